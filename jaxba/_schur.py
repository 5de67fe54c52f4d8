"""The damped Gauss-Newton step by Schur complement (tier 3 of the design).

Solves ``(JᵀJ + λ·D) δ = -Jᵀr`` with the points eliminated. In blocks,

    [U* W ] [δc]   [-g_c]        U* = U + λ·D_c,  V* = V + λ·D_p,
    [Wᵀ V*] [δp] = [-g_p],

the reduced camera system is ``S δc = b`` with ``S = U* - W V*⁻¹ Wᵀ`` and
``b = -g_c + W V*⁻¹ g_p``; then ``δp = -V*⁻¹ (g_p + Wᵀ δc)``. ``V*`` is block-diagonal with 3×3
blocks, inverted in closed form.

Two solvers of the reduced system are offered, chosen by passing an object:
`SchurPCG` (matrix-free ``S·x`` and a Schur-Jacobi preconditioner, truncated by a forcing
tolerance, for any size) and `DenseSchur` (explicit ``S`` and a Cholesky factorisation, for small
camera counts).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float

from . import _blocks as blocks
from ._jacobian import Linearization, sum_per_camera, sum_per_point
from ._problem import DENSE_SCHUR_MAX_SIZE, Problem


class SchurPCG(eqx.Module):
    """Preconditioned conjugate gradients on the reduced camera system, never forming ``S``.

    The preconditioner is Schur-Jacobi: the inverses of the diagonal ``dc×dc`` blocks of ``S``.
    The iteration stops, as Ceres' does inside Levenberg-Marquardt, when the quadratic model
    ``Q(x) = ½xᵀSx - bᵀx`` stalls: ``i·(Q_i - Q_{i-1})/Q_i < eta`` (Nash and Sofer's forcing
    test), or after `max_iterations`. ``eta = 0.1`` is Ceres' default; Ceres' BAL example uses
    1e-2, which costs about twice the PCG iterations for the same final cost on Ladybug-49.
    """

    eta: float = eqx.field(static=True, default=1e-1)
    max_iterations: int = eqx.field(static=True, default=500)
    min_iterations: int = eqx.field(static=True, default=1)


class DenseSchur(eqx.Module):
    """Forms the reduced camera matrix ``S`` explicitly and solves it by Cholesky (lineax).

    Needs the camera-pair lists of `Problem.build(..., camera_pairs=True)`. Exact, and the
    fastest choice while ``num_cameras × dc`` is small (up to a few thousand).
    """


def choose_linear_solver(problem: Problem, camera_dim: int, linear_solver=None):
    """The solver to use: the one given, or dense Cholesky for small reduced systems that have
    pair lists, else PCG. Decided at trace time from static sizes."""
    if linear_solver is not None:
        if isinstance(linear_solver, DenseSchur) and problem.camera_pairs is None:
            raise ValueError(
                "DenseSchur needs the camera-pair lists; build the problem with "
                "Problem.build(..., camera_pairs=True) (jaxba.bal.load(..., camera_pairs=True))."
            )
        if not isinstance(linear_solver, (DenseSchur, SchurPCG)):
            raise TypeError(
                f"linear_solver must be jaxba.SchurPCG() or jaxba.DenseSchur(), got "
                f"{type(linear_solver).__name__}."
            )
        return linear_solver
    if problem.camera_pairs is not None and problem.num_cameras * camera_dim <= DENSE_SCHUR_MAX_SIZE:
        return DenseSchur()
    return SchurPCG()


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


def damped_step(
    problem: Problem,
    lin: Linearization,
    D_cam: Float[Array, "n_cam dc"],
    D_pt: Float[Array, "n_pt 3"],
    damping: Float[Array, ""],
    linear_solver,
) -> DampedStep:
    """Solve ``(JᵀJ + damping·D) δ = -Jᵀr`` by eliminating the points."""
    U_damped = _add_to_diagonal(lin.U, damping * D_cam)
    V_inv = _inverse_3x3(_add_to_diagonal(lin.V, damping * D_pt))
    V_inv_g_pt = blocks.matvec(V_inv, lin.g_pt)
    b = -lin.g_cam + sum_per_camera(problem, blocks.matvec(lin.W, V_inv_g_pt[problem.point_index]))
    # W V*⁻¹ per observation: the piece of the elimination that both solvers reuse.
    WV_inv = blocks.matmul(lin.W, V_inv[problem.point_index])

    if isinstance(linear_solver, DenseSchur):
        delta_cameras, iterations = _solve_dense(problem, lin, U_damped, WV_inv, b)
    else:
        delta_cameras, iterations = _solve_pcg(
            problem, lin, U_damped, V_inv, WV_inv, b, linear_solver
        )
    rhs_pt = lin.g_pt + sum_per_point(problem, blocks.rmatvec(lin.W, delta_cameras[problem.camera_index]))
    delta_points = -blocks.matvec(V_inv, rhs_pt)
    return DampedStep(delta_cameras, delta_points, iterations)


def reduced_camera_matrix(problem: Problem, lin: Linearization, U_damped, WV_inv):
    """The explicit ``S = U* - W V*⁻¹ Wᵀ`` as an ``(n_cam·dc, n_cam·dc)`` matrix."""
    pairs = problem.camera_pairs
    n_cam, dc = problem.num_cameras, lin.W.shape[1]
    # One dc×dc product per pair a < b of observations of the same point, summed per camera
    # block; the blocks of the pairs b > a are their transposes, so S = D - (X + Xᵀ).
    products = blocks.matmul_bt(WV_inv[pairs.observation_a], lin.W[pairs.observation_b])
    summed = jax.ops.segment_sum(
        products, pairs.block_index, num_segments=pairs.num_blocks, indices_are_sorted=True
    )
    X = jnp.zeros((n_cam, n_cam, dc, dc), lin.W.dtype)
    X = X.at[pairs.block_row, pairs.block_col].add(summed)
    S = -(X + jnp.transpose(X, (1, 0, 3, 2)))
    diagonal = schur_jacobi_blocks(problem, lin, U_damped, WV_inv)
    S = S.at[jnp.arange(n_cam), jnp.arange(n_cam)].add(diagonal)
    return jnp.transpose(S, (0, 2, 1, 3)).reshape(n_cam * dc, n_cam * dc)


def _solve_dense(problem, lin, U_damped, WV_inv, b):
    S = reduced_camera_matrix(problem, lin, U_damped, WV_inv)
    operator = lx.MatrixLinearOperator(S, lx.positive_semidefinite_tag)
    solution = lx.linear_solve(operator, b.reshape(-1), lx.Cholesky(), throw=False)
    # A failed factorisation (S not positive definite) leaves non-finite values, which the
    # trust-region loop treats as a failed step.
    x = jnp.where(
        solution.result == lx.RESULTS.successful, solution.value, jnp.nan
    ).reshape(b.shape)
    return x, jnp.asarray(1, jnp.int32)


def schur_jacobi_blocks(problem, lin, U_damped, WV_inv):
    """The diagonal blocks ``S_ii = U*_i - Σ_k W_k V*⁻¹ W_kᵀ`` over camera i's observations."""
    per_obs = blocks.matmul_bt(WV_inv, lin.W)
    return U_damped - sum_per_camera(problem, per_obs)


