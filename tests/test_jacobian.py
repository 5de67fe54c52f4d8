import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
import equinox as eqx

from helpers import dense_jacobian, flat_tangent, linearize, perturbed, synthetic_bal, synthetic_problem, tangent_from_flat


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


class _ReverseMode(jaxba.SnavelyReprojection):
    value_and_jacobians = None


class _Doubled(jaxba.SnavelyReprojection):
    """Overrides __call__ only: its inherited closed form is another residual's Jacobian."""

    def __call__(self, camera, point, observation):
        return 2.0 * super().__call__(camera, point, observation)


class _DoubledReverse(_Doubled):
    value_and_jacobians = None


class _OwnClosedForm(jaxba.SnavelyReprojection):
    """Overrides __call__ and value_and_jacobians: linearized by its own closed form, not by the
    per-camera constants it inherits (which are the undoubled residual's)."""

    def __call__(self, camera, point, observation):
        return 2.0 * super().__call__(camera, point, observation)

    def value_and_jacobians(self, camera, point, observation):
        r, (J_camera, J_point) = super().value_and_jacobians(camera, point, observation)
        return 2.0 * r, (2.0 * J_camera, 2.0 * J_point)


class _NoConstants(jaxba.SnavelyReprojection):
    camera_constants = None


def test_closed_form_jacobians_takes_the_constants_only_from_the_class_of_the_closed_form():
    from jaxba._jacobian import closed_form_jacobians

    snavely = jaxba.SnavelyReprojection()
    constants, value_and_jacobians = closed_form_jacobians(snavely)
    assert constants == snavely.camera_constants
    assert value_and_jacobians == snavely.value_and_jacobians_from_constants
    for residual in (_OwnClosedForm(), _NoConstants()):
        assert closed_form_jacobians(residual) == (None, residual.value_and_jacobians)
    assert closed_form_jacobians(_ReverseMode()) is None
    assert closed_form_jacobians(_Doubled()) is None


@jax.jit
def _linearizations(closed, reverse, doubled, doubled_reverse, params):
    from jaxba._jacobian import linearize as linearize_blocks

    return (linearize_blocks(closed, params), linearize_blocks(reverse, params),
            linearize_blocks(closed, params, chunk_size=16), linearize_blocks(doubled, params),
            linearize_blocks(doubled_reverse, params))


def test_closed_form_linearization_equals_jacrev_with_fixed_rows_weights_loss_and_chunks():
    import dataclasses

    cam, pt, obs, cameras, points = synthetic_bal(seed=6, num_cameras=4, num_points=15, obs_fraction=0.8)
    weights = np.random.default_rng(2).uniform(0.5, 2.0, len(cam))
    closed = jaxba.Problem.build(jaxba.SnavelyReprojection(), cam, pt, obs, loss=jaxba.CauchyLoss(2.0),
                                 weights=weights, fixed={"cameras": jaxba.Fix(rows=[0]), "points": jaxba.Fix(rows=[3])})
    params = perturbed(jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points)))
    reverse, doubled, doubled_reverse = (dataclasses.replace(closed, residual=r)
                                         for r in (_ReverseMode(), _Doubled(), _DoubledReverse()))
    lin, lin_reverse, lin_chunked, lin_doubled, lin_doubled_reverse = _linearizations(
        closed, reverse, doubled, doubled_reverse, params)
    for got, want in zip(jax.tree_util.tree_leaves(lin), jax.tree_util.tree_leaves(lin_reverse)):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
    for got, want in zip(jax.tree_util.tree_leaves(lin_chunked), jax.tree_util.tree_leaves(lin)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.all(np.asarray(lin.jacobian.reduced[0])[np.asarray(closed.camera_index) == 0] == 0)  # fixed camera
    # A subclass that overrides __call__ alone is linearized by jacrev of its own residual, not
    # by the closed form it inherits.
    # (The same jacrev twice in one program: XLA may round the two apart, at -O0 by 1e-13.)
    for got, want in zip(jax.tree_util.tree_leaves(lin_doubled), jax.tree_util.tree_leaves(lin_doubled_reverse)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert not np.allclose(lin_doubled.jacobian.points, lin.jacobian.points)
