import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba import RESULTS
from conftest import ROOT, SHIPPED_BAL
from helpers import perturbed, similarity_align, synthetic_problem

# One problem shape and a few solver settings for the whole module, so that each compiles once.
PCG = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(eta=1e-3), max_iterations=40,
                               function_tolerance=1e-12)
DENSE = jaxba.LevenbergMarquardt(linear_solver=jaxba.DenseSchur(), max_iterations=40,
                                 function_tolerance=1e-12)


@pytest.fixture(scope="module")
def scene():
    problem, truth = synthetic_problem(seed=7, num_cameras=6, num_points=50, obs_fraction=0.8)
    return problem, truth, perturbed(truth, seed=8)


@pytest.mark.parametrize("solver", [PCG, DENSE], ids=["pcg", "dense"])
def test_recovers_the_ground_truth_up_to_the_gauge(scene, solver):
    problem, truth, start = scene
    sol = jaxba.solve(problem, start, solver)
    assert bool(sol.converged), sol.message
    assert float(sol.final_cost) < 1e-14 * float(sol.initial_cost) + 1e-16
    aligned = similarity_align(sol.params.points, truth.points)
    np.testing.assert_allclose(aligned, truth.points, atol=1e-6)
    np.testing.assert_allclose(sol.params.cameras[:, 6], truth.cameras[:, 6], rtol=1e-6)
    # History: entry 0 is the start, costs never increase, and every recorded step is accounted for.
    n = int(sol.iterations)
    costs = np.asarray(sol.history.cost[: n + 1])
    assert costs[0] == float(sol.initial_cost) and costs[n] == float(sol.final_cost)
    assert np.all(np.diff(costs) <= 0)
    assert np.all(np.asarray(sol.history.linear_iterations[1 : n + 1]) >= 1)


def test_pcg_and_dense_agree(scene):
    problem, truth, start = scene
    a = jaxba.solve(problem, start, dataclasses.replace(PCG, max_iterations=3))
    b = jaxba.solve(problem, start, dataclasses.replace(DENSE, max_iterations=3))
    # Truncated PCG and exact Cholesky take slightly different steps; both must make the same
    # progress from the start (the cost falls by ~8 orders of magnitude in 3 iterations).
    initial = float(a.initial_cost)
    assert abs(float(a.final_cost) - float(b.final_cost)) <= 1e-6 * initial
    assert float(a.final_cost) < 1e-6 * initial and float(b.final_cost) < 1e-6 * initial


def test_solve_under_jit_equals_direct(scene):
    problem, truth, start = scene
    direct = jaxba.solve(problem, start, PCG)
    jitted = jax.jit(jaxba.solve, static_argnames="solver")(problem, start, solver=PCG)
    np.testing.assert_allclose(jitted.params.points, direct.params.points, rtol=1e-12, atol=1e-12)
    assert bool(jitted.result == direct.result)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the compiler options are XLA:CPU's")
def test_a_direct_solve_compiles_with_jaxbas_cpu_options(scene, monkeypatch):
    """Called with concrete arrays, `solve` compiles with `compiler_options()`, and equals the
    solve compiled with them by hand; inside the user's jit (also on closed-over arrays, see
    above) it takes the user's options, since jax refuses options on a nested jit."""
    from jaxba import _solve
    problem, truth, start = scene
    assert jaxba.compiler_options() == {"xla_cpu_experimental_ynn_fusion_type": ""}
    calls = []
    on_cpu = _solve._solve_on_cpu
    monkeypatch.setattr(_solve, "_solve_on_cpu", lambda *args: calls.append(1) or on_cpu(*args))
    direct = jaxba.solve(problem, start, PCG)
    assert calls == [1]
    by_hand = jax.jit(jaxba.solve, static_argnames="solver").lower(problem, start, solver=PCG).compile(
        jaxba.compiler_options())(problem, start)
    assert calls == [1]
    np.testing.assert_allclose(by_hand.params.points, direct.params.points, rtol=1e-12, atol=1e-12)
    assert int(by_hand.iterations) == int(direct.iterations)


