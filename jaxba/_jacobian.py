"""Tier 2 of the design: the block-sparse Jacobian and the normal-equation blocks, as operators.

Each observation touches one row of every reduced block (the cameras and each parameter group,
`_structure.ReducedBlock`) and one point. Its Jacobian is one ``r×d_b`` block per reduced block
and one ``r×3`` point block, from ``vmap(jacrev(residual))`` over the gathered rows, in tangent
coordinates (`BlockJacobian`). A symmetric matrix of the same structure (`NormalBlocks`) is

    H = [H_rr  H_rp]     H_rr: the diagonal blocks U_b (one d_b×d_b per row of block b) and the
        [H_pr  V   ]           per-observation cross blocks between reduced blocks,
                         H_rp: the per-observation blocks W_b (d_b×3), V: one 3×3 per point,

built either as Gauss-Newton's ``JᵀJ`` (`NormalBlocks.gauss_newton`: the off-diagonal blocks stay
implicit, applied through the Jacobian, which is cheaper for residuals of dimension 2 and saves
216 MB per copy at 1M observations) or as an exact Hessian (`NormalBlocks.exact`: the
per-observation blocks stored). The Schur complement (`_schur.py`) sees only the methods of
`NormalBlocks`, whichever way it was built.

Products of the small blocks go through `_blocks.py` (see there why).
"""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import sparse
from jaxtyping import Array, Float

from ._host import device_array
from . import _blocks as blocks
from ._loss import robustify
from ._manifold import Euclidean
from ._problem import BAParams, Problem, _check_groups, across_shards, is_plain_least_squares, max_across_shards
from ._terms import linearize_term, zero_term_linearization
from ._structure import (
    FixedMasks,
    Structure,
    Tangent,
    block_indices,
    block_manifolds,
    block_values,
    fixed_masks,
    structure_of,
)


class Incidence(eqx.Module):
    """Which rows each observation touches: one ``(n_obs,)`` index per reduced block and the
    point index (sorted, as `Problem.build` leaves it), with the row counts for sums per row."""

    reduced_index: tuple
    point_index: Array
    rows: tuple = eqx.field(static=True)
    num_points: int = eqx.field(static=True)
    # In a sharded solve, the mesh axis of the shards: sums into the reduced rows (cameras and
    # groups, whole on every shard) are completed across it; sums into points stay local.
    axis_name: Optional[str] = eqx.field(static=True, default=None)
    # The first padded observation of a padded problem (`Problem.padding_start`): the chunked
    # sums over observations skip chunks of padding alone.
    padding_start: Optional[Array] = None

    @staticmethod
    def of(problem: Problem, structure: Structure) -> "Incidence":
        return Incidence(block_indices(problem, structure), problem.point_index,
                         tuple(b.rows for b in structure.blocks), structure.num_points, problem.axis_name,
                         problem.padding_start)

    def across_shards(self, x):
        """`x` (a sum over this shard's observations) summed over the shards."""
        return across_shards(x, self.axis_name)

    def row_of_camera(self, b: int, num_cameras: int):
        """Each camera's row of block `b`, whose row is a function of the camera (row 0 for a
        camera without observations), the same on every shard."""
        return jnp.maximum(self._index_map(num_cameras, self.reduced_index[0], self.reduced_index[b]), 0)

    def camera_of_row(self, b: int):
        """Each row's camera, for a block `b` whose every row serves one camera (``-1`` for a row
        without observations), the same on every shard."""
        return self._index_map(self.rows[b], self.reduced_index[b], self.reduced_index[0])

    def _index_map(self, size: int, keys, values):
        """``m[keys] = values`` over `size` entries, ``-1`` where no observation says; the
        shards' maps merged (each says only what its observations say, and they agree)."""
        local = jnp.full((size,), -1, jnp.int32).at[keys].set(values)
        return max_across_shards(local, self.axis_name)

    @property
    def num_observations(self) -> int:
        return self.point_index.shape[0]

    def gather(self, x_reduced: tuple) -> tuple:
        """Each reduced block's row of every observation: ``(n_obs, d_b)`` arrays."""
        return tuple(x[index] for x, index in zip(x_reduced, self.reduced_index))

    def sum_reduced(self, values: tuple) -> tuple:
        """Per-observation values of each reduced block summed into its rows."""
        return self.across_shards(tuple(jax.ops.segment_sum(v, index, num_segments=n)
                                        for v, index, n in zip(values, self.reduced_index, self.rows)))

    def sum_points(self, values):
        return jax.ops.segment_sum(values, self.point_index, num_segments=self.num_points,
                                   indices_are_sorted=True)

    def sum_block_products(self, b: int, block_of):
        """``Σ_k block_of(k)`` into block `b`'s rows, a chunk of observations at a time: the
        per-observation ``9×9`` products of a 1M-observation problem alone would be 650 MB
        (see `_blocks.chunked_segment_sum`)."""
        return self.across_shards(blocks.chunked_segment_sum(block_of, self.reduced_index[b], self.rows[b],
                                                             padding_start=self.padding_start))

    def sum_point_products(self, block_of):
        return blocks.chunked_segment_sum(block_of, self.point_index, self.num_points,
                                          indices_are_sorted=True, padding_start=self.padding_start)