def _solve_pcg(problem, lin, U_damped, V_inv, WV_inv, b, options: SchurPCG):
    P_inv = jnp.linalg.inv(schur_jacobi_blocks(problem, lin, U_damped, WV_inv))
    camera_index, point_index = problem.camera_index, problem.point_index

    def S_times(x):
        # (U* - W V*⁻¹ Wᵀ) x, one observation at a time, without forming S.
        z = sum_per_point(problem, blocks.rmatvec(lin.W, x[camera_index]))
        z = blocks.matvec(V_inv, z)
        return blocks.matvec(U_damped, x) - sum_per_camera(problem, blocks.matvec(lin.W, z[point_index]))

    def precondition(r):
        return blocks.matvec(P_inv, r)

    def dot(a, b):
        return jnp.sum(a * b)

    x0 = jnp.zeros_like(b)
    z0 = precondition(b)
    # state: x, r, p, rz, Q, iteration, done
    init = (x0, b, z0, dot(b, z0), jnp.zeros((), b.dtype), jnp.asarray(0, jnp.int32), dot(b, b) == 0)

    def cond(state):
        *_, i, done = state
        return (~done) & (i < options.max_iterations)

    def body(state):
        x, r, p, rz, Q_prev, i, _ = state
        Sp = S_times(p)
        pSp = dot(p, Sp)
        curvature_ok = pSp > 0
        alpha = jnp.where(curvature_ok, rz / jnp.where(curvature_ok, pSp, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * Sp
        i = i + 1
        Q = -0.5 * (dot(b, x) + dot(r, x))
        zeta = i * (Q - Q_prev) / jnp.where(Q == 0, 1.0, Q)
        converged = (zeta < options.eta) & (i >= options.min_iterations)
        z = precondition(r)
        rz_new = dot(r, z)
        beta = rz_new / jnp.where(rz == 0, 1.0, rz)
        p = z + beta * p
        done = converged | ~curvature_ok | (rz_new <= 0)
        return x, r, p, rz_new, Q, i, done

    x, *_, iterations, _ = jax.lax.while_loop(cond, body, init)
    return x, iterations
