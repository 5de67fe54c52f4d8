"""Batches of problems: padding problems of different sizes to one shape, and stacking them.

`jax.vmap` needs every problem of a batch to have the same array shapes and the same static
sizes. `pad` grows a problem to given sizes without changing its solution: padded observations
repeat the last observation with weight zero (no cost, no Jacobian), padded cameras, points and
group rows are fixed copies of the last row (the identity in the linear system), and padded
camera pairs point at a padded observation (a zero block). `stack` pads a list of problems to
their common sizes and stacks them along a new leading axis, ready for `jax.vmap`.

The same padding serves problems that grow (an incremental reconstruction): `size_class`
rounds every size up to a geometric ladder, so that a problem padded to its class
(``jaxba.solve(..., capacity="size_class")``) reuses the solver compiled for the class instead
of compiling a new one for every size. With concrete arrays the padding is done in NumPy:
eager ``jnp`` calls would compile a small XLA kernel for every new shape.
"""

import dataclasses
import math
from typing import Optional, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from . import _problem
from ._problem import BAParams, CameraPairs, Fix, Problem, default_pair_order, order_pairs
from ._structure import structure_of


# Each size class is at most this factor above the one below it. Measured on the incremental
# benchmark (docs/performance.md, "Problems that grow, measured"): against 1.25 and 2.0, 1.5 gave the
# fewest seconds with a warm cache and as few as 2.0 with an empty one; it pads by 23 % on average.
SIZE_CLASS_GROWTH = 1.5


