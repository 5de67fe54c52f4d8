"""Derivatives of the solution: the implicit function theorem at the optimum, or an unrolled solve.

At a minimum ``x*`` of ``C(x, θ)`` the tangent-space gradient ``G(x*, θ) = 0``, so
``dx*/dθ = -H⁻¹ ∂G/∂θ`` with ``H`` the Hessian of ``C`` in tangent coordinates. `ImplicitAdjoint`
attaches that rule to the solution with a `jax.custom_jvp` (reverse mode follows by JAX's
transposition, the linear solve by `lax.custom_linear_solve`): the forward solve itself is never
differentiated, so memory is that of one linearisation, not of every iteration. ``H`` has the
block structure of ``JᵀJ`` (each observation touches one camera, one point and its group rows), so
the solve reuses the Schur machinery of the LM step.

``θ`` is every floating-point array of the problem and of the initial parameters:
observations, weights, loss scales, array fields of the residual, and the values of fixed
parameters (free initial values do not change the optimum, so their derivative is zero).
"""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from . import _blocks as blocks
from ._jacobian import (
    Linearization,
    assemble,
    camera_point_matvec,
    camera_point_rmatvec,
    linearize,
    observation_function,
    sum_per_camera,
    sum_per_group_unknown,
    sum_per_point,
)
from ._linear_solvers import AbstractReducedSolver, SchurPCG
from ._problem import BAParams, Problem, cost, gathered, is_plain_least_squares, retract
from ._schur import schur_solve
from ._static import require_python_numbers
from ._structure import FixedMasks, Structure, fixed_masks, group_flat_index, split_groups


class ImplicitAdjoint(eqx.Module):
    """Differentiate the solution by the implicit function theorem (the default).

    - `hessian`: ``"exact"`` (the Hessian of the robust cost, per-observation blocks by
      ``jax.hessian``; derivatives are exact at the optimum) or ``"gauss_newton"`` (``JᵀJ``, which
      drops the residual-curvature terms: cheaper, biased in proportion to the residuals).
    - `damping`: ``H + damping·diag(H)`` is what is factorised, then refined
      (`refinement_steps` of iterative refinement against the undamped ``H``). Bundle adjustment
      has a 7-dimensional gauge (rotation, translation, scale of the whole scene) along which
      ``H`` is singular unless parameters are fixed; the damping keeps the solve defined there.
      Derivatives of gauge-invariant quantities (reprojections, relative poses, the cost) are
      unaffected; derivatives of gauge-dependent ones (absolute positions) are only meaningful
      with the gauge fixed (fix a camera and a scale). ``None``: 1e-8 in float64, 1e-4 in float32.
    - `linear_solver`: as for the forward solve; ``None`` picks `DenseSchur` where the forward
      solve's automatic choice would (pair lists, small, float64), else a tight `SchurPCG`.

    The theorem holds at a minimum: differentiate a converged solve. Stopped short of one (few
    iterations, an ill-posed problem), the exact Hessian can be indefinite; `DenseSchur`'s
    Cholesky then fails and the derivative is NaN, and PCG's is meaningless. Use
    ``hessian="gauss_newton"`` (always positive semi-definite) or `UnrolledAdjoint` for the
    derivative of a deliberately truncated solve.
    """

    hessian: str = eqx.field(static=True, default="exact")
    damping: Optional[float] = eqx.field(static=True, default=None)
    refinement_steps: int = eqx.field(static=True, default=2)
    linear_solver: Optional[AbstractReducedSolver] = eqx.field(static=True, default=None)

    def __check_init__(self):
        require_python_numbers(self, {"refinement_steps": int}, ("damping",))
        if self.hessian not in ("exact", "gauss_newton"):
            raise ValueError(f"hessian must be 'exact' or 'gauss_newton', got {self.hessian!r}.")


class UnrolledAdjoint(eqx.Module):
    """Differentiate through every LM iteration: the loop runs as a ``lax.scan`` of exactly
    ``max_iterations`` steps (steps after termination change nothing). Memory grows with the
    iterations; use it to check `ImplicitAdjoint`, or when the solve is stopped early on purpose
    and the derivative of that truncated solve is wanted. Needs `DenseSchur` (PCG's
    ``while_loop`` has no reverse-mode derivative)."""


def _stop_gradient(tree):
    arrays, static = eqx.partition(tree, eqx.is_inexact_array)
    return eqx.combine(jax.lax.stop_gradient(arrays), static)


def _ambient_fixed(problem: Problem, structure: Structure, masks: FixedMasks):
    """Fixed masks in stored coordinates (``None`` where nothing of a kind is fixed)."""
    cameras = None
    if masks.cameras is not None:
        cameras = problem.camera_manifold.ambient_mask(masks.cameras, structure.camera_dim)
    groups = {}
    if masks.groups is not None:
        layout = structure.groups
        stored = dict(zip(layout.names, layout.stored_dims))
        for name, mask in split_groups(layout, masks.groups).items():
            groups[name] = problem.group_manifolds[name].ambient_mask(mask, stored[name])
    return cameras, masks.points, groups


