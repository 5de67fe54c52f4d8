"""The damped Gauss-Newton step by Schur complement (tier 3 of the design).

Solves ``(JᵀJ + λ·D) δ = -Jᵀr`` with the points eliminated. In blocks,

    [U* W ] [δc]   [-g_c]        U* = U + λ·D_c,  V* = V + λ·D_p,
    [Wᵀ V*] [δp] = [-g_p],

the reduced camera system is ``S δc = b`` with ``S = U* - W V*⁻¹ Wᵀ`` and
``b = -g_c + W V*⁻¹ g_p``; then ``δp = -V*⁻¹ (g_p + Wᵀ δc)``. ``V*`` is block-diagonal with 3×3
blocks, inverted in closed form.

The reduced system is an operator (`ReducedSystem`: ``b``, ``S·x``, its diagonal blocks and the
explicit matrix); the solvers of it are objects (`_linear_solvers.py`): `SchurPCG`
(matrix-free, Schur-Jacobi preconditioned, truncated by a forcing tolerance, for any size) and
`DenseSchur` (explicit ``S`` and a Cholesky factorisation, for small camera counts).
"""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _blocks as blocks
from ._jacobian import (
    Linearization,
    camera_point_blocks,
    camera_point_matvec,
    camera_point_rmatvec,
    sum_per_camera,
    sum_per_group_unknown,
    sum_per_point,
)
from ._linear_solvers import AbstractReducedSolver
from ._problem import Problem
from ._structure import FixedMasks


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


class DampedStep(eqx.Module):
    delta_cameras: Float[Array, "n_cam dc"]
    delta_points: Float[Array, "n_pt 3"]
    linear_iterations: Array
    delta_groups: Optional[Float[Array, " n_grp"]] = None


def _plus(A, mask):
    return A if mask is None else A + mask


def damped_step(
    problem: Problem,
    lin: Linearization,
    D_cam: Float[Array, "n_cam dc"],
    D_pt: Float[Array, "n_pt 3"],
    damping: Float[Array, ""],
    linear_solver: AbstractReducedSolver,
    D_grp: Optional[Float[Array, " n_grp"]] = None,
    masks: Optional[FixedMasks] = None,
) -> DampedStep:
    """The Levenberg-Marquardt step: `schur_solve` with the gradient ``Jᵀr`` of `lin`."""
    return schur_solve(problem, lin, (lin.g_cam, lin.g_pt, lin.g_grp), D_cam, D_pt, damping,
                       linear_solver, D_grp, masks)


def schur_solve(
    problem: Problem,
    lin: Linearization,
    gradient: tuple,
    D_cam: Float[Array, "n_cam dc"],
    D_pt: Float[Array, "n_pt 3"],
    damping: Float[Array, ""],
    linear_solver: AbstractReducedSolver,
    D_grp: Optional[Float[Array, " n_grp"]] = None,
    masks: Optional[FixedMasks] = None,
) -> DampedStep:
    """Solve ``(H + damping·D) δ = -g`` by eliminating the points, where ``H`` is given by the
    normal-equation blocks of `lin` (``JᵀJ`` from `linearize`, or the exact Hessian of
    `_implicit.exact_hessian_blocks`) and ``g = (g_cameras, g_points, g_groups or None)`` is
    any right-hand side: the LM step passes ``Jᵀr``, the implicit adjoint its tangent.

    Fixed coordinates (`masks`) get a unit diagonal; their rows and columns of ``H`` and
    entries of ``g`` are zero, so their step is exactly zero and they do not couple.
    """
    masks = FixedMasks(None, None, None) if masks is None else masks
    system = ReducedSystem.build(problem, lin, gradient, D_cam, D_pt, damping, D_grp, masks)
    x, iterations = linear_solver.solve(system)
    delta_cameras, delta_groups = x
    t = camera_point_rmatvec(lin, delta_cameras[problem.camera_index])
    if delta_groups is not None:
        t = t + blocks.rmatvec(lin.W_grp, delta_groups[lin.group_index])
    delta_points = -blocks.matvec(system.V_inv, gradient[1] + sum_per_point(problem, t))
    return DampedStep(delta_cameras, delta_points, iterations, delta_groups)