def test_plain_function_residual_passes_through_jax_jit_and_vmap(scene):
    problem, truth, start = scene

    def residual(camera, point, observation):
        return jaxba.snavely_project(camera, point) - observation

    plain = jaxba.Problem.build(residual, problem.camera_index, problem.point_index,
                                problem.observations, camera_pairs=False)
    solver = dataclasses.replace(PCG, max_iterations=3)
    jitted = jax.jit(jaxba.solve, static_argnames="solver")(plain, start, solver=solver)
    direct = jaxba.solve(problem, start, solver)
    np.testing.assert_allclose(jitted.params.points, direct.params.points, rtol=1e-9, atol=1e-12)
    assert type(jitted.linear_solver) is jaxba.SchurPCG
    batched = jax.vmap(lambda y: jaxba.solve(plain, y, solver))(
        jax.tree_util.tree_map(lambda *x: jnp.stack(x), start, start))
    np.testing.assert_allclose(batched.params.points[1], jitted.params.points, rtol=1e-9, atol=1e-12)


def test_solve_inside_jit_on_closed_over_arrays(scene):
    problem, truth, start = scene
    solver = dataclasses.replace(PCG, max_iterations=3)
    closed = jax.jit(lambda: jaxba.solve(problem, start, solver).final_cost)()
    assert float(closed) == pytest.approx(float(jaxba.solve(problem, start, solver).final_cost), rel=1e-12)


def test_vmap_over_problems_equals_a_loop(scene):
    problem, truth, start = scene
    starts = [perturbed(truth, seed=s) for s in (11, 12)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *starts)
    solver = dataclasses.replace(PCG, max_iterations=5)
    batched = jax.vmap(lambda y: jaxba.solve(problem, y, solver))(stacked)
    for i, y in enumerate(starts):
        single = jaxba.solve(problem, y, solver)
        np.testing.assert_allclose(batched.params.points[i], single.params.points, rtol=1e-9, atol=1e-9)
        assert int(batched.iterations[i]) == int(single.iterations)


def test_new_values_of_the_same_shapes_do_not_recompile(scene):
    problem, truth, start = scene
    traces = []

    class CountingSnavely(jaxba.SnavelyReprojection):
        def __call__(self, camera, point, observation):
            traces.append(1)
            return super().__call__(camera, point, observation)

    p1 = eqx.tree_at(lambda p: p.residual, problem, CountingSnavely())
    solver = dataclasses.replace(PCG, max_iterations=2)
    jaxba.solve(p1, start, solver)
    first = len(traces)
    assert first > 0
    p2 = eqx.tree_at(lambda p: p.observations, p1, p1.observations + 0.5)
    jaxba.solve(p2, perturbed(truth, seed=21), solver)
    assert len(traces) == first


def test_rejected_steps_never_move_the_parameters(scene):
    problem, truth, start = scene

    def trap(camera, point, observation):
        """Finite where the focal length is a multiple of 1e-6 (the start), NaN after any step,
        so that every trial point has a non-finite cost and must be rejected."""
        r = jaxba.snavely_project(camera, point) - observation
        return jnp.where(camera[6] == jnp.round(camera[6], 6), r, jnp.nan)

    cams = start.cameras.at[:, 6].set(jnp.round(start.cameras[:, 6], 6))
    start = jaxba.BAParams(cams, start.points)
    trapped = eqx.tree_at(lambda p: p.residual, problem, jax.tree_util.Partial(trap))
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), max_iterations=4)
    sol = jaxba.solve(trapped, start, solver)
    assert not np.any(np.asarray(sol.history.accepted))
    np.testing.assert_array_equal(sol.params.cameras, start.cameras)
    np.testing.assert_array_equal(sol.params.points, start.points)
    assert float(sol.final_cost) == float(sol.initial_cost)
    radii = np.asarray(sol.history.radius[:5])
    np.testing.assert_allclose(radii, [1e4, 5e3, 1.25e3, 1.5625e2, 9.765625])  # /2, /4, /8, /16
    assert sol.result_name == "max_iterations"
    # The history is the callback's IterationInfo, stacked: entry i is iteration i.
    assert isinstance(sol.stats.history, jaxba.IterationInfo)
    np.testing.assert_array_equal(np.asarray(sol.stats.history.iteration[:5]), np.arange(5))
    last = jax.tree_util.tree_map(lambda x: x[4], sol.stats.history)
    assert bool(last.result == RESULTS.max_iterations) and int(last.iteration) == 4