class BlockJacobian(eqx.Module):
    """The Jacobian of the residuals in tangent coordinates, one block per observation and kind:
    `reduced[b]` is ``(n_obs, r, d_b)``, `points` is ``(n_obs, r, 3)``. Fixed coordinates have
    zero columns."""

    reduced: tuple
    points: Float[Array, "n_obs r 3"]
    incidence: Incidence

    def mv(self, x: Tangent) -> Float[Array, "n_obs r"]:
        """``J x`` as one ``r``-vector per observation."""
        return (self.reduced_mv(self.incidence.gather(x.reduced))
                + blocks.matvec(self.points, x.points[self.incidence.point_index]))

    def reduced_mv(self, y: tuple) -> Float[Array, "n_obs r"]:
        """``Σ_b J_b y_b`` per observation, for per-observation reduced values `y`."""
        out = blocks.matvec(self.reduced[0], y[0])
        for J_b, y_b in zip(self.reduced[1:], y[1:]):
            out = out + blocks.matvec(J_b, y_b)
        return out

    def rmv(self, y: Float[Array, "n_obs r"]) -> Tangent:
        """``Jᵀ y`` for one ``r``-vector per observation."""
        # Summed a chunk at a time like the blocks of JᵀJ: as one segment_sum in the program of
        # linearize, a group's gradient (coke-scene2mesh: all 30,249 observations into its one
        # intrinsics row) made XLA:CPU's linearisation 7-10 ms slower, doubling it.
        reduced = tuple(self.incidence.sum_block_products(b, lambda k, J=J: blocks.rmatvec(J[k], y[k]))
                        for b, J in enumerate(self.reduced))
        return Tangent(reduced, self.incidence.sum_points(blocks.rmatvec(self.points, y)))


def gauss_newton_coupling(J_left, J_right, J_pt, V_inv, a, d):
    """``(J_leftᵀ J_pt)_a M (J_rightᵀ J_pt)_dᵀ`` for observations `a`, `d` with `M` the per-pair
    ``3×3`` matrices `V_inv`, through the ``r×r`` middle factor ``J_pt,a M J_pt,dᵀ``."""
    middle = blocks.matmul_bt(blocks.matmul(J_pt[a], V_inv), J_pt[d])
    return blocks.matmul(blocks.matmul_at(J_left[a], middle), J_right[d])