class ReducedSystem(eqx.Module):
    """The reduced system ``S x = b`` over ``x = (cameras, groups)``, points eliminated:
    ``S = U* - W V*⁻¹ Wᵀ`` where ``U*`` also holds the camera-group and group-group blocks."""

    problem: Problem
    lin: Linearization
    U_damped: Array  # per camera, dc×dc
    D_grp_damped: Optional[Array]  # damping and fixed identity of the flat group unknowns
    V_inv: Array
    WgV_inv: Optional[Array]  # W_grp V*⁻¹ per observation, K×3
    b: tuple

    @staticmethod
    def build(problem, lin, gradient, D_cam, D_pt, damping, D_grp, masks):
        g_cam, g_pt, g_grp = gradient
        U_damped = _add_to_diagonal(lin.U, _plus(damping * D_cam, masks.cameras))
        V_inv = _inverse_3x3(_add_to_diagonal(lin.V, _plus(damping * D_pt, masks.points)))
        V_inv_g = blocks.matvec(V_inv, g_pt)[problem.point_index]
        b_cam = -g_cam + sum_per_camera(problem, camera_point_matvec(lin, V_inv_g))
        D_grp_damped = WgV_inv = b_grp = None
        if lin.W_grp is not None:
            D_grp_damped = _plus(damping * D_grp, masks.groups)
            WgV_inv = blocks.matmul(lin.W_grp, V_inv[problem.point_index])
            b_grp = -g_grp + sum_per_group_unknown(lin, blocks.matvec(lin.W_grp, V_inv_g))
        return ReducedSystem(
            problem, lin, U_damped, D_grp_damped, V_inv, WgV_inv, (b_cam, b_grp),
        )

    def S_times(self, x):
        """``S x`` one observation at a time, without forming ``S``."""
        problem, lin = self.problem, self.lin
        x_cam, x_grp = x
        ci, pi = problem.camera_index, problem.point_index
        x_cam_obs = x_cam[ci]
        t = camera_point_rmatvec(lin, x_cam_obs)
        if x_grp is not None:
            x_grp_obs = x_grp[lin.group_index]
            t = t + blocks.rmatvec(lin.W_grp, x_grp_obs)
        z = blocks.matvec(self.V_inv, sum_per_point(problem, t))[pi]
        per_camera = -camera_point_matvec(lin, z)
        out_grp = None
        if x_grp is not None:
            per_camera = per_camera + blocks.matvec(lin.U_cg, x_grp_obs)
            per_group = (
                blocks.matvec(lin.U_gg, x_grp_obs)
                + blocks.rmatvec(lin.U_cg, x_cam_obs)
                - blocks.matvec(lin.W_grp, z)
            )
            out_grp = sum_per_group_unknown(lin, per_group) + self.D_grp_damped * x_grp
        out_cam = blocks.matvec(self.U_damped, x_cam) + sum_per_camera(problem, per_camera)
        return out_cam, out_grp

    def camera_diagonal_blocks(self):
        return schur_jacobi_blocks(self.problem, self.lin, self.U_damped, self.V_inv)

    def matrix(self):
        """The explicit reduced matrix (see `reduced_matrix`)."""
        return reduced_matrix(self)

    def group_diagonal(self):
        """The diagonal of ``U*`` for the group unknowns, an upper bound of ``S``'s; Jacobi
        preconditioning of the (usually few) group unknowns."""
        diag = jnp.diagonal(self.lin.U_gg, axis1=1, axis2=2)
        return sum_per_group_unknown(self.lin, diag) + self.D_grp_damped


def reduced_camera_matrix(problem: Problem, lin: Linearization, U_damped, V_inv):
    """The explicit camera block ``U* - W V*⁻¹ Wᵀ`` as an ``(n_cam·dc, n_cam·dc)`` matrix."""
    pairs = problem.camera_pairs
    n_cam, dc = problem.num_cameras, lin.U.shape[1]
    # One dc×dc product per pair a < b of observations of the same point, summed per camera
    # block; the blocks of the pairs b > a are their transposes, so S = D - (X + Xᵀ).
    summed = blocks.chunked_segment_sum(
        lambda k: schur_products(problem, lin, V_inv, pairs.observation_a[k], pairs.observation_b[k]),
        pairs.block_index, pairs.num_blocks, indices_are_sorted=True,
    )
    X = jnp.zeros((n_cam, n_cam, dc, dc), U_damped.dtype)
    X = X.at[pairs.block_row, pairs.block_col].add(summed)
    S = -(X + jnp.transpose(X, (1, 0, 3, 2)))
    diagonal = schur_jacobi_blocks(problem, lin, U_damped, V_inv)
    S = S.at[jnp.arange(n_cam), jnp.arange(n_cam)].add(diagonal)
    return jnp.transpose(S, (0, 2, 1, 3)).reshape(n_cam * dc, n_cam * dc)


