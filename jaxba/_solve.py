"""Levenberg-Marquardt as a jit-compiled ``lax.while_loop``, with Ceres' trust-region rules.

Each iteration solves the damped system ``(JᵀJ + D/radius) δ = -Jᵀr`` by Schur complement
(`_schur.py`), with Marquardt scaling ``D = clamp(diag(JᵀJ), min_diagonal, max_diagonal)``,
evaluates the cost at the trial point, and accepts the step when the ratio ``ρ`` of actual to
predicted decrease exceeds `min_relative_decrease`. On success the radius grows by
``1/max(1/3, 1 - (2ρ - 1)³)`` and the problem is linearised again; on failure the radius
shrinks by a factor that doubles with each consecutive failure, and the parameters stay put.
"""

import dataclasses
import time
from typing import Callable, ClassVar, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback
from jax.sharding import PartitionSpec
from jaxtyping import Array, Bool, Float, Int

from ._batch import GrowingCapacity, capacity_of, is_concrete, pad, unpad
from ._blas import limit_blas_threads
from ._executables import cached as cached_executable
from ._jacobian import Linearization, linearize, zero_linearization
from ._implicit import (ImplicitAdjoint, UnrolledAdjoint, _stop_gradient, implicit_solution,
                        optimal_cost, shard_cotangents)
from ._linear_solvers import AbstractReducedSolver, DenseSchur, SparseSchur
from ._memory import TRIM_AFTER_OBSERVATIONS, return_freed_host_memory
from ._problem import (BAParams, Problem, _check_groups, _cost, across_shards, check, max_across_shards,
                       retract)
from ._schur import schur_solve
from ._shard import AXIS_NAME as SHARD_AXIS, ShardedProblem
from ._static import require_python_numbers
from ._structure import FixedMasks, Structure, Tangent, block_values, fixed_masks, structure_of


# LevenbergMarquardt.low_memory: on by default from this many observations (per device); and
# its observations per chunk of an evaluation of the residuals or the Jacobian. A chunk's
# temporaries are about 130 MB for a BAL camera in float64. Smaller chunks ran slower: a
# 1M-observation PCG solve took 3 % longer than without low_memory in chunks of 2**18, 9-18 %
# in chunks of 2**16 and 23 % in chunks of 2**14 (same process, 2 cores).
LOW_MEMORY_OBSERVATIONS = 1 << 21
LINEARIZE_CHUNK = 1 << 18


class RESULTS(eqx.Enumeration):
    """Why a solve stopped: ``Solution.result``, an `eqx.Enumeration` item that works under
    `jax.jit` and `jax.vmap` (compare it with ``==``: ``sol.result == jaxba.RESULTS.max_iterations``;
    ``jaxba.RESULTS[sol.result]`` is its message, per problem of a batch)."""

    running = "still running"
    function_tolerance = "converged: relative cost change below function_tolerance"
    gradient_tolerance = "converged: gradient max-norm below gradient_tolerance"
    parameter_tolerance = "converged: relative step size below parameter_tolerance"
    max_iterations = "stopped: maximum number of iterations reached"
    min_radius = "stopped: trust-region radius fell below min_radius"
    time_limit = "stopped: time_limit seconds of solving elapsed"
    non_finite_initial_cost = (
        "failed: the initial cost is not finite (a residual, a parameter or an observation is "
        "NaN or infinite at the start)"
    )


# In the order RESULTS declares them, so that a name can be found for an item on the host.
RESULT_NAMES = ("running", "function_tolerance", "gradient_tolerance", "parameter_tolerance",
                "max_iterations", "min_radius", "time_limit", "non_finite_initial_cost")
_CONVERGED = ("function_tolerance", "gradient_tolerance", "parameter_tolerance")
_FAILED = ("non_finite_initial_cost",)


def result_name(result) -> str:
    """The name of a (concrete, unbatched) `RESULTS` item, e.g. ``"max_iterations"``."""
    for name in RESULT_NAMES:
        if bool(result == getattr(RESULTS, name)):
            return name
    raise ValueError(f"not a jaxba.RESULTS item: {result!r}")


def _any_of(result, names) -> Bool[Array, "..."]:
    out = jnp.zeros(jnp.shape(result._value), bool)
    for name in names:
        out = out | (result == getattr(RESULTS, name))
    return out


class Monitor:
    """Base class of monitors: host objects that `LevenbergMarquardt(callback=...)` calls
    during a solve (through `jax.debug.callback`, in order).

    ``__call__(info)`` receives the `IterationInfo` after every iteration. Subclasses may also
    override `iteration_started` and `linear_solve_finished`, which are called at those two
    points of every iteration, for timing the phases (the command line does). A monitor whose
    `hears_start` is true also receives the start (iteration 0: the initial cost and gradient,
    no step), as Ceres prints it first. A plain function ``callback(info)`` is also accepted,
    and gets only the per-iteration calls.
    """

    hears_start: ClassVar[bool] = False

    def iteration_started(self) -> None:
        pass

    def linear_solve_finished(self) -> None:
        pass

    def __call__(self, info: "IterationInfo") -> None:
        pass


