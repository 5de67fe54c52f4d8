import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxba
from jaxba import _geometry as geo


def _angle_axes():
    rng = np.random.default_rng(0)
    near_pi = np.pi - 1e-6
    return [
        np.zeros(3),
        np.array([1e-9, -2e-9, 0.5e-9]),
        np.array([1e-4, 0.0, 0.0]),
        *rng.normal(0, 1.0, (5, 3)),
        near_pi * np.array([0.0, 0.0, 1.0]),
        near_pi * np.array([1.0, 2.0, -2.0]) / 3.0,
        np.pi * np.array([0.6, 0.0, 0.8]),
    ]


@pytest.mark.parametrize("w", _angle_axes())
def test_angle_axis_rotate_matches_scipy(w):
    p = np.array([0.3, -1.2, 2.5])
    expected = Rotation.from_rotvec(w).apply(p)
    np.testing.assert_allclose(jaxba.angle_axis_rotate(jnp.asarray(w), jnp.asarray(p)), expected, atol=1e-12)
    np.testing.assert_allclose(jaxba.angle_axis_to_matrix(jnp.asarray(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("w", [np.zeros(3), np.array([1e-9, 0, 0]), np.array([0.3, -0.2, 0.1]),
                               (np.pi - 1e-6) * np.array([0.0, 0.6, 0.8])])
def test_angle_axis_gradient_is_finite_and_matches_finite_differences(w):
    p = jnp.array([0.3, -1.2, 2.5])
    J = jax.jacfwd(jaxba.angle_axis_rotate)(jnp.asarray(w), p)
    J_rev = jax.jacrev(jaxba.angle_axis_rotate)(jnp.asarray(w), p)
    assert np.all(np.isfinite(J)) and np.all(np.isfinite(J_rev))
    h = 1e-6
    fd = np.stack([(np.asarray(jaxba.angle_axis_rotate(jnp.asarray(w + h * e), p))
                    - np.asarray(jaxba.angle_axis_rotate(jnp.asarray(w - h * e), p))) / (2 * h)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(J, fd, atol=1e-7)
    np.testing.assert_allclose(J_rev, J, atol=1e-12)
    # The second derivative (used by implicit differentiation) is finite at zero too.
    H = jax.hessian(lambda w: jaxba.angle_axis_rotate(w, p)[0])(jnp.asarray(w))
    assert np.all(np.isfinite(H))


def _wxyz(rotation):
    x, y, z, w = rotation.as_quat()
    return np.array([w, x, y, z])


@pytest.mark.parametrize("w", _angle_axes())
def test_so3_exp_log_match_scipy(w):
    q = jaxba.so3_exp(jnp.asarray(w))
    expected = _wxyz(Rotation.from_rotvec(w))
    assert np.allclose(q, expected, atol=1e-12) or np.allclose(q, -expected, atol=1e-12)
    # log returns the rotation vector of angle in [0, π]: compare rotations, not vectors, at π.
    np.testing.assert_allclose(Rotation.from_rotvec(np.array(jaxba.so3_log(q))).as_matrix(),
                               Rotation.from_rotvec(w).as_matrix(), atol=1e-9)
    if np.linalg.norm(w) < np.pi - 1e-3:
        np.testing.assert_allclose(jaxba.so3_log(q), w, atol=1e-10)


def test_so3_compose_act_inverse():
    r1, r2 = Rotation.from_rotvec([0.2, -0.4, 0.9]), Rotation.from_rotvec([-1.1, 0.3, 0.2])
    q1, q2 = jnp.asarray(_wxyz(r1)), jnp.asarray(_wxyz(r2))
    p_np = np.array([1.0, 2.0, -0.5])
    p = jnp.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(jaxba.so3_act(jaxba.so3_compose(q1, q2), p), (r1 * r2).apply(p_np), atol=1e-12)
    np.testing.assert_allclose(jaxba.so3_act(jaxba.so3_inverse(q1), jaxba.so3_act(q1, p)), p, atol=1e-12)
    np.testing.assert_allclose(geo.so3_to_matrix(q1), r1.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(jaxba.so3_retract(q1, jnp.zeros(3)), q1, atol=1e-15)


def test_so3_from_matrix_inverts_so3_to_matrix_near_every_branch():
    """Shepperd's four formulas, each chosen somewhere (angles near 0, π/2 and π about each axis),
    under jit and vmap: the quaternion of the matrix, with w ≥ 0."""
    angle_axes = np.array([*_angle_axes(), [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [np.pi / 2, 0, 0]])
    expected = np.array([_wxyz(Rotation.from_rotvec(w)) for w in angle_axes])
    expected *= np.where(expected[:, :1] < 0, -1.0, 1.0)
    matrices = np.array([Rotation.from_rotvec(w).as_matrix() for w in angle_axes])
    q = np.asarray(jax.jit(jax.vmap(geo.so3_from_matrix))(jnp.asarray(matrices)))
    at_pi = np.abs(expected[:, 0]) < 1e-6  # q and -q both have w ≈ 0 there
    np.testing.assert_allclose(q[~at_pi], expected[~at_pi], atol=1e-12)
    np.testing.assert_allclose(np.abs(np.sum(q[at_pi] * expected[at_pi], axis=1)), 1.0, atol=1e-12)
    assert (q[:, 0] >= 0).all()


def test_se3_exp_log_roundtrip_and_action():
    rng = np.random.default_rng(3)
    # log is the principal branch (rotation angle in [0, π]), so keep |phi| < π.
    for xi in [np.zeros(6), np.array([1e-9, 0, 0, 1e-9, 0, 0]), *rng.normal(0, 0.8, (4, 6))]:
        assert np.linalg.norm(xi[3:]) < np.pi
        T = jaxba.se3_exp(jnp.asarray(xi))
        np.testing.assert_allclose(jaxba.se3_log(T), xi, atol=1e-9)
        J = jax.jacfwd(jaxba.se3_exp)(jnp.asarray(xi))
        assert np.all(np.isfinite(J))
    T1 = jaxba.se3_exp(jnp.asarray(rng.normal(0, 1, 6)))
    T2 = jaxba.se3_exp(jnp.asarray(rng.normal(0, 1, 6)))
    p = jnp.array([0.1, -0.3, 2.0])
    np.testing.assert_allclose(jaxba.se3_act(jaxba.se3_compose(T1, T2), p),
                               jaxba.se3_act(T1, jaxba.se3_act(T2, p)), atol=1e-12)
    np.testing.assert_allclose(jaxba.se3_act(jaxba.se3_inverse(T1), jaxba.se3_act(T1, p)), p, atol=1e-12)
    # Retraction by a small step moves the point by the action's derivative (finite differences).
    delta = 1e-6 * jnp.array([1.0, -2.0, 0.5, 0.3, 0.2, -0.1])
    moved = jaxba.se3_act(jaxba.se3_retract(T1, delta), p) - jaxba.se3_act(T1, p)
    J = jax.jacfwd(lambda d: jaxba.se3_act(jaxba.se3_retract(T1, d), p))(jnp.zeros(6))
    np.testing.assert_allclose(moved, J @ delta, atol=1e-11)


def test_geometry_under_vmap_and_jit():
    w = jnp.asarray(np.random.default_rng(1).normal(0, 1, (7, 3)))
    p = jnp.ones((7, 3))
    out = jax.jit(jax.vmap(jaxba.angle_axis_rotate))(w, p)
    np.testing.assert_allclose(out, Rotation.from_rotvec(np.array(w)).apply(np.ones((7, 3))), atol=1e-12)
