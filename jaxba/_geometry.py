"""Rotations and rigid motions: angle-axis, SO(3) and SE(3) on quaternion storage, and SE(2).

Conventions (one place, so that every caller agrees):

- an angle-axis vector ``w`` (3,) rotates by ``|w|`` radians about ``w/|w|`` (Rodrigues);
- a unit quaternion is stored scalar first, ``q = (qw, qx, qy, qz)``;
- an SE(3) element is stored as 7 numbers, ``(qw, qx, qy, qz, tx, ty, tz)``, and acts as
  ``p -> R(q) p + t``;
- tangent vectors of SE(3) are ``(rho, phi)`` = (translational, rotational) parts, 6 numbers;
- ``retract(x, delta) = x * exp(delta)`` (a right perturbation), the same for SO(3) and SE(3);
- a planar pose (SE(2)) is ``(x, y, θ)``, its tangent ``(v_x, v_y, ω)`` (GTSAM's ``Pose2``).

Every function here handles one element; ``jax.vmap`` batches them. Small-angle branches use
Taylor expansions behind a ``jnp.where`` whose untaken side is evaluated at a safe argument, so
that values *and* gradients stay finite at the zero rotation.
"""

from typing import Optional

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float


def _small_angle_threshold(dtype) -> float:
    # Below sqrt(eps) in theta^2 the next Taylor term (theta^4/120) is below eps, so the
    # truncated series is exact to working precision.
    return float(jnp.finfo(dtype).eps) ** 0.5


def _rodrigues_coefficients(theta2):
    """Return ``(cos θ, sin θ / θ, (1 - cos θ) / θ²)`` as smooth functions of ``θ²``."""
    small = theta2 < _small_angle_threshold(theta2.dtype)
    safe_theta2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe_theta2)
    cos_theta = jnp.where(small, 1.0 - theta2 / 2.0, jnp.cos(theta))
    sinc = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    one_minus_cos_over_theta2 = jnp.where(
        small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe_theta2
    )
    return cos_theta, sinc, one_minus_cos_over_theta2


def angle_axis_rotate(
    angle_axis: Float[Array, "3"], p: Float[Array, "3"]
) -> Float[Array, "3"]:
    """Rotate the point ``p`` by the angle-axis vector ``angle_axis`` (Rodrigues' formula).

    Finite, with finite derivatives of every order used by Gauss-Newton, at zero rotation.
    """
    theta2 = jnp.dot(angle_axis, angle_axis)
    return _rodrigues(angle_axis, p, *_rodrigues_coefficients(theta2))


def _rodrigues(angle_axis, p, cos_theta, sinc, c2):
    return cos_theta * p + sinc * jnp.cross(angle_axis, p) + c2 * jnp.dot(angle_axis, p) * angle_axis


def angle_axis_coefficients(angle_axis: Float[Array, "3"]) -> Float[Array, "5"]:
    """``(θ², cos θ, sin θ/θ, (1 - cos θ)/θ², (θ - sin θ)/θ³)`` for ``θ = |angle_axis|``: what
    Rodrigues' formula and the left Jacobian of SO(3) need besides the vector itself, as smooth
    functions of ``θ²`` (series below the small-angle threshold). A camera's rotation computes
    them once for all of its points (`angle_axis_rotate_with_jacobians`)."""
    theta2 = jnp.dot(angle_axis, angle_axis)
    cos_theta, sinc, c2 = _rodrigues_coefficients(theta2)
    small = theta2 < _small_angle_threshold(theta2.dtype)
    # (θ - sin θ)/θ³ = (1 - sinc)/θ²; its series below the threshold, as in _rodrigues_coefficients.
    c3 = jnp.where(small, 1.0 / 6.0 - theta2 / 120.0, (1.0 - sinc) / jnp.where(small, 1.0, theta2))
    return jnp.stack([theta2, cos_theta, sinc, c2, c3])


def small_matmul(A: Float[Array, "m k"], B: Float[Array, "k n"]) -> Float[Array, "m n"]:
    """``A @ B`` for matrices of a few rows, as a sum of ``k`` outer products. Under ``vmap``,
    ``@`` of 3×3 matrices becomes a batched dot, which XLA:CPU runs as a loop of tiny dot
    products; the sum fuses with its neighbours instead (the closed-form BAL Jacobian: about 10
    of the 55-60 ms of a linearization of problem-16)."""
    return sum(A[:, k, None] * B[None, k, :] for k in range(A.shape[1]))


