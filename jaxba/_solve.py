"""Levenberg-Marquardt as a jit-compiled ``lax.while_loop``, with Ceres' trust-region rules.

Each iteration solves the damped system ``(JᵀJ + D/radius) δ = -Jᵀr`` by Schur complement
(`_schur.py`), with Marquardt scaling ``D = clamp(diag(JᵀJ), min_diagonal, max_diagonal)``,
evaluates the cost at the trial point, and accepts the step when the ratio ``ρ`` of actual to
predicted decrease exceeds `min_relative_decrease`. On success the radius grows by
``1/max(1/3, 1 - (2ρ - 1)³)`` and the problem is linearised again; on failure the radius
shrinks by a factor that doubles with each consecutive failure, and the parameters stay put.
"""

import enum
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._blas import limit_blas_threads
from ._jacobian import Linearization, jacobian_matvec, linearize, sum_per_group_unknown
from ._implicit import ImplicitAdjoint, UnrolledAdjoint, _stop_gradient, implicit_solution
from ._linear_solvers import AbstractReducedSolver, DenseSchur
from ._problem import BAParams, Problem, _check_groups, cost, retract
from ._schur import damped_step
from ._structure import Structure, fixed_masks, structure_of


class Termination(enum.IntEnum):
    """Why the solve stopped (``Solution.termination`` holds the integer code)."""

    RUNNING = 0
    FUNCTION_TOLERANCE = 1
    GRADIENT_TOLERANCE = 2
    PARAMETER_TOLERANCE = 3
    MAX_ITERATIONS = 4
    MIN_RADIUS = 5
    NON_FINITE_INITIAL_COST = 6

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def converged(self) -> bool:
        return self in (
            Termination.FUNCTION_TOLERANCE,
            Termination.GRADIENT_TOLERANCE,
            Termination.PARAMETER_TOLERANCE,
        )


_MESSAGES = {
    Termination.RUNNING: "still running",
    Termination.FUNCTION_TOLERANCE: "converged: relative cost change below function_tolerance",
    Termination.GRADIENT_TOLERANCE: "converged: gradient max-norm below gradient_tolerance",
    Termination.PARAMETER_TOLERANCE: "converged: relative step size below parameter_tolerance",
    Termination.MAX_ITERATIONS: "stopped: maximum number of iterations reached",
    Termination.MIN_RADIUS: "stopped: trust-region radius fell below min_radius",
    Termination.NON_FINITE_INITIAL_COST: "failed: the initial cost is not finite",
}


class LevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt for bundle adjustment, with Ceres' defaults.

    **Arguments:** (all static: changing one recompiles)

    - `linear_solver`: `SchurPCG()` or `DenseSchur()`; ``None`` chooses by size: dense Cholesky
      when the problem has camera-pair lists and ``num_cameras × dc`` is at most
      ``DENSE_SCHUR_MAX_SIZE`` (5000), else PCG.
    - `max_iterations`: iterations, accepted and rejected together (Ceres counts both).
    - `function_tolerance`: stop when ``|Δcost| ≤ function_tolerance · cost`` on a step.
    - `gradient_tolerance`: stop when ``max|Jᵀr| ≤ gradient_tolerance``.
    - `parameter_tolerance`: stop when ``‖δ‖ ≤ parameter_tolerance · (‖x‖ + parameter_tolerance)``.
    - `initial_radius`, `max_radius`, `min_radius`: the trust region; damping is ``1/radius``.
    - `min_diagonal`, `max_diagonal`: the clamp of Marquardt's ``diag(JᵀJ)``.
    - `min_relative_decrease`: the smallest ``ρ`` that accepts a step.
    - `callback`: an optional host function called after every iteration with an
      `IterationInfo` (through `jax.debug.callback`); used by the command line for progress. If
      it has a method ``mark(tag)``, that is called with ``"start"`` at the start of each
      iteration and ``"linear_solve"`` once the damped step is solved, for timing.
    """

    linear_solver: Optional[AbstractReducedSolver] = eqx.field(static=True, default=None)
    max_iterations: int = eqx.field(static=True, default=50)
    function_tolerance: float = eqx.field(static=True, default=1e-6)
    gradient_tolerance: float = eqx.field(static=True, default=1e-10)
    parameter_tolerance: float = eqx.field(static=True, default=1e-8)
    initial_radius: float = eqx.field(static=True, default=1e4)
    max_radius: float = eqx.field(static=True, default=1e16)
    min_radius: float = eqx.field(static=True, default=1e-32)
    min_diagonal: float = eqx.field(static=True, default=1e-6)
    max_diagonal: float = eqx.field(static=True, default=1e32)
    min_relative_decrease: float = eqx.field(static=True, default=1e-3)
    callback: Optional[Callable] = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}.")
        if not 0 < self.initial_radius <= self.max_radius:
            raise ValueError(
                f"need 0 < initial_radius <= max_radius, got {self.initial_radius} and "
                f"{self.max_radius}."
            )


class History(eqx.Module):
    """Per-iteration records; entry 0 is the initial state, entry ``i`` iteration ``i``.
    Entries past ``Solution.iterations`` are unused (zero)."""

    cost: Float[Array, " n"]
    cost_change: Float[Array, " n"]
    gradient_max_norm: Float[Array, " n"]
    step_norm: Float[Array, " n"]
    relative_decrease: Float[Array, " n"]
    radius: Float[Array, " n"]
    accepted: Bool[Array, " n"]
    linear_iterations: Int[Array, " n"]


class Solution(eqx.Module):
    """The result of `solve`; `linear_solver` is the reduced-system solver it used."""

    params: BAParams
    termination: Int[Array, ""]
    iterations: Int[Array, ""]
    initial_cost: Float[Array, ""]
    final_cost: Float[Array, ""]
    history: History
    linear_solver: Optional[AbstractReducedSolver] = eqx.field(static=True, default=None)

    @property
    def value(self) -> BAParams:
        return self.params

    @property
    def termination_reason(self) -> Termination:
        """The `Termination` (host side: needs a concrete value)."""
        return Termination(int(self.termination))


class IterationInfo(eqx.Module):
    """What the callback receives after each iteration."""

    iteration: Int[Array, ""]
    cost: Float[Array, ""]
    cost_change: Float[Array, ""]
    gradient_max_norm: Float[Array, ""]
    step_norm: Float[Array, ""]
    relative_decrease: Float[Array, ""]
    radius: Float[Array, ""]
    accepted: Bool[Array, ""]
    linear_iterations: Int[Array, ""]
    termination: Int[Array, ""]


class _State(eqx.Module):
    params: BAParams
    lin: Linearization
    cost: Float[Array, ""]
    D_cam: Array
    D_pt: Array
    D_grp: Optional[Array]
    gradient_max_norm: Float[Array, ""]
    radius: Float[Array, ""]
    decrease_factor: Float[Array, ""]
    iteration: Int[Array, ""]
    termination: Int[Array, ""]
    history: History


def _gradient_max_norm(lin: Linearization):
    norm = jnp.maximum(jnp.max(jnp.abs(lin.g_cam)), jnp.max(jnp.abs(lin.g_pt)))
    if lin.g_grp is not None:
        norm = jnp.maximum(norm, jnp.max(jnp.abs(lin.g_grp)))
    return norm


def _marquardt_diagonal(lin: Linearization, solver: LevenbergMarquardt):
    D_cam = jnp.diagonal(lin.U, axis1=1, axis2=2)
    D_pt = jnp.diagonal(lin.V, axis1=1, axis2=2)
    clamp = lambda d: jnp.clip(d, solver.min_diagonal, solver.max_diagonal)
    D_grp = None
    if lin.U_gg is not None:
        D_grp = clamp(sum_per_group_unknown(lin, jnp.diagonal(lin.U_gg, axis1=1, axis2=2)))
    return clamp(D_cam), clamp(D_pt), D_grp


def _norm(params_like) -> Float[Array, ""]:
    leaves = jax.tree_util.tree_leaves(params_like)
    return jnp.sqrt(sum(jnp.sum(x * x) for x in leaves))


def _run(problem: Problem, structure: Structure, params: BAParams, solver: LevenbergMarquardt,
         unrolled: bool = False) -> Solution:
    dtype = params.points.dtype
    masks = fixed_masks(structure, problem.fixed, dtype)
    linear_solver = structure.resolve_linear_solver(solver.linear_solver)
    n_hist = solver.max_iterations + 1
    T = Termination
    linearize_at = lambda x: linearize(problem, x, structure, masks)

    lin = linearize_at(params)
    cost0 = lin.cost
    D_cam, D_pt, D_grp = _marquardt_diagonal(lin, solver)
    g0 = _gradient_max_norm(lin)
    zeros = jnp.zeros((n_hist,), dtype)
    history = History(
        cost=zeros.at[0].set(cost0),
        cost_change=zeros,
        gradient_max_norm=zeros.at[0].set(g0),
        step_norm=zeros,
        relative_decrease=zeros,
        radius=zeros.at[0].set(solver.initial_radius),
        accepted=jnp.zeros((n_hist,), bool),
        linear_iterations=jnp.zeros((n_hist,), jnp.int32),
    )
    termination = jnp.where(
        ~jnp.isfinite(cost0),
        T.NON_FINITE_INITIAL_COST,
        jnp.where(
            g0 <= solver.gradient_tolerance,
            T.GRADIENT_TOLERANCE,
            jnp.where(solver.max_iterations == 0, T.MAX_ITERATIONS, T.RUNNING),
        ),
    ).astype(jnp.int32)
    state = _State(
        params=params,
        lin=lin,
        cost=cost0,
        D_cam=D_cam,
        D_pt=D_pt,
        D_grp=D_grp,
        gradient_max_norm=g0,
        radius=jnp.asarray(solver.initial_radius, dtype),
        decrease_factor=jnp.asarray(2.0, dtype),
        iteration=jnp.asarray(0, jnp.int32),
        termination=termination,
        history=history,
    )

    def cond(state: _State):
        return state.termination == T.RUNNING

    mark = getattr(solver.callback, "mark", None)

    def body(state: _State) -> _State:
        lin = state.lin
        if mark is not None:
            jax.debug.callback(lambda _: mark("start"), state.cost, ordered=True)
        step = damped_step(
            problem, lin, state.D_cam, state.D_pt, 1.0 / state.radius, linear_solver,
            state.D_grp, masks,
        )
        dc, dp, dg = step.delta_cameras, step.delta_points, step.delta_groups
        step_norm = _norm((dc, dp, dg))
        if mark is not None:
            jax.debug.callback(lambda _: mark("linear_solve"), step_norm, ordered=True)
        # Predicted decrease of ½‖r + Jδ‖² from ½‖r‖².
        Jd = jacobian_matvec(problem, lin, dc, dp, dg)
        model_decrease = -jnp.sum(lin.residuals * Jd) - 0.5 * jnp.sum(Jd * Jd)
        step_valid = jnp.isfinite(step_norm) & jnp.isfinite(model_decrease) & (model_decrease > 0)

        x_norm = _norm(state.params)
        tiny_step = step_valid & (
            step_norm <= solver.parameter_tolerance * (x_norm + solver.parameter_tolerance)
        )

        trial = retract(problem, structure, state.params, dc, dp, dg, masks)
        trial_cost = cost(problem, trial)
        cost_change = state.cost - trial_cost
        relative_decrease = cost_change / jnp.where(step_valid, model_decrease, 1.0)
        accepted = (
            step_valid
            & ~tiny_step
            & jnp.isfinite(trial_cost)
            & (relative_decrease > solver.min_relative_decrease)
        )

        new_params = jax.tree_util.tree_map(
            lambda a, b: jnp.where(accepted, a, b), trial, state.params
        )
        new_lin = jax.lax.cond(
            accepted, lambda: linearize_at(trial), lambda: state.lin
        )
        new_cost = jnp.where(accepted, trial_cost, state.cost)
        new_D_cam, new_D_pt, new_D_grp = _marquardt_diagonal(new_lin, solver)
        new_g = _gradient_max_norm(new_lin)

        grown = state.radius / jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * relative_decrease - 1.0) ** 3)
        radius = jnp.where(
            accepted,
            jnp.minimum(grown, solver.max_radius),
            state.radius / state.decrease_factor,
        )
        decrease_factor = jnp.where(accepted, 2.0, 2.0 * state.decrease_factor)
        iteration = state.iteration + 1

        function_converged = accepted & (
            jnp.abs(cost_change) <= solver.function_tolerance * state.cost
        )
        termination = jnp.select(
            [
                tiny_step,
                function_converged,
                accepted & (new_g <= solver.gradient_tolerance),
                ~accepted & (radius < solver.min_radius),
                iteration >= solver.max_iterations,
            ],
            [
                T.PARAMETER_TOLERANCE,
                T.FUNCTION_TOLERANCE,
                T.GRADIENT_TOLERANCE,
                T.MIN_RADIUS,
                T.MAX_ITERATIONS,
            ],
            T.RUNNING,
        ).astype(jnp.int32)

        h = state.history
        history = History(
            cost=h.cost.at[iteration].set(new_cost),
            cost_change=h.cost_change.at[iteration].set(cost_change),
            gradient_max_norm=h.gradient_max_norm.at[iteration].set(new_g),
            step_norm=h.step_norm.at[iteration].set(step_norm),
            relative_decrease=h.relative_decrease.at[iteration].set(relative_decrease),
            radius=h.radius.at[iteration].set(radius),
            accepted=h.accepted.at[iteration].set(accepted),
            linear_iterations=h.linear_iterations.at[iteration].set(step.linear_iterations),
        )
        if solver.callback is not None:
            info = IterationInfo(
                iteration=iteration,
                cost=new_cost,
                cost_change=cost_change,
                gradient_max_norm=new_g,
                step_norm=step_norm,
                relative_decrease=relative_decrease,
                radius=radius,
                accepted=accepted,
                linear_iterations=step.linear_iterations,
                termination=termination,
            )
            jax.debug.callback(solver.callback, info, ordered=True)
        return _State(
            params=new_params,
            lin=new_lin,
            cost=new_cost,
            D_cam=new_D_cam,
            D_pt=new_D_pt,
            D_grp=new_D_grp,
            gradient_max_norm=new_g,
            radius=radius,
            decrease_factor=decrease_factor,
            iteration=iteration,
            termination=termination,
            history=history,
        )

    if unrolled:
        # A fixed-length scan so that reverse mode can differentiate through every iteration;
        # iterations after termination pass the state through unchanged.
        def scan_step(state, _):
            return jax.lax.cond(cond(state), body, lambda s: s, state), None

        final, _ = jax.lax.scan(scan_step, state, None, length=solver.max_iterations)
    else:
        final = jax.lax.while_loop(cond, body, state)
    return Solution(
        params=final.params,
        termination=final.termination,
        iterations=final.iteration,
        initial_cost=cost0,
        final_cost=final.cost,
        history=final.history,
        linear_solver=linear_solver,
    )


def solve(
    problem: Problem,
    params: BAParams,
    solver: Optional[LevenbergMarquardt] = None,
    adjoint: Optional[ImplicitAdjoint | UnrolledAdjoint] = None,
    *,
    blas_threads: Optional[int] = 1,
) -> Solution:
    """Refine `params` by Levenberg-Marquardt; jit-compiled, and usable inside `jax.jit`.

    **Arguments:**

    - `problem`: a `Problem` (from `Problem.build` or `jaxba.bal.load`).
    - `params`: the initial `BAParams`.
    - `solver`: a `LevenbergMarquardt`; its settings are static.
    - `adjoint`: how `jax.grad`/`jax.vjp`/`jax.jvp` differentiate the solution:
      `ImplicitAdjoint()` (default; implicit function theorem at the optimum, memory of one
      linearisation) or `UnrolledAdjoint()` (through every iteration of a ``lax.scan``).
      Derivatives flow to every floating-point array of `problem` (observations, weights, loss
      scales, array fields of the residual) and to the values of fixed parameters in `params`.
    - `blas_threads`: called with concrete arrays (not under `jax.jit`, `vmap` or `grad`), the
      solve runs with the BLAS behind jax's CPU LAPACK kernels limited to this many threads
      and returns once it has finished; the previous thread counts are restored afterwards.
      OpenBLAS's busy-waiting threads otherwise slow a `DenseSchur` solve up to 8x on shared
      cores. ``None`` leaves BLAS alone. Under a transformation this has no effect: wrap the
      call of your compiled function in `jaxba.limit_blas_threads` instead.

    **Returns:** a `Solution` with the refined `params`, the `termination` code (see
    `Termination`), the number of `iterations`, the initial and final cost ``0.5·Σ‖r‖²`` and the
    per-iteration `history`.
    """
    leaves = jax.tree_util.tree_leaves((problem, params))
    if blas_threads is None or any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return _solve(problem, params, solver, adjoint)
    with limit_blas_threads(blas_threads):
        # Blocking inside the limit: jax dispatches asynchronously, so the LAPACK calls would
        # otherwise run after the limit is lifted.
        return jax.block_until_ready(_solve(problem, params, solver, adjoint))


@eqx.filter_jit
def _solve(problem, params, solver, adjoint) -> Solution:
    if solver is None:
        solver = LevenbergMarquardt()
    if not isinstance(solver, LevenbergMarquardt):
        raise TypeError(f"solver must be a jaxba.LevenbergMarquardt, got {type(solver).__name__}.")
    _check_shapes(problem, params)
    _check_groups(problem, params)
    structure = structure_of(problem, params)
    if adjoint is None:
        adjoint = ImplicitAdjoint()
    if isinstance(adjoint, UnrolledAdjoint):
        if not isinstance(structure.resolve_linear_solver(solver.linear_solver), DenseSchur):
            raise ValueError(
                "UnrolledAdjoint needs linear_solver=DenseSchur() (and a problem built with "
                "camera_pairs=True): PCG's while_loop has no reverse-mode derivative."
            )
        return _run(problem, structure, params, solver, unrolled=True)
    if not isinstance(adjoint, ImplicitAdjoint):
        raise TypeError(
            f"adjoint must be jaxba.ImplicitAdjoint() or jaxba.UnrolledAdjoint(), got "
            f"{type(adjoint).__name__}."
        )
    solution = _run(_stop_gradient(problem), structure, _stop_gradient(params), solver)
    x = implicit_solution(problem, structure, params, solution.params, adjoint)
    # The value is the solver's; the derivative is that of the cost at the (differentiable)
    # solution, which by the envelope theorem is the derivative of the optimal cost.
    final = cost(problem, x)
    final_cost = solution.final_cost + (final - jax.lax.stop_gradient(final))
    return eqx.tree_at(lambda s: (s.params, s.final_cost), solution, (x, final_cost))


def _check_shapes(problem: Problem, params: BAParams):
    dtypes = {leaf.dtype for leaf in jax.tree_util.tree_leaves(problem.observations)
              if jnp.issubdtype(leaf.dtype, jnp.inexact)}
    if dtypes - {params.points.dtype}:
        raise ValueError(
            f"the observations are {sorted(map(str, dtypes))} but the parameters "
            f"{params.points.dtype}; use one floating-point dtype for both."
        )
    if params.cameras.ndim != 2 or params.cameras.shape[0] != problem.num_cameras:
        raise ValueError(
            f"params.cameras must have shape ({problem.num_cameras}, dc) for this problem, got "
            f"{params.cameras.shape}."
        )
    if params.points.shape != (problem.num_points, 3):
        raise ValueError(
            f"params.points must have shape ({problem.num_points}, 3) for this problem, got "
            f"{params.points.shape}."
        )
    if params.cameras.dtype != params.points.dtype:
        raise ValueError(
            f"cameras and points must share a dtype, got {params.cameras.dtype} and "
            f"{params.points.dtype}."
        )
