"""Derivatives of the solution: the implicit function theorem at the optimum, or an unrolled solve.

At a minimum ``x*`` of ``C(x, θ)`` the tangent-space gradient ``G(x*, θ) = 0``, so
``dx*/dθ = -H⁻¹ ∂G/∂θ`` with ``H`` the Hessian of ``C`` in tangent coordinates. `ImplicitAdjoint`
attaches that rule to the solution with a `jax.custom_jvp` (reverse mode follows by JAX's
transposition, the linear solve by `lax.custom_linear_solve`): the forward solve itself is never
differentiated, so memory is that of one linearisation, not of every iteration. ``H`` has the
block structure of ``JᵀJ`` (each observation touches one row of every reduced block and one point), so
the solve reuses the Schur machinery of the LM step.

``θ`` is every floating-point array of the problem and of the initial parameters:
observations, weights, loss scales, array fields of the residual, and the values of fixed
parameters (free initial values do not change the optimum, so their derivative is zero).
"""

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp

from ._jacobian import Incidence, NormalBlocks, gathered_rows, linearize, observation_function
from ._linear_solvers import AbstractReducedSolver, SchurPCG
from ._problem import BAParams, Problem, _cost as cost, is_plain_least_squares, retract
from ._schur import schur_solve
from ._static import require_python_numbers
from ._structure import FixedMasks, Structure, Tangent, block_manifolds, fixed_masks
from ._terms import exact_term_hessian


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
    derivative of a deliberately truncated solve. The derivative of `Solution.final_cost` needs
    no Hessian (``∂C/∂θ`` at the solution, `optimal_cost`) and is finite either way.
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
    """Fixed masks in stored coordinates, ``(per reduced block, points)`` (``None`` where
    nothing of a kind is fixed)."""
    reduced = tuple(
        None if mask is None else manifold.ambient_mask(mask, block.stored_dim)
        for manifold, block, mask in zip(block_manifolds(problem, structure), structure.blocks,
                                         masks.reduced)
    )
    return reduced, masks.points


def _with_fixed_from(structure: Structure, x: BAParams, params0: BAParams, fixed) -> BAParams:
    """``x`` with its fixed stored coordinates taken from ``params0``."""
    reduced_fixed, points_fixed = fixed
    pick = lambda mask, a, b: b if mask is None else jnp.where(mask > 0, a, b)
    groups = {block.name: pick(mask, params0.groups[block.name], x.groups[block.name])
              for block, mask in zip(structure.group_blocks, reduced_fixed[1:])}
    return BAParams(
        cameras=pick(reduced_fixed[0], params0.cameras, x.cameras),
        points=pick(points_fixed, params0.points, x.points),
        groups=groups,
    )


def _free(tangent: Tangent, masks: FixedMasks) -> Tangent:
    """`tangent` with its fixed coordinates zeroed."""
    free = lambda g, mask: g if mask is None else g * (1 - mask)
    return Tangent(tuple(free(g, m) for g, m in zip(tangent.reduced, masks.reduced)),
                   free(tangent.points, masks.points))


def tangent_gradient(problem: Problem, structure: Structure, x: BAParams, masks: FixedMasks) -> Tangent:
    """``G(x)``: the gradient of the cost in tangent coordinates at ``x``, zero where fixed."""
    zeros = Tangent.zeros(structure, x.points.dtype)
    return _free(jax.grad(lambda d: cost(problem, retract(problem, structure, x, d)))(zeros), masks)


