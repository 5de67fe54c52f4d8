"""One problem split over the devices of a mesh by its points (`shard`), and its solve.

Each device (a *shard*) holds a contiguous run of the points, with all of their observations
and camera pairs: a track never spans two shards. The cameras and the parameter groups are
whole on every shard. The solve is the single-device loop, run by every shard on its part
under `jax.shard_map`: every sum over observations into the cameras' or groups' rows (the
gradient, ``JᵀJ``'s blocks, ``S·x``, the reduced matrix) and every sum of a cost, a model
decrease or a norm over observations or points is completed across the shards
(`_problem.across_shards`), so every shard computes the same reduced system, takes the same
step and makes the same accept/reject and stopping decisions. Points, their ``3×3`` blocks
and the back-substitution stay local. PCG communicates one camera-sized vector per iteration.

Shards are padded to equal sizes exactly as `jaxba.pad` pads a problem: padded observations
repeat the shard's last one with weight zero and padded points are fixed.
"""

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._host import device_array
from ._batch import is_concrete, pad, without_padding_start
from ._problem import BAParams, CameraPairs, Fix, Problem

AXIS_NAME = "points"


class ShardedProblem(eqx.Module):
    """A `Problem` split over the devices of a one-axis `mesh` by its points (see `shard`).

    `local` holds the shards' problems: every per-observation and per-point array is the
    concatenation of the shards' (padded to equal lengths), the cameras' and groups' arrays are
    those of the whole problem. `point_starts` and `point_counts` are each shard's run of the
    problem's points, `observation_counts` its observations before padding."""

    local: Problem
    mesh: Mesh = eqx.field(static=True)
    sharded_leaves: tuple = eqx.field(static=True)  # per leaf of `local`: split over the mesh or whole
    point_starts: tuple = eqx.field(static=True)
    point_counts: tuple = eqx.field(static=True)
    observation_counts: tuple = eqx.field(static=True)
    num_points: int = eqx.field(static=True)

    @property
    def num_shards(self) -> int:
        return len(self.point_counts)

    @property
    def num_cameras(self) -> int:
        return self.local.num_cameras

    @property
    def group_rows(self) -> tuple:
        return self.local.group_rows

    @property
    def points_per_shard(self) -> int:
        """Each shard's padded number of points."""
        return self.local.num_points

    @property
    def balance(self) -> float:
        """The largest shard's observations over the mean (1.0: perfectly balanced)."""
        counts = np.asarray(self.observation_counts)
        return float(counts.max() / counts.mean())

    def specs(self):
        """The `PartitionSpec` of every leaf of `local`, as a pytree of its shape."""
        leaves, treedef = jax.tree_util.tree_flatten(self.local)
        return jax.tree_util.tree_unflatten(
            treedef, [PartitionSpec(AXIS_NAME) if split else PartitionSpec() for split in self.sharded_leaves])

    def shard_points(self, points):
        """The problem's ``(num_points, ...)`` array laid out by shards: each shard's run, padded
        with copies of its last row."""
        return points[device_array(self._gather_index())]

    def shard_cotangent(self, points):
        """`shard_points` for a cotangent: each padded row is zero, not a copy, so that the
        padding carries no derivative."""
        return self._zero_padding(self.shard_points(points))

    def unshard_points(self, points):
        """The inverse of `shard_points`: the problem's rows from the shards' layout."""
        n = self.points_per_shard
        index = np.concatenate([k * n + np.arange(count) for k, count in enumerate(self.point_counts)])
        return points[device_array(index)]

    def addressable_points(self, points):
        """This process's points of `points` laid out by shards (the points of a solution of a
        problem from `jaxba.bal.load_sharded`, whose processes hold their own shards only):
        ``(point_index, rows)``, numpy arrays of the points' indices in the whole problem and
        their rows, the padding left out."""
        n = self.points_per_shard
        pieces = {}
        for piece in getattr(points, "addressable_shards", None) or []:
            pieces.setdefault(piece.index[0].start or 0, piece.data)
        if not pieces:
            pieces = {0: points}
        index, rows = [], []
        for k in addressable_shards(self.mesh):
            start = next(s for s, block in pieces.items() if s <= k * n and k * n + n <= s + block.shape[0])
            offset = k * n - start
            rows.append(np.asarray(pieces[start][offset:offset + self.point_counts[k]]))
            index.append(self.point_starts[k] + np.arange(self.point_counts[k]))
        return np.concatenate(index), np.concatenate(rows)

    def _in_problem_layout(self, points) -> bool:
        """Whether `points` are the problem's rows (``(num_points, 3)``) rather than laid out by
        shards (``(num_shards * points_per_shard, 3)``, as `jaxba.bal.load_sharded` gives them).
        Where the two shapes agree, so do the layouts (every shard is full, none is padded)."""
        return points.shape[0] == self.num_points

    def _to_shards(self, points, cotangent: bool = False):
        """`points` in either layout (`_in_problem_layout`) laid out by shards; for a `cotangent`,
        with the padded rows zero."""
        if self._in_problem_layout(points):
            return self.shard_cotangent(points) if cotangent else self.shard_points(points)
        return self._zero_padding(points) if cotangent else points

    def _zero_padding(self, points):
        """`points` laid out by shards with their padded rows zero."""
        n = self.points_per_shard
        real = np.concatenate([np.arange(n) < count for count in self.point_counts])
        return points * jnp.asarray(real, points.dtype).reshape((-1,) + (1,) * (points.ndim - 1))

    def _from_shards(self, points, like):
        """The inverse of `_to_shards`: `points` laid out by shards in the layout of `like`."""
        return self.unshard_points(points) if self._in_problem_layout(like) else points

    def _gather_index(self):
        n = self.points_per_shard
        return np.concatenate([start + np.minimum(np.arange(n), count - 1)
                               for start, count in zip(self.point_starts, self.point_counts)])