def angle_axis_rotate_with_jacobians(angle_axis: Float[Array, "3"], p: Float[Array, "3"],
                                     coefficients: Optional[Float[Array, "5"]] = None):
    """``(R p, ∂(R p)/∂angle_axis, R)`` for ``R = R(angle_axis)``, in closed form.

    ``R(w + δ) ≈ exp(J_l(w) δ) R(w)`` with the left Jacobian of SO(3)
    ``J_l = I + (1 - cos θ)/θ² W + (θ - sin θ)/θ³ W²`` (``W = hat(w)``, ``W² = w wᵀ - θ² I``), so
    ``∂(R p)/∂w = -hat(R p) J_l``. ``R p`` is `angle_axis_rotate`'s to rounding. `coefficients`
    are `angle_axis_coefficients(angle_axis)`, computed here if not given."""
    if coefficients is None:
        coefficients = angle_axis_coefficients(angle_axis)
    theta2, cos_theta, sinc, c2, c3 = (coefficients[i] for i in range(5))
    rotated = _rodrigues(angle_axis, p, cos_theta, sinc, c2)
    W = hat(angle_axis)
    eye = jnp.eye(3, dtype=p.dtype)
    ww = jnp.outer(angle_axis, angle_axis)
    R = cos_theta * eye + sinc * W + c2 * ww
    left_jacobian = eye + c2 * W + c3 * (ww - theta2 * eye)
    return rotated, small_matmul(-hat(rotated), left_jacobian), R


def hat(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The skew-symmetric matrix with ``hat(w) @ v == cross(w, v)``."""
    zero = jnp.zeros_like(w[0])
    return jnp.stack(
        [
            jnp.stack([zero, -w[2], w[1]]),
            jnp.stack([w[2], zero, -w[0]]),
            jnp.stack([-w[1], w[0], zero]),
        ]
    )


def angle_axis_to_matrix(angle_axis: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The rotation matrix of an angle-axis vector."""
    theta2 = jnp.dot(angle_axis, angle_axis)
    cos_theta, sinc, c2 = _rodrigues_coefficients(theta2)
    eye = jnp.eye(3, dtype=angle_axis.dtype)
    return cos_theta * eye + sinc * hat(angle_axis) + c2 * jnp.outer(angle_axis, angle_axis)


# ---------------------------------------------------------------------------------------
# SO(3) on unit quaternions (qw, qx, qy, qz)
# ---------------------------------------------------------------------------------------


def so3_identity(dtype=jnp.float64) -> Float[Array, "4"]:
    return jnp.array([1.0, 0.0, 0.0, 0.0], dtype=dtype)


def so3_exp(phi: Float[Array, "3"]) -> Float[Array, "4"]:
    """The unit quaternion of the rotation vector ``phi``."""
    theta2 = jnp.dot(phi, phi)
    small = theta2 < _small_angle_threshold(phi.dtype)
    safe_theta = jnp.sqrt(jnp.where(small, jnp.ones_like(theta2), theta2))
    half_theta = 0.5 * safe_theta
    # sin(θ/2)/θ and cos(θ/2), Taylor-expanded near zero.
    sin_half_over_theta = jnp.where(
        small, 0.5 - theta2 / 48.0, jnp.sin(half_theta) / safe_theta
    )
    cos_half = jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(half_theta))
    return jnp.concatenate([cos_half[None], sin_half_over_theta * phi])


def so3_log(q: Float[Array, "4"]) -> Float[Array, "3"]:
    """The rotation vector of a unit quaternion, with angle in ``[0, π]``."""
    # q and -q are the same rotation; pick the representative with qw >= 0 so that the angle
    # 2·atan2(|v|, w) lies in [0, π].
    q = jnp.where(q[0] < 0, -q, q)
    w, v = q[0], q[1:]
    norm_v2 = jnp.dot(v, v)
    small = norm_v2 < _small_angle_threshold(q.dtype)
    safe_norm_v = jnp.sqrt(jnp.where(small, jnp.ones_like(norm_v2), norm_v2))
    # Near zero, 2·atan2(|v|, w)/|v| -> 2/w · (1 - |v|²/(3w²)).
    scale = jnp.where(
        small,
        2.0 / w * (1.0 - norm_v2 / (3.0 * w * w)),
        2.0 * jnp.arctan2(safe_norm_v, w) / safe_norm_v,
    )
    return scale * v


