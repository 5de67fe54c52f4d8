"""The static structure of a problem: every size the engine needs, derived in one place.

A `Structure` is tier 1's record of a problem's shape: the number of cameras, points and
observations, the stored and tangent dimension of a camera, the layout of the further parameter
groups in the reduced system, the reduced-system size, whether camera-pair lists exist, and the
linear solver chosen for it. It is built once per call of a public entry point (`solve`,
`linearize`, ...) by `structure_of(problem, params)` and handed down; nothing below re-derives a
size from ``(problem, params)``. All of it is static (plain Python), so it costs nothing under
`jax.jit` and is the same for every problem of a `vmap`ped batch.

`Problem.build` records the stored dimensions when it knows them (from ``params=``, or
``camera_dim=``/``group_dims=``, or a residual that declares ``camera_dim``), so that
``problem.structure`` is available before any parameters exist (the command line and the
benchmarks read the chosen solver from it).
"""

from typing import Optional

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Int

from ._linear_solvers import AbstractReducedSolver, DenseSchur, SchurPCG

# Reduced systems up to this size are solved by dense Cholesky when the solver is chosen
# automatically (and the pair lists exist). Past ~5000 unknowns the O(n³) factorisation and the
# O(n²) matrix (200 MB at 5000) take over; the measurements behind it are in
# docs/performance.md ("Dense Schur against PCG").
DENSE_SCHUR_MAX_SIZE = 5000


class GroupLayout(eqx.Module):
    """Where the tangent coordinates of the further groups sit in one flat vector: group
    ``name`` owns ``offset + row·dim + (0..dim-1)``, in the order of `Problem.group_names`."""

    names: tuple = eqx.field(static=True)
    rows: tuple = eqx.field(static=True)
    dims: tuple = eqx.field(static=True)  # tangent dimensions
    stored_dims: tuple = eqx.field(static=True)
    offsets: tuple = eqx.field(static=True)
    size: int = eqx.field(static=True)


class Structure(eqx.Module):
    """The static sizes of a problem (see the module docstring)."""

    num_cameras: int = eqx.field(static=True)
    num_points: int = eqx.field(static=True)
    num_observations: int = eqx.field(static=True)
    camera_dim: int = eqx.field(static=True)
    camera_tangent_dim: int = eqx.field(static=True)
    groups: GroupLayout
    has_camera_pairs: bool = eqx.field(static=True)

    point_dim = 3

    @property
    def reduced_size(self) -> int:
        """Unknowns of the reduced system: camera and group tangent coordinates."""
        return self.num_cameras * self.camera_tangent_dim + self.groups.size

    @property
    def dense_schur_fits(self) -> bool:
        """Whether the automatic choice is `DenseSchur`: pair lists exist and the reduced
        system has at most `DENSE_SCHUR_MAX_SIZE` unknowns."""
        return self.has_camera_pairs and self.reduced_size <= DENSE_SCHUR_MAX_SIZE

    @property
    def linear_solver(self) -> AbstractReducedSolver:
        """The solver chosen automatically for this structure in float64."""
        return self.automatic_linear_solver(jnp.float64)

    def automatic_linear_solver(self, dtype) -> AbstractReducedSolver:
        """`DenseSchur` where it fits (`dense_schur_fits`) and the problem is float64, else
        `SchurPCG`. In float32 the explicit reduced matrix loses definiteness: dense steps were
        NaN on 6 of the 8 shared BAL problems (docs/solvers.md, float32), where PCG converges."""
        if self.dense_schur_fits and jnp.dtype(dtype) != jnp.float32:
            return DenseSchur()
        return SchurPCG()

    def resolve_linear_solver(self, requested: Optional[AbstractReducedSolver],
                              dtype=jnp.float64) -> AbstractReducedSolver:
        """`requested`, checked against the structure, or the automatic choice for ``None``
        (for parameters of `dtype`)."""
        if requested is None:
            return self.automatic_linear_solver(dtype)
        if not isinstance(requested, AbstractReducedSolver):
            raise TypeError(
                f"linear_solver must be jaxba.SchurPCG(), jaxba.DenseSchur() or another "
                f"jaxba.AbstractReducedSolver, got {type(requested).__name__}."
            )
        if requested.needs_camera_pairs and not self.has_camera_pairs:
            raise ValueError(
                f"{type(requested).__name__} needs the camera-pair lists; build the problem with "
                "Problem.build(..., camera_pairs=True) (jaxba.bal.load(..., camera_pairs=True))."
            )
        return requested


