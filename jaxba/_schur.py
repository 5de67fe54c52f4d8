"""The damped Gauss-Newton step by Schur complement (tier 3 of the design).

Solves ``(JᵀJ + λ·D) δ = -Jᵀr`` with the points eliminated. In blocks,

    [U* W ] [δc]   [-g_c]        U* = U + λ·D_c,  V* = V + λ·D_p,
    [Wᵀ V*] [δp] = [-g_p],

the reduced camera system is ``S δc = b`` with ``S = U* - W V*⁻¹ Wᵀ`` and
``b = -g_c + W V*⁻¹ g_p``; then ``δp = -V*⁻¹ (g_p + Wᵀ δc)``. ``V*`` is block-diagonal with 3×3
blocks, inverted in closed form.

Here ``c`` stands for every reduced block alike (cameras and parameter groups, see
`_structure.ReducedBlock`), and ``U``, ``W`` for the normal-equation blocks of
`_jacobian.NormalBlocks` (Gauss-Newton or an exact Hessian; this module does not know which).

The reduced system is an operator (`ReducedSystem`: ``b``, ``S·x``, its block-Jacobi diagonal
blocks and the explicit matrix); the solvers of it are objects (`_linear_solvers.py`):
`SchurPCG` (matrix-free, block-Jacobi preconditioned, truncated by a forcing tolerance, for any
size) and `DenseSchur` (explicit ``S`` and a Cholesky factorisation, for small camera counts).
"""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _blocks as blocks
from ._jacobian import NormalBlocks, gauss_newton_coupling
from ._linear_solvers import AbstractReducedSolver
from ._problem import pair_factors
from ._structure import FixedMasks, Structure, Tangent, no_fixed