def so3_compose(q1: Float[Array, "4"], q2: Float[Array, "4"]) -> Float[Array, "4"]:
    """The Hamilton product ``q1 ⊗ q2`` (apply ``q2`` first, then ``q1``)."""
    w1, x1, y1, z1 = q1
    w2, x2, y2, z2 = q2
    return jnp.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def so3_inverse(q: Float[Array, "4"]) -> Float[Array, "4"]:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def so3_act(q: Float[Array, "4"], p: Float[Array, "3"]) -> Float[Array, "3"]:
    """Rotate ``p`` by the unit quaternion ``q``."""
    w, v = q[0], q[1:]
    uv = 2.0 * jnp.cross(v, p)
    return p + w * uv + jnp.cross(v, uv)


def so3_to_matrix(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    return jnp.stack([so3_act(q, e) for e in jnp.eye(3, dtype=q.dtype)], axis=1)


def so3_from_matrix(R: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """The unit quaternion ``(w, x, y, z)``, ``w ≥ 0``, of a rotation matrix. Shepperd's method:
    each of the four rows below is ``4·q_k·q``; the one whose ``q_k²`` is largest is divided by
    its norm, so no small number is ever divided by."""
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    rows = jnp.stack([
        jnp.stack([1 + trace, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.stack([R[2, 1] - R[1, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 - R[0, 0] + R[1, 1] - R[2, 2], R[1, 2] + R[2, 1]]),
        jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 - R[0, 0] - R[1, 1] + R[2, 2]]),
    ])
    q = rows[jnp.argmax(jnp.stack([trace, R[0, 0], R[1, 1], R[2, 2]]))]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def so3_retract(q: Float[Array, "4"], delta: Float[Array, "3"]) -> Float[Array, "4"]:
    """``q ⊗ exp(delta)``, renormalised so that rounding never drifts off the unit sphere."""
    out = so3_compose(q, so3_exp(delta))
    return out / jnp.linalg.norm(out)


# ---------------------------------------------------------------------------------------
# SE(3) on (qw, qx, qy, qz, tx, ty, tz)
# ---------------------------------------------------------------------------------------


def se3_identity(dtype=jnp.float64) -> Float[Array, "7"]:
    return jnp.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=dtype)


def _se3_left_jacobian_coefficients(theta2):
    """``((1 - cos θ)/θ², (θ - sin θ)/θ³)`` as smooth functions of ``θ²``."""
    small = theta2 < _small_angle_threshold(theta2.dtype)
    safe_theta2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe_theta2)
    a = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / safe_theta2)
    b = jnp.where(
        small, 1.0 / 6.0 - theta2 / 120.0, (theta - jnp.sin(theta)) / (safe_theta2 * theta)
    )
    return a, b


def se3_exp(xi: Float[Array, "6"]) -> Float[Array, "7"]:
    """The group element of the tangent vector ``xi = (rho, phi)``."""
    rho, phi = xi[:3], xi[3:]
    a, b = _se3_left_jacobian_coefficients(jnp.dot(phi, phi))
    phi_cross_rho = jnp.cross(phi, rho)
    t = rho + a * phi_cross_rho + b * jnp.cross(phi, phi_cross_rho)
    return jnp.concatenate([so3_exp(phi), t])


def se3_log(T: Float[Array, "7"]) -> Float[Array, "6"]:
    """The tangent vector ``(rho, phi)`` of a group element (inverse of ``se3_exp``)."""
    phi = so3_log(T[:4])
    t = T[4:]
    theta2 = jnp.dot(phi, phi)
    small = theta2 < _small_angle_threshold(T.dtype)
    safe_theta2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(safe_theta2)
    # V⁻¹ = I - ½ φ^ + c φ^², with c = (1 - θ sin θ / (2(1 - cos θ))) / θ².
    c = jnp.where(
        small,
        1.0 / 12.0 + theta2 / 720.0,
        (1.0 - theta * jnp.sin(theta) / (2.0 * (1.0 - jnp.cos(theta)))) / safe_theta2,
    )
    phi_cross_t = jnp.cross(phi, t)
    rho = t - 0.5 * phi_cross_t + c * jnp.cross(phi, phi_cross_t)
    return jnp.concatenate([rho, phi])