class NormalBlocks(eqx.Module):
    """A symmetric matrix with the structure of ``JᵀJ`` (see the module docstring).

    `U[b]` are the summed diagonal blocks of reduced block b, ``(rows_b, d_b, d_b)``, or ``None``
    for Gauss-Newton (summed from `jacobian` where they are needed, `own_diagonal_blocks`);
    `V` those of the points. The off-diagonal blocks come from `jacobian` (Gauss-Newton: ``W_b =
    J_bᵀ J_pt``, cross blocks ``J_bᵀ J_c``, never stored) or are stored per observation (`W[b]`,
    ``(n_obs, d_b, 3)``, and `cross[(b, c)]` for ``b < c``, ``(n_obs, d_b, d_c)``)."""

    U: Optional[tuple]
    V: Float[Array, "n_pt 3 3"]
    incidence: Incidence
    jacobian: Optional[BlockJacobian] = None
    W: Optional[tuple] = None
    cross: Optional[dict] = None
    # The blocks of the problem's camera-only terms (`_terms.TermBlocks`), kept apart from `U`
    # (which holds the reprojections' alone) and added wherever the cameras' blocks are used.
    terms: tuple = ()

    @staticmethod
    def gauss_newton(jacobian: BlockJacobian, terms: tuple = ()) -> "NormalBlocks":
        """``JᵀJ``: the points' diagonal blocks summed, the rest applied through `jacobian`;
        `terms` are the camera-only terms' `TermBlocks`. The reduced blocks' diagonal blocks are
        not summed here: the damped step sums ``U* - W V*⁻¹ Wᵀ`` per row in one pass over the
        observations (`_schur.ReducedSystem.diagonal_blocks`), and Marquardt's diagonal needs
        only ``diag(U)`` (`diagonal`). That saved the pass over the observations that summed
        ``U`` in every linearization: 10 iterations of problem-16 in 453 instead of 490 ms
        (minima of 21, one process, alternating)."""
        J_pt = jacobian.points
        V = jacobian.incidence.sum_point_products(lambda k: blocks.matmul_at(J_pt[k], J_pt[k]))
        return NormalBlocks(None, V, jacobian.incidence, jacobian=jacobian, terms=tuple(terms))

    @staticmethod
    def exact(H: Float[Array, "n_obs n n"], incidence: Incidence, dims: tuple,
              terms: tuple = ()) -> "NormalBlocks":
        """From per-observation matrices `H` over ``(reduced blocks in order, point)``, each
        block `dims[b]` wide: the diagonal blocks summed, the off-diagonal ones stored."""
        starts = np.concatenate([[0], np.cumsum(dims)]).astype(int)
        part = [slice(int(s), int(e)) for s, e in zip(starts[:-1], starts[1:])]
        p = slice(int(starts[-1]), int(starts[-1]) + 3)
        U = incidence.sum_reduced(tuple(H[:, s, s] for s in part))
        cross = {(b, c): H[:, part[b], part[c]]
                 for b in range(len(dims)) for c in range(b + 1, len(dims))}
        return NormalBlocks(U, incidence.sum_points(H[:, p, p]), incidence,
                            W=tuple(H[:, s, p] for s in part), cross=cross, terms=tuple(terms))

    def own_diagonal_blocks(self, b: int):
        """`U[b]`, the reprojections' summed diagonal blocks of reduced block `b`, ``(rows_b, d_b,
        d_b)``: stored, or summed from `jacobian` (Gauss-Newton)."""
        if self.U is not None:
            return self.U[b]
        return self.incidence.sum_block_products(b, lambda k, J=self.jacobian.reduced[b]: blocks.matmul_at(J[k], J[k]))

    def reduced_diagonal_blocks(self, b: int):
        """The summed diagonal blocks of reduced block `b`, ``(rows_b, d_b, d_b)``: `U[b]`, plus
        the camera-only terms' for the cameras."""
        return self._plus_term_blocks(b, self.own_diagonal_blocks(b))

    def _plus_term_blocks(self, b: int, blocks_b):
        if b != 0 or not self.terms:
            return blocks_b
        return blocks_b + sum(term.diagonal_blocks() for term in self.terms)

    def _with_terms(self, reduced: tuple, x_cameras) -> tuple:
        if not self.terms:
            return reduced
        return (reduced[0] + sum(term.times(x_cameras) for term in self.terms),) + tuple(reduced[1:])

    def point_coupling(self, y: tuple) -> Float[Array, "n_obs 3"]:
        """``Σ_b W_bᵀ y_b`` per observation, for per-observation reduced values `y`."""
        if self.jacobian is not None:
            return blocks.rmatvec(self.jacobian.points, self.jacobian.reduced_mv(y))
        return sum(blocks.rmatvec(W_b, y_b) for W_b, y_b in zip(self.W, y))

    def reduced_times(self, x_reduced: tuple, z: Float[Array, "n_obs 3"]) -> tuple:
        """``H_rr x_r + H_rp z`` summed into the reduced rows, for a point vector given per
        observation (`z`, ``(n_obs, 3)``): one scatter per block."""
        incidence = self.incidence
        y = incidence.gather(x_reduced)
        if self.jacobian is not None:
            u = self.jacobian.reduced_mv(y) + blocks.matvec(self.jacobian.points, z)
            return self._with_terms(
                incidence.sum_reduced(tuple(blocks.rmatvec(J_b, u) for J_b in self.jacobian.reduced)), x_reduced[0])
        per_observation = []
        for b, W_b in enumerate(self.W):
            out = blocks.matvec(W_b, z)
            for c in range(len(y)):
                if c != b:
                    out = out + blocks.matvec(self.cross_block(b, c), y[c])
            per_observation.append(out)
        summed = incidence.sum_reduced(tuple(per_observation))
        return self._with_terms(
            tuple(s + blocks.matvec(U_b, x_b) for s, U_b, x_b in zip(summed, self.U, x_reduced)), x_reduced[0])

    def reduced_from_points(self, z: Float[Array, "n_obs 3"]) -> tuple:
        """``H_rp z`` summed into the reduced rows, for a point vector given per observation."""
        if self.jacobian is not None:
            u = blocks.matvec(self.jacobian.points, z)
            per_observation = tuple(blocks.rmatvec(J_b, u) for J_b in self.jacobian.reduced)
        else:
            per_observation = tuple(blocks.matvec(W_b, z) for W_b in self.W)
        return self.incidence.sum_reduced(per_observation)

    def cross_block(self, b: int, c: int, k=None):
        """The per-observation block ``H_bc`` (``d_b×d_c``) of observations `k` (all: ``None``)
        between two different reduced blocks."""
        if self.jacobian is not None:
            J = self.jacobian.reduced
            if k is None:
                return blocks.matmul_at(J[b], J[c])
            return blocks.matmul_at(J[b][k], J[c][k])
        H = self.cross[(b, c)] if b < c else jnp.swapaxes(self.cross[(c, b)], 1, 2)
        return H if k is None else H[k]

    def coupling_products(self, b: int, c: int, V_inv, a, d):
        """``W_b,a M W_c,dᵀ`` (``d_b×d_c``) for observations `a`, `d` of the same points, with
        `M` the per-pair ``3×3`` matrices `V_inv` (``V*⁻¹`` of their point).

        Gauss-Newton: ``J_b,aᵀ (J_pt,a M J_pt,dᵀ) J_c,d``, whose middle factor is ``r×r`` (2×2
        for reprojections), and nothing per observation is stored."""
        if self.jacobian is not None:
            J = self.jacobian.reduced
            return gauss_newton_coupling(J[b], J[c], self.jacobian.points, V_inv, a, d)
        return blocks.matmul_bt(blocks.matmul(self.W[b][a], V_inv), self.W[c][d])

    def coupling_factors(self, members: tuple, V_inv):
        """Per observation, the factors of the pair products of the stacked rows of the reduced
        blocks `members` (``W = [W_m]``, ``D×3``): ``W V*⁻¹`` (``(n_obs, D, 3)``) and ``Wᵀ``
        (``(n_obs, 3, D)``, so that a product reads its rows whole), with `V_inv` the ``3×3``
        of each observation's point. ``W_a V*⁻¹ W_bᵀ`` is then the product of the first of
        observation a and the second of b."""
        if self.jacobian is not None:
            J = self.jacobian
            J_stacked = jnp.concatenate([J.reduced[m] for m in members], axis=2)
            W = blocks.matmul_at(J_stacked, J.points)
            return blocks.matmul(W, V_inv), blocks.matmul_at(J.points, J_stacked)
        W = jnp.concatenate([self.W[m] for m in members], axis=1)
        return blocks.matmul(W, V_inv), jnp.swapaxes(W, 1, 2)

    def camera_point_blocks(self, b: int = 0):
        """The per-observation blocks ``W_b`` (``d_b×3``), formed if not stored (for export)."""
        if self.jacobian is not None:
            return blocks.matmul_at(self.jacobian.reduced[b], self.jacobian.points)
        return self.W[b]

    def mv(self, x: Tangent) -> Tangent:
        """``H x``."""
        z = x.points[self.incidence.point_index]
        reduced = self.reduced_times(x.reduced, z)
        coupling = self.point_coupling(self.incidence.gather(x.reduced))
        return Tangent(reduced, blocks.matvec(self.V, x.points) + self.incidence.sum_points(coupling))

    def diagonal(self) -> Tangent:
        """The diagonal of ``H``, in the shapes of a tangent vector."""
        diag = lambda A: jnp.diagonal(A, axis1=1, axis2=2)
        if self.U is not None:
            return Tangent(tuple(diag(self.reduced_diagonal_blocks(b)) for b in range(len(self.U))), diag(self.V))
        J = self.jacobian.reduced
        squares = self.incidence.sum_reduced(tuple(jnp.sum(J_b * J_b, axis=1) for J_b in J))
        reduced = tuple(s if b or not self.terms else s + sum(diag(t.diagonal_blocks()) for t in self.terms)
                        for b, s in enumerate(squares))
        return Tangent(reduced, diag(self.V))