class LevenbergMarquardt(eqx.Module):
    """Levenberg-Marquardt for bundle adjustment, with Ceres' defaults.

    **Arguments:** (all static: changing one recompiles)

    - `linear_solver`: an `AbstractReducedSolver` (`SchurPCG()`, `DenseSchur()`); ``None``
      takes the structure's automatic choice (`Structure.automatic_linear_solver`): dense
      Cholesky when the problem has camera-pair lists, at most ``DENSE_SCHUR_MAX_SIZE`` (5000)
      reduced unknowns and float64 parameters, else PCG (always PCG in float32).
    - `max_iterations`: iterations, accepted and rejected together (Ceres counts both).
    - `function_tolerance`: stop when a trial step, accepted or not, changes the cost by
      ``|Δcost| ≤ function_tolerance · cost`` (Ceres' test).
    - `gradient_tolerance`: stop when ``max|Jᵀr| ≤ gradient_tolerance``.
    - `parameter_tolerance`: stop when ``‖δ‖ ≤ parameter_tolerance · (‖x‖ + parameter_tolerance)``,
      with ``‖x‖`` over the free parameters only (fixed ones do not move).
    - `initial_radius`, `max_radius`, `min_radius`: the trust region; damping is ``1/radius``.
    - `min_diagonal`, `max_diagonal`: the clamp of Marquardt's ``diag(JᵀJ)``.
    - `min_relative_decrease`: the smallest ``ρ`` that accepts a step.
    - `time_limit`: stop, with ``RESULTS.time_limit``, once this many seconds of wall time have
      passed since the solve started running (compilation not counted; Ceres'
      ``max_solver_time_in_seconds``). Checked after the start's linearisation and after every
      iteration, so an iteration under way is finished. ``None`` (default): no limit. The clock
      is read through a host callback (`jax.experimental.io_callback`), which JAX's persistent
      compilation cache does not keep: a solver with a time limit compiles in every process.
    - `callback`: an optional `Monitor`, or a host function called with the `IterationInfo`
      of every iteration (through `jax.debug.callback`); used by the command line for progress.
    - `low_memory`: hold one linearisation instead of two, and bound the temporaries of
      evaluating it. The residuals and Jacobian are evaluated ``LINEARIZE_CHUNK`` (262,144)
      observations at a time, and a trial point's cost is evaluated on its own, its Jacobian
      only once the step is accepted. The iterates are the same to rounding; each iteration
      evaluates the residuals once more, and the program is larger (compiles longer).
      ``None`` (default): on from ``LOW_MEMORY_OBSERVATIONS`` (2**21) observations per
      device. See docs/scaling.md (memory) for what it saves and costs.

    The loop is `init`, then `step` until `terminate`, then `postprocess`; the same three serve
    the ``while_loop`` of a solve and the ``scan`` of `UnrolledAdjoint`.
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
    time_limit: Optional[float] = eqx.field(static=True, default=None)
    callback: Optional[Callable] = eqx.field(static=True, default=None)
    low_memory: Optional[bool] = eqx.field(static=True, default=None)

    def __check_init__(self):
        # Static settings must be plain Python numbers: a traced or array value would enter
        # JAX's compilation caches as a static argument and break every later solve of the
        # process ("static arguments should be comparable using __eq__").
        require_python_numbers(self, {"max_iterations": int}, (
            "function_tolerance", "gradient_tolerance", "parameter_tolerance", "initial_radius",
            "max_radius", "min_radius", "min_diagonal", "max_diagonal", "min_relative_decrease",
            "time_limit"))
        if self.low_memory is not None and not isinstance(self.low_memory, bool):
            raise TypeError(f"LevenbergMarquardt.low_memory must be None, True or False (it is static), "
                            f"got {type(self.low_memory).__name__} {self.low_memory!r}.")
        if self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}.")
        for name in ("function_tolerance", "gradient_tolerance", "parameter_tolerance"):
            # NaN compares false, so a NaN tolerance would never stop anything.
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 (0 turns the test off), got {getattr(self, name)}.")
        if self.time_limit is not None:
            if not self.time_limit >= 0:
                raise ValueError(f"time_limit must be None or >= 0 seconds, got {self.time_limit}.")
        if not 0 < self.initial_radius <= self.max_radius:
            raise ValueError(
                f"need 0 < initial_radius <= max_radius, got {self.initial_radius} and "
                f"{self.max_radius}."
            )
        if not np.isfinite(self.initial_radius):
            # Its inverse damps the first pass's step from the zero linearization (computed
            # under vmap, then selected away); with no damping that system is singular.
            raise ValueError(f"initial_radius must be finite, got {self.initial_radius}.")

    def init(self, ctx: "_Context", params: BAParams) -> "_State":
        """The state before the first pass of the loop: `params` not yet linearised. The first
        `step` linearises them and sets the initial result (non-finite cost, already converged,
        no iterations allowed, or running). The loop thus holds the one linearisation site of
        the program: with a second one here, XLA compiled the residual's Jacobian twice."""
        dtype = params.points.dtype
        lin = zero_linearization(ctx.problem, ctx.structure, dtype)
        zero = jnp.zeros((), dtype)
        first = IterationInfo(
            iteration=jnp.asarray(0, jnp.int32), cost=zero, cost_change=zero,
            gradient_max_norm=zero, step_norm=zero, relative_decrease=zero,
            radius=jnp.asarray(self.initial_radius, dtype), accepted=jnp.asarray(False),
            linear_iterations=jnp.asarray(0, jnp.int32), result=RESULTS.running,
        )
        # Entry 0 is the start; entries past the last iteration stay zero (running).
        history = jax.tree_util.tree_map(
            lambda x: jnp.zeros((self.max_iterations + 1,) + jnp.shape(x), jnp.asarray(x).dtype), first)
        return _State(
            # Ones, so that a step from the zero linearization (computed under vmap, then
            # selected away) solves a positive definite system: zero, not NaN.
            params=params, lin=lin, cost=zero,
            diagonal=jax.tree_util.tree_map(jnp.ones_like, Tangent.zeros(ctx.structure, dtype)),
            gradient_max_norm=zero, radius=first.radius, decrease_factor=jnp.asarray(2.0, dtype),
            iteration=first.iteration, result=RESULTS.running, history=history,
            linearized=jnp.asarray(False),
            start_time=(_clock(first.iteration) if self.time_limit is not None
                        else jnp.zeros((), _clock_dtype())),
        )

    def terminate(self, state: "_State") -> Bool[Array, ""]:
        return state.linearized & (state.result != RESULTS.running)

    def _try_step(self, ctx: "_Context", state: "_State"):
        """Solve the damped step at `state`: the trial point, the step's norm, the decrease the
        linear model predicts and the linear solver's iterations."""
        lin = state.lin
        monitor = self.callback if isinstance(self.callback, Monitor) else None
        if monitor is not None:
            jax.debug.callback(lambda _: monitor.iteration_started(), state.cost, ordered=True)
        step = schur_solve(ctx.structure, ctx.problem.camera_pairs, lin.normal, lin.gradient,
                           state.diagonal, 1.0 / state.radius, ctx.linear_solver, ctx.masks)
        step_norm = _norm(step.delta, ctx.problem.axis_name)
        if monitor is not None:
            jax.debug.callback(lambda _: monitor.linear_solve_finished(), step_norm, ordered=True)
        model_decrease = lin.model_decrease(step.delta)
        trial = retract(ctx.problem, ctx.structure, state.params, step.delta, ctx.masks)
        return trial, step_norm, model_decrease, step.linear_iterations

    def step(self, ctx: "_Context", state: "_State") -> "_State":
        """One pass of the loop. The first linearises the start and records it as entry 0 of
        the history; every later one is an iteration: solve the damped step, try it, accept or
        reject it (linearising again on acceptance), update the radius, record the iteration
        and decide whether to stop."""
        first = ~state.linearized
        dtype = state.cost.dtype

        def no_step():
            zero = jnp.zeros((), dtype)
            return state.params, zero, zero, jnp.asarray(0, jnp.int32)

        trial, step_norm, model_decrease, linear_iterations = jax.lax.cond(
            first, no_step, lambda: self._try_step(ctx, state))
        # By default the trial point is linearised whether or not it is accepted, and its cost
        # taken from that linearisation. An accepted step (most of them) then evaluates its residuals once
        # instead of twice (a cost, then a linearisation of the same point), and the program
        # holds one residual evaluation instead of two: XLA:CPU compiles every kernel for
        # 15-20 ms, and the second evaluation was about 20 of the solver's 150 kernels.
        if ctx.low_memory:
            # Its cost alone: the trial's Jacobian is evaluated below, once it is accepted and
            # the current one is no longer needed, so that the loop holds one of them.
            trial_cost = _cost(ctx.problem, trial, LINEARIZE_CHUNK)
        else:
            trial_lin = ctx.linearize(trial)
            trial_cost = trial_lin.cost
        step_valid = jnp.isfinite(step_norm) & jnp.isfinite(model_decrease) & (model_decrease > 0)
        x_norm = _free_norm(ctx, state.params)
        tiny_step = ~first & step_valid & (
            step_norm <= self.parameter_tolerance * (x_norm + self.parameter_tolerance)
        )
        cost_change = jnp.where(first, 0.0, state.cost - trial_cost)
        relative_decrease = jnp.where(first, 0.0, cost_change / jnp.where(step_valid, model_decrease, 1.0))
        accepted = (
            ~first
            & step_valid
            & ~tiny_step
            & jnp.isfinite(trial_cost)
            & (relative_decrease > self.min_relative_decrease)
        )

        moved = first | accepted
        new_params = jax.tree_util.tree_map(lambda a, b: jnp.where(accepted, a, b), trial, state.params)
        if ctx.low_memory:
            new_lin = jax.lax.cond(moved, lambda: ctx.linearize(new_params), lambda: state.lin)
        else:
            new_lin = jax.lax.cond(moved, lambda: trial_lin, lambda: state.lin)
        new_cost = jnp.where(moved, trial_cost, state.cost)
        new_g = _gradient_max_norm(new_lin)

        grown = state.radius / jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * relative_decrease - 1.0) ** 3)
        radius = jnp.where(
            first, state.radius,
            jnp.where(accepted, jnp.minimum(grown, self.max_radius), state.radius / state.decrease_factor),
        )
        decrease_factor = jnp.where(moved, 2.0, 2.0 * state.decrease_factor)
        iteration = state.iteration + jnp.where(first, 0, 1).astype(state.iteration.dtype)

        # Tested on every finite trial, accepted or not, as Ceres does: near the minimum a
        # float32 cost is only resolved to about 1e-6 of itself, so steps there fail the ratio
        # test at random, and waiting for an accepted one cost problem-16 four or five iterations.
        function_converged = (~first & step_valid & jnp.isfinite(trial_cost)
                              & (jnp.abs(cost_change) <= self.function_tolerance * state.cost))
        if self.time_limit is not None:
            # The clock is read after this pass's work: its argument depends on the new cost.
            elapsed = _clock(iteration, new_cost) - state.start_time
            out_of_time = elapsed >= self.time_limit
        else:
            out_of_time = jnp.asarray(False)
        # The first condition that holds wins, in this order.
        stops = [
            (first & ~jnp.isfinite(new_cost), RESULTS.non_finite_initial_cost),
            (tiny_step, RESULTS.parameter_tolerance),
            (function_converged, RESULTS.function_tolerance),
            (moved & (new_g <= self.gradient_tolerance), RESULTS.gradient_tolerance),
            (~moved & (radius < self.min_radius), RESULTS.min_radius),
            (iteration >= self.max_iterations, RESULTS.max_iterations),
            (out_of_time, RESULTS.time_limit),
        ]
        result = RESULTS.running
        for condition, reason in reversed(stops):
            result = RESULTS.where(condition, reason, result)

        info = IterationInfo(
            iteration=iteration, cost=new_cost, cost_change=cost_change, gradient_max_norm=new_g,
            step_norm=step_norm, relative_decrease=relative_decrease, radius=radius,
            accepted=accepted, linear_iterations=linear_iterations, result=result,
        )
        history = jax.tree_util.tree_map(lambda h, x: h.at[iteration].set(x), state.history, info)
        if self.callback is not None:
            # The first pass is the start, not an iteration: callbacks hear iterations only,
            # unless a monitor asks for the start too. Under vmap the loop body also runs for
            # problems that have already stopped (until all have); those are not reported.
            callback = self.callback
            report = ((~first | (isinstance(callback, Monitor) and callback.hears_start))
                      & (state.result == RESULTS.running))
            jax.debug.callback(lambda info, report: callback(info) if np.all(report) else None,
                               info, report, ordered=True)
        return _State(
            params=new_params, lin=new_lin, cost=new_cost, diagonal=_marquardt_diagonal(new_lin, self),
            gradient_max_norm=new_g, radius=radius, decrease_factor=decrease_factor,
            iteration=iteration, result=result, history=history, linearized=jnp.asarray(True),
            start_time=state.start_time,
        )

    def postprocess(self, ctx: "_Context", initial: "_State", final: "_State") -> "Solution":
        return Solution(
            value=final.params,
            result=final.result,
            initial_cost=final.history.cost[0],
            final_cost=final.cost,
            stats=Stats(iterations=final.iteration, history=final.history,
                        linear_solver=ctx.linear_solver),
        )