def exact_hessian_blocks(problem: Problem, structure: Structure, x: BAParams,
                         masks: FixedMasks) -> NormalBlocks:
    """The Hessian of the (robust, weighted) cost in tangent coordinates as `NormalBlocks`: one
    ``jax.hessian`` per observation, over its rows of every reduced block and its point."""
    dims = tuple(block.dim for block in structure.blocks)
    starts = [sum(dims[:b]) for b in range(len(dims))]
    n_reduced = sum(dims)
    f = observation_function(problem, structure, lambda r: r)
    plain = is_plain_least_squares(problem)

    def observation_cost(delta, row_values, point, observation, weight):
        deltas = tuple(delta[start:start + dim] for start, dim in zip(starts, dims))
        r = f(deltas, delta[n_reduced:], row_values, point, observation)
        s = jnp.sum(r * r)
        if plain:
            return 0.5 * s
        return 0.5 * weight * problem.loss(s)[0]

    row_values, points = gathered_rows(problem, structure, x)
    n_obs = problem.num_observations
    weights = jnp.ones(n_obs, x.points.dtype) if problem.weights is None else problem.weights
    delta0 = jnp.zeros((n_reduced + 3,), x.points.dtype)
    H = jax.vmap(jax.hessian(observation_cost), in_axes=(None, 0, 0, 0, 0))(
        delta0, row_values, points, problem.observations, weights
    )
    incidence = Incidence.of(problem, structure)
    free = [jnp.ones((n_obs, dim), H.dtype) if mask is None else 1 - mask[index]
            for dim, mask, index in zip(dims, masks.reduced, incidence.reduced_index)]
    free.append(jnp.ones((n_obs, 3), H.dtype) if masks.points is None
                else 1 - masks.points[problem.point_index])
    free = jnp.concatenate(free, axis=1)
    H = H * free[:, :, None] * free[:, None, :]
    cameras = structure.blocks[0]
    terms = tuple(exact_term_hessian(term, block_manifolds(problem, structure)[0], cameras.dim, x.cameras,
                                     cameras.rows, masks.reduced[0]) for term in problem.terms)
    return NormalBlocks.exact(H, incidence, dims, terms)


def normal_matvec(normal: NormalBlocks, v: Tangent, masks: FixedMasks) -> Tangent:
    """``H v`` from the blocks of `normal`, with a unit diagonal on fixed coordinates."""
    out = normal.mv(v)
    plus = lambda o, x, mask: o if mask is None else o + mask * x
    return Tangent(tuple(plus(o, x, m) for o, x, m in zip(out.reduced, v.reduced, masks.reduced)),
                   plus(out.points, v.points, masks.points))


def _solve_normal(structure, camera_pairs, normal, masks, b, adjoint: ImplicitAdjoint,
                  linear_solver, dtype):
    """``x = H⁻¹ b`` by damped Schur solves and iterative refinement against ``H``."""
    damping = adjoint.damping
    if damping is None:
        damping = 1e-8 if dtype == jnp.float64 else 1e-4
    diagonal = jax.tree_util.tree_map(lambda d: jnp.maximum(d, 1e-12), normal.diagonal())

    def damped_inverse(rhs):
        # schur_solve solves (H + damping·D) δ = -g, so g = -rhs gives δ ≈ H⁻¹ rhs.
        gradient = jax.tree_util.tree_map(jnp.negative, rhs)
        return schur_solve(structure, camera_pairs, normal, gradient, diagonal, damping,
                           linear_solver, masks).delta

    def refine(_, x):
        residual = jax.tree_util.tree_map(jnp.subtract, b, normal_matvec(normal, x, masks))
        return jax.tree_util.tree_map(jnp.add, x, damped_inverse(residual))

    # From x = 0 (whose residual is b exactly), one damped solve and then the refinement
    # steps, as a loop: unrolled, the program held 1 + refinement_steps copies of the Schur
    # solve, and compiled that much longer.
    x = jax.tree_util.tree_map(jnp.zeros_like, b)
    return jax.lax.fori_loop(0, 1 + adjoint.refinement_steps, refine, x)


def _adjoint_system(problem: Problem, structure: Structure, x_star: BAParams, masks: FixedMasks,
                    adjoint: ImplicitAdjoint):
    """``H`` at the solution as `NormalBlocks` (`adjoint.hessian`'s) and the linear solver of the
    adjoint's systems."""
    if adjoint.hessian == "exact":
        normal = exact_hessian_blocks(problem, structure, x_star, masks)
    else:
        normal = linearize(problem, x_star, structure, masks).normal
    linear_solver = structure.resolve_linear_solver(adjoint.linear_solver, x_star.points.dtype)
    if adjoint.linear_solver is None and isinstance(linear_solver, SchurPCG):
        # A derivative wants the solve itself, not an LM step's truncated one.
        linear_solver = SchurPCG(eta=1e-12, max_iterations=2000)
    return normal, linear_solver