class Linearization(eqx.Module):
    """Residuals, Jacobian blocks, the points' diagonal blocks of the Gauss-Newton ``JᵀJ`` and the
    gradient ``Jᵀr`` at one parameter value; `normal` is ``JᵀJ`` as `NormalBlocks`.

    With a robust loss or weights, `residuals` and the Jacobian blocks are the corrected ones
    (see `_loss.robustify`) and `cost` is the robust cost. The Jacobian is held once: `normal`
    is built on demand around it, so that the solver's loop carries no second copy of it."""

    cost: Float[Array, ""]
    residuals: Float[Array, "n_obs r"]
    jacobian: BlockJacobian
    V: Float[Array, "n_pt 3 3"]
    gradient: Tangent
    terms: tuple = ()  # one `_terms.TermLinearization` per camera-only term of the problem

    @property
    def normal(self) -> NormalBlocks:
        return NormalBlocks(None, self.V, self.jacobian.incidence, jacobian=self.jacobian,
                            terms=tuple(term.gauss_newton() for term in self.terms))

    def model_decrease(self, delta: Tangent) -> Float[Array, ""]:
        """The decrease of the Gauss-Newton model ``½‖r + Jδ‖²`` from ``½‖r‖²`` for the step
        `delta`, over the reprojections and every camera-only term."""
        Jd = self.jacobian.mv(delta)
        total = self.jacobian.incidence.across_shards(-jnp.sum(self.residuals * Jd) - 0.5 * jnp.sum(Jd * Jd))
        for term in self.terms:
            Jd = term.mv(delta.reduced[0])
            total = total - jnp.sum(term.residuals * Jd) - 0.5 * jnp.sum(Jd * Jd)
        return total