@pytest.mark.parametrize(
    "settings,reason",
    [
        (dict(max_iterations=0), "max_iterations"),
        (dict(gradient_tolerance=1e30), "gradient_tolerance"),
        (dict(parameter_tolerance=1e30), "parameter_tolerance"),
        (dict(function_tolerance=1.0), "function_tolerance"),
    ],
)
def test_termination_reasons(scene, settings, reason):
    problem, truth, start = scene
    sol = jaxba.solve(problem, start, jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), **settings))
    assert sol.result_name == reason and bool(sol.result == getattr(RESULTS, reason))
    assert sol.message == RESULTS[getattr(RESULTS, reason)]
    if reason in ("max_iterations", "gradient_tolerance", "parameter_tolerance"):
        np.testing.assert_array_equal(sol.params.points, start.points)


def test_function_tolerance_is_tested_on_a_rejected_trial(scene):
    """As in Ceres, a trial step that changes the cost by at most function_tolerance·cost stops
    the solve even when it is rejected (here every step is: no ratio exceeds
    min_relative_decrease), and the parameters stay where they were."""
    problem, truth, start = scene
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), function_tolerance=1.0,
                                      min_relative_decrease=1.0 - 1e-12, max_iterations=10)
    sol = jax.jit(jaxba.solve, static_argnames="solver")(problem, start, solver=solver)
    assert sol.result_name == "function_tolerance" and int(sol.iterations) == 1
    assert not bool(sol.history.accepted[1])
    np.testing.assert_array_equal(sol.params.points, start.points)
    assert float(sol.final_cost) == float(sol.initial_cost)


def _nan_at_first_observation(problem):
    marker = problem.observations[0]

    def residual(camera, point, observation):
        r = jaxba.snavely_project(camera, point) - observation
        return jnp.where(jnp.all(observation == marker), jnp.nan, r)

    return eqx.tree_at(lambda p: p.residual, problem, jax.tree_util.Partial(residual))


def test_non_finite_start_is_reported(scene):
    problem, truth, start = scene
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG())
    bad = jaxba.BAParams(start.cameras, start.points.at[0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match=r"params.points\[0\] is not finite"):
        jaxba.solve(problem, bad, solver)
    # Finite inputs, a non-finite residual: named by its observation in the input's order.
    nan_residual = _nan_at_first_observation(problem)
    first = int(problem.observation_order[0])
    with pytest.raises(ValueError, match=rf"residual of observation {first} .* is not finite"):
        jaxba.solve(nan_residual, start, solver)
    sol = jaxba.solve(nan_residual, start, solver, throw=False)
    assert sol.result_name == "non_finite_initial_cost" and bool(sol.failed)
    assert int(sol.iterations) == 0
    # Under jax.jit the same failure is a runtime error with the result's message.
    with pytest.raises(Exception, match="initial cost is not finite"):
        jax.block_until_ready(jax.jit(jaxba.solve, static_argnames="solver")(nan_residual, start, solver=solver))


def test_indices_edited_out_of_range_are_caught_at_solve(scene):
    problem, truth, start = scene
    edited = eqx.tree_at(lambda p: p.camera_index, problem, problem.camera_index.at[3].set(99))
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), max_iterations=2)
    with pytest.raises(ValueError, match=r"problem.camera_index\[3\] is 99, outside 0..5"):
        jaxba.solve(edited, start, solver)
    with pytest.raises(Exception, match=r"camera_index holds an index outside 0..5"):
        jax.block_until_ready(jax.jit(jaxba.solve, static_argnames="solver")(edited, start, solver=solver))


def test_result_works_under_vmap(scene):
    problem, truth, start = scene
    bad = jaxba.BAParams(start.cameras, start.points.at[0, 0].set(jnp.nan))
    starts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), start, bad)
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), max_iterations=2)
    batch = jax.vmap(lambda y: jaxba.solve(problem, y, solver, throw=False))(starts)
    np.testing.assert_array_equal(np.asarray(batch.result == RESULTS.non_finite_initial_cost), [False, True])
    np.testing.assert_array_equal(np.asarray(batch.failed), [False, True])
    assert "maximum number of iterations" in batch.message and "not finite" in batch.message