class IterationInfo(eqx.Module):
    """One iteration's record: what a callback receives after each iteration, and, stacked
    along a leading axis, the history of a solve (``Solution.stats.history``; entry 0 is the
    start, entry ``i`` iteration ``i``, entries past the last iteration are zero)."""

    iteration: Int[Array, ""]
    cost: Float[Array, ""]
    cost_change: Float[Array, ""]
    gradient_max_norm: Float[Array, ""]
    step_norm: Float[Array, ""]
    relative_decrease: Float[Array, ""]
    radius: Float[Array, ""]
    accepted: Bool[Array, ""]
    linear_iterations: Int[Array, ""]
    result: RESULTS


class Stats(eqx.Module):
    """Statistics of a solve: the number of `iterations` (accepted and rejected), the
    per-iteration `history` (an `IterationInfo` of stacked arrays) and the `linear_solver` that
    solved the reduced systems."""

    iterations: Int[Array, ""]
    history: IterationInfo
    linear_solver: Optional[AbstractReducedSolver] = eqx.field(static=True, default=None)

    @property
    def accepted_iterations(self) -> Int[Array, ""]:
        return jnp.sum(self.history.accepted[..., 1:], axis=-1)

    @property
    def linear_iterations(self) -> Int[Array, ""]:
        """Linear-solver iterations over the whole solve (PCG steps; 1 per dense solve)."""
        return jnp.sum(self.history.linear_iterations[..., 1:], axis=-1)


