"""Derivatives of the solution: implicit function theorem against central finite differences
(float64), against differentiating the unrolled solve, and jvp against vjp."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from helpers import cost_gradient, perturb_pinhole, perturbed, pinhole_problem, synthetic_bal, synthetic_pinhole

# Converged to the gradient tolerance so that finite differences of the solution are exact to
# well below the 1e-5 they are checked to.
def tight(max_iterations=60):
    return jaxba.LevenbergMarquardt(max_iterations=max_iterations, function_tolerance=0.0,
                                    parameter_tolerance=0.0, gradient_tolerance=1e-11,
                                    linear_solver=jaxba.DenseSchur())


TIGHT = tight()


@pytest.fixture(scope="module")
def robust_setup():
    """A noisy Snavely scene with a Huber loss and weights; cameras 0 and 1 fixed (the gauge)."""
    ci, pi, obs, cams, pts = synthetic_bal(0, num_cameras=4, num_points=16, pixel_noise=0.5)
    rng = np.random.default_rng(1)
    weights = rng.uniform(0.5, 1.5, len(ci))
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), ci, pi, obs, camera_pairs=True,
                                  loss=jaxba.HuberLoss(0.6), weights=weights, fixed={"cameras": [0, 1]})
    exact = jaxba.BAParams(jnp.asarray(cams), jnp.asarray(pts))
    init = perturbed(exact, camera_sigma=(1e-3,) * 6 + (1.0, 0, 0))
    init = jaxba.BAParams(init.cameras.at[:2].set(exact.cameras[:2]), init.points)
    theta = {"observations": problem.observations, "weights": problem.weights,
             "scale": problem.loss.scale, "camera0": init.cameras[0]}

    def with_theta(theta):
        p = eqx.tree_at(lambda q: (q.observations, q.weights, q.loss.scale), problem,
                        (theta["observations"], theta["weights"], theta["scale"]))
        return p, jaxba.BAParams(init.cameras.at[0].set(theta["camera0"]), init.points)

    def outer(theta, adjoint=None, solver=TIGHT):
        p, x0 = with_theta(theta)
        x = jaxba.solve(p, x0, solver, adjoint).params
        return jnp.sum(jnp.sin(x.points)) + 1e-2 * jnp.sum(x.cameras[2:, 6]) + jnp.sum(x.cameras[2:, :6])

    return theta, outer, with_theta


@pytest.fixture(scope="module")
def robust_gradient(robust_setup):
    """The implicit gradient of the robust scene's outer function at theta, compiled and
    computed once for the tests that check it against other derivatives."""
    theta, outer, _ = robust_setup
    return jax.jit(jax.grad(outer))(theta)


def _directions(theta, seed):
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(rng.standard_normal(np.shape(x))), theta)


def _central_difference(f, theta, v, eps):
    plus = jax.tree_util.tree_map(lambda x, d: x + eps * d, theta, v)
    minus = jax.tree_util.tree_map(lambda x, d: x - eps * d, theta, v)
    return (f(plus) - f(minus)) / (2 * eps)


def _along(g, v):
    return sum(jnp.sum(a * b) for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(v)))


def test_implicit_gradient_matches_central_differences(robust_setup, robust_gradient):
    theta, outer, _ = robust_setup
    grad = robust_gradient
    f = jax.jit(outer)
    errors = {}
    # Steps where central differences are flat (truncation error below the solve's noise).
    steps = {"observations": 1e-3, "weights": 1e-3, "scale": 1e-2, "camera0": 1e-4}
    for name in theta:
        # One direction per input, the others held: observations, weights, the Huber scale and
        # the values of a fixed camera.
        v = _directions(theta, seed=len(name))
        v = {k: (d if k == name else jnp.zeros_like(d)) for k, d in v.items()}
        fd = _central_difference(f, theta, v, steps[name])
        errors[name] = abs(float(_along(grad, v) - fd)) / abs(float(fd))
    print("relative errors against central differences:", {k: f"{e:.1e}" for k, e in errors.items()})
    assert max(errors.values()) <= 1e-5, f"relative errors against central differences: {errors}"


def test_jvp_equals_vjp_and_unrolled_solve(robust_setup, robust_gradient):
    theta, outer, _ = robust_setup
    v = _directions(theta, seed=7)
    grad = robust_gradient
    _, tangent = jax.jit(lambda t, v: jax.jvp(outer, (t,), (v,)))(theta, v)
    # Each program compiles its own solve, which stops where the cost no longer changes; XLA
    # may round two programs apart enough to stop at another iterate, which moves the
    # derivative by up to about 1e-8 relative (5.6e-9 measured with the suite's XLA flags).
    np.testing.assert_allclose(float(tangent), float(_along(grad, v)), rtol=1e-7)
    unrolled = jax.jit(jax.grad(lambda t: outer(t, jaxba.UnrolledAdjoint(), TIGHT)))(theta)
    flat = lambda g: jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(g)])
    error = float(jnp.linalg.norm(flat(unrolled) - flat(grad)) / jnp.linalg.norm(flat(grad)))
    assert error <= 1e-6, f"implicit vs unrolled relative error {error:.2e}"


def test_gradient_through_fixed_shared_intrinsics():
    """Intrinsics held fixed are inputs: the derivative of the solved points with respect to
    the fixed focal lengths, against central differences."""
    scene = synthetic_pinhole(seed=5, num_cameras=4, num_points=14, num_intrinsics=2, pixel_noise=0.3)
    # Cameras 0 and 1 fix the gauge (rotation, translation and scale of the scene).
    problem, exact = pinhole_problem(scene, fixed={"intrinsics": True, "cameras": [0, 1]})
    init = perturb_pinhole(exact, intrinsics_sigma=(0.0,) * 4)
    solver = tight(80)

    def outer(intrinsics):
        x0 = jaxba.BAParams(init.cameras, init.points, {"intrinsics": intrinsics})
        x = jaxba.solve(problem, x0, solver).params
        return jnp.sum(x.points[:, 2] ** 2) + jnp.sum(x.cameras[2:, 3:])

    k = init.groups["intrinsics"]
    grad = jax.jit(jax.grad(outer))(k)
    v = jnp.zeros_like(k).at[:, 0].set(1.0).at[:, 1].set(0.5)  # the focal lengths
    fd = _central_difference(jax.jit(outer), k, v, 1e-2)
    error = abs(float(jnp.sum(grad * v) - fd)) / abs(float(fd))
    print(f"fixed intrinsics: relative error {error:.2e} against central differences")
    assert error <= 1e-5, f"relative error {error:.2e} (gradient {float(jnp.sum(grad * v))}, fd {float(fd)})"


@pytest.mark.parametrize("max_iterations", [60, 2], ids=["converged", "stopped-short"])
def test_optimal_cost_gradient_is_the_envelope(robust_setup, max_iterations):
    """d(final cost)/dθ is ∂cost/∂θ at the solution held where it is (observations, weights,
    the loss scale, a fixed camera's values): at an optimum the derivative of the optimal cost;
    and, finite and the same, for a solve stopped short of one, whose exact Hessian may be
    indefinite (through the solution's derivative it was NaN there)."""
    theta, _, with_theta = robust_setup
    solver = tight(max_iterations)

    def final_cost(theta):
        problem, x0 = with_theta(theta)
        solution = jaxba.solve(problem, x0, solver)
        return solution.final_cost, solution.params

    # The solution the differentiated program found: a solve compiled apart may stop elsewhere
    # in the flat valley where the cost no longer changes (1e-8 apart, within sqrt(eps)).
    grad, x = jax.jit(jax.grad(final_cost, has_aux=True))(theta)
    problem, x0 = with_theta(theta)
    assert max_iterations == 60 or float(jnp.max(jnp.abs(cost_gradient(problem, x).points))) > 1e-3  # not an optimum

    def cost_at_solution(theta):
        problem, x0 = with_theta(theta)
        return jaxba.cost(problem, jaxba.BAParams(x.cameras.at[0].set(x0.cameras[0]), x.points))

    expected = jax.jit(jax.grad(cost_at_solution))(theta)
    for name in theta:
        assert np.all(np.isfinite(np.asarray(grad[name]))), name
        np.testing.assert_allclose(grad[name], expected[name], rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(expected[name]))))


def test_unrolled_adjoint_refuses_pcg():
    ci, pi, obs, cams, pts = synthetic_bal(0, num_cameras=3, num_points=8)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), ci, pi, obs, camera_pairs=False)
    with pytest.raises(ValueError, match="UnrolledAdjoint needs linear_solver=DenseSchur"):
        jaxba.solve(problem, jaxba.BAParams(jnp.asarray(cams), jnp.asarray(pts)), adjoint=jaxba.UnrolledAdjoint())