def test_bad_arguments_raise_clear_errors(scene):
    problem, truth, start = scene
    with pytest.raises(ValueError, match=r"params.points must have shape \(50, 3\)"):
        jaxba.solve(problem, jaxba.BAParams(start.cameras, start.points[:10]))
    with pytest.raises(TypeError, match="linear_solver must be"):
        jaxba.solve(problem, start, jaxba.LevenbergMarquardt(linear_solver="pcg"))
    no_pairs = eqx.tree_at(lambda p: p.camera_pairs, problem, None, is_leaf=lambda x: x is None)
    with pytest.raises(ValueError, match="DenseSchur needs the camera-pair lists"):
        jaxba.solve(no_pairs, start, DENSE)
    with pytest.raises(ValueError, match="max_iterations must be >= 0"):
        jaxba.LevenbergMarquardt(max_iterations=-1)
    with pytest.raises(ValueError, match="initial_radius must be finite"):
        jaxba.LevenbergMarquardt(initial_radius=float("inf"), max_radius=float("inf"))


@pytest.mark.slow
@pytest.mark.optimized
@pytest.mark.parametrize("linear_solver", [None, jaxba.DenseSchur()], ids=["pcg", "dense"])
def test_shipped_ladybug_problem_reaches_the_ceres_cost(linear_solver):
    problem, params = jaxba.bal.load(SHIPPED_BAL, camera_pairs=linear_solver is not None)
    sol = jaxba.solve(problem, params, jaxba.LevenbergMarquardt(linear_solver=linear_solver))
    # Ceres 2.1 (same model, no gauge fixing, 50 iterations) reaches 13,344.3 (REFERENCE.md).
    assert float(sol.final_cost) <= 13357.0, float(sol.final_cost)
    assert bool(sol.converged), sol.message


@pytest.mark.parametrize("solver", [PCG, DENSE], ids=["pcg", "dense"])
def test_the_step_from_the_state_before_the_first_pass_is_zero_and_finite(scene, solver):
    """Under vmap the loop's first pass (which linearises the start) also computes a step from
    the initial state and selects it away; a NaN there would poison the derivatives of a
    vmapped unrolled solve and trip jax_debug_nans."""
    from jaxba._problem import cost
    from jaxba._solve import _Context
    from jaxba._structure import fixed_masks, structure_of

    problem, _, start = scene
    structure = structure_of(problem, start)
    ctx = _Context(problem, structure, fixed_masks(structure, problem.fixed, start.points.dtype),
                   solver.linear_solver)
    def try_step(state):
        trial, step_norm, model_decrease, _ = solver._try_step(ctx, state)
        return trial, cost(problem, trial), step_norm, model_decrease

    trial, trial_cost, step_norm, model_decrease = eqx.filter_jit(try_step)(solver.init(ctx, start))
    assert float(step_norm) == 0.0 and float(model_decrease) == 0.0 and np.isfinite(float(trial_cost))
    for got, want in zip(jax.tree_util.tree_leaves(trial), jax.tree_util.tree_leaves(start)):
        np.testing.assert_array_equal(got, want)


SHARED_BAL = ROOT.parent / "shared" / "data" / "bal"


@pytest.mark.slow
@pytest.mark.optimized
@pytest.mark.parametrize("name", ["problem-16-22106-pre.txt.bz2", "problem-73-11032-pre.txt.bz2"],
                         ids=["problem-16", "problem-73"])
def test_float32_converges_like_float64(name):
    """The default solver in float32 takes no non-finite step and ends within 0.1 % of the
    float64 cost in at most 4 more iterations, and at most 1.5 times its accepted ones. Before
    the forcing tolerance followed the dtype and the function tolerance was tested on rejected
    trials too, problem-16 took 14 iterations (float64: 7) and problem-73 stopped 0.33 % above. The path in float32 depends on the CPU and
    on XLA's pipeline: on an AMD EPYC with the suite's XLA flags problem-16 takes 11 (9 with
    XLA's defaults), the last 3 of them trials rejected 2e-6 of the cost above it, which is the
    noise of a float32 residual there (the summation itself is good to 5e-8)."""
    path = SHARED_BAL / name
    if not path.exists():
        pytest.skip(f"{path} is absent (the shared BAL data is not part of a clone)")
    data = jaxba.bal.read(path)
    reference = jax.jit(jaxba.solve)(*jaxba.bal.to_problem(data, dtype=np.float64))
    assert bool(reference.converged), reference.message
    float64_iterations, float64_cost = int(reference.iterations), float(reference.final_cost)
    problem, params = jaxba.bal.to_problem(data, dtype=np.float32)
    sol = jax.jit(jaxba.solve)(problem, params)
    n = int(sol.iterations)
    assert sol.params.points.dtype == jnp.float32 and isinstance(sol.linear_solver, jaxba.SchurPCG)
    assert np.all(np.isfinite(np.asarray(sol.history.step_norm[1:n + 1])))
    assert bool(sol.converged), sol.message
    assert n <= float64_iterations + 4, (n, float64_iterations)
    # The steps that count converge as fast as float64's: the original bound, on accepted ones.
    accepted, float64_accepted = int(sol.stats.accepted_iterations), int(reference.stats.accepted_iterations)
    assert accepted <= 1.5 * float64_accepted, (accepted, float64_accepted)
    assert abs(float(sol.final_cost) - float64_cost) <= 1e-3 * float64_cost, float(sol.final_cost)