class Solution(eqx.Module):
    """The result of `solve`, shaped like optimistix's: the refined parameters `value`, the
    `result` (a `RESULTS` item), the initial and final cost ``½·Σ w·ρ(‖r‖²)`` and the `stats`.
    Every field works under `jax.jit` and `jax.vmap`."""

    value: BAParams
    result: RESULTS
    initial_cost: Float[Array, ""]
    final_cost: Float[Array, ""]
    stats: Stats

    @property
    def params(self) -> BAParams:
        """The refined parameters (the same as `value`)."""
        return self.value

    @property
    def iterations(self) -> Int[Array, ""]:
        return self.stats.iterations

    @property
    def history(self) -> IterationInfo:
        return self.stats.history

    @property
    def linear_solver(self) -> Optional[AbstractReducedSolver]:
        return self.stats.linear_solver

    @property
    def converged(self) -> Bool[Array, "..."]:
        """Whether a tolerance stopped the solve (per problem of a batch)."""
        return _any_of(self.result, _CONVERGED)

    @property
    def failed(self) -> Bool[Array, "..."]:
        return _any_of(self.result, _FAILED)

    @property
    def message(self) -> str:
        """The result's message (host side; one per problem of a batch)."""
        return RESULTS[self.result]

    @property
    def result_name(self) -> str:
        """The result's name, e.g. ``"function_tolerance"`` (host side, one problem)."""
        return result_name(self.result)


class _State(eqx.Module):
    params: BAParams
    lin: Linearization
    cost: Float[Array, ""]
    diagonal: Tangent  # Marquardt's clamped diag(JᵀJ)
    gradient_max_norm: Float[Array, ""]
    radius: Float[Array, ""]
    decrease_factor: Float[Array, ""]
    iteration: Int[Array, ""]
    result: RESULTS
    history: IterationInfo
    linearized: Bool[Array, ""]  # False until the first pass has linearised the start
    start_time: Float[Array, ""]  # host clock at the start (zero without a time limit)


class _Context(eqx.Module):
    """What every iteration of one solve reads and never changes: the problem, its structure,
    the fixed masks and the resolved linear solver."""

    problem: Problem
    structure: Structure
    masks: FixedMasks
    linear_solver: AbstractReducedSolver = eqx.field(static=True)
    low_memory: bool = eqx.field(static=True, default=False)  # LevenbergMarquardt.low_memory, resolved

    def linearize(self, params: BAParams) -> Linearization:
        return linearize(self.problem, params, self.structure, self.masks,
                         LINEARIZE_CHUNK if self.low_memory else None)


_CLOCK_EPOCH = time.perf_counter()


def _clock_dtype():
    return jnp.result_type(float)  # float64 with x64 enabled, else float32


def _clock(*after) -> Float[Array, ""]:
    """The host's monotonic clock in seconds since jaxba was imported (small numbers, so that
    float32 resolves milliseconds for days), read when the arrays `after` are computed:
    an `io_callback`, so XLA neither drops nor merges two reads. Its arguments carry no
    tangent into it (stop_gradient), so solves with a time limit can still be differentiated."""
    dtype = _clock_dtype()
    after = [jax.lax.stop_gradient(a) for a in after]
    return io_callback(lambda *_: np.asarray(time.perf_counter() - _CLOCK_EPOCH, dtype),
                       jax.ShapeDtypeStruct((), dtype), *after)


def _gradient_max_norm(lin: Linearization):
    # Empty leaves (the points of a pose graph) have no maximum.
    gradient = lin.gradient
    norm = jnp.max(jnp.stack([jnp.max(jnp.abs(g)) for g in gradient.reduced if g.size]
                             + [jnp.zeros((), gradient.points.dtype)]))
    if gradient.points.size:
        points = jnp.max(jnp.abs(gradient.points))
        norm = jnp.maximum(norm, max_across_shards(points, lin.jacobian.incidence.axis_name))
    return norm


def _marquardt_diagonal(lin: Linearization, solver: LevenbergMarquardt) -> Tangent:
    clamp = lambda d: jnp.clip(d, solver.min_diagonal, solver.max_diagonal)
    return jax.tree_util.tree_map(clamp, lin.normal.diagonal())


def _norm(delta: Tangent, axis_name: Optional[str]) -> Float[Array, ""]:
    """``‖δ‖``, the points' part summed across the shards of a sharded solve."""
    squares = sum(jnp.sum(x * x) for x in delta.reduced) + across_shards(jnp.sum(delta.points ** 2), axis_name)
    return jnp.sqrt(squares)