def observation_function(problem: Problem, structure: Structure, value_of_residual):
    """``f(deltas, delta_point, row_values, point, observation)`` applying `value_of_residual` to
    the residual at the retracted rows (`deltas`, `row_values`: one per reduced block); the
    common core of Jacobians and Hessians."""
    manifolds = block_manifolds(problem, structure)
    names = tuple(b.name for b in structure.group_blocks)

    def f(deltas, delta_point, row_values, point, observation):
        moved = [m.retract(x, d) for m, x, d in zip(manifolds, row_values, deltas)]
        r = problem.residual(moved[0], point + delta_point, observation, **dict(zip(names, moved[1:])))
        return value_of_residual(r)

    return f


def gathered_rows(problem: Problem, structure: Structure, params: BAParams):
    """Per observation: its row of every reduced block (a tuple) and its point."""
    row_values = tuple(x[index] for x, index in zip(block_values(params, structure),
                                                    block_indices(problem, structure)))
    return row_values, params.points[problem.point_index]


def _mask_columns(J, fixed, index):
    """Zero the Jacobian columns of fixed coordinates (`fixed`: ``(rows, d)`` or ``None``)."""
    if fixed is None:
        return J
    return J * (1 - fixed[index])[:, None, :]


def closed_form_jacobians(residual):
    """``(camera_constants, value_and_jacobians)`` of a residual whose Jacobians are in closed
    form, or ``None``. ``value_and_jacobians(row, point, observation, **groups)`` gives ``(r,
    (J_camera, J_point))``, and ``(r, (J_camera, J_point, {name: J_group}))`` for a residual
    that takes parameter groups (those its class names in ``closed_form_groups``), the camera's
    with respect to the tangent of its class's ``camera_manifold`` (`_closed_form_applies`);
    `row` is ``camera_constants(camera)`` if the residual's class defines
    ``camera_constants`` and ``value_and_jacobians_from_constants`` beside ``value_and_jacobians``
    (`camera_constants` is then that method, else ``None`` and `row` the camera row itself).
    ``None`` also where a subclass overrides ``__call__`` but not ``value_and_jacobians``, whose
    inherited closed form would be the Jacobian of another residual."""
    method = getattr(residual, "value_and_jacobians", None)
    if method is None:
        return None
    defines = lambda name: next((c for c in type(residual).__mro__ if name in vars(c)), None)
    owner = defines("value_and_jacobians")
    if defines("__call__") is not owner:
        return None
    constants = getattr(residual, "camera_constants", None)
    from_constants = getattr(residual, "value_and_jacobians_from_constants", None)
    if (constants is not None and from_constants is not None and defines("camera_constants") is owner
            and defines("value_and_jacobians_from_constants") is owner):
        return constants, from_constants
    return None, method