def attach_derivative(value, inputs, tangent_of):
    """`value`, with the derivative ``tangent_of(value, diff, diff_dot, rebuild)`` with respect
    to the floating-point arrays of the pytree `inputs`: `diff` are those arrays (a partition of
    `inputs`), `diff_dot` their tangents, and ``rebuild(diff)`` is `inputs` again.

    A `jax.custom_jvp` whose arguments are every array of `inputs` (the integer ones too: a
    custom_jvp rule must not close over tracers), so that nothing is computed for the
    derivative unless something is differentiated."""
    diff, rest = eqx.partition(inputs, eqx.is_inexact_array)
    arrays, static = eqx.partition(rest, eqx.is_array)

    @jax.custom_jvp
    def attach(value, diff, arrays):
        return value

    @attach.defjvp
    def attach_jvp(primals, tangents):
        value, diff, arrays = primals
        _, diff_dot, _ = tangents
        rebuild = lambda d: eqx.combine(d, arrays, static)
        return value, tangent_of(value, diff, diff_dot, rebuild)

    return attach(value, diff, arrays)


def implicit_solution(problem: Problem, structure: Structure, params0: BAParams, x_star: BAParams,
                      adjoint: ImplicitAdjoint):
    """``x_star`` (already solved) with the implicit-function derivative attached, as a function
    of every floating-point array of `problem` and `params0`."""

    def tangent_of(x_star, diff, diff_dot, rebuild):
        problem, params0 = rebuild(diff)
        dtype = x_star.points.dtype
        masks = fixed_masks(structure, problem.fixed, dtype)
        fixed = _ambient_fixed(problem, structure, masks)

        def G(diff):
            problem, params0 = rebuild(diff)
            return tangent_gradient(problem, structure, _with_fixed_from(structure, x_star, params0, fixed), masks)

        _, G_dot = jax.jvp(G, (diff,), (diff_dot,))
        # Reverse mode transposes custom_linear_solve, which needs its right-hand side linear
        # in the tangents throughout; a block of G that no differentiated input reaches (the
        # points' when only a camera prior's data is differentiated) comes out of jvp as a
        # constant zero. Adding zero times a sum of the tangents makes it linear.
        anchor = 0.0 * sum(jnp.sum(t) for t in jax.tree_util.tree_leaves(diff_dot))
        G_dot = jax.tree_util.tree_map(lambda g: g + anchor.astype(g.dtype), G_dot)
        normal, linear_solver = _adjoint_system(problem, structure, x_star, masks, adjoint)
        solve = lambda matvec, b: _solve_normal(structure, problem.camera_pairs, normal, masks, b,
                                                adjoint, linear_solver, dtype)
        x_dot = jax.lax.custom_linear_solve(
            lambda v: normal_matvec(normal, v, masks), G_dot, solve, symmetric=True
        )
        delta_dot = jax.tree_util.tree_map(jnp.negative, x_dot)
        zeros = jax.tree_util.tree_map(jnp.zeros_like, delta_dot)
        _, moved = jax.jvp(lambda d: retract(problem, structure, x_star, d), (zeros,), (delta_dot,))
        params0_dot = diff_dot[1]
        return _with_fixed_from(structure, moved, params0_dot, fixed)

    return attach_derivative(_stop_gradient(x_star), (problem, params0), tangent_of)


def optimal_cost(final_cost, problem: Problem, structure: Structure, params0: BAParams, x_star: BAParams):
    """`final_cost` (the solver's value) with the derivative of the cost at the solution
    `x_star` held where it is: ``∂C/∂θ`` with respect to every floating-point array of
    `problem` and to the values of the fixed coordinates in `params0`.

    At an optimum the cost's gradient vanishes on the free coordinates, so by the envelope
    theorem this is the derivative of the optimal cost, without the solve with the Hessian that
    the solution's derivative needs: it costs one gradient of the cost, and it is defined where
    that Hessian is not positive definite (a solve stopped short of an optimum, where the
    derivative through the solution was NaN)."""
    def tangent_of(value, diff, diff_dot, rebuild):
        def cost_at_solution(diff):
            problem, params0, x_star = rebuild(diff)
            fixed = _ambient_fixed(problem, structure, fixed_masks(structure, problem.fixed, x_star.points.dtype))
            return cost(problem, _with_fixed_from(structure, x_star, params0, fixed))

        return jax.jvp(cost_at_solution, (diff,), (diff_dot,))[1]

    # x_star is an input of the rule (which must not close over tracers), held by stop_gradient.
    return attach_derivative(final_cost, (problem, params0, _stop_gradient(x_star)), tangent_of)