def _free_norm(ctx: "_Context", params: BAParams) -> Float[Array, ""]:
    """``‖x‖`` over the free parameters only, the scale of the parameter tolerance.

    Fixed values do not move, so they say nothing about how small a step is. Counted, they let
    a size-class solve (whose padded rows are fixed copies of a real row) stop an iteration
    before the plain one (tests/test_batch.py), and a large fixed map would loosen the test of
    a motion-only solve the same way. A row stored in more numbers than its tangent (a
    quaternion) counts whole when any of its coordinates is free."""
    def free_squares(values, fixed):
        squares = values * values
        if fixed is not None:
            free = 1.0 - fixed
            if free.shape[1] != values.shape[1]:
                free = jnp.max(free, axis=1, keepdims=True)
            squares = squares * free
        return jnp.sum(squares)

    total = sum((free_squares(values, fixed) for values, fixed
                 in zip(block_values(params, ctx.structure), ctx.masks.reduced)), jnp.zeros((), params.points.dtype))
    total = total + across_shards(free_squares(params.points, ctx.masks.points), ctx.problem.axis_name)
    return jnp.sqrt(total)


def uses_low_memory(solver: LevenbergMarquardt, problem: Problem) -> bool:
    """`solver.low_memory`, or where it is ``None`` whether `problem` (in a sharded solve, one
    shard) has ``LOW_MEMORY_OBSERVATIONS`` observations or more."""
    if solver.low_memory is not None:
        return solver.low_memory
    return problem.num_observations >= LOW_MEMORY_OBSERVATIONS


def _run(problem: Problem, structure: Structure, params: BAParams, solver: LevenbergMarquardt,
         unrolled: bool = False) -> "Solution":
    ctx = _Context(problem, structure, fixed_masks(structure, problem.fixed, params.points.dtype),
                   structure.resolve_linear_solver(solver.linear_solver, params.points.dtype),
                   uses_low_memory(solver, problem))
    initial = solver.init(ctx, params)
    running = lambda state: ~solver.terminate(state)
    step = lambda state: solver.step(ctx, state)
    if unrolled:
        # A fixed-length scan so that reverse mode can differentiate through every iteration
        # (one pass more than iterations: the first linearises the start); passes after
        # termination leave the state unchanged.
        def scan_step(state, _):
            return jax.lax.cond(running(state), step, lambda s: s, state), None

        final, _ = jax.lax.scan(scan_step, initial, None, length=solver.max_iterations + 1)
    else:
        final = jax.lax.while_loop(running, step, initial)
    return solver.postprocess(ctx, initial, final)


def solve(
    problem: Problem,
    params: BAParams,
    solver: Optional[LevenbergMarquardt] = None,
    adjoint: Optional[ImplicitAdjoint | UnrolledAdjoint] = None,
    *,
    throw: bool = True,
    blas_threads: Optional[int] = 1,
    capacity: Optional[str | dict | GrowingCapacity] = None,
) -> Solution:
    """Refine `params` by Levenberg-Marquardt; jit-compiled, and usable inside `jax.jit`.

    **Arguments:**

    - `problem`: a `Problem` (from `Problem.build` or `jaxba.bal.load`), or a `ShardedProblem`
      (`jaxba.shard`), solved over the devices of its mesh with the same `params` and result
      (see docs/scaling.md; reverse mode differentiates it with `ImplicitAdjoint`).
    - `params`: the initial `BAParams`.
    - `solver`: a `LevenbergMarquardt`; its settings are static.
    - `adjoint`: how `jax.grad`/`jax.vjp`/`jax.jvp` differentiate the solution:
      `ImplicitAdjoint()` (default; implicit function theorem at the optimum, memory of one
      linearisation) or `UnrolledAdjoint()` (through every iteration of a ``lax.scan``).
      Derivatives flow to every floating-point array of `problem` (observations, weights, loss
      scales, array fields of the residual) and to the values of fixed parameters in `params`.
    - `throw`: raise when the solve fails (`Solution.failed`: the initial cost is not
      finite) or the problem's indices are out of range. Called with concrete arrays this is a
      `ValueError` naming the first offending observation or parameter; under `jax.jit` a
      runtime error through `eqx.error_if`. ``False`` (for batches, where one problem should
      not stop the others) returns the `Solution` with its `result` instead.
    - `blas_threads`: called with concrete arrays (not under `jax.jit`, `vmap` or `grad`), the
      solve runs with the BLAS behind jax's CPU LAPACK kernels limited to this many threads
      and returns once it has finished; the previous thread counts are restored afterwards.
      OpenBLAS's busy-waiting threads otherwise slow a `DenseSchur` solve up to 8x on shared
      cores. ``None`` leaves BLAS alone. Under a transformation this has no effect: wrap the
      call of your compiled function in `jaxba.limit_blas_threads` instead.
    - `capacity`: ``"size_class"`` pads the problem to its size class (`jaxba.capacity_of`:
      every size rounded up on a geometric ladder of ratio 1.5) before solving, so that a
      problem that grows (an incremental reconstruction) compiles one solver per class, not one
      per size. A dict gives the sizes (`jaxba.pad`'s keywords). The padding is exact: padded
      observations have weight zero and padded rows are fixed, so `value`, costs and
      derivatives are those of the unpadded problem; the history and iteration counts are the
      padded solve's. A `jaxba.GrowingCapacity`, passed to every solve of a growing problem,
      keeps the sizes until the problem outgrows them and then raises all of them at once,
      which compiles fewer solvers than rounding each size on its own. ``None`` (the default)
      solves the problem as it is.

    **Returns:** a `Solution`: the refined `value` (also `params`), the `result` (see
    `RESULTS`), the initial and final cost ``0.5·Σ‖r‖²`` and the `stats` (iterations, history,
    the linear solver used).
    """
    if isinstance(problem, ShardedProblem):
        if capacity is not None:
            raise ValueError("capacity= pads a problem before solving it; pad it (jaxba.pad) before "
                             "jaxba.shard instead.")
        return _solve_sharded(problem, params, solver, adjoint, throw, blas_threads)
    if capacity is not None:
        return _solve_padded(problem, params, solver, adjoint, throw, blas_threads, capacity)
    if not is_concrete(problem, params):
        return _solve(problem, params, solver, adjoint, throw)
    if throw:
        check(problem, params)
    if problem.num_observations >= TRIM_AFTER_OBSERVATIONS:
        return_freed_host_memory()
    with limit_blas_threads(blas_threads):
        # Blocking inside the limit: jax dispatches asynchronously, so the LAPACK calls would
        # otherwise run after the limit is lifted.
        solution = jax.block_until_ready(_solve_top_level(problem, params, solver, adjoint))
    if not is_concrete(solution.result):
        # Concrete inputs closed over by an outer jax.jit: the solve was staged into that trace,
        # so its failure can only be reported at run time.
        return RESULTS.non_finite_initial_cost.error_if(solution, solution.failed) if throw else solution
    if throw and bool(jnp.any(solution.failed)):
        check(problem, params, residuals_too=True)
        raise ValueError(f"jaxba.solve: {solution.message}.")
    return solution