def _closed_form_applies(problem: Problem, structure: Structure) -> bool:
    """Whether the residual's `closed_form_jacobians` are the Jacobians in the problem's
    tangents. A closed form is written for the class that defines ``value_and_jacobians``:
    with respect to the tangent of that class's default ``camera_manifold`` (the stored
    coordinates where it is `Euclidean`), not of whatever manifold an instance was given, and
    to the stored coordinates of the groups that class names in ``closed_form_groups`` (or, for
    a group it names in ``closed_form_group_manifolds``, to the tangent of that manifold
    class). So the problem must update its cameras by that manifold, and have no groups but
    those, each updated by addition or by the manifold named for it; and an instance may say
    that its closed form does not apply (``closed_form_applies``, a rig whose image residual
    is not one of jaxba's). Otherwise it is linearized by ``jax.jacrev``."""
    owner = next(c for c in type(problem.residual).__mro__ if "value_and_jacobians" in vars(c))
    own = getattr(owner, "camera_manifold", Euclidean())
    names = tuple(b.name for b in structure.group_blocks)
    group_manifolds = getattr(owner, "closed_form_group_manifolds", {})
    return (type(problem.camera_manifold) is type(own)
            and set(names) <= set(getattr(owner, "closed_form_groups", ()))
            and all(type(problem.group_manifolds.get(name, Euclidean())) is group_manifolds.get(name, Euclidean)
                    for name in names)
            and getattr(problem.residual, "closed_form_applies", True))


def _per_camera(constants_of, cameras):
    """``constants_of`` of every camera row, ``(n_cam, c)``. On CPU they are then multiplied by
    the identity: XLA:CPU counts cosines and sines as cheap and fused their computation into the
    gather that hands every observation its camera's constants, so that they were computed again
    for each observation and entry (11.6 of the 48 ms that a linearization of problem-16 took
    under the profiler). A dot is never fused into a gather. The product keeps every normal
    finite value (subnormals become zero); a non-finite entry makes its camera's whole row NaN
    (``inf·0``), and so that camera's linearization, which the solver takes as a failed step."""
    constants = jax.vmap(constants_of)(cameras)
    if jax.default_backend() != "cpu":
        return constants
    return jnp.matmul(constants, jnp.eye(constants.shape[-1], dtype=constants.dtype),
                      precision=jax.lax.Precision.HIGHEST)


def jacobian_blocks(problem: Problem, structure: Structure, params: BAParams, masks: FixedMasks,
                    chunk_size: Optional[int] = None):
    """Residuals ``(n, r)`` and the `BlockJacobian`; fixed columns are zero. With `chunk_size`,
    evaluated that many observations at a time (`blocks.chunked_map`), which bounds the
    temporaries of the evaluation to one chunk's; the values are the same."""
    closed_form = closed_form_jacobians(problem.residual)
    values = block_values(params, structure)
    if closed_form is not None and _closed_form_applies(problem, structure):
        camera_constants, value_and_jacobians = closed_form
        if camera_constants is not None:
            values = (_per_camera(camera_constants, values[0]), *values[1:])
        names = tuple(b.name for b in structure.group_blocks)

        def f(deltas, delta_point, row_values, point, observation):
            r, jacobians = value_and_jacobians(row_values[0], point, observation, **dict(zip(names, row_values[1:])))
            J_groups = jacobians[2] if names else {}
            return ((jacobians[0], *(J_groups[name] for name in names)), jacobians[1]), r

        jac = jax.vmap(f, in_axes=(None, None, 0, 0, 0))
    else:
        f = observation_function(problem, structure, lambda r: (r, r))
        jac = jax.vmap(jax.jacrev(f, argnums=(0, 1), has_aux=True), in_axes=(None, None, 0, 0, 0))
    dtype = params.points.dtype
    zeros = (tuple(jnp.zeros((b.dim,), dtype) for b in structure.blocks), jnp.zeros((3,), dtype))
    incidence = Incidence.of(problem, structure)

    def evaluate(k):
        """Of the observations `k` (``None``: all, indexed by the whole index arrays, so that
        the unchunked program is the one solves had before chunking)."""
        of = (lambda x: x) if k is None else (lambda x: x[k])
        index = tuple(of(i) for i in incidence.reduced_index)
        point_index = of(problem.point_index)
        observations = jax.tree_util.tree_map(of, problem.observations)
        (J_reduced, J_pt), r = jac(*zeros, tuple(x[i] for x, i in zip(values, index)),
                                   params.points[point_index], observations)
        J_reduced = tuple(_mask_columns(J, fixed, i) for J, fixed, i in zip(J_reduced, masks.reduced, index))
        return r, J_reduced, _mask_columns(J_pt, masks.points, point_index)

    r, J_reduced, J_pt = blocks.map_observations(evaluate, problem.num_observations, chunk_size,
                                                 problem.padding_start)
    return r, BlockJacobian(J_reduced, J_pt, incidence)


