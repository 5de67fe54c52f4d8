"""jaxba against optimistix's stock solvers on a small problem: a dense oracle of the whole
solve. optimistix builds the full Jacobian and damps with λI (Levenberg-Marquardt) or not at all
(Gauss-Newton), so it shares nothing with jaxba's block-sparse Schur engine but the residual.

Without Marquardt scaling, λI damping crawls on BA's badly scaled, gauge-free problems (it
stopped 1.8x above jaxba's cost with a gradient of 200 on this scene), so the oracle gets a
well-posed problem: the gauge and the intrinsics fixed in both solvers."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import jaxba
from helpers import flat, perturbed, synthetic_problem, unflat


@pytest.mark.parametrize("oracle", [optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12),
                                    optx.GaussNewton(rtol=1e-12, atol=1e-12)],
                         ids=["levenberg_marquardt", "gauss_newton"])
def test_solve_reaches_the_optimum_that_optimistix_finds(oracle):
    problem, truth = synthetic_problem(seed=5, num_cameras=4, num_points=30, pixel_noise=0.5)
    start = perturbed(truth, seed=6)
    # Camera 0 and camera 1's t_x hold the 7-DoF gauge; f, k1, k2 are held fixed everywhere.
    mask = np.zeros((4, 9), bool)
    mask[0] = True
    mask[1, 3] = True
    mask[:, 6:] = True
    fixed = eqx.tree_at(lambda p: p.fixed, problem, {"cameras": jaxba.Fix(mask=jnp.asarray(mask))})
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.DenseSchur(), max_iterations=100,
                                      function_tolerance=1e-15, parameter_tolerance=1e-14)
    ours = jaxba.solve(fixed, start, solver)

    x0 = flat(start)
    free = np.flatnonzero(~np.concatenate([mask.ravel(), np.zeros(start.points.size, bool)]))

    def residual_vector(z, _):
        return jaxba.residuals(problem, unflat(problem, start, x0.at[free].set(z))).reshape(-1)

    z = jax.jit(lambda z0: optx.least_squares(residual_vector, oracle, z0, max_steps=200).value)(x0[free])
    oracle_cost = 0.5 * float(jnp.sum(residual_vector(z, None) ** 2))
    assert oracle_cost < 1e-2 * float(ours.initial_cost)
    np.testing.assert_allclose(float(ours.final_cost), oracle_cost, rtol=1e-10)
    np.testing.assert_allclose(flat(ours.params)[free], z, atol=1e-7 * float(jnp.abs(z).max()))
    np.testing.assert_array_equal(ours.params.cameras[np.asarray(mask)], start.cameras[np.asarray(mask)])