def _solve_padded(problem, params, solver, adjoint, throw, blas_threads, capacity) -> Solution:
    """`solve` of `problem` padded to `capacity`, with the value cut back to its rows."""
    if capacity == "size_class":
        sizes = capacity_of(problem)
    elif isinstance(capacity, GrowingCapacity):
        sizes = capacity.fit(problem)
    elif isinstance(capacity, dict):
        sizes = capacity
    else:
        raise ValueError("capacity must be None, 'size_class', a jaxba.GrowingCapacity or a dict of "
                         f"jaxba.pad's sizes, got {capacity!r}.")
    if throw and is_concrete(problem, params):
        check(problem, params)  # before padding, so that a message names the user's rows
    _check_shapes(problem, params)
    _check_groups(problem, params)
    padded_problem, padded_params = pad(problem, params, **sizes)
    solution = solve(padded_problem, padded_params, solver, adjoint, throw=throw, blas_threads=blas_threads)
    return eqx.tree_at(lambda s: s.value, solution, unpad(solution.value, params))


def _solve_sharded(sharded: ShardedProblem, params: BAParams, solver, adjoint, throw, blas_threads) -> Solution:
    """`solve` of a problem split over devices (`jaxba.shard`)."""
    if solver is None:
        solver = LevenbergMarquardt()
    if not isinstance(solver, LevenbergMarquardt):
        raise TypeError(f"solver must be a jaxba.LevenbergMarquardt, got {type(solver).__name__}.")
    if isinstance(solver.linear_solver, SparseSchur):
        raise ValueError("SparseSchur factorises on the host and does not run on a sharded problem; "
                         "use SchurPCG or DenseSchur.")
    if solver.time_limit is not None:
        # Each shard would read its own clock, and shards that stopped at different
        # iterations would no longer agree on the step.
        raise ValueError("a sharded solve has no time_limit; limit max_iterations instead.")
    if adjoint is None:
        adjoint = ImplicitAdjoint()
    if not isinstance(adjoint, ImplicitAdjoint):
        raise ValueError("a sharded solve is differentiated by the implicit function theorem only: adjoint= "
                         "must be None or an ImplicitAdjoint (UnrolledAdjoint needs the unsharded solve).")
    if isinstance(adjoint.linear_solver, SparseSchur):
        raise ValueError("SparseSchur factorises on the host and does not run on a sharded problem; give the "
                         "ImplicitAdjoint SchurPCG or DenseSchur.")
    _check_sharded_params(sharded, params)
    if not is_concrete(sharded, params):  # under a transformation, of either
        return _run_sharded(sharded, params, solver, adjoint, throw)
    with limit_blas_threads(blas_threads):
        solution = jax.block_until_ready(_run_sharded(sharded, params, solver, adjoint, False))
    if throw and bool(solution.failed):
        raise ValueError(f"jaxba.solve: {solution.message}.")
    return solution


@eqx.filter_jit
def _run_sharded(sharded: ShardedProblem, params: BAParams, solver: LevenbergMarquardt,
                 adjoint: ImplicitAdjoint, throw: bool) -> Solution:
    """Every shard runs the loop of `_run` on its part (`_shard`'s module docstring); reverse
    mode differentiates it by the implicit function theorem (`_sharded_solution`)."""
    # The layout without the arrays: the arguments after the first carry no derivative.
    layout = dataclasses.replace(sharded, local=None)
    solution = _sharded_solution((sharded.local, params), layout, solver, adjoint)
    if throw:
        solution = RESULTS.non_finite_initial_cost.error_if(solution, solution.failed)
    return solution


def _sharded_forward(sharded: ShardedProblem, local: Problem, params: BAParams, solver: LevenbergMarquardt):
    """The sharded solve, and its value's points in the shards' layout."""
    split, whole = PartitionSpec(SHARD_AXIS), PartitionSpec()

    def per_shard(problem, cameras, points, groups):
        local = BAParams(cameras, points, groups)
        solution = _run(problem, structure_of(problem, local), local, solver)
        value = solution.value
        return value.cameras, value.points, value.groups, (solution.result, solution.initial_cost,
                                                           solution.final_cost, solution.stats)

    # Only sums completed across the shards reach the cameras, groups and scalars, so every
    # shard holds the same values of them (not checked: check_vma would need every sum in
    # the loop typed as varying or not).
    run = jax.shard_map(per_shard, mesh=sharded.mesh, in_specs=(sharded.specs(), whole, split, whole),
                        out_specs=(whole, split, whole, whole), check_vma=False)
    cameras, points, groups, (result, initial_cost, final_cost, stats) = run(
        local, params.cameras, sharded._to_shards(params.points), params.groups)
    value = BAParams(cameras, sharded._from_shards(points, params.points), groups)
    solution = Solution(value, result, initial_cost, final_cost, stats)
    return solution, points