def _with_fixed_from(x: BAParams, params0: BAParams, fixed) -> BAParams:
    """``x`` with its fixed stored coordinates taken from ``params0``."""
    cameras_fixed, points_fixed, groups_fixed = fixed
    pick = lambda mask, a, b: b if mask is None else jnp.where(mask > 0, a, b)
    groups = {name: pick(groups_fixed.get(name), params0.groups[name], x.groups[name]) for name in x.groups}
    return BAParams(
        cameras=pick(cameras_fixed, params0.cameras, x.cameras),
        points=pick(points_fixed, params0.points, x.points),
        groups=groups,
    )


def tangent_gradient(problem: Problem, structure: Structure, x: BAParams, masks: FixedMasks):
    """``G(x)``: the gradient of the cost in tangent coordinates at ``x``, zero where fixed."""
    dtype = x.points.dtype
    zeros = (
        jnp.zeros((structure.num_cameras, structure.camera_tangent_dim), dtype),
        jnp.zeros((structure.num_points, 3), dtype),
        jnp.zeros((structure.groups.size,), dtype),
    )
    g_cam, g_pt, g_grp = jax.grad(lambda d: cost(problem, retract(problem, structure, x, *d)))(zeros)
    free = lambda g, mask: g if mask is None else g * (1 - mask)
    return free(g_cam, masks.cameras), free(g_pt, masks.points), free(g_grp, masks.groups)


def exact_hessian_blocks(problem: Problem, structure: Structure, x: BAParams,
                         masks: FixedMasks) -> Linearization:
    """The Hessian of the (robust, weighted) cost in tangent coordinates, as the blocks of a
    `Linearization` (gradients zero): one ``jax.hessian`` per observation, of size
    ``dc + 3 + K``."""
    layout = structure.groups
    dc, K = structure.camera_tangent_dim, sum(layout.dims)
    f = observation_function(problem, x, lambda r: r)
    plain = is_plain_least_squares(problem)

    def observation_cost(delta, camera, point, observation, rows, weight):
        delta_groups, start = {}, dc + 3
        for name, dim in zip(layout.names, layout.dims):
            delta_groups[name] = delta[start:start + dim]
            start += dim
        r = f(delta[:dc], delta[dc:dc + 3], delta_groups, camera, point, observation, rows)
        s = jnp.sum(r * r)
        if plain:
            return 0.5 * s
        return 0.5 * weight * problem.loss(s)[0]

    cameras, points, rows = gathered(problem, x)
    weights = jnp.ones(problem.num_observations, x.points.dtype) if problem.weights is None else problem.weights
    delta0 = jnp.zeros((dc + 3 + K,), x.points.dtype)
    H = jax.vmap(jax.hessian(observation_cost), in_axes=(None, 0, 0, 0, 0, 0))(
        delta0, cameras, points, problem.observations, rows, weights
    )
    free = [jnp.ones((problem.num_observations, dc), H.dtype) if masks.cameras is None
            else 1 - masks.cameras[problem.camera_index],
            jnp.ones((problem.num_observations, 3), H.dtype) if masks.points is None
            else 1 - masks.points[problem.point_index]]
    if K:
        index = group_flat_index(problem, layout)
        free.append(jnp.ones(index.shape, H.dtype) if masks.groups is None else 1 - masks.groups[index])
    free = jnp.concatenate(free, axis=1)
    H = H * free[:, :, None] * free[:, None, :]
    c, p = slice(0, dc), slice(dc, dc + 3)
    g = slice(dc + 3, dc + 3 + K)
    groups = dict(U_cg=H[:, c, g], U_gg=H[:, g, g], W_grp=H[:, g, p]) if K else {}
    # No gradient: the adjoint's right-hand sides go to schur_solve directly.
    return assemble(problem, structure, cost=jnp.zeros((), H.dtype), residuals=None, J_cam=None,
                    J_pt=None, J_grp=None, U=sum_per_camera(problem, H[:, c, c]),
                    V=sum_per_point(problem, H[:, p, p]), W=H[:, c, p], g_cam=None, g_pt=None, **groups)


