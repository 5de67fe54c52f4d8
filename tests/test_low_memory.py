"""The low-memory solve: chunked evaluation of residuals and Jacobians, and a trial point's
Jacobian evaluated only once its step is accepted. Same iterates as the default solve."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba import _blocks, _solve
from jaxba._jacobian import linearize
from jaxba._problem import _cost

from helpers import perturb_pinhole, pinhole_problem, synthetic_pinhole


@pytest.fixture(scope="module")
def scene():
    """Shared intrinsics with a fixed camera, a fixed coordinate of one intrinsics row and a
    robust loss: every part of the Jacobian a chunk has to carry."""
    scene = synthetic_pinhole(seed=5, num_cameras=6, num_points=30, num_intrinsics=2, radial=True)
    problem, exact = pinhole_problem(
        scene, fixed={"cameras": [0], "intrinsics": jaxba.Fix(rows=[1], coordinates=(2,))},
        loss=jaxba.HuberLoss(1.0))
    # Perturbed enough that some steps are rejected (the iterations 9 and 12 with Ceres' radius).
    return problem, perturb_pinhole(exact, seed=2, pose_sigma=(0.1,) * 3 + (0.5,) * 3, point_sigma=0.5)


def test_chunked_map_equals_one_evaluation():
    x = jnp.arange(23.0 * 3).reshape(23, 3)

    def f(k):
        return {"square": x[k] ** 2, "sum": jnp.sum(x[k], axis=1)}

    for chunk_size in (1, 5, 23, 64):  # overlapping last chunk, exact fit, one chunk
        got = jax.jit(lambda: _blocks.chunked_map(f, 23, chunk_size))()
        want = f(jnp.arange(23))
        np.testing.assert_array_equal(got["square"], want["square"])
        np.testing.assert_array_equal(got["sum"], want["sum"])


def test_linearization_in_chunks_equals_one_evaluation(scene):
    problem, params = scene
    whole, chunked = jax.jit(lambda p: (linearize(problem, p), linearize(problem, p, chunk_size=7)))(params)
    for a, b in zip(jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(chunked)):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    cost, chunked_cost = jax.jit(lambda p: (jaxba.cost(problem, p), _cost(problem, p, 7)))(params)
    np.testing.assert_allclose(chunked_cost, cost, rtol=1e-14)


@pytest.mark.parametrize("linear_solver, rtol", [(jaxba.DenseSchur(), 1e-8), (jaxba.SchurPCG(), 1e-6)],
                         ids=["dense", "pcg"])
def test_low_memory_solve_takes_the_same_steps(scene, linear_solver, rtol, monkeypatch):
    # Chunks of 16 observations, so that the chunk loop runs (the problem has 144); traced
    # here, so the module constant is read with the patch in place.
    monkeypatch.setattr(_solve, "LINEARIZE_CHUNK", 16)
    problem, params = scene
    solve = eqx.filter_jit(lambda p, low: jaxba.solve(problem, p, jaxba.LevenbergMarquardt(
        max_iterations=12, linear_solver=linear_solver, low_memory=low)))
    default, low = solve(params, False), solve(params, True)
    assert int(low.iterations) == int(default.iterations)
    np.testing.assert_array_equal(low.history.accepted, default.history.accepted)
    assert bool(jnp.any(~default.history.accepted[1:int(default.iterations) + 1])), "no step was rejected"
    # The same arithmetic in other kernels: the costs agree to rounding, which the iterations
    # amplify on this problem (after 12 of them 1e-9 relative with Cholesky, 4e-8 with PCG's
    # inexact steps).
    np.testing.assert_allclose(low.history.cost, default.history.cost, rtol=rtol)
    for a, b in zip(jax.tree_util.tree_leaves(low.params), jax.tree_util.tree_leaves(default.params)):
        np.testing.assert_allclose(a, b, rtol=100 * rtol, atol=100 * rtol)


def test_low_memory_is_chosen_by_observations_per_device(scene, monkeypatch):
    problem, _ = scene
    assert not _solve.uses_low_memory(jaxba.LevenbergMarquardt(), problem)
    assert _solve.uses_low_memory(jaxba.LevenbergMarquardt(low_memory=True), problem)
    monkeypatch.setattr(_solve, "LOW_MEMORY_OBSERVATIONS", problem.num_observations)
    assert _solve.uses_low_memory(jaxba.LevenbergMarquardt(), problem)
    assert not _solve.uses_low_memory(jaxba.LevenbergMarquardt(low_memory=False), problem)


def test_low_memory_must_be_a_bool():
    with pytest.raises(TypeError, match="low_memory must be None, True or False"):
        jaxba.LevenbergMarquardt(low_memory=1)