def _inverse_3x3(A):
    """Closed-form inverse of a batch of 3×3 matrices via the adjugate."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co00, co01, co02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co00 + b * co01 + c * co02
    adj = jnp.stack(
        [
            jnp.stack([co00, c * h - b * i, b * f - c * e], axis=-1),
            jnp.stack([co01, a * i - c * g, c * d - a * f], axis=-1),
            jnp.stack([co02, b * g - a * h, a * e - b * d], axis=-1),
        ],
        axis=-2,
    )
    return adj / det[..., None, None]


def _add_to_diagonal(blocks, diagonal):
    n = blocks.shape[-1]
    return blocks + diagonal[..., :, None] * jnp.eye(n, dtype=blocks.dtype)


def _plus(A, mask):
    return A if mask is None else A + mask


class DampedStep(eqx.Module):
    delta: Tangent
    linear_iterations: Array


def schur_solve(
    structure: Structure,
    camera_pairs,
    normal: NormalBlocks,
    gradient: Tangent,
    diagonal: Tangent,
    damping,
    linear_solver: AbstractReducedSolver,
    masks: Optional[FixedMasks] = None,
) -> DampedStep:
    """Solve ``(H + damping·D) δ = -g`` by eliminating the points, where ``H`` is `normal`
    (``JᵀJ`` from `linearize`, or the exact Hessian of `_implicit.exact_hessian_blocks`),
    ``D`` is `diagonal` and ``g`` is any right-hand side: the LM step passes ``Jᵀr``, the
    implicit adjoint its tangent. `camera_pairs` (``problem.camera_pairs``) is needed by
    solvers that form ``S``.

    Fixed coordinates (`masks`) get a unit diagonal; their rows and columns of ``H`` and
    entries of ``g`` are zero, so their step is exactly zero and they do not couple.
    """
    masks = no_fixed(structure) if masks is None else masks
    system = ReducedSystem.build(structure, camera_pairs, normal, gradient, diagonal, damping, masks)
    x, iterations = linear_solver.solve(system)
    incidence = normal.incidence
    t = incidence.sum_points(normal.point_coupling(incidence.gather(x)))
    delta_points = -blocks.matvec(system.V_inv, gradient.points + t)
    return DampedStep(Tangent(tuple(x), delta_points), iterations)


class ReducedSystem(eqx.Module):
    """The reduced system ``S x = b`` over the reduced blocks ``x = (x_b)``, points eliminated:
    ``S = H_rr + damping - W V*⁻¹ Wᵀ``."""

    blocks: tuple = eqx.field(static=True)  # Structure.blocks
    camera_pairs: object
    normal: NormalBlocks
    damping: tuple  # per block (rows, d): damping·D plus 1 on fixed coordinates
    V_inv: Array
    b: tuple

    @staticmethod
    def build(structure, camera_pairs, normal, gradient, diagonal, damping, masks):
        incidence = normal.incidence
        damped = tuple(_plus(damping * D_b, fixed) for D_b, fixed in zip(diagonal.reduced, masks.reduced))
        V_inv = _inverse_3x3(_add_to_diagonal(normal.V, _plus(damping * diagonal.points, masks.points)))
        z = blocks.matvec(V_inv, gradient.points)[incidence.point_index]
        coupled = normal.reduced_from_points(z)
        b = tuple(-g_b + c_b for g_b, c_b in zip(gradient.reduced, coupled))
        return ReducedSystem(structure.blocks, camera_pairs, normal, damped, V_inv, b)

    def S_times(self, x: tuple) -> tuple:
        """``S x`` one observation at a time, without forming ``S``."""
        normal = self.normal
        incidence = normal.incidence
        t = incidence.sum_points(normal.point_coupling(incidence.gather(x)))
        z = -blocks.matvec(self.V_inv, t)[incidence.point_index]
        return tuple(h + d * x_b for h, d, x_b in zip(normal.reduced_times(x, z), self.damping, x))

    def diagonal_blocks(self) -> tuple:
        """Block-Jacobi blocks, one ``d×d`` per row of every reduced block: ``U*_i - Σ_k W_k
        V*⁻¹ W_kᵀ`` over the observations k of row i. For a camera (which sees a point once)
        these are exactly the diagonal blocks of ``S``; for a group row used by several
        observations of one point they leave out those observations' pair terms, and stay
        positive definite (``J_pt,k V*⁻¹ J_pt,kᵀ ≤ I``)."""
        normal = self.normal
        if normal.U is None:
            J = normal.jacobian
            point = normal.incidence.point_index
            eye = jnp.eye(J.points.shape[1], dtype=J.points.dtype)

            def own(k, J_b):
                # J_bᵀ (I - J_pt V*⁻¹ J_ptᵀ) J_b: U* less W V*⁻¹ Wᵀ in one pass over observations.
                middle = eye - blocks.matmul_bt(blocks.matmul(J.points[k], self.V_inv[point[k]]), J.points[k])
                return blocks.matmul_at(J_b[k], blocks.matmul(middle, J_b[k]))

            return tuple(
                _add_to_diagonal(normal._plus_term_blocks(b, normal.incidence.sum_block_products(
                    b, lambda k, J_b=J_b: own(k, J_b))), self.damping[b])
                for b, J_b in enumerate(J.reduced))
        return tuple(
            _add_to_diagonal(normal.reduced_diagonal_blocks(b), self.damping[b]) - normal.incidence.sum_block_products(
                b, lambda k, b=b: _pair_products(self, b, b, k, k))
            for b in range(len(self.blocks))
        )

    def block_jacobi(self) -> "BlockJacobi":
        """PCG's preconditioner (see `BlockJacobi`)."""
        diagonal = self.diagonal_blocks()
        joined = tuple(b for b in range(1, len(self.blocks)) if self.blocks[b].camera_owned)
        if not joined:
            return BlockJacobi(tuple(jnp.linalg.inv(D) for D in diagonal))
        normal = self.normal
        incidence = normal.incidence
        n_cam = self.blocks[0].rows
        members = (0,) + joined
        size, slot = _member_slots(self.blocks, members)
        # A camera without observations takes row 0 here and has no cross blocks, so its own
        # block is unaffected; only a row's owner writes that row's result.
        row_of_camera = {m: incidence.row_of_camera(m, n_cam) for m in joined}
        owner_of_row = tuple(jnp.where(owner < 0, n_cam, owner)
                             for owner in (incidence.camera_of_row(m) for m in joined))
        own = jnp.zeros((n_cam, size, size), diagonal[0].dtype)
        own = own.at[:, slot[0], slot[0]].set(diagonal[0])
        for i, b in enumerate(members):
            if b:
                own = own.at[:, slot[b], slot[b]].set(diagonal[b][row_of_camera[b]])
            for c in members[i + 1:]:
                # S_bc between a camera's rows: each of its observations' own cross block less
                # its W_b V*⁻¹ W_cᵀ (a camera sees a point once, so no pair of observations of
                # one point meets two of these rows).
                cross = incidence.sum_block_products(
                    0, lambda k, b=b, c=c: normal.cross_block(b, c, k) - _pair_products(self, b, c, k, k))
                own = own.at[:, slot[b], slot[c]].set(cross).at[:, slot[c], slot[b]].set(jnp.swapaxes(cross, 1, 2))
        inverses = tuple(None if b == 0 else jnp.linalg.inv(D) for b, D in enumerate(diagonal))
        return BlockJacobi(inverses, joined, jnp.linalg.inv(own), tuple(row_of_camera[m] for m in joined),
                           owner_of_row, tuple(slot[m] for m in members))

    def matrix(self):
        """The explicit reduced matrix (see `reduced_matrix`)."""
        return reduced_matrix(self)

    def sparse_entries(self):
        """The camera block of ``S`` as coordinate entries ``(values, rows, cols)`` (flat,
        duplicates to be summed), for problems whose only reduced block is the cameras: their
        diagonal blocks, the pair blocks ``(a, b)`` and ``(b, a)``, and the camera-only terms'
        off-diagonal blocks. Never forms the dense matrix."""
        if len(self.blocks) != 1:
            raise ValueError("SparseSchur handles problems whose only reduced unknowns are the cameras; "
                             "this one has parameter groups (use DenseSchur or SchurPCG).")
        n_cam, dc = self.blocks[0].rows, self.blocks[0].dim
        pairs = self.camera_pairs
        summed = _camera_pair_blocks(self)
        cameras = jnp.arange(n_cam, dtype=jnp.int32)
        pieces = [(self.diagonal_blocks()[0], cameras, cameras),
                  (-summed, pairs.block_row, pairs.block_col),
                  (-jnp.swapaxes(summed, 1, 2), pairs.block_col, pairs.block_row)]
        for term in self.normal.terms:
            pieces += term.off_diagonal()
        i = jnp.arange(dc, dtype=jnp.int32)
        values, rows, cols = [], [], []
        for block, row, col in pieces:
            values.append(block.reshape(-1))
            # Entry (p, q) of a block at (row, col) lies at (row·dc + p, col·dc + q).
            r, c = jnp.broadcast_arrays(row[:, None, None] * dc + i[None, :, None],
                                        col[:, None, None] * dc + i[None, None, :])
            rows.append(r.reshape(-1))
            cols.append(c.reshape(-1))
        return jnp.concatenate(values), jnp.concatenate(rows), jnp.concatenate(cols)


