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
