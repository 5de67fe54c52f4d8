import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

import jaxba


def _snavely_numpy(camera, X):
    P = Rotation.from_rotvec(camera[:3]).apply(X) + camera[3:6]
    p = -P[:2] / P[2]
    r2 = p @ p
    return camera[6] * (1 + camera[7] * r2 + camera[8] * r2 * r2) * p


def test_snavely_projection_matches_the_bal_formula():
    camera = np.array([0.1, -0.2, 0.05, 0.3, -0.1, -5.0, 500.0, -0.1, 0.02])
    X = np.array([0.2, 0.4, -1.0])
    np.testing.assert_allclose(jaxba.snavely_project(jnp.asarray(camera), jnp.asarray(X)),
                               _snavely_numpy(camera, X), rtol=1e-13)


def test_point_behind_camera_keeps_its_residual():
    camera = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 500.0, 0.0, 0.0])
    behind = jnp.array([0.1, 0.2, 3.0])  # P_z > 0: behind a camera that looks down -z
    r = jaxba.SnavelyReprojection()(camera, behind, jnp.zeros(2))
    np.testing.assert_allclose(r, _snavely_numpy(np.array(camera), np.array(behind)))
    assert np.all(r != 0)


def test_se3_camera_equals_angle_axis_camera():
    camera = np.array([0.1, -0.2, 0.05, 0.3, -0.1, -5.0, 500.0, -0.1, 0.02])
    q = jaxba.so3_exp(jnp.asarray(camera[:3]))
    camera_se3 = jnp.concatenate([q, jnp.asarray(camera[3:])])
    X, obs = jnp.array([0.2, 0.4, -1.0]), jnp.array([3.0, -4.0])
    np.testing.assert_allclose(jaxba.SnavelySE3Reprojection()(camera_se3, X, obs),
                               jaxba.SnavelyReprojection()(jnp.asarray(camera), X, obs), rtol=1e-12)


def test_pinhole_looks_down_plus_z():
    model = jaxba.PinholeReprojection(fx=400.0, fy=410.0, cx=320.0, cy=240.0)
    camera = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    r = model(camera, jnp.array([0.5, -0.25, 2.0]), jnp.zeros(2))
    np.testing.assert_allclose(r, [320 + 400 * 0.25, 240 - 410 * 0.125])
    # Intrinsics are traced fields: the residual is differentiable in them.
    g = jax.grad(lambda m: jnp.sum(m(camera, jnp.array([0.5, -0.25, 2.0]), jnp.zeros(2))))(model)
    np.testing.assert_allclose([g.fx, g.fy, g.cx, g.cy], [0.25, -0.125, 1.0, 1.0])


def _snavely_cameras():
    """BAL cameras whose rotations take both sides of the small-angle threshold (θ² = √eps,
    θ ≈ 1.2e-4), one near π, and random ones."""
    rng = np.random.default_rng(4)
    rotations = [np.zeros(3), [1e-9, -2e-9, 0.5e-9], [1e-4, 0.0, 0.0], [2e-4, -1e-4, 0.0],
                 (np.pi - 1e-6) * np.array([0.0, 0.6, 0.8]), *rng.normal(0.0, 0.8, (5, 3))]
    cameras = np.array([[*w, 0.3, -0.1, -5.0, 500.0, -0.1, 0.02] for w in rotations])
    cameras[5:, 3:6] += rng.normal(0.0, 0.3, (5, 3))
    points = rng.normal(0.0, 0.7, (len(cameras), 3))
    return cameras, points, rng.normal(0.0, 50.0, (len(cameras), 2))


@jax.jit
def _closed_form_and_autodiff(cameras, points, observations):
    model = jaxba.SnavelyReprojection()
    closed = jax.vmap(model.value_and_jacobians)(cameras, points, observations)
    value = jax.vmap(model)(cameras, points, observations)
    autodiff = jax.vmap(jax.jacrev(model, argnums=(0, 1)))(cameras, points, observations)
    # Second derivatives, which an UnrolledAdjoint or a gradient through jaxba.linearize takes.
    second = jax.vmap(jax.jacfwd(lambda c, p, o: model.value_and_jacobians(c, p, o)[1], argnums=(0, 1)))(
        cameras, points, observations)
    second_autodiff = jax.vmap(jax.jacfwd(jax.jacrev(model, argnums=(0, 1)), argnums=(0, 1)))(cameras, points, observations)
    return closed, value, autodiff, second, second_autodiff


def test_snavely_closed_form_jacobians_equal_autodiff_and_finite_differences():
    cameras, points, observations = _snavely_cameras()
    (r, (J_camera, J_point)), value, (A_camera, A_point), second, second_autodiff = _closed_form_and_autodiff(
        cameras, points, observations)
    # The residual is __call__'s to rounding (the rotation's coefficients come through
    # snavely_camera_constants, which XLA may fuse and contract differently).
    np.testing.assert_allclose(r, value, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(J_camera, A_camera, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(J_point, A_point, rtol=1e-10, atol=1e-9)
    for got, want in zip(jax.tree_util.tree_leaves(second), jax.tree_util.tree_leaves(second_autodiff)):
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-6)
    # Central differences of the NumPy formula, an oracle independent of JAX.
    k = 7
    h = 1e-6 * np.maximum(1.0, np.abs(cameras[k]))
    fd = np.stack([(_snavely_numpy(cameras[k] + h[i] * e, points[k]) - _snavely_numpy(cameras[k] - h[i] * e, points[k]))
                   / (2 * h[i]) for i, e in enumerate(np.eye(9))], axis=1)
    np.testing.assert_allclose(J_camera[k], fd, rtol=1e-6, atol=1e-4)
    # float32 in, float32 out.
    r32, (J32, _) = jax.jit(jax.vmap(jaxba.SnavelyReprojection().value_and_jacobians))(
        *(jnp.asarray(x, jnp.float32) for x in (cameras, points, observations)))
    assert r32.dtype == J32.dtype == jnp.float32