class BlockJacobi(eqx.Module):
    """The preconditioner of PCG: ``r ↦ P⁻¹ r`` with ``P`` the diagonal blocks of ``S``, one
    ``d×d`` block per row of every reduced block (`ReducedSystem.diagonal_blocks`), except that
    each camera is joined with its rows of the camera-owned groups (`ReducedBlock.camera_owned`,
    one intrinsics row per image) in one block of ``S``. Pose and intrinsics of one image
    couple strongly (focal length against depth along the optical axis), which separate
    blocks leave to the iteration: on mouse-myhan1023 (56 images, one PINHOLE camera each)
    joined blocks took PCG from 1,085 iterations in 10 Levenberg-Marquardt steps to 131
    (docs/performance.md)."""

    inverses: tuple  # per reduced block, (rows, d, d); None for the cameras when joined
    joined: tuple = eqx.field(static=True, default=())  # the camera-owned groups' block indices
    joined_inverse: Optional[Array] = None  # (n_cam, D, D), D the dimensions of a camera and its rows
    row_of_camera: tuple = ()  # per joined group, each camera's row
    owner_of_row: tuple = ()  # per joined group, each row's camera (n_cam for a row no camera uses)
    slots: tuple = eqx.field(static=True, default=())  # where the cameras, then each group, lie in D

    def __call__(self, r: tuple) -> tuple:
        z = [None if P is None else blocks.matvec(P, r_b) for P, r_b in zip(self.inverses, r)]
        if not self.joined:
            return tuple(z)
        n_cam = r[0].shape[0]
        stacked = jnp.concatenate([r[0]] + [r[m][row] for m, row in zip(self.joined, self.row_of_camera)], axis=1)
        y = blocks.matvec(self.joined_inverse, stacked)
        z[0] = y[:, self.slots[0]]
        for m, owner, slot in zip(self.joined, self.owner_of_row, self.slots[1:]):
            owned = y[jnp.minimum(owner, n_cam - 1), slot]
            z[m] = jnp.where((owner < n_cam)[:, None], owned, z[m])
        return tuple(z)