def shard_cotangents(problem: Problem, structure: Structure, params0: BAParams, x_star: BAParams,
                     x_bar: BAParams, cost_bar, adjoint: ImplicitAdjoint, replicated, num_shards: int):
    """One shard's part of the reverse-mode derivative of a sharded solve (run under
    `jax.shard_map`; `problem` is the shard's, with its `axis_name`): the cotangents of the
    floating-point arrays of ``(problem, params0)`` for the cotangents `x_bar` of the solution
    `x_star` (the shard's points, the whole cameras and groups) and `cost_bar` of its final cost.

    The transpose of `implicit_solution`'s rule and of `optimal_cost`'s: the final cost's
    cotangent pulls back through ``∂C/∂θ`` at ``x*`` held where it is; ``λ = H⁻¹ δ̄`` for the
    tangent cotangent ``δ̄`` of the free coordinates, by the sharded Schur solve (its
    sums into cameras and groups completed across the shards), and ``-λ`` is pulled back
    through the gradient ``G``. ``G`` and ``C`` are sums over the shards of their observations'
    parts, so each shard pulls back through its own (the local problem without `axis_name`), the
    camera-only terms weighted ``1/num_shards``, and the cotangents of arrays that every shard
    holds whole (`replicated`: a pytree of bools in the shape of the floating-point arrays of
    ``(problem, params0)``) are summed across the shards. The cotangent of a fixed coordinate of
    the solution passes to its value in `params0` unchanged, once."""
    dtype = x_star.points.dtype
    axis_name = problem.axis_name
    masks = fixed_masks(structure, problem.fixed, dtype)
    fixed = _ambient_fixed(problem, structure, masks)
    zeros = Tangent.zeros(structure, dtype)
    diff, rest = eqx.partition((problem, params0), eqx.is_inexact_array)

    def gradient_and_cost(diff):
        shard_problem, shard_params0 = eqx.combine(diff, rest)
        x = _with_fixed_from(structure, x_star, shard_params0, fixed)
        observed = dataclasses.replace(shard_problem, axis_name=None, terms=())

        def local_cost(delta):
            y = retract(observed, structure, x, delta)
            terms = sum(term.cost(y.cameras) for term in shard_problem.terms)
            return cost(observed, y) + terms / num_shards

        return _free(jax.grad(local_cost)(zeros), masks), local_cost(zeros)

    _, pullback = jax.vjp(gradient_and_cost, diff)

    zero_params = jax.tree_util.tree_map(jnp.zeros_like, x_star)
    direct = _with_fixed_from(structure, zero_params, x_bar, fixed)  # x̄ on the fixed coordinates
    free_bar = _with_fixed_from(structure, x_bar, zero_params, fixed)
    _, retract_vjp = jax.vjp(lambda d: retract(problem, structure, x_star, d), zeros)
    (delta_bar,) = retract_vjp(free_bar)
    delta_bar = _free(delta_bar, masks)
    normal, linear_solver = _adjoint_system(problem, structure, x_star, masks, adjoint)
    lam = _solve_normal(structure, problem.camera_pairs, normal, masks, delta_bar, adjoint, linear_solver, dtype)

    (diff_bar,) = pullback((jax.tree_util.tree_map(jnp.negative, lam), jnp.asarray(cost_bar, dtype)))
    diff_bar = jax.tree_util.tree_map(
        lambda g, whole: jax.lax.psum(g, axis_name) if whole else g, diff_bar, replicated)
    problem_bar, params0_bar = diff_bar
    params0_bar = jax.tree_util.tree_map(jnp.add, params0_bar, direct)
    return problem_bar, params0_bar
