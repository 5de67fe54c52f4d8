"""The static structure of a problem: every size the engine needs, derived in one place.

A `Structure` is tier 1's record of a problem's shape: the number of cameras, points and
observations, the reduced-side blocks (the cameras and each further parameter group, with their
rows, stored and tangent dimensions and place in the reduced system), the reduced-system size, whether camera-pair lists exist, and the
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
from jaxtyping import Array

from ._linear_solvers import AbstractReducedSolver, DenseSchur, SchurPCG, SparseSchur

# Reduced systems up to this size are solved by dense Cholesky when the solver is chosen
# automatically (and the pair lists exist). Past ~5000 unknowns the O(n³) factorisation and the
# O(n²) matrix (200 MB at 5000) take over; the measurements behind it are in
# docs/performance.md ("Dense Schur against PCG").
DENSE_SCHUR_MAX_SIZE = 5000


class ReducedBlock(eqx.Module):
    """One kind of unknown kept in the reduced system: the cameras, or one parameter group.

    Each observation touches one row of each block (`block_indices` says which), so cameras and
    groups are handled alike everywhere below: Jacobian blocks, normal-equation blocks,
    block-Jacobi preconditioning, damping and fixed masks. A new kind (a rig, a time offset) is
    one more `ReducedBlock`. `offset` is where the block starts in the flat reduced vector
    (`Structure.reduced_size` long), the order of `DenseSchur`'s matrix."""

    name: str = eqx.field(static=True)
    rows: int = eqx.field(static=True)
    dim: int = eqx.field(static=True)  # tangent dimension of a row
    stored_dim: int = eqx.field(static=True)
    offset: int = eqx.field(static=True)
    # A group whose row is a function of the observation's camera (declared per="camera").
    per_camera: bool = eqx.field(static=True, default=False)
    # A group each of whose rows serves one camera alone, which uses no other row (one
    # intrinsics row per image): PCG's preconditioner joins each camera with its row.
    camera_owned: bool = eqx.field(static=True, default=False)

    @property
    def size(self) -> int:
        return self.rows * self.dim


class Structure(eqx.Module):
    """The static sizes of a problem (see the module docstring).

    `blocks` are the reduced-side unknowns, the cameras first and then the parameter groups in
    the order of `Problem.group_names`; the points are the one eliminated block."""

    num_cameras: int = eqx.field(static=True)
    num_points: int = eqx.field(static=True)
    num_observations: int = eqx.field(static=True)
    blocks: tuple = eqx.field(static=True)
    has_camera_pairs: bool = eqx.field(static=True)

    point_dim = 3

    @property
    def camera_dim(self) -> int:
        return self.blocks[0].stored_dim

    @property
    def camera_tangent_dim(self) -> int:
        return self.blocks[0].dim

    @property
    def group_blocks(self) -> tuple:
        return self.blocks[1:]

    @property
    def reduced_size(self) -> int:
        """Unknowns of the reduced system: camera and group tangent coordinates."""
        return sum(block.size for block in self.blocks)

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
        """`SparseSchur` for a problem without points (a pose graph); else `DenseSchur` where it
        fits (`dense_schur_fits`) and the problem is float64, else `SchurPCG` (whose forcing
        tolerance follows the dtype). In float32 the explicit reduced
        matrix loses definiteness: dense steps were NaN on 6 of the 8 shared BAL problems
        (docs/solvers.md, float32), where PCG converges."""
        if self.num_points == 0 and self.has_camera_pairs and len(self.blocks) == 1:
            # A pose graph: block-Jacobi PCG crawls along its chains (input_M3500: 100 iterations
            # and 4.8x the optimal cost), dense Cholesky is cubic (intel: 17 s), SuperLU
            # reaches GTSAM's optimum on every dependable shared file (bench/pose_graph.py).
            return SparseSchur()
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
                   camera_dim: int, group_dims: dict, per_camera_groups: tuple = (),
                   camera_owned_groups: tuple = ()) -> Structure:
    """A `Structure` from sizes, manifolds and stored dimensions (`group_rows`: ``((name,
    rows), ...)``; `group_dims`: ``{name: stored dimension}``; `per_camera_groups`: the names
    of the groups with a row per camera; `camera_owned_groups`: those whose every row serves
    one camera alone)."""
    kinds = [("cameras", int(num_cameras), camera_manifold, int(camera_dim))]
    kinds += [(name, int(n), group_manifolds[name], int(group_dims[name])) for name, n in group_rows]
    blocks, offset = [], 0
    for name, rows, manifold, stored_dim in kinds:
        block = ReducedBlock(name, rows, manifold.tangent_dim(stored_dim), stored_dim, offset,
                             per_camera=name in per_camera_groups, camera_owned=name in camera_owned_groups)
        blocks.append(block)
        offset += block.size
    return Structure(
        num_cameras=int(num_cameras),
        num_points=int(num_points),
        num_observations=int(num_observations),
        blocks=tuple(blocks),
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
        per_camera_groups=problem.per_camera_groups,
        camera_owned_groups=problem.camera_owned_groups,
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


def block_indices(problem, structure: Structure) -> tuple:
    """For each reduced block, the row each observation touches: ``(n_obs,)`` arrays."""
    return (problem.camera_index,) + tuple(problem.group_index[b.name] for b in structure.group_blocks)


def block_manifolds(problem, structure: Structure) -> tuple:
    """For each reduced block, the manifold its rows live on."""
    return (problem.camera_manifold,) + tuple(problem.group_manifolds[b.name] for b in structure.group_blocks)


def block_values(params, structure: Structure) -> tuple:
    """The stored rows of each reduced block of `params` (a `BAParams`)."""
    return (params.cameras,) + tuple(params.groups[b.name] for b in structure.group_blocks)


class FixedMasks(eqx.Module):
    """``1.0`` where a tangent coordinate is fixed: one ``(rows, dim)`` mask per reduced block
    (`reduced`) and one for the points; ``None`` where a whole kind is free."""

    reduced: tuple
    points: Optional[Array]

    @property
    def cameras(self) -> Optional[Array]:
        return self.reduced[0]


def no_fixed(structure: Structure) -> FixedMasks:
    return FixedMasks((None,) * len(structure.blocks), None)


def fixed_masks(structure: Structure, fixed: dict, dtype) -> FixedMasks:
    """The fixed specifications of a problem (``problem.fixed``, `Fix` objects) resolved into
    tangent masks of the structure's shapes."""

    def resolve(name, rows, dim):
        return fixed[name].resolve(rows, dim, dtype) if name in fixed else None

    reduced = tuple(resolve(b.name, b.rows, b.dim) for b in structure.blocks)
    return FixedMasks(reduced, resolve("points", structure.num_points, Structure.point_dim))


class Tangent(eqx.Module):
    """A vector of the parameters' tangent space (a step, a gradient, a diagonal): one
    ``(rows, dim)`` array per reduced block, in `Structure.blocks` order, and ``(num_points, 3)``
    for the points. A pytree, so ``jax.tree_util`` maps over it."""

    reduced: tuple
    points: Array

    @staticmethod
    def zeros(structure: Structure, dtype) -> "Tangent":
        return Tangent(
            tuple(jnp.zeros((b.rows, b.dim), dtype) for b in structure.blocks),
            jnp.zeros((structure.num_points, Structure.point_dim), dtype),
        )