def reduced_camera_matrix(system: ReducedSystem, diagonal_blocks, summed=None):
    """The explicit camera block of ``S`` as an ``(n_cam·dc, n_cam·dc)`` matrix, from the
    camera-pair lists (or their blocks `summed`, when already formed), the cameras'
    `diagonal_blocks` and the off-diagonal blocks of the camera-only terms."""
    pairs = system.camera_pairs
    n_cam, dc = system.blocks[0].rows, system.blocks[0].dim
    # The blocks of the pairs b > a are the transposes of those of a < b, so S = D - (X + Xᵀ).
    # Each block is added where it goes in the matrix, ``(camera, dc, camera, dc)``, so that
    # the matrix is a reshape of the sum: formed as ``(camera, camera, dc, dc)``, ``X + Xᵀ``
    # and the final transpose cost two passes over the whole matrix (coke-scene2mesh: 666²).
    if summed is None:
        summed = _camera_pair_blocks(system)
    cameras = jnp.arange(n_cam)
    S = jnp.zeros((n_cam, dc, n_cam, dc), diagonal_blocks.dtype)
    S = S.at[pairs.block_row, :, pairs.block_col, :].add(-summed)
    S = S.at[pairs.block_col, :, pairs.block_row, :].add(-jnp.swapaxes(summed, 1, 2))
    S = S.at[cameras, :, cameras, :].add(diagonal_blocks)
    # Camera-only terms (relative poses) couple their cameras directly, not through a point.
    for term in system.normal.terms:
        for block, row, col in term.off_diagonal():
            S = S.at[row, :, col, :].add(block)
    return S.reshape(n_cam * dc, n_cam * dc)


def _camera_pair_blocks(system: ReducedSystem):
    """``Σ W_a V*⁻¹ W_bᵀ`` per camera block ``(block_row, block_col)`` of the pair lists: one
    dc×dc product per pair a < b of observations of the same point, ``(num_blocks, dc, dc)``."""
    return _pair_blocks(system, (0,))


def _by_factors(system: ReducedSystem) -> bool:
    """Whether the pair products are formed from per-observation factors (`pair_factors`)."""
    return pair_factors(system.camera_pairs.observation_a.shape[0], system.normal.incidence.point_index.shape[0])