def zero_linearization(problem: Problem, structure: Structure, dtype) -> Linearization:
    """A `Linearization` in the shapes `linearize` returns, for the solver's loop state before
    its first pass: zero Jacobian, residuals and gradient, identity point blocks ``V``. A step
    computed from it (under `vmap` the first pass computes one and selects it away) is zero
    and finite, with the loop's first diagonal of ones (`LevenbergMarquardt.init`); zero blocks
    made it NaN. Only the residual of one observation is traced
    for its size: `jax.eval_shape` of `linearize` traced the whole Jacobian a second time."""
    f = observation_function(problem, structure, lambda r: r)
    one = lambda shape, d=dtype: jax.ShapeDtypeStruct(shape, d)
    r_dim = jax.eval_shape(
        f, tuple(one((b.dim,)) for b in structure.blocks), one((3,)),
        tuple(one((b.stored_dim,)) for b in structure.blocks), one((3,)),
        jax.tree_util.tree_map(lambda o: one(o.shape[1:], o.dtype), problem.observations),
    ).shape[0]
    n_obs = problem.num_observations
    zeros = lambda *shape: jnp.zeros(shape, dtype)
    identity = lambda rows, dim: jnp.broadcast_to(jnp.eye(dim, dtype=dtype), (rows, dim, dim))
    jacobian = BlockJacobian(tuple(zeros(n_obs, r_dim, b.dim) for b in structure.blocks),
                             zeros(n_obs, r_dim, 3), Incidence.of(problem, structure))
    cameras = structure.blocks[0]
    return Linearization(
        cost=zeros(), residuals=zeros(n_obs, r_dim), jacobian=jacobian,
        V=identity(structure.num_points, 3), gradient=Tangent.zeros(structure, dtype),
        terms=tuple(zero_term_linearization(term, cameras.dim, cameras.stored_dim, cameras.rows, dtype)
                    for term in problem.terms),
    )


def linearize(problem: Problem, params: BAParams, structure: Optional[Structure] = None,
              masks: Optional[FixedMasks] = None, chunk_size: Optional[int] = None) -> Linearization:
    """Residuals, the `BlockJacobian`, the blocks of ``JᵀJ`` and the gradient ``Jᵀr``.

    `structure` and `masks` are those of ``(problem, params)``; the solver passes the ones it
    built once, a direct call derives them. `chunk_size`: see `jacobian_blocks`."""
    if structure is None:
        _check_groups(problem, params)
        structure = structure_of(problem, params)
    if masks is None:
        masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    r, J = jacobian_blocks(problem, structure, params, masks, chunk_size)
    if is_plain_least_squares(problem):
        total = 0.5 * jnp.sum(r * r)
    else:
        r, J_pt, *J_reduced, per_observation = robustify(problem.loss, problem.weights, r,
                                                         J.points, *J.reduced)
        J = BlockJacobian(tuple(J_reduced), J_pt, J.incidence)
        total = jnp.sum(per_observation)
    total = J.incidence.across_shards(total)
    normal = NormalBlocks.gauss_newton(J)
    gradient = J.rmv(r)
    term_linearizations = []
    if problem.terms:
        manifold = block_manifolds(problem, structure)[0]
        cameras = structure.blocks[0]
        camera_gradient = gradient.reduced[0]
        for term in problem.terms:
            term_cost, term_lin = linearize_term(term, manifold, cameras.dim, params.cameras,
                                                 cameras.rows, masks.reduced[0])
            total = total + term_cost
            camera_gradient = camera_gradient + term_lin.rmv(term_lin.residuals)
            term_linearizations.append(term_lin)
        gradient = Tangent((camera_gradient,) + tuple(gradient.reduced[1:]), gradient.points)
    return Linearization(cost=total, residuals=r, jacobian=J, V=normal.V, gradient=gradient,
                         terms=tuple(term_linearizations))


# ---------------------------------------------------------------------------------------
# Export as jax.experimental.sparse matrices (interchange; not on the hot path)
# ---------------------------------------------------------------------------------------
# Columns are ordered cameras first (camera i owns columns i·dc .. i·dc+dc-1), then points,
# then the rows of each parameter group in `Structure.blocks` order; fixed coordinates appear as
# zero columns.


def _block_coordinates(block_row, block_col, height, width, row_offset=0, col_offset=0):
    """Row and column indices of every entry of a stack of ``height×width`` blocks."""
    i = np.arange(height)[:, None]
    j = np.arange(width)[None, :]
    r = row_offset + np.asarray(block_row)[:, None, None] * height + i
    c = col_offset + np.asarray(block_col)[:, None, None] * width + j
    return np.stack(np.broadcast_arrays(r, c), axis=-1).reshape(-1, 2)


