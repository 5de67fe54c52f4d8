import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
import equinox as eqx

from helpers import dense_jacobian, flat_tangent, linearize, perturbed, synthetic_problem, tangent_from_flat


@pytest.fixture(scope="module")
def setup():
    problem, exact = synthetic_problem(seed=0, num_cameras=4, num_points=12, obs_fraction=0.7)
    params = perturbed(exact)
    lin = linearize(problem, params)
    J = np.asarray(dense_jacobian(problem, params))
    return problem, params, lin, J


def _columns(problem, params):
    nc = params.cameras.size
    return nc


def test_blocks_equal_the_dense_jacobian(setup):
    problem, params, lin, J = setup
    n_obs, r, dc = lin.jacobian.reduced[0].shape
    nc = _columns(problem, params)
    for k in range(n_obs):
        c, p = int(problem.camera_index[k]), int(problem.point_index[k])
        rows = slice(k * r, (k + 1) * r)
        np.testing.assert_allclose(lin.jacobian.reduced[0][k], J[rows, c * dc:(c + 1) * dc], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(lin.jacobian.points[k], J[rows, nc + 3 * p: nc + 3 * p + 3], rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(lin.residuals.reshape(-1), jaxba.residuals(problem, params).reshape(-1))


def test_normal_equation_blocks_equal_dense_products(setup):
    problem, params, lin, J = setup
    r = np.asarray(lin.residuals).reshape(-1)
    H, g = J.T @ J, J.T @ r
    H_sparse = np.asarray(jaxba.normal_matrix_bcoo(problem, lin).todense())
    np.testing.assert_allclose(H_sparse, H, rtol=1e-9, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(np.asarray(jaxba.normal_matrix_bcsr(problem, lin).todense()), H_sparse, rtol=1e-12)
    np.testing.assert_allclose(flat_tangent(lin.gradient), g, rtol=1e-9, atol=1e-9)
    JTr = eqx.filter_jit(lambda J, y: J.rmv(y))(lin.jacobian, lin.residuals)
    np.testing.assert_allclose(flat_tangent(JTr), g, rtol=1e-9, atol=1e-9)


def test_bcoo_and_products_equal_dense(setup):
    problem, params, lin, J = setup
    np.testing.assert_allclose(np.asarray(jaxba.jacobian_bcoo(problem, lin).todense()), J, rtol=1e-10, atol=1e-9)
    x = np.random.default_rng(0).standard_normal(J.shape[1])
    Jx = eqx.filter_jit(lambda J, x: J.mv(x))(lin.jacobian, tangent_from_flat(problem.structure, x))
    np.testing.assert_allclose(np.asarray(Jx).ravel(), J @ x, rtol=1e-9, atol=1e-8)


def test_se3_blocks_are_tangent_derivatives():
    problem_aa, params_aa = synthetic_problem(seed=2, num_cameras=3, num_points=6)
    q = jax.vmap(jaxba.so3_exp)(params_aa.cameras[:, :3])
    cams = jnp.concatenate([q, params_aa.cameras[:, 3:]], axis=1)
    problem = jaxba.Problem.build(jaxba.SnavelySE3Reprojection(), problem_aa.camera_index,
                                  problem_aa.point_index, problem_aa.observations)
    params = jaxba.BAParams(cams, params_aa.points)
    lin = linearize(problem, params)
    assert lin.jacobian.reduced[0].shape[-1] == 9
    k, h = 4, 1e-6
    c, p = int(problem.camera_index[k]), int(problem.point_index[k])
    f = lambda d: problem.residual(problem.camera_manifold.retract(cams[c], d), params.points[p], problem.observations[k])
    central = jax.jit(jax.vmap(lambda e: (f(h * e) - f(-h * e)) / (2 * h)))  # one jitted call, not 18 eager ones
    fd = np.asarray(central(jnp.eye(9))).T
    np.testing.assert_allclose(lin.jacobian.reduced[0][k], fd, rtol=1e-5, atol=1e-4)