def normal_matvec(problem: Problem, lin: Linearization, v, masks: FixedMasks):
    """``H v`` from the blocks of `lin`, with a unit diagonal on fixed coordinates."""
    v_cam, v_pt, v_grp = v
    ci, pi = problem.camera_index, problem.point_index
    per_cam = camera_point_matvec(lin, v_pt[pi])
    per_pt = camera_point_rmatvec(lin, v_cam[ci])
    out_grp = None
    if lin.W_grp is not None:
        v_grp_obs = v_grp[lin.group_index]
        per_cam = per_cam + blocks.matvec(lin.U_cg, v_grp_obs)
        per_pt = per_pt + blocks.rmatvec(lin.W_grp, v_grp_obs)
        out_grp = sum_per_group_unknown(
            lin,
            blocks.matvec(lin.U_gg, v_grp_obs) + blocks.rmatvec(lin.U_cg, v_cam[ci])
            + blocks.matvec(lin.W_grp, v_pt[pi]),
        )
        if masks.groups is not None:
            out_grp = out_grp + masks.groups * v_grp
    out_cam = blocks.matvec(lin.U, v_cam) + sum_per_camera(problem, per_cam)
    out_pt = blocks.matvec(lin.V, v_pt) + sum_per_point(problem, per_pt)
    if masks.cameras is not None:
        out_cam = out_cam + masks.cameras * v_cam
    if masks.points is not None:
        out_pt = out_pt + masks.points * v_pt
    return out_cam, out_pt, out_grp


def _solve_normal(problem, lin, masks, b, adjoint: ImplicitAdjoint, linear_solver, dtype):
    """``x = H⁻¹ b`` by damped Schur solves and iterative refinement against ``H``."""
    damping = adjoint.damping
    if damping is None:
        damping = 1e-8 if dtype == jnp.float64 else 1e-4
    clamp = lambda d: jnp.maximum(d, 1e-12)
    D_cam = clamp(jnp.diagonal(lin.U, axis1=1, axis2=2))
    D_pt = clamp(jnp.diagonal(lin.V, axis1=1, axis2=2))
    D_grp = None
    if lin.U_gg is not None:
        D_grp = clamp(sum_per_group_unknown(lin, jnp.diagonal(lin.U_gg, axis1=1, axis2=2)))

    def damped_inverse(rhs):
        # schur_solve solves (H + damping·D) δ = -g, so g = -rhs gives δ ≈ H⁻¹ rhs.
        gradient = jax.tree_util.tree_map(jnp.negative, rhs)
        step = schur_solve(problem, lin, gradient, D_cam, D_pt, damping, linear_solver, D_grp, masks)
        return step.delta_cameras, step.delta_points, step.delta_groups

    x = damped_inverse(b)
    for _ in range(adjoint.refinement_steps):
        residual = jax.tree_util.tree_map(jnp.subtract, b, normal_matvec(problem, lin, x, masks))
        x = jax.tree_util.tree_map(jnp.add, x, damped_inverse(residual))
    return x


def implicit_solution(problem: Problem, structure: Structure, params0: BAParams, x_star: BAParams,
                      adjoint: ImplicitAdjoint):
    """``x_star`` (already solved) with the implicit-function derivative attached, as a function
    of every floating-point array of `problem` and `params0`."""
    diff, rest = eqx.partition((problem, params0), eqx.is_inexact_array)
    arrays, static = eqx.partition(rest, eqx.is_array)

    @jax.custom_jvp
    def attach(x_star, diff, arrays):
        return x_star

    @attach.defjvp
    def attach_jvp(primals, tangents):
        x_star, diff, arrays = primals
        _, diff_dot, _ = tangents
        problem, params0 = eqx.combine(diff, arrays, static)
        dtype = x_star.points.dtype
        masks = fixed_masks(structure, problem.fixed, dtype)
        fixed = _ambient_fixed(problem, structure, masks)

        def G(diff):
            problem, params0 = eqx.combine(diff, arrays, static)
            return tangent_gradient(problem, structure, _with_fixed_from(x_star, params0, fixed), masks)

        _, G_dot = jax.jvp(G, (diff,), (diff_dot,))
        if adjoint.hessian == "exact":
            lin = exact_hessian_blocks(problem, structure, x_star, masks)
        else:
            lin = linearize(problem, x_star, structure, masks)
        linear_solver = structure.resolve_linear_solver(adjoint.linear_solver, dtype)
        if adjoint.linear_solver is None and isinstance(linear_solver, SchurPCG):
            # A derivative wants the solve itself, not an LM step's truncated one.
            linear_solver = SchurPCG(eta=1e-12, max_iterations=2000)
        G_dot = G_dot if structure.groups.size else G_dot[:2] + (None,)
        solve = lambda matvec, b: _solve_normal(problem, lin, masks, b, adjoint, linear_solver, dtype)
        x_dot = jax.lax.custom_linear_solve(
            lambda v: normal_matvec(problem, lin, v, masks), G_dot, solve, symmetric=True
        )
        delta_dot = jax.tree_util.tree_map(jnp.negative, x_dot)
        zeros = jax.tree_util.tree_map(jnp.zeros_like, delta_dot)
        _, moved = jax.jvp(lambda d: retract(problem, structure, x_star, *d), (zeros,), (delta_dot,))
        params0_dot = diff_dot[1]
        return x_star, _with_fixed_from(moved, params0_dot, fixed)

    return attach(_stop_gradient(x_star), diff, arrays)