def schur_products(problem: Problem, lin: Linearization, V_inv, a, b):
    """``W_a V*⁻¹ W_bᵀ`` for arrays `a`, `b` of observations of the same points.

    With ``W`` not stored, as ``J_cam,aᵀ (J_pt,a V*⁻¹ J_pt,bᵀ) J_cam,b``: the middle factor is
    ``r×r`` (2×2 for reprojections), and nothing per observation needs storing.
    """
    V_inv_ab = V_inv[problem.point_index[a]]
    if lin.W is not None:
        return blocks.matmul_bt(blocks.matmul(lin.W[a], V_inv_ab), lin.W[b])
    middle = blocks.matmul_bt(blocks.matmul(lin.J_pt[a], V_inv_ab), lin.J_pt[b])
    return blocks.matmul(blocks.matmul_at(lin.J_cam[a], middle), lin.J_cam[b])


def _scatter_blocks(S, rows, cols, values):
    """``S[rows[k, i], cols[k, j]] += values[k, i, j]``."""
    return S.at[rows[:, :, None], cols[:, None, :]].add(values)


def reduced_matrix(system: "ReducedSystem"):
    """The explicit reduced matrix over ``(cameras, groups)``: the camera block as in
    `reduced_camera_matrix`, the group blocks scattered entry by entry from every observation
    and every ordered pair of observations of one point."""
    problem, lin = system.problem, system.lin
    S_cc = reduced_camera_matrix(problem, lin, system.U_damped, system.V_inv)
    if lin.W_grp is None:
        return S_cc
    pairs = problem.camera_pairs
    dc = lin.U.shape[1]
    all_observations = jnp.arange(problem.num_observations)
    WV_inv = blocks.matmul(
        camera_point_blocks(lin, all_observations), system.V_inv[problem.point_index]
    )
    n_c, n_g = S_cc.shape[0], lin.num_group_unknowns
    cam_rows = problem.camera_index[:, None] * dc + jnp.arange(dc)[None, :]
    grp = lin.group_index
    a, b = pairs.observation_a, pairs.observation_b
    # Camera-group block: U_cg of each observation, minus W V⁻¹ W_gᵀ over ordered pairs.
    S_cg = jnp.zeros((n_c, n_g), S_cc.dtype)
    S_cg = _scatter_blocks(S_cg, cam_rows, grp, lin.U_cg - blocks.matmul_bt(WV_inv, lin.W_grp))
    S_cg = _scatter_blocks(S_cg, cam_rows[a], grp[b], -blocks.matmul_bt(WV_inv[a], lin.W_grp[b]))
    S_cg = _scatter_blocks(S_cg, cam_rows[b], grp[a], -blocks.matmul_bt(WV_inv[b], lin.W_grp[a]))
    # Group-group block: symmetric, so the pairs a < b and their transposes.
    X = jnp.zeros((n_g, n_g), S_cc.dtype)
    X = _scatter_blocks(X, grp[a], grp[b], blocks.matmul_bt(system.WgV_inv[a], lin.W_grp[b]))
    S_gg = jnp.zeros((n_g, n_g), S_cc.dtype)
    S_gg = _scatter_blocks(S_gg, grp, grp, lin.U_gg - blocks.matmul_bt(system.WgV_inv, lin.W_grp))
    S_gg = S_gg - X - X.T + jnp.diag(system.D_grp_damped)
    return jnp.block([[S_cc, S_cg], [S_cg.T, S_gg]])


def schur_jacobi_blocks(problem, lin, U_damped, V_inv):
    """The diagonal blocks ``S_ii = U*_i - Σ_k W_k V*⁻¹ W_kᵀ`` over camera i's observations."""
    return U_damped - blocks.chunked_segment_sum(
        lambda k: schur_products(problem, lin, V_inv, k, k), problem.camera_index, problem.num_cameras
    )