def se3_compose(T1: Float[Array, "7"], T2: Float[Array, "7"]) -> Float[Array, "7"]:
    """``T1 ∘ T2``: apply ``T2`` first."""
    q = so3_compose(T1[:4], T2[:4])
    t = so3_act(T1[:4], T2[4:]) + T1[4:]
    return jnp.concatenate([q, t])


def se3_inverse(T: Float[Array, "7"]) -> Float[Array, "7"]:
    q_inv = so3_inverse(T[:4])
    return jnp.concatenate([q_inv, -so3_act(q_inv, T[4:])])


def se3_act(T: Float[Array, "7"], p: Float[Array, "3"]) -> Float[Array, "3"]:
    """``R p + t``."""
    return so3_act(T[:4], p) + T[4:]


def se3_retract(T: Float[Array, "7"], delta: Float[Array, "6"]) -> Float[Array, "7"]:
    """``T ∘ exp(delta)``, with the rotation renormalised."""
    out = se3_compose(T, se3_exp(delta))
    q = out[:4] / jnp.linalg.norm(out[:4])
    return jnp.concatenate([q, out[4:]])


def angle_axis_to_quaternion(angle_axis: Float[Array, "3"]) -> Float[Array, "4"]:
    return so3_exp(angle_axis)


def quaternion_to_angle_axis(q: Float[Array, "4"]) -> Float[Array, "3"]:
    return so3_log(q)


# ---------------------------------------------------------------------------------------
# SE(2) on (x, y, theta)
# ---------------------------------------------------------------------------------------


def _se2_v_coefficients(theta):
    """``(sin θ/θ, (1 - cos θ)/θ)``, the entries of SE(2)'s ``V(θ)``, smooth at zero."""
    theta2 = theta * theta
    small = theta2 < _small_angle_threshold(theta.dtype)
    safe = jnp.where(small, jnp.ones_like(theta), theta)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(safe) / safe)
    b = jnp.where(small, theta / 2.0 - theta * theta2 / 24.0, (1.0 - jnp.cos(safe)) / safe)
    return a, b


def se2_compose(T1: Float[Array, "3"], T2: Float[Array, "3"]) -> Float[Array, "3"]:
    """``T1 ∘ T2`` for poses ``(x, y, θ)``: apply ``T2`` first."""
    c, s = jnp.cos(T1[2]), jnp.sin(T1[2])
    return jnp.stack([T1[0] + c * T2[0] - s * T2[1], T1[1] + s * T2[0] + c * T2[1], T1[2] + T2[2]])


def se2_inverse(T: Float[Array, "3"]) -> Float[Array, "3"]:
    c, s = jnp.cos(T[2]), jnp.sin(T[2])
    return jnp.stack([-c * T[0] - s * T[1], s * T[0] - c * T[1], -T[2]])


def se2_exp(xi: Float[Array, "3"]) -> Float[Array, "3"]:
    """The pose of the tangent vector ``xi = (v_x, v_y, ω)``: ``t = V(ω)·v``, ``θ = ω``."""
    a, b = _se2_v_coefficients(xi[2])
    return jnp.stack([a * xi[0] - b * xi[1], b * xi[0] + a * xi[1], xi[2]])


def se2_log(T: Float[Array, "3"]) -> Float[Array, "3"]:
    """The tangent vector ``(v_x, v_y, ω)`` of a pose, ``ω`` wrapped into ``(-π, π]`` and
    ``v = V(ω)⁻¹·t`` (GTSAM's ``Pose2::Logmap``)."""
    theta = jnp.arctan2(jnp.sin(T[2]), jnp.cos(T[2]))
    a, b = _se2_v_coefficients(theta)
    det = a * a + b * b
    return jnp.stack([(a * T[0] + b * T[1]) / det, (-b * T[0] + a * T[1]) / det, theta])


def se2_retract(T: Float[Array, "3"], delta: Float[Array, "3"]) -> Float[Array, "3"]:
    """``T ∘ exp(delta)``."""
    return se2_compose(T, se2_exp(delta))


def unit_quaternion(q) -> np.ndarray:
    """``q / ‖q‖`` on the host, scaled by its largest entry first so that entries near the ends
    of the float range (1e308, whose norm overflows to inf) give the unit quaternion they stand
    for; zeros for a zero or non-finite `q`, which callers refuse."""
    q = np.asarray(q, dtype=np.float64)
    scale = np.max(np.abs(q))
    if not (np.isfinite(scale) and scale > 0):
        return np.zeros_like(q)
    q = q / scale
    return q / np.linalg.norm(q)