def _pair_blocks(system: ReducedSystem, members: tuple):
    """``Σ W_a V*⁻¹ W_bᵀ`` per camera block of the pair lists for the stacked rows ``W = [W_m]``
    of the blocks `members` (the cameras first): ``(num_blocks, D, D)`` with ``D = Σ d_m``."""
    normal, pairs = system.normal, system.camera_pairs
    point = normal.incidence.point_index
    a, b = pairs.observation_a, pairs.observation_b
    if _by_factors(system):
        left, right = normal.coupling_factors(members, system.V_inv[point])
        block_of = lambda k: blocks.matmul(left[a[k]], right[b[k]])
    elif members == (0,):
        block_of = lambda k: _pair_products(system, 0, 0, a[k], b[k])
    else:
        J = normal.jacobian
        J_stacked = jnp.concatenate([J.reduced[m] for m in members], axis=2)
        block_of = lambda k: gauss_newton_coupling(J_stacked, J_stacked, J.points, system.V_inv[point[a[k]]], a[k], b[k])
    return normal.incidence.across_shards(blocks.chunked_segment_sum(
        block_of, pairs.block_index, pairs.num_blocks, indices_are_sorted=pairs.sorted_by_block,
        padding_start=pairs.padding_start))


def _with_cameras(system: ReducedSystem) -> tuple:
    """The groups whose pair products are formed in one pass with the cameras': those with a row
    per camera (so that a pair's camera block says which group rows it couples) whose blocks
    are not summed per point, in a Gauss-Newton system. On mouse-myhan1023 (one intrinsics
    row per image, 105,320 pairs) the pass over pairs of ``[W_cam; W_intrinsics]`` took 7.4 ms
    against 3.8 ms for the cameras' alone plus 12 ms for the three passes of the group's
    blocks."""
    if system.normal.jacobian is None or system.camera_pairs is None:
        return ()
    return tuple(c for c in range(1, len(system.blocks))
                 if system.blocks[c].per_camera and not _by_points(system, 0, c) and not _by_points(system, c, c))


def _stacked_pair_blocks(system: ReducedSystem, members: tuple):
    """`_pair_blocks` of the blocks `members` and the slice of each member in them."""
    return _pair_blocks(system, members), _member_slots(system.blocks, members)[1]


def _member_slots(reduced_blocks, members: tuple):
    """The size of the stacked rows of the blocks `members` (in that order) and each member's
    slice of them."""
    starts = np.cumsum([0] + [reduced_blocks[m].dim for m in members])
    return int(starts[-1]), {m: slice(int(starts[i]), int(starts[i + 1])) for i, m in enumerate(members)}


def _pair_products(system: ReducedSystem, b, c, a, d):
    """``W_b,a V*⁻¹ W_c,dᵀ`` for observations `a`, `d` of the same points."""
    V_inv = system.V_inv[system.normal.incidence.point_index[a]]
    return system.normal.coupling_products(b, c, V_inv, a, d)


def _summed_blocks(pieces, rows_b, rows_c, d_b, d_c, dtype, incidence, whole=()):
    """``Σ`` of per-item ``d_b×d_c`` blocks into the dense ``(rows_b·d_b, rows_c·d_c)`` matrix of
    block rows and columns: `pieces` are ``(block_of, row, col)`` with `row`, `col` arrays of
    block indices, over this shard's observations or pairs (summed across shards); `whole` are
    pieces of blocks already summed over every shard. The blocks are first summed per (row,
    col) by `chunked_segment_sum` (whole blocks per index: an entry-by-entry scatter-add of
    blocks that mostly hit the same entries, as a group row shared by every observation does,
    is several times slower on CPU)."""
    def summed(pieces):
        total = jnp.zeros((rows_b * rows_c, d_b, d_c), dtype)
        for block_of, row, col in pieces:
            total = total + blocks.chunked_segment_sum(block_of, row * rows_c + col, rows_b * rows_c)
        return total

    total = incidence.across_shards(summed(pieces)) + summed(whole)
    return jnp.transpose(total.reshape(rows_b, rows_c, d_b, d_c), (0, 2, 1, 3)).reshape(rows_b * d_b, rows_c * d_c)