def test_pcg_forcing_tolerance_follows_the_dtype():
    assert jaxba.SchurPCG().forcing_tolerance(jnp.float64) == 0.1
    assert jaxba.SchurPCG().forcing_tolerance(jnp.float32) == 0.01
    assert jaxba.SchurPCG(eta=0.5).forcing_tolerance(jnp.float32) == 0.5


def test_progress_printer_history_and_full_report(scene):
    """The public progress table starts at iteration 0 (the start) and has one row per
    iteration; the table printed afterwards from the history has the same rows without times;
    the full report names the sizes, costs, iterations and termination."""
    import io

    problem, truth, start = scene
    stream = io.StringIO()
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.SchurPCG(), max_iterations=4,
                                      callback=jaxba.ProgressPrinter(stream))
    sol = jax.jit(jaxba.solve, static_argnames="solver")(problem, start, solver=solver)
    live = stream.getvalue().splitlines()
    n = int(sol.iterations)
    assert live[0].split()[:3] == ["iter", "cost", "cost_change"] and len(live) == n + 2
    assert [int(line.split()[0]) for line in live[1:]] == list(range(n + 1))
    assert float(live[1].split()[1]) == pytest.approx(float(sol.initial_cost), rel=1e-6)
    after = io.StringIO()
    jaxba.print_history(sol, after)
    afterwards = after.getvalue().splitlines()
    assert [line.split()[:-1] for line in live[1:]] == [line.split() for line in afterwards[1:]]
    report = jaxba.full_report(sol)
    for text in ("Cameras                       6", "Points                        50",
                 "Linear solver                 SchurPCG", f"Iterations                    {n}",
                 f"Final cost                    {float(sol.final_cost):.6e}", "Termination"):
        assert text in report, report


def test_time_limit_stops_the_solve_cleanly(scene):
    """A solve stops with RESULTS.time_limit once time_limit seconds have passed, finishing the
    iteration under way; its parameters are the last accepted ones, its history ends there, and
    the implicit gradient of a time-limited solve is still defined. A callback that sleeps makes
    each iteration last at least 0.2 s, so the limit of 0.3 s falls within the solve."""
    import time

    problem, truth, start = scene
    solver = dataclasses.replace(PCG, time_limit=0.3, callback=lambda info: time.sleep(0.2))
    t0 = time.perf_counter()
    sol = jax.jit(jaxba.solve, static_argnames="solver")(problem, start, solver=solver)
    elapsed = time.perf_counter() - t0
    assert sol.result_name == "time_limit" and not bool(sol.converged) and not bool(sol.failed)
    n = int(sol.iterations)
    assert 1 <= n <= 3 and elapsed >= 0.3, (n, elapsed)
    last = jax.tree_util.tree_map(lambda column: column[n], sol.history)
    assert bool(last.result == RESULTS.time_limit)
    assert float(sol.final_cost) < float(sol.initial_cost)

    quick = dataclasses.replace(solver, callback=None)
    grad = jax.jit(jax.grad(lambda obs: jaxba.solve(eqx.tree_at(lambda p: p.observations, problem, obs),
                                                    start, quick).final_cost))(problem.observations)
    assert np.all(np.isfinite(np.asarray(grad)))
    with pytest.raises(ValueError, match="time_limit must be None or >= 0"):
        jaxba.LevenbergMarquardt(time_limit=-1.0)