def is_concrete(*xs) -> bool:
    """Whether nothing in the pytrees `xs` is traced (a call with concrete arrays, not under
    `jax.jit`, `vmap` or `grad`)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def _concatenate(parts):
    """``jnp.concatenate`` along axis 0, in NumPy when nothing is traced (no kernel to compile
    for each new shape)."""
    if is_concrete(parts):
        return device_array(np.concatenate([np.asarray(p) for p in parts]))
    return jnp.concatenate(parts)


def _pad_rows(x, n):
    """Pad the leading axis of ``x`` to ``n`` rows with copies of the last row."""
    extra = n - x.shape[0]
    if extra < 0:
        raise ValueError(f"cannot pad {x.shape[0]} rows down to {n}.")
    if extra == 0:
        return x
    if is_concrete(x):
        host = np.asarray(x)
        return device_array(np.concatenate([host, np.repeat(host[-1:], extra, axis=0)]))
    return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)


def _first_rows(x, n):
    return device_array(np.asarray(x)[:n]) if is_concrete(x) else x[:n]


def _fix_from(fix: Optional[Fix], old_rows: int, new_rows: int, dim: int) -> Fix:
    """The `Fix` of a padded group as a boolean ``(new_rows, dim)`` mask: the old fixed
    coordinates, plus every padded row. A mask has the same shape whatever is fixed, so padded
    problems that fix different rows still stack."""
    if fix is None:
        old = np.zeros((old_rows, dim), bool)
    else:
        old = fix.resolve(old_rows, dim, bool, xp=np if is_concrete(fix) else jnp)
    return Fix(mask=_concatenate([old, np.ones((new_rows - old_rows, dim), bool)]))


def _pad_pairs(pairs: CameraPairs, num_pairs: int, num_blocks: int, dummy_observation: int) -> CameraPairs:
    extra_pairs = num_pairs - pairs.observation_a.shape[0]
    extra_blocks = num_blocks - pairs.num_blocks
    if extra_pairs < 0 or extra_blocks < 0:
        raise ValueError(
            f"cannot pad {pairs.observation_a.shape[0]} camera pairs in {pairs.num_blocks} blocks "
            f"down to {num_pairs} pairs in {num_blocks} blocks."
        )
    dummy = np.full((extra_pairs,), dummy_observation, np.int32)
    # Padded pairs go to the last block, so block indices sorted by block stay sorted.
    last_block = np.full((extra_pairs,), num_blocks - 1, np.int32)
    zeros = np.zeros((extra_blocks,), np.int32)
    return CameraPairs(
        observation_a=_concatenate([pairs.observation_a, dummy]),
        observation_b=_concatenate([pairs.observation_b, dummy]),
        block_index=_concatenate([pairs.block_index, last_block]),
        block_row=_concatenate([pairs.block_row, zeros]),
        block_col=_concatenate([pairs.block_col, zeros]),
        num_blocks=num_blocks,
        sorted_by_block=pairs.sorted_by_block,
        padding_start=_padding_start(pairs.padding_start, pairs.observation_a.shape[0]),
    )


def _padding_start(earlier, count: int):
    """The index of the first padded item: that of an earlier padding, else `count` (set even
    where nothing is added, so that every problem of a size class has the same pytree)."""
    return device_array(np.asarray(count, np.int32)) if earlier is None else earlier


def without_padding_start(problem: Problem) -> Problem:
    """`problem` with its `padding_start`s dropped, for the padded problems of a batch and the
    shards of one problem. Under `vmap` a batch of starts would turn the skip of padded chunks
    into a select between whole accumulators, once per chunk; a sharded problem copies its
    scalar leaves whole to every shard, whose starts differ. Their padded rows keep weight
    zero, so the solve is the same."""
    pairs = problem.camera_pairs
    if pairs is not None:
        pairs = dataclasses.replace(pairs, padding_start=None)
    return dataclasses.replace(problem, camera_pairs=pairs, padding_start=None)


def pad(problem: Problem, params: BAParams, *, num_observations: int, num_cameras: Optional[int] = None,
        num_points: Optional[int] = None, group_rows: Optional[dict] = None,
        num_pairs: Optional[int] = None, num_pair_blocks: Optional[int] = None,
        term_rows: Optional[dict] = None):
    """Grow `problem` and `params` to the given sizes without changing the solution.

    Returns ``(problem, params)``. Padding adds weights (ones) to a problem without them; the
    padded observations have weight zero, so they need a loss that is zero at weight zero (all
    of jaxba's are). The first ``num_cameras``/``num_points`` rows of the solution are those of
    the unpadded problem (see `unpad`). The padded problem records where its padding starts
    (`Problem.padding_start`, and the pair lists' own), so that the solver's chunked loops over
    observations and pairs skip the chunks of padding alone at run time; the problems of a
    `stack` do not (under `vmap` the skip would compute both ways): stack padded problems with
    `stack`, or drop their starts. The loss must have finite derivatives at zero, as jaxba's
    do: skipped rows have zero residuals. `term_rows` (``{term name: rows}``) pads camera-only
    terms the same way: copies of their last row, of weight zero.
    """
    n_obs = problem.num_observations
    if n_obs == 0 and (num_observations or (num_points or 0) > problem.num_points or num_pairs or num_pair_blocks):
        # A padded observation copies the last one; a problem without any (a pose graph) pads only
        # its cameras and term rows.
        raise ValueError("a problem without observations (a pose graph) pads only num_cameras, group_rows and "
                         f"term_rows; got num_observations={num_observations}, num_points={num_points}, "
                         f"num_pairs={num_pairs}, num_pair_blocks={num_pair_blocks}.")
    num_cameras = problem.num_cameras if num_cameras is None else num_cameras
    num_points = problem.num_points if num_points is None else num_points
    group_rows = dict(problem.group_rows) | (group_rows or {})
    extra = num_observations - n_obs
    if extra < 0:
        raise ValueError(f"cannot pad {n_obs} observations down to {num_observations}.")
    pairs = problem.camera_pairs
    if pairs is not None:
        num_pairs = pairs.observation_a.shape[0] if num_pairs is None else num_pairs
        num_pair_blocks = pairs.num_blocks if num_pair_blocks is None else num_pair_blocks
        if num_pairs > pairs.observation_a.shape[0] and extra == 0:
            raise ValueError("padding camera pairs needs at least one padded observation to point at.")
        # The order the padded block count calls for: problems padded alike (a batch, one size
        # class) then agree in it, which is static.
        pairs = order_pairs(_pad_pairs(pairs, num_pairs, num_pair_blocks, num_observations - 1),
                            default_pair_order(num_pair_blocks, num_pairs, num_observations))
    dtype = params.points.dtype
    unknown = sorted(set(term_rows or {}) - {term.name for term in problem.terms})
    if unknown:
        raise ValueError(f"term_rows names {unknown}, which are not terms of the problem "
                         f"({sorted(term.name for term in problem.terms)}).")
    weights = np.ones((n_obs,), dtype) if problem.weights is None else problem.weights
    weights = _concatenate([weights, np.zeros((extra,), dtype)])
    order = _concatenate([problem.observation_order, np.arange(n_obs, num_observations, dtype=np.int32)])
    structure = structure_of(problem, params)
    dims = {block.name: block.dim for block in structure.blocks} | {"points": structure.point_dim}
    sizes = {"cameras": (problem.num_cameras, num_cameras), "points": (problem.num_points, num_points)}
    sizes |= {name: (rows, group_rows[name]) for name, rows in problem.group_rows}
    fixed = {name: _fix_from(problem.fixed.get(name), old, new, dims[name]) for name, (old, new) in sizes.items()}
    padded = Problem(
        residual=problem.residual,
        camera_index=_pad_rows(problem.camera_index, num_observations),
        point_index=_pad_rows(problem.point_index, num_observations),
        observations=jax.tree_util.tree_map(lambda x: _pad_rows(x, num_observations), problem.observations),
        observation_order=order,
        camera_manifold=problem.camera_manifold,
        camera_pairs=pairs,
        loss=problem.loss,
        weights=weights,
        group_index={name: _pad_rows(index, num_observations) for name, index in problem.group_index.items()},
        group_manifolds=problem.group_manifolds,
        fixed=fixed,
        num_cameras=num_cameras,
        num_points=num_points,
        group_rows=tuple((name, group_rows[name]) for name, _ in problem.group_rows),
        # A padded observation repeats the last one and padded rows serve no observation, so
        # what the groups' rows are a function of is unchanged.
        per_camera_groups=problem.per_camera_groups,
        camera_owned_groups=problem.camera_owned_groups,
        stored_dims=problem.stored_dims,
        terms=tuple(_pad_term(term, (term_rows or {}).get(term.name, term.num_rows), dtype)
                    for term in problem.terms),
        padding_start=_padding_start(problem.padding_start, n_obs),
    )
    padded_params = BAParams(
        cameras=_pad_rows(params.cameras, num_cameras),
        points=_pad_rows(params.points, num_points),
        groups={name: _pad_rows(x, group_rows[name]) for name, x in params.groups.items()},
    )
    return padded, padded_params


def _pad_term(term, rows: int, dtype):
    extra = rows - term.num_rows
    if extra < 0:
        raise ValueError(f"cannot pad term {term.name!r} from {term.num_rows} rows down to {rows}.")
    # Weights always, even when nothing is added: the problems of a batch must share one pytree.
    weights = np.ones((term.num_rows,), dtype) if term.weights is None else term.weights
    return eqx.tree_at(
        lambda t: (t.camera_index, t.data, t.weights), term,
        (_pad_rows(term.camera_index, rows), jax.tree_util.tree_map(lambda x: _pad_rows(x, rows), term.data),
         _concatenate([weights, np.zeros((extra,), dtype)])),
        is_leaf=lambda x: x is None)


def unpad(params: BAParams, like: BAParams) -> BAParams:
    """The rows of padded `params` that belong to the problem `like` was the parameters of."""
    return BAParams(
        cameras=_first_rows(params.cameras, like.cameras.shape[0]),
        points=_first_rows(params.points, like.points.shape[0]),
        groups={name: _first_rows(params.groups[name], x.shape[0]) for name, x in like.groups.items()},
    )


def size_class(n: int, growth: float = SIZE_CLASS_GROWTH) -> int:
    """The smallest size of the ladder ``1, 2, 3, 5, 8, 12, 18, 27, 41, 62, ...`` (for the
    default growth 1.5: each step ``⌈growth·previous⌉``, at least one more) that holds `n`."""
    if not growth > 1:
        raise ValueError(f"growth must be > 1, got {growth}.")
    size = 1
    while size < n:
        size = max(size + 1, math.ceil(size * growth))
    return size


def _counts(problem: Problem) -> dict:
    """The least sizes `pad` accepts for `problem`, as its keyword arguments: every count as it
    is, plus the padded observation and pair block that padded camera pairs point at."""
    if problem.num_observations == 0:  # a pose graph: its cameras and term rows
        return dict(num_observations=0, num_cameras=problem.num_cameras, group_rows=dict(problem.group_rows),
                    term_rows={term.name: term.num_rows for term in problem.terms})
    counts = dict(num_observations=problem.num_observations, num_cameras=problem.num_cameras,
                  num_points=problem.num_points, group_rows=dict(problem.group_rows))
    if problem.terms:
        counts["term_rows"] = {term.name: term.num_rows for term in problem.terms}
    pairs = problem.camera_pairs
    if pairs is not None:
        counts["num_observations"] = problem.num_observations + 1
        counts["num_pairs"] = pairs.observation_a.shape[0]
        counts["num_pair_blocks"] = pairs.num_blocks + 1
    return counts


def _map_counts(counts: dict, f, *others) -> dict:
    """`counts` with ``f(key, n, *same count of each of others)`` applied to every count, nested
    dicts (group and term rows) too."""
    return {key: {name: f(key, n, *(o[key][name] for o in others)) for name, n in value.items()}
            if isinstance(value, dict) else f(key, value, *(o[key] for o in others))
            for key, value in counts.items()}


def _unless_no_observations(key: str, n: int, size: int) -> int:
    """`size`, except that a pose graph (no observations) stays without observations."""
    return 0 if key == "num_observations" and n == 0 else size


def capacity_of(problem: Problem, growth: float = SIZE_CLASS_GROWTH) -> dict:
    """The sizes of `problem`'s size class, as keyword arguments of `pad`: every count
    (observations, cameras, points, group rows, camera pairs and their blocks) rounded up with
    `size_class`. Problems of one class share one compiled solver."""
    return _map_counts(_counts(problem), lambda key, n: _unless_no_observations(
        key, n, _in_point_order(key, n, size_class(n, growth))))


def _in_point_order(key: str, n: int, size: int) -> int:
    """`size`, except that pair blocks stop at `POINT_ORDER_MAX_BLOCKS` while their real count `n`
    fits in it: more would sort the pairs by block (unless their products come from
    per-observation factors, `_problem.pair_factors`, which keep observation order at any block
    count), which is slower on CPU than the observation order the real count allows (on CPU
    only: elsewhere they are always sorted by block). The cap is off the ladder, but as
    reproducible for another process."""
    if key == "num_pair_blocks" and not default_pair_order(n) and default_pair_order(size):
        return _problem.POINT_ORDER_MAX_BLOCKS
    return size


# Counts whose padding costs little per iteration, so `GrowingCapacity` gives them the square of
# its headroom: a padded point is one 3x3 identity block, a padded pair block one zero block of
# the reduced matrix, and on CPU the chunks of padded observations and pairs are skipped
# (`Problem.padding_start`; on GPU and TPU the chunks are 65,536 long, so little is skipped
# there). Padded cameras and group rows are not cheap: they widen the dense reduced matrix, and
# its factorisation with it (docs/performance.md).
_CHEAP_COUNTS = ("num_points", "num_pair_blocks")
_CHEAP_COUNTS_CPU = _CHEAP_COUNTS + ("num_observations", "num_pairs")


def _cheap_counts() -> tuple:
    return _CHEAP_COUNTS_CPU if jax.default_backend() == "cpu" else _CHEAP_COUNTS


class GrowingCapacity:
    """The sizes to pad a growing problem to, so that a sequence of solves compiles few solvers.

    An incremental reconstruction solves a problem that gains a few cameras, points and
    observations each time. Pass one `GrowingCapacity` to every call of
    ``jaxba.solve(..., capacity=capacity)``: while the problem fits the current sizes, it is
    padded to them and the compiled solver is reused; once any count outgrows them, *every*
    count moves up at once to its size class (`size_class` with ratio `growth`) of
    ``headroom`` times its present value for the cameras and group rows, ``headroom²`` for the
    points and pair blocks and, on CPU, for the observations and camera pairs, whose padding
    costs little there (chunks of padding alone are skipped). Rounding each count on its own,
    as ``capacity="size_class"`` does, changes class whenever any one of the five counts
    crosses a step: on the 45 solves of
    `bench/incremental.py` that meant 22 compilations against 5 (8 before padded chunks were
    skipped, with a headroom of 1.25 and the observations and pairs at ``headroom``).

    The sizes only grow, and they lie on a ladder, so another process that grows a problem the
    same way finds the same solvers in the persistent compilation cache. A problem with other
    parameter groups, terms or pair lists than the last one starts afresh. `changes` counts how
    often the sizes changed (each change is one solver to compile), `sizes` holds the current
    ones (`jaxba.pad`'s keywords), and `fit(problem)` returns the sizes for `problem` without
    solving.
    """

    def __init__(self, growth: float = 1.25, headroom: float = 1.5):
        if not growth > 1:
            raise ValueError(f"growth must be > 1, got {growth}.")
        if not headroom >= 1:
            raise ValueError(f"headroom must be >= 1, got {headroom}.")
        self.growth = growth
        self.headroom = headroom
        self.sizes: Optional[dict] = None
        self.changes = 0

    def fit(self, problem: Problem) -> dict:
        """The sizes to pad `problem` to: the current ones if it fits them, else larger ones
        (which become the current ones)."""
        counts = _counts(problem)
        if self.sizes is not None and _fits(counts, self.sizes):
            return self.sizes
        previous = self.sizes if self.sizes is not None and _same_keys(counts, self.sizes) else None

        cheap = _cheap_counts()

        def grown(key, n):
            room = self.headroom ** 2 if key in cheap else self.headroom
            size = size_class(math.ceil(n * room), self.growth)
            return _unless_no_observations(key, n, _in_point_order(key, n, size))

        sizes = _map_counts(counts, grown)
        if previous is not None:
            sizes = _map_counts(sizes, lambda _, m, before: max(m, before), previous)
        self.sizes = sizes
        self.changes += 1
        return sizes

    def __repr__(self) -> str:
        return f"GrowingCapacity(growth={self.growth}, headroom={self.headroom}, sizes={self.sizes}, changes={self.changes})"


def _same_keys(counts: dict, sizes: dict) -> bool:
    return counts.keys() == sizes.keys() and all(
        counts[key].keys() == sizes[key].keys() for key in counts if isinstance(counts[key], dict))


def _fits(counts: dict, sizes: dict) -> bool:
    return _same_keys(counts, sizes) and all(jax.tree_util.tree_leaves(
        _map_counts(counts, lambda _, n, size: n <= size, sizes)))


def stack(problems: Sequence[Problem], params: Sequence[BAParams]):
    """Pad every problem to the largest sizes among them and stack along a new leading axis.

    Returns ``(problems, params)`` for ``jax.vmap`` (or `eqx.filter_vmap`) of `jaxba.solve`:
    one compiled solve for the whole batch. The problems must share their residual, loss type,
    manifolds and parameter groups.
    """
    if len(problems) != len(params) or not problems:
        raise ValueError(f"need as many params as problems (at least one), got {len(problems)} and {len(params)}.")
    sizes = dict(
        num_observations=max(p.num_observations for p in problems),
        num_cameras=max(p.num_cameras for p in problems),
        num_points=max(p.num_points for p in problems),
    )
    names = {p.group_names for p in problems}
    if len(names) != 1:
        raise ValueError(f"the problems of a batch must have the same parameter groups, got {sorted(names)}.")
    sizes["group_rows"] = {name: max(dict(p.group_rows)[name] for p in problems) for name in problems[0].group_names}
    term_names = {tuple(t.name for t in p.terms) for p in problems}
    if len(term_names) != 1:
        raise ValueError(f"the problems of a batch must have the same terms, got {sorted(term_names)}.")
    if problems[0].terms:
        sizes["term_rows"] = {name: max(t.num_rows for p in problems for t in p.terms if t.name == name)
                              for name in term_names.pop()}
    with_pairs = {p.camera_pairs is not None for p in problems}
    if len(with_pairs) != 1:
        raise ValueError("either every problem of a batch has camera-pair lists or none has.")
    if with_pairs.pop() and sizes["num_observations"]:  # pose graphs' pair lists are empty
        n_pairs = [p.camera_pairs.observation_a.shape[0] for p in problems]
        sizes["num_pairs"] = max(n_pairs)
        sizes["num_pair_blocks"] = max(p.camera_pairs.num_blocks for p in problems) + 1
        # A padded pair must point at a padded observation, so pad every problem by one.
        sizes["num_observations"] += 1
    padded = [pad(p, x, **sizes) for p, x in zip(problems, params)]
    padded = [(without_padding_start(p), x) for p, x in padded]
    arrays = [eqx.partition(item, eqx.is_array) for item in padded]
    statics = {_static_key(s) for _, s in arrays}
    if len(statics) != 1:
        raise ValueError("the problems of a batch differ in more than their sizes (residual, loss or "
                         "manifold types, or static settings); they cannot share one compiled solve.")
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[a for a, _ in arrays])
    problem, x = eqx.combine(stacked, arrays[0][1])
    return problem, x


def _static_key(static):
    leaves, treedef = jax.tree_util.tree_flatten(static)
    return treedef, tuple(repr(leaf) for leaf in leaves)