def _by_points(system: ReducedSystem, b: int, c: int) -> bool:
    """Whether the blocks ``S_bc`` (``c`` a parameter group) are cheaper summed per point than per
    pair of observations: with ``G_p,r = Σ_{d ∈ track p, row r} W_c,d`` a group of few rows
    couples through each point in ``O(observations × rows)`` products instead of
    ``O(pairs)``. On coke-scene2mesh (one intrinsics row, 422,256 pairs of 30,249 observations)
    the group's blocks cost more than the camera block's pairs."""
    pairs = system.camera_pairs
    n_obs = system.normal.incidence.point_index.shape[0]
    rows = system.blocks[c].rows * (system.blocks[b].rows if b == c else 1)
    return pairs is not None and n_obs * rows < pairs.observation_a.shape[0] and n_obs * rows <= 1_000_000


def _point_summed_blocks(system: ReducedSystem, b: int, c: int, dtype):
    """``S_bc`` as a dense ``(rows_b·d_b, rows_c·d_c)`` matrix, summed per point: the
    observations' own cross blocks minus ``Σ_p Σ_{a,d ∈ p} W_b,a V_p*⁻¹ W_c,dᵀ`` (every ordered
    pair of one track, ``a = d`` included). For ``b == c`` the whole block: the damped diagonal
    blocks ``U*`` minus the same sum."""
    normal = system.normal
    incidence = normal.incidence
    point = incidence.point_index
    index = incidence.reduced_index
    block_b, block_c = system.blocks[b], system.blocks[c]
    R = block_c.rows
    W_c = normal.camera_point_blocks(c)                                   # (n_obs, d_c, 3)
    G = jax.ops.segment_sum(W_c, point * R + index[c], incidence.num_points * R)
    G = G.reshape(incidence.num_points, R, block_c.dim, 3)                # Σ of a track's W_c per row
    if b == c:
        # The damped U* of each row, minus Σ_p G_p,r V⁻¹ G_p,sᵀ.
        rows = jnp.arange(R)
        M = -incidence.across_shards(jnp.einsum("prik,pkl,psjl->rsij", G, system.V_inv, G))
        M = M.at[rows, rows].add(_add_to_diagonal(normal.reduced_diagonal_blocks(c), system.damping[c]))
        return jnp.transpose(M, (0, 2, 1, 3)).reshape(block_c.size, block_c.size)
    own = _summed_blocks([(lambda k: normal.cross_block(b, c, k), index[b], index[c])],
                         block_b.rows, R, block_b.dim, block_c.dim, dtype, incidence)
    W_V = blocks.matmul(normal.camera_point_blocks(b), system.V_inv[point])   # (n_obs, d_b, 3)
    G_obs = G[point]                                                      # (n_obs, R, d_c, 3)
    if R <= 8:  # unrolled: XLA:CPU runs an einsum over a batch of tiny matrices as tiny dots
        coupled = jnp.stack([blocks.matmul_bt(W_V, G_obs[:, r]) for r in range(R)], axis=1)
    else:
        coupled = jnp.einsum("oik,orjk->orij", W_V, G_obs)                # (n_obs, R, d_b, d_c)
    key = (index[b][:, None] * R + jnp.arange(R)[None, :]).reshape(-1)
    summed = incidence.across_shards(
        jax.ops.segment_sum(coupled.reshape(-1, block_b.dim, block_c.dim), key, block_b.rows * R))
    coupled = jnp.transpose(summed.reshape(block_b.rows, R, block_b.dim, block_c.dim), (0, 2, 1, 3))
    return own - coupled.reshape(block_b.size, block_c.size)


