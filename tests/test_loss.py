import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from conftest import SHIPPED_BAL
from helpers import cost_gradient, linearize, perturbed, synthetic_bal

LOSSES = [jaxba.TrivialLoss(), jaxba.HuberLoss(2.0), jaxba.SoftL1Loss(2.0), jaxba.CauchyLoss(2.0),
          jaxba.ArctanLoss(2.0), jaxba.TukeyLoss(2.0)]


@pytest.mark.parametrize("loss", LOSSES, ids=lambda l: type(l).__name__)
def test_loss_derivatives_match_autodiff(loss):
    rho = lambda s: loss(s)[0]
    for s in [1e-3, 0.5, 3.9, 4.1, 9.0, 100.0]:  # both sides of scale² = 4
        value, d1, d2 = loss(jnp.asarray(s))
        np.testing.assert_allclose(d1, jax.grad(rho)(jnp.asarray(s)), rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(d2, jax.grad(jax.grad(rho))(jnp.asarray(s)), rtol=1e-10, atol=1e-14)
        assert value >= 0 and d1 >= 0
    np.testing.assert_allclose(loss(jnp.asarray(1e-8))[1], 1.0, rtol=1e-6)  # least squares near 0


@pytest.mark.parametrize("loss", LOSSES[1:4], ids=lambda l: type(l).__name__)
def test_corrected_gradient_is_the_gradient_of_the_robust_cost(loss):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed=3, num_cameras=3, num_points=8, pixel_noise=3.0)
    weights = np.random.default_rng(0).uniform(0.2, 2.0, obs.shape[0])
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, loss=loss, weights=weights)
    params = perturbed(jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points)))
    lin = linearize(problem, params)
    grad = cost_gradient(problem, params)
    np.testing.assert_allclose(lin.gradient.reduced[0], grad.cameras, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lin.gradient.points, grad.points, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lin.cost, jaxba.cost(problem, params), rtol=1e-12)


def test_weights_are_validated():
    with pytest.raises(ValueError, match="weight 1 must be finite and >= 0"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 1], [0, 0], np.zeros((2, 2)), weights=[1.0, -1.0])


@pytest.mark.slow
@pytest.mark.optimized
def test_robust_losses_resist_gross_outliers_on_ladybug():
    data = jaxba.bal.read(SHIPPED_BAL)
    rng = np.random.default_rng(0)
    n = data.num_observations
    bad = rng.choice(n, size=n // 20, replace=False)  # 5% gross outliers
    corrupted = data.observations.copy()
    corrupted[bad] += rng.choice([-1, 1], (bad.size, 2)) * rng.uniform(50, 200, (bad.size, 2))

    # The gauge is fixed (camera 0, and camera 1's t_x for the scale), so that points can be
    # compared without an alignment: with it free, the unconverged 50-iteration solves drifted
    # along it by amounts that changed with the rounding of the Cholesky (one BLAS thread or
    # two moved Huber's median error from 0.07 to 0.14), and the comparison meant little.
    gauge = np.zeros((data.num_cameras, 9), bool)
    gauge[0] = True
    gauge[1, 3] = True

    def solve(observations, loss):
        problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), data.camera_index, data.point_index,
                                      observations, loss=loss, camera_pairs=True,
                                      fixed={"cameras": jaxba.Fix(mask=jnp.asarray(gauge))})
        params = jaxba.BAParams(jnp.asarray(data.cameras), jnp.asarray(data.points))
        return np.asarray(jaxba.solve(problem, params).params.points)

    clean = solve(data.observations, None)
    errors = {}
    # Cauchy is not convex: at scale 1 px (about the inliers' own spread) it converged to a
    # worse minimum than least squares (median 0.33), at 4 px it resists the outliers.
    for name, loss in [("trivial", None), ("huber", jaxba.HuberLoss(1.0)), ("soft_l1", jaxba.SoftL1Loss(1.0)),
                       ("cauchy", jaxba.CauchyLoss(4.0))]:
        points = solve(corrupted, loss)
        # The median ignores the few points that the outliers push far away.
        errors[name] = float(np.median(np.linalg.norm(points - clean, axis=1)))
    message = f"median distance of the points to the clean solve's: {errors}"
    assert errors["huber"] < 0.5 * errors["trivial"], message
    assert errors["soft_l1"] < 0.5 * errors["trivial"], message
    assert errors["cauchy"] < errors["trivial"], message
    print(message)