def shard(problem: Problem, mesh: Optional[Mesh] = None, *, params: Optional[BAParams] = None) -> ShardedProblem:
    """Split `problem` over the devices of `mesh` (default: every device, ``jax.devices()``) by its
    points, for `jaxba.solve` (``jaxba.solve(jaxba.shard(problem), params)`` takes and returns
    the problem's parameters, as the unsharded solve does).

    The points are cut into one contiguous run per device, each with as nearly the same number
    of observations as whole tracks allow (`ShardedProblem.balance`); then the shards are padded
    to equal sizes exactly (see the module docstring). `mesh` has one axis. A problem without
    points (a pose graph) is not sharded. `params` (any parameters of the problem) give the
    parameter dimensions where `Problem.build` did not record them.
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"jaxba.shard takes a jaxba.Problem, got {type(problem).__name__}.")
    if not is_concrete(problem):
        raise ValueError("jaxba.shard splits a problem on the host: call it outside jax.jit, on concrete arrays.")
    if problem.axis_name is not None:
        raise ValueError("this problem is already one shard of a sharded problem.")
    mesh = one_axis_mesh(mesh, AXIS_NAME)
    num_shards = mesh.size
    if problem.num_observations == 0 or problem.num_points < num_shards:
        raise ValueError(f"a problem with {problem.num_points} points cannot be split over {num_shards} devices "
                         "(each shard needs at least one point; a pose graph has none).")
    if params is not None:
        stored_dims = (int(params.cameras.shape[-1]),
                       tuple((name, int(params.groups[name].shape[-1])) for name, _ in problem.group_rows))
        if problem.stored_dims not in (None, stored_dims):
            raise ValueError(f"params have the dimensions {stored_dims} but the problem was built for "
                             f"{problem.stored_dims}.")
        problem = dataclasses.replace(problem, stored_dims=stored_dims)
    if problem.stored_dims is None:
        raise ValueError("jaxba.shard needs the parameter dimensions: pass params=, or build the problem "
                         "with params= (or camera_dim= and group_dims=).")
    point_index = np.asarray(problem.point_index)
    starts = _point_runs(point_index, problem.num_points, num_shards)
    counts = np.diff(np.append(starts, problem.num_points))
    first_observation = np.searchsorted(point_index, starts)
    observation_ends = np.append(first_observation[1:], problem.num_observations)
    shards = {k: _shard_problem(problem, int(first_observation[k]), int(observation_ends[k]), int(starts[k]),
                                int(starts[k] + counts[k]))
              for k in addressable_shards(mesh)}
    num_pairs = None
    if problem.camera_pairs is not None:
        shard_of = np.searchsorted(first_observation, np.asarray(problem.camera_pairs.observation_a), side="right") - 1
        num_pairs = int(np.bincount(shard_of, minlength=num_shards).max())
    return _assemble(shards, mesh, starts, counts, observation_ends - first_observation, problem.num_points,
                     num_pairs)


def shard_part(part: Problem, mesh: Mesh, starts, num_points: int, observation_counts) -> ShardedProblem:
    """`shard` for a process that holds only its part of a problem: `part` has all cameras and
    groups, and the points (with all their observations) of the runs of this process's shards of
    `mesh`, in order (`starts`: every shard's first point of the whole problem's `num_points`;
    `observation_counts`: every shard's observations). The processes agree on the camera-pair
    blocks and the padded sizes through `jax.experimental.multihost_utils`."""
    starts = np.asarray(starts)
    counts = np.diff(np.append(starts, num_points))
    mine = addressable_shards(mesh)
    local_starts = np.concatenate([[0], np.cumsum(counts[mine])])
    point_index = np.asarray(part.point_index)
    first_observation = np.searchsorted(point_index, local_starts)
    shards = {k: _shard_problem(part, int(first_observation[i]), int(first_observation[i + 1]),
                                int(local_starts[i]), int(local_starts[i + 1]))
              for i, k in enumerate(mine)}
    num_pairs = None
    pairs = part.camera_pairs
    have_pairs = _all_processes(np.asarray([pairs is not None]))
    if have_pairs.all():
        # Every process's blocks are those its observations share; the whole problem's are their
        # union, in the order of their (row, column) codes, as `build_camera_pairs` sorts them.
        codes = np.asarray(pairs.block_row, np.int64) * part.num_cameras + np.asarray(pairs.block_col)
        every = _all_processes(codes, ragged=True)
        union = np.unique(np.concatenate(every))
        for k, s in shards.items():
            block = codes[np.asarray(s.camera_pairs.block_index)]
            shards[k] = dataclasses.replace(s, camera_pairs=dataclasses.replace(
                s.camera_pairs, block_index=device_array(np.searchsorted(union, block), np.int32),
                block_row=device_array(union // part.num_cameras, np.int32),
                block_col=device_array(union % part.num_cameras, np.int32), num_blocks=int(union.shape[0])))
        local_pairs = max(s.camera_pairs.observation_a.shape[0] for s in shards.values())
        num_pairs = int(_all_processes(np.asarray([local_pairs])).max())
    elif pairs is not None:
        # Some process's part has too many pairs for dense Schur (camera_pairs="auto"): none has them.
        shards = {k: dataclasses.replace(s, camera_pairs=None) for k, s in shards.items()}
    return _assemble(shards, mesh, starts, counts, np.asarray(observation_counts), num_points, num_pairs)


def addressable_shards(mesh: Mesh) -> list:
    """The shards (positions along the mesh's axis) whose devices belong to this process."""
    return [k for k, device in enumerate(mesh.devices.flat) if device.process_index == jax.process_index()]


def _all_processes(values: np.ndarray, ragged: bool = False):
    """`values` of every process (stacked; a list of arrays if `ragged`, whose lengths may
    differ), through JAX's collectives: just `values` in a single process."""
    if jax.process_count() == 1:
        return [values] if ragged else values[None]
    from jax.experimental import multihost_utils

    if not ragged:
        return np.asarray(multihost_utils.process_allgather(values))
    lengths = np.asarray(multihost_utils.process_allgather(np.asarray([values.shape[0]])))[:, 0]
    padded = np.zeros(max(int(lengths.max()), 1), values.dtype)  # an empty array gathers nothing
    padded[:values.shape[0]] = values
    every = np.asarray(multihost_utils.process_allgather(padded))
    return [row[:n] for row, n in zip(every, lengths)]


def _assemble(shards: dict, mesh: Mesh, starts, counts, observation_counts, num_points: int,
              num_pairs: Optional[int]) -> ShardedProblem:
    """The `ShardedProblem` of `shards` (``{position on the mesh: unpadded shard}``, those of this
    process's devices), padded to the sizes common to all shards: every shard's observations
    (`observation_counts`) and points (`counts`), and `num_pairs` the largest shard's pairs."""
    sizes = dict(num_observations=int(np.max(observation_counts)) + 1, num_points=int(np.max(counts)))
    first = next(iter(shards.values()))
    if first.camera_pairs is not None:
        sizes |= dict(num_pairs=num_pairs + 1, num_pair_blocks=first.camera_pairs.num_blocks)
    padded = {k: dataclasses.replace(without_padding_start(pad(s, _placeholder_params(s), **sizes)[0]),
                                     axis_name=AXIS_NAME)
              for k, s in shards.items()}
    flat = {k: jax.tree_util.tree_flatten(p) for k, p in padded.items()}
    treedef = flat[next(iter(flat))][1]
    if any(t != treedef for _, t in flat.values()):
        raise AssertionError("the shards of a problem differ in structure")  # pad makes them alike
    split = _split_leaves(next(iter(padded.values())))
    leaves = []
    for i, is_split in enumerate(split):
        parts = {k: np.asarray(f[0][i]) for k, f in flat.items()}
        if is_split:
            leaves.append(array_from_shards(mesh, parts))
        else:
            leaves.append(jax.device_put(next(iter(parts.values())), NamedSharding(mesh, PartitionSpec())))
    return ShardedProblem(
        local=jax.tree_util.tree_unflatten(treedef, leaves), mesh=mesh, sharded_leaves=tuple(split),
        point_starts=tuple(int(s) for s in starts), point_counts=tuple(int(c) for c in counts),
        observation_counts=tuple(int(n) for n in observation_counts), num_points=int(num_points),
    )


def array_from_shards(mesh: Mesh, parts: dict):
    """One array split over `mesh`'s axis from the parts of this process's shards
    (``{position on the mesh: numpy array}``, all of one shape)."""
    shape = next(iter(parts.values())).shape
    n = shape[0]
    return jax.make_array_from_callback(
        (mesh.size * n,) + shape[1:], NamedSharding(mesh, PartitionSpec(AXIS_NAME)),
        lambda index: parts[(index[0].start or 0) // n])


def one_axis_mesh(mesh: Optional[Mesh], axis_name: str) -> Mesh:
    """`mesh` (default: every device of ``jax.devices()``), checked to have one axis, with that
    axis named `axis_name` (the name jaxba's collectives use)."""
    if mesh is None:
        return Mesh(np.asarray(jax.devices()), (axis_name,))
    if not isinstance(mesh, Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be a jax.sharding.Mesh with one axis, got {mesh!r}.")
    return mesh if mesh.axis_names[0] == axis_name else Mesh(mesh.devices, (axis_name,))


def _point_runs(point_index, num_points: int, num_shards: int):
    """The first point of each shard (`_point_runs_of_counts`) for the observations' point
    indices, in any order."""
    return _point_runs_of_counts(np.bincount(point_index, minlength=num_points), num_shards)


def _point_runs_of_counts(per_point, num_shards: int):
    """The first point of each shard, from the number of observations of each point: cuts
    between points nearest to equal shares of the observations, each shard keeping at least one
    point."""
    num_points = per_point.shape[0]
    observations_before = np.concatenate([[0], np.cumsum(per_point)])
    targets = np.arange(1, num_shards) * (observations_before[-1] / num_shards)
    right = np.clip(np.searchsorted(observations_before, targets), 1, num_points)
    left = right - 1
    nearer = np.where(np.abs(observations_before[left] - targets) <= np.abs(observations_before[right] - targets),
                      left, right)
    starts = [0]
    for k, cut in enumerate(nearer, start=1):
        # At least one point per shard, and room for one in each of the shards after it.
        starts.append(int(min(max(cut, starts[-1] + 1), num_points - (num_shards - k))))
    return np.asarray(starts)


def _shard_problem(problem: Problem, o0: int, o1: int, p0: int, p1: int) -> Problem:
    """The problem of observations ``o0:o1`` and points ``p0:p1`` (whole tracks), indexed
    locally; cameras, groups and camera-pair blocks as in `problem`."""
    rows = lambda x: device_array(np.asarray(x)[o0:o1])
    fixed = dict(problem.fixed)
    if "points" in fixed:
        mask = fixed["points"].resolve(problem.num_points, 3, bool, xp=np)
        fixed["points"] = Fix(mask=device_array(mask[p0:p1]))
    pairs = problem.camera_pairs
    if pairs is not None:
        a = np.asarray(pairs.observation_a)
        mine = (a >= o0) & (a < o1)
        pairs = CameraPairs(
            observation_a=device_array(a[mine] - o0),
            observation_b=device_array(np.asarray(pairs.observation_b)[mine] - o0),
            block_index=device_array(np.asarray(pairs.block_index)[mine]),
            block_row=pairs.block_row, block_col=pairs.block_col, num_blocks=pairs.num_blocks,
            sorted_by_block=pairs.sorted_by_block,
        )
    return Problem(
        residual=problem.residual,
        camera_index=rows(problem.camera_index),
        point_index=device_array(np.asarray(problem.point_index)[o0:o1] - p0),
        observations=jax.tree_util.tree_map(rows, problem.observations),
        observation_order=rows(problem.observation_order),
        camera_manifold=problem.camera_manifold,
        camera_pairs=pairs,
        loss=problem.loss,
        weights=None if problem.weights is None else rows(problem.weights),
        group_index={name: rows(index) for name, index in problem.group_index.items()},
        group_manifolds=problem.group_manifolds,
        fixed=fixed,
        num_cameras=problem.num_cameras,
        num_points=p1 - p0,
        group_rows=problem.group_rows,
        per_camera_groups=problem.per_camera_groups,
        camera_owned_groups=problem.camera_owned_groups,
        stored_dims=problem.stored_dims,
        terms=problem.terms,
    )


def _placeholder_params(problem: Problem) -> BAParams:
    """Zero parameters of the problem's recorded dimensions and its observations' dtype (what
    `pad` reads from parameters)."""
    dtype = jax.tree_util.tree_leaves(problem.observations)[0].dtype
    camera_dim, group_dims = problem.stored_dims
    groups = {name: np.zeros((rows, dict(group_dims)[name]), dtype) for name, rows in problem.group_rows}
    return BAParams(np.zeros((problem.num_cameras, camera_dim), dtype), np.zeros((problem.num_points, 3), dtype),
                    groups)


def _split_leaves(problem: Problem) -> list:
    """For every leaf of `problem`: whether it is per observation or per point (split over the
    shards) rather than whole on every shard."""
    marks = jax.tree_util.tree_map(lambda _: False, problem)
    split = lambda node: jax.tree_util.tree_map(lambda _: True, node)

    def per_shard(p):
        nodes = [p.camera_index, p.point_index, p.observations, p.observation_order, p.weights,
                 p.fixed["points"].mask, *p.group_index.values()]
        if p.camera_pairs is not None:
            nodes += [p.camera_pairs.observation_a, p.camera_pairs.observation_b, p.camera_pairs.block_index]
        return nodes

    marks = eqx.tree_at(per_shard, marks, replace_fn=split)
    return jax.tree_util.tree_leaves(marks)