@eqx.filter_custom_vjp
def _sharded_solution(inputs, layout: ShardedProblem, solver: LevenbergMarquardt, adjoint: ImplicitAdjoint):
    """The `Solution` of the sharded solve of ``inputs = (local, params)`` (`layout`: the
    `ShardedProblem` without its `local`), whose value and final cost reverse mode
    differentiates with respect to the floating-point arrays of both, as `ImplicitAdjoint` does
    the unsharded solve (`_implicit.shard_cotangents`)."""
    local, params = inputs
    return _sharded_forward(dataclasses.replace(layout, local=local), local, params, solver)[0]


@_sharded_solution.def_fwd
def _sharded_solution_fwd(perturbed, inputs, layout, solver, adjoint):
    local, params = inputs
    solution, points = _sharded_forward(dataclasses.replace(layout, local=local), local, params, solver)
    return solution, (solution.value.cameras, points, solution.value.groups)


@_sharded_solution.def_bwd
def _sharded_solution_bwd(x_star, solution_bar, perturbed, inputs, layout, solver, adjoint):
    local, params = inputs
    sharded = dataclasses.replace(layout, local=local)
    cameras, points, groups = x_star
    value_bar = solution_bar.value
    or_zeros = lambda bar, like: jnp.zeros_like(like) if bar is None else bar
    x_bar = BAParams(or_zeros(value_bar.cameras, cameras), or_zeros(value_bar.points, params.points),
                     {name: or_zeros(value_bar.groups.get(name), rows) for name, rows in groups.items()})
    cost_bar = or_zeros(solution_bar.final_cost, jnp.zeros((), points.dtype))
    # The floating-point arrays of (local, params), flat, and which of them every shard holds whole.
    leaves, treedef = jax.tree_util.tree_flatten(inputs)
    inexact = [eqx.is_inexact_array(leaf) for leaf in leaves]
    params_whole = jax.tree_util.tree_leaves(BAParams(True, False, {name: True for name in params.groups}))
    whole_leaves = [not split for split in sharded.sharded_leaves] + params_whole
    replicated = jax.tree_util.tree_unflatten(treedef, [w if i else None for w, i in zip(whole_leaves, inexact)])
    split, whole = PartitionSpec(SHARD_AXIS), PartitionSpec()
    out_specs = [whole if w else split for w, i in zip(whole_leaves, inexact) if i]

    def per_shard(problem, params0_cameras, params0_points, params0_groups, cameras, points, groups,
                  bar_cameras, bar_points, bar_groups, cost_bar):
        params0 = BAParams(params0_cameras, params0_points, params0_groups)
        x_star = BAParams(cameras, points, groups)
        problem_bar, params0_bar = shard_cotangents(
            problem, structure_of(problem, x_star), params0, x_star, BAParams(bar_cameras, bar_points, bar_groups),
            cost_bar, adjoint, replicated, sharded.num_shards)
        return jax.tree_util.tree_leaves((problem_bar, params0_bar))

    run = jax.shard_map(
        per_shard, mesh=sharded.mesh,
        in_specs=(sharded.specs(), whole, split, whole, whole, split, whole, whole, split, whole, whole),
        out_specs=out_specs, check_vma=False)
    bars = iter(run(local, params.cameras, sharded._to_shards(params.points), params.groups, cameras, points,
                    groups, x_bar.cameras, sharded._to_shards(x_bar.points, cotangent=True), x_bar.groups, cost_bar))
    flat = [next(bars) if i else None for i in inexact]
    local_bar, params_bar = jax.tree_util.tree_unflatten(treedef, flat)
    params_bar = BAParams(params_bar.cameras, sharded._from_shards(params_bar.points, params.points),
                          params_bar.groups)
    keep = lambda bar, p: bar if p else None
    return jax.tree_util.tree_map(keep, (local_bar, params_bar), perturbed, is_leaf=lambda x: x is None)


def _check_sharded_params(sharded: ShardedProblem, params: BAParams):
    if not isinstance(params, BAParams):
        raise TypeError(f"params must be a jaxba.BAParams, got {type(params).__name__}.")
    _check_groups(sharded.local, params)  # names and rows, as the unsharded solve checks them
    camera_dim, group_dims = sharded.local.stored_dims
    laid_out = (sharded.num_shards * sharded.points_per_shard, 3)
    if tuple(params.points.shape) not in ((sharded.num_points, 3), laid_out):
        raise ValueError(f"params.points must have shape {(sharded.num_points, 3)} for this problem (or "
                         f"{laid_out}, laid out by shards), got {tuple(params.points.shape)}.")
    expected = {"cameras": (sharded.num_cameras, camera_dim)}
    expected |= {f"groups[{name!r}]": (rows, dict(group_dims)[name]) for name, rows in sharded.group_rows}
    got = {"cameras": params.cameras.shape}
    got |= {f"groups[{name!r}]": x.shape for name, x in params.groups.items()}
    for name, shape in expected.items():
        if tuple(got[name]) != shape:
            raise ValueError(f"params.{name} must have shape {shape} for this problem, got {tuple(got[name])}.")
    dtype = jax.tree_util.tree_leaves(sharded.local.observations)[0].dtype
    for leaf in jax.tree_util.tree_leaves(params):
        if leaf.dtype != dtype:
            raise ValueError(f"the observations are {dtype} but the parameters hold {leaf.dtype}; use one dtype.")


def _solve_impl(problem, params, solver, adjoint, throw) -> Solution:
    if solver is None:
        solver = LevenbergMarquardt()
    if not isinstance(solver, LevenbergMarquardt):
        raise TypeError(f"solver must be a jaxba.LevenbergMarquardt, got {type(solver).__name__}.")
    _check_shapes(problem, params)
    _check_groups(problem, params)
    structure = structure_of(problem, params)
    if throw:
        problem = _error_if_out_of_range(problem)
    if adjoint is None:
        adjoint = ImplicitAdjoint()
    if isinstance(adjoint, UnrolledAdjoint):
        if not isinstance(structure.resolve_linear_solver(solver.linear_solver, params.points.dtype), DenseSchur):
            raise ValueError(
                "UnrolledAdjoint needs linear_solver=DenseSchur() (and a problem built with "
                "camera_pairs=True): PCG's while_loop has no reverse-mode derivative."
            )
        solution = _run(problem, structure, params, solver, unrolled=True)
    elif isinstance(adjoint, ImplicitAdjoint):
        solution = _run(_stop_gradient(problem), structure, _stop_gradient(params), solver)
        x = implicit_solution(problem, structure, params, solution.value, adjoint)
        final_cost = optimal_cost(solution.final_cost, problem, structure, params, solution.value)
        solution = eqx.tree_at(lambda s: (s.value, s.final_cost), solution, (x, final_cost))
    else:
        raise TypeError(
            f"adjoint must be jaxba.ImplicitAdjoint() or jaxba.UnrolledAdjoint(), got "
            f"{type(adjoint).__name__}."
        )
    if throw:
        solution = RESULTS.non_finite_initial_cost.error_if(solution, solution.failed)
    return solution