def _column_offsets(incidence: Incidence, dims: tuple):
    """Column offsets of the cameras, the points and the further reduced blocks, and the
    number of columns."""
    cameras = incidence.rows[0] * dims[0]
    offsets = [0]
    position = cameras + incidence.num_points * 3
    for rows, dim in zip(incidence.rows[1:], dims[1:]):
        offsets.append(position)
        position += rows * dim
    return offsets, cameras, position


def jacobian_bcoo(problem: Problem, lin: Linearization) -> sparse.BCOO:
    """The Jacobian ``J`` (rows: observations × r, then the rows of each camera-only term;
    columns: cameras, points, groups)."""
    J = lin.jacobian
    incidence = J.incidence
    n_obs, r_dim, _ = J.points.shape
    dims = tuple(block.shape[-1] for block in J.reduced)
    offsets, point_offset, n_cols = _column_offsets(incidence, dims)
    obs = np.arange(n_obs)
    index = [_block_coordinates(obs, np.asarray(incidence.point_index), r_dim, 3, col_offset=point_offset)]
    index += [_block_coordinates(obs, np.asarray(idx), r_dim, d, col_offset=off)
              for idx, d, off in zip(incidence.reduced_index, dims, offsets)]
    data = [J.points.reshape(-1)] + [block.reshape(-1) for block in J.reduced]
    # The camera-only terms' rows follow the observations', term by term.
    n_rows = n_obs * r_dim
    for term in lin.terms:
        rows, r_t, kd = term.J.shape
        k = term.camera_index.shape[1]
        d = kd // k
        for s in range(k):
            index.append(_block_coordinates(np.arange(rows), np.asarray(term.camera_index[:, s]), r_t, d,
                                            row_offset=n_rows))
            data.append(term.J[:, :, s * d:(s + 1) * d].reshape(-1))
        n_rows += rows * r_t
    indices = device_array(np.concatenate(index), np.int32)
    return sparse.BCOO((jnp.concatenate(data), indices), shape=(n_rows, n_cols))


def normal_matrix_bcoo(problem: Problem, lin: Linearization) -> sparse.BCOO:
    """``JᵀJ`` from its blocks (columns as `jacobian_bcoo`'s); duplicates are summed."""
    normal = lin.normal
    incidence = normal.incidence
    dims = tuple(J_b.shape[-1] for J_b in normal.jacobian.reduced)
    offsets, point_offset, n = _column_offsets(incidence, dims)
    points = np.arange(incidence.num_points)
    point_of_obs = np.asarray(incidence.point_index)
    index = [_block_coordinates(points, points, 3, 3, point_offset, point_offset)]
    data = [normal.V.reshape(-1)]
    for b, (rows, d, off) in enumerate(zip(incidence.rows, dims, offsets)):
        own = np.asarray(incidence.reduced_index[b])
        index.append(_block_coordinates(np.arange(rows), np.arange(rows), d, d, off, off))
        data.append(normal.own_diagonal_blocks(b).reshape(-1))
        W = normal.camera_point_blocks(b)
        index += [_block_coordinates(own, point_of_obs, d, 3, off, point_offset),
                  _block_coordinates(point_of_obs, own, 3, d, point_offset, off)]
        data += [W.reshape(-1), jnp.swapaxes(W, 1, 2).reshape(-1)]
        for c in range(b + 1, len(dims)):
            other = np.asarray(incidence.reduced_index[c])
            H = normal.cross_block(b, c)
            index += [_block_coordinates(own, other, d, dims[c], off, offsets[c]),
                      _block_coordinates(other, own, dims[c], d, offsets[c], off)]
            data += [H.reshape(-1), jnp.swapaxes(H, 1, 2).reshape(-1)]
    for term in normal.terms:
        k = term.camera_index.shape[1]
        for s in range(k):
            for t in range(k):
                index.append(_block_coordinates(np.asarray(term.camera_index[:, s]),
                                                np.asarray(term.camera_index[:, t]), dims[0], dims[0]))
                data.append(term.block(s, t).reshape(-1))
    index = np.concatenate(index)
    matrix = sparse.BCOO((jnp.concatenate(data), device_array(index, np.int32)), shape=(n, n))
    return matrix.sum_duplicates(nse=int(index.shape[0]))


def normal_matrix_bcsr(problem: Problem, lin: Linearization) -> sparse.BCSR:
    """``JᵀJ`` as BCSR (rows sorted, duplicates summed)."""
    return sparse.BCSR.from_bcoo(normal_matrix_bcoo(problem, lin).sort_indices())