def reduced_matrix(system: ReducedSystem):
    """The explicit reduced matrix over all reduced blocks, in `ReducedBlock.offset` order: the
    camera block as in `reduced_camera_matrix`; every other block summed from each
    observation's own terms and each pair of observations of one point (the upper blocks, the
    lower ones by symmetry)."""
    normal = system.normal
    incidence = normal.incidence
    diagonal = system.diagonal_blocks()
    with_cameras = _with_cameras(system)
    if with_cameras:
        members = (0,) + with_cameras
        stacked, slots = _stacked_pair_blocks(system, members)
        S_cc = reduced_camera_matrix(system, diagonal[0], stacked[:, slots[0], slots[0]])
        # Each member's row for each camera (a function of the camera, by `_with_cameras`); a
        # camera without observations has no pair blocks, so its row does not matter.
        row_of_camera = {m: incidence.row_of_camera(m, system.blocks[0].rows)
                         for m in with_cameras} | {0: jnp.arange(system.blocks[0].rows, dtype=jnp.int32)}
    else:
        members = ()
        S_cc = reduced_camera_matrix(system, diagonal[0])
    if len(system.blocks) == 1:
        return S_cc
    pairs = system.camera_pairs
    a, d = pairs.observation_a, pairs.observation_b
    index = incidence.reduced_index
    n = sum(block.size for block in system.blocks)
    S = jnp.zeros((n, n), S_cc.dtype).at[:S_cc.shape[0], :S_cc.shape[0]].set(S_cc)

    def place(S, b, c, M):
        rb, cb = system.blocks[b], system.blocks[c]
        return S.at[rb.offset:rb.offset + rb.size, cb.offset:cb.offset + cb.size].add(M)

    for b, block in enumerate(system.blocks):
        for c in range(max(b, 1), len(system.blocks)):
            other = system.blocks[c]
            if b in members and c in members:
                # The pair terms from the stacked blocks: block (i, j) of camera pairs holds
                # Σ W_b,a V⁻¹ W_c,dᵀ for rows (row_b(i), row_c(j)), and its (c, b) part
                # transposed the pairs' other order, rows (row_b(j), row_c(i)).
                rb, rc, i, j = row_of_camera[b], row_of_camera[c], pairs.block_row, pairs.block_col
                sb, sc = slots[b], slots[c]
                pieces, whole = [], [(lambda k, sb=sb, sc=sc: -stacked[k][:, sb, sc], rb[i], rc[j])]
                if b != c:
                    whole.append((lambda k, sb=sb, sc=sc: -jnp.swapaxes(stacked[k][:, sc, sb], 1, 2), rb[j], rc[i]))
            elif _by_points(system, b, c):
                M = _point_summed_blocks(system, b, c, S_cc.dtype)
                if b == c:
                    S = place(S, b, b, M)
                else:
                    S = place(S, b, c, M)
                    S = place(S, c, b, M.T)
                continue
            else:
                # Each pair a < d once (for b == c the diagonal blocks carry the observations'
                # own terms), and for b != c the pairs' other order too.
                whole = []
                pieces = [(lambda k, b=b, c=c: -_pair_products(system, b, c, a[k], d[k]), index[b][a], index[c][d])]
                if b != c:
                    pieces.append((lambda k, b=b, c=c: -_pair_products(system, b, c, d[k], a[k]), index[b][d], index[c][a]))
            if b != c:
                own = lambda k, b=b, c=c: normal.cross_block(b, c, k) - _pair_products(system, b, c, k, k)
                pieces.append((own, index[b], index[c]))
            M = _summed_blocks(pieces, block.rows, other.rows, block.dim, other.dim, S_cc.dtype, incidence, whole)
            if b == c:
                rows = jnp.arange(block.rows)
                diag = jnp.zeros((block.rows, block.rows, block.dim, block.dim), S_cc.dtype)
                diag = diag.at[rows, rows].set(diagonal[b])
                diag = jnp.transpose(diag, (0, 2, 1, 3)).reshape(block.size, block.size)
                S = place(S, b, b, M + M.T + diag)
            else:
                S = place(S, b, c, M)
                S = place(S, c, b, M.T)
    return S