def make_structure(*, num_cameras: int, num_points: int, num_observations: int, camera_manifold,
                   group_rows: tuple, group_manifolds: dict, has_camera_pairs: bool,
                   camera_dim: int, group_dims: dict) -> Structure:
    """A `Structure` from sizes, manifolds and stored dimensions (`group_rows`: ``((name,
    rows), ...)``; `group_dims`: ``{name: stored dimension}``)."""
    names, rows, dims, stored, offsets, size = [], [], [], [], [], 0
    for name, n in group_rows:
        stored_dim = int(group_dims[name])
        dim = group_manifolds[name].tangent_dim(stored_dim)
        names.append(name)
        rows.append(n)
        dims.append(dim)
        stored.append(stored_dim)
        offsets.append(size)
        size += n * dim
    layout = GroupLayout(tuple(names), tuple(rows), tuple(dims), tuple(stored), tuple(offsets), size)
    return Structure(
        num_cameras=int(num_cameras),
        num_points=int(num_points),
        num_observations=int(num_observations),
        camera_dim=int(camera_dim),
        camera_tangent_dim=camera_manifold.tangent_dim(int(camera_dim)),
        groups=layout,
        has_camera_pairs=bool(has_camera_pairs),
    )


def problem_structure(problem, camera_dim: int, group_dims: dict) -> Structure:
    """The `Structure` of a built `Problem` with the given stored dimensions."""
    return make_structure(
        num_cameras=problem.num_cameras,
        num_points=problem.num_points,
        num_observations=problem.camera_index.shape[-1],
        camera_manifold=problem.camera_manifold,
        group_rows=problem.group_rows,
        group_manifolds=problem.group_manifolds,
        has_camera_pairs=problem.camera_pairs is not None,
        camera_dim=camera_dim,
        group_dims=group_dims,
    )


def structure_of(problem, params) -> Structure:
    """The `Structure` of ``(problem, params)``: the problem's recorded one, checked against the
    shapes of `params`, or one derived from those shapes."""
    camera_dim = params.cameras.shape[-1]
    group_dims = {name: params.groups[name].shape[-1] for name in problem.group_names}
    recorded = problem.stored_dims
    if recorded is not None:
        want_camera, want_groups = recorded
        if camera_dim != want_camera or group_dims != dict(want_groups):
            raise ValueError(
                f"the parameters have camera dimension {camera_dim} and group dimensions "
                f"{group_dims}, but the problem was built for {want_camera} and "
                f"{dict(want_groups)}."
            )
    return problem_structure(problem, camera_dim, group_dims)


def group_flat_index(problem, layout: GroupLayout) -> Int[Array, "n_obs K"]:
    """For each observation, the flat tangent indices of all its group rows, concatenated."""
    parts = [
        offset + problem.group_index[name][:, None] * dim + jnp.arange(dim)[None, :]
        for name, dim, offset in zip(layout.names, layout.dims, layout.offsets)
    ]
    return jnp.concatenate(parts, axis=1).astype(jnp.int32)


def split_groups(layout: GroupLayout, flat) -> dict:
    """A flat group tangent vector as ``{name: (rows, dim)}``."""
    return {
        name: flat[offset : offset + n * dim].reshape(n, dim)
        for name, n, dim, offset in zip(layout.names, layout.rows, layout.dims, layout.offsets)
    }


class FixedMasks(eqx.Module):
    """``1.0`` where a tangent coordinate is fixed; ``None`` where a whole kind is free."""

    cameras: Optional[Array]
    points: Optional[Array]
    groups: Optional[Array]  # flat, in `GroupLayout` order


def fixed_masks(structure: Structure, fixed: dict, dtype) -> FixedMasks:
    """The fixed specifications of a problem (``problem.fixed``, `Fix` objects) resolved into
    tangent masks of the structure's shapes."""
    layout = structure.groups

    def resolve(name, rows, dim):
        return fixed[name].resolve(rows, dim, dtype) if name in fixed else None

    cameras = resolve("cameras", structure.num_cameras, structure.camera_tangent_dim)
    points = resolve("points", structure.num_points, Structure.point_dim)
    groups = None
    if any(name in fixed for name in layout.names):
        groups = jnp.concatenate([
            (resolve(name, n, dim) if name in fixed else jnp.zeros((n, dim), dtype)).reshape(-1)
            for name, n, dim in zip(layout.names, layout.rows, layout.dims)
        ])
    return FixedMasks(cameras, points, groups)