_solve = eqx.filter_jit(_solve_impl)

# XLA:CPU options of a solve compiled on its own (a call of `jaxba.solve` with concrete arrays,
# outside any jax.jit; the options of a solve inside the user's jax.jit are the user's, and
# jax refuses them on a nested jit). No reductions offloaded to YNNPACK: the Jacobian's
# transposed broadcasts are reductions over axes of 2 or 3, which ran slower there than as
# XLA's own loops. Solves of 10 iterations in 0.85-1.00x the time in two runs of
# bench/compiler_options.py (medians of 15 on problem-16, -21, -49 and coke-scene2mesh, both
# compiled in one process; docs/performance.md), compile times within noise.
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}
_solve_on_cpu = eqx.filter_jit(_solve_impl, compiler_options=CPU_COMPILER_OPTIONS)


def compiler_options() -> dict:
    """The XLA compiler options `jaxba.solve` compiles its own solves with on this backend
    (``{}`` off CPU): pass them to your top-level compilation of a function that calls
    `jaxba.solve`, ``jax.jit(f, compiler_options=jaxba.compiler_options())`` or
    ``jax.jit(f).lower(...).compile(jaxba.compiler_options())``, for the same speed. jax
    accepts them on a top-level jit only."""
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}


def _inside_a_trace() -> bool:
    """Whether this call is being traced. Concrete arrays closed over by an outer jax.jit reach
    `solve` as concrete arrays, but the solve is staged into that trace: a new array is a tracer
    there."""
    return isinstance(jnp.zeros(()), jax.core.Tracer)


def compiled_solve(problem: Problem, params: BAParams, solver: Optional[LevenbergMarquardt] = None,
                   adjoint=None) -> Callable[[Problem, BAParams], Solution]:
    """The solve of problems of this kind (shapes, dtypes, residual, solver), compiled: a function
    of ``(problem, params)`` that returns the `Solution` of ``solve(..., throw=False)``, to call
    outside any transformation (and inside `jaxba.limit_blas_threads`, as `solve` itself does).

    Where JAX's persistent compilation cache is on, the executable is kept in it and found
    again by a later process without tracing the solve (`_executables`); otherwise, and for
    arguments it cannot describe, this is ``jax.jit(...).lower(...).compile(...)``."""
    args = (problem, params, solver, adjoint, False)
    run = cached_executable(_solve_impl, args, compiler_options())
    origin = getattr(run, "origin", "compiled")
    if run is None:
        run = _solve.lower(*args).compile(compiler_options())

    def compiled(problem, params):
        return run(problem, params, solver, adjoint, False)

    compiled.origin = origin  # "memory", "disk" (compiled by an earlier process) or "compiled"
    return compiled


def _solve_top_level(problem, params, solver, adjoint) -> Solution:
    """`_solve_impl` without `throw`: under a trace, staged into it; else the executable kept on
    disk (`_executables`) where that applies, or the copy compiled with `CPU_COMPILER_OPTIONS`
    on CPU."""
    args = (problem, params, solver, adjoint, False)
    if _inside_a_trace():
        return _solve(*args)
    run = cached_executable(_solve_impl, args, compiler_options())
    if run is None:
        run = _solve_on_cpu if compiler_options() else _solve
    return run(*args)


def _error_if_out_of_range(problem: Problem) -> Problem:
    """The problem, with a runtime error attached where an index is out of range (a problem
    edited after `Problem.build`): XLA would clamp the gather and solve something else."""
    for name, index, size in (("camera_index", problem.camera_index, problem.num_cameras),
                              ("point_index", problem.point_index, problem.num_points)):
        bad = jnp.any((index < 0) | (index >= size))
        index = eqx.error_if(index, bad, f"jaxba.solve: problem.{name} holds an index outside 0..{size - 1}.")
        problem = eqx.tree_at(lambda p: getattr(p, name), problem, index)
    terms = []
    for term in problem.terms:
        bad = jnp.any((term.camera_index < 0) | (term.camera_index >= problem.num_cameras))
        terms.append(eqx.tree_at(lambda t: t.camera_index, term, eqx.error_if(
            term.camera_index, bad,
            f"jaxba.solve: term {term.name!r} names a camera outside 0..{problem.num_cameras - 1}.")))
    if terms:
        problem = eqx.tree_at(lambda p: p.terms, problem, tuple(terms))
    return problem




def _check_shapes(problem: Problem, params: BAParams):
    dtypes = {leaf.dtype for leaf in jax.tree_util.tree_leaves(problem.observations)
              if jnp.issubdtype(leaf.dtype, jnp.inexact)}
    if dtypes - {params.points.dtype}:
        raise ValueError(
            f"the observations are {sorted(map(str, dtypes))} but the parameters "
            f"{params.points.dtype}; use one floating-point dtype for both."
        )
    for term in problem.terms:
        term_dtypes = {leaf.dtype for leaf in jax.tree_util.tree_leaves((term.data, term.weights))
                       if jnp.issubdtype(leaf.dtype, jnp.inexact)}
        if term_dtypes - {params.points.dtype}:
            raise ValueError(
                f"term {term.name!r} holds {sorted(map(str, term_dtypes))} data or weights but the "
                f"parameters are {params.points.dtype}; build it with arrays of the parameters' dtype."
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
