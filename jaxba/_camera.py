"""Camera models: the residual of one observation, for the BAL/Snavely, pinhole and COLMAP
cameras.

A residual is a pure function ``residual(camera, point, observation) -> r`` of one observation;
jaxba gathers and vmaps it. Each residual class names the update rule of its camera rows in
``camera_manifold`` and, where it is fixed, their stored dimension in ``camera_dim`` (which lets
`Problem.build` know the problem's `Structure` without an example of the parameters).
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._colmap_cameras import colmap_distort_to_pixels, colmap_model_params
from ._geometry import (angle_axis_coefficients, angle_axis_rotate, angle_axis_rotate_with_jacobians, hat, se3_act,
                        se3_compose, small_matmul, so3_to_matrix)
from ._manifold import AbstractManifold, Euclidean, SE3Prefix


def snavely_distort_project(p_cam: Float[Array, "3"], f, k1, k2) -> Float[Array, "2"]:
    """Bundler's projection: the camera looks down -z, ``p = -P[:2]/P[2]``, and
    ``pixel = f·(1 + k1·|p|² + k2·|p|⁴)·p``.

    Points behind the camera (``P[2] > 0``) still get a residual, as in Ceres' BAL example; a
    point exactly on the camera plane gives a non-finite residual, which the solver treats as a
    failed step.
    """
    p, r2, distortion = _snavely_distortion(p_cam, k1, k2)
    return f * distortion * p


def _snavely_distortion(p_cam, k1, k2):
    """``(p, |p|², 1 + k1·|p|² + k2·|p|⁴)`` for ``p = -P[:2]/P[2]``."""
    p = -p_cam[:2] / p_cam[2]
    r2 = jnp.dot(p, p)
    return p, r2, 1.0 + r2 * (k1 + k2 * r2)


def snavely_project(camera: Float[Array, "9"], p_world: Float[Array, "3"]) -> Float[Array, "2"]:
    """Project ``p_world`` with a BAL camera ``(angle_axis(3), t(3), f, k1, k2)``:
    ``P = R(angle_axis)·X + t``."""
    p_cam = angle_axis_rotate(camera[:3], p_world) + camera[3:6]
    return snavely_distort_project(p_cam, camera[6], camera[7], camera[8])


def snavely_camera_constants(camera: Float[Array, "9"]) -> Float[Array, "14"]:
    """What `snavely_value_and_jacobians_from_constants` needs of a BAL camera, the same for
    all of its observations: ``(angle_axis, angle_axis_coefficients(angle_axis), t, f, k1,
    k2)``. Computed once per camera, its cosine and sine are not evaluated per observation."""
    return jnp.concatenate([camera[:3], angle_axis_coefficients(camera[:3]), camera[3:]])


def snavely_value_and_jacobians_from_constants(constants: Float[Array, "14"], p_world: Float[Array, "3"],
                                               observation: Float[Array, "2"]):
    """`snavely_value_and_jacobians` of the camera whose `snavely_camera_constants` are
    `constants`."""
    angle_axis, coefficients, t = constants[:3], constants[3:8], constants[8:11]
    f, k1, k2 = constants[11], constants[12], constants[13]
    rotated, d_rotated, R = angle_axis_rotate_with_jacobians(angle_axis, p_world, coefficients)
    p_cam = rotated + t
    p, r2, distortion = _snavely_distortion(p_cam, k1, k2)
    residual = f * distortion * p - observation
    inv_z = 1.0 / p_cam[2]
    eye = jnp.eye(2, dtype=p.dtype)
    # pixel = f·distortion(|p|²)·p, with ∂distortion/∂p = 2 (k1 + 2 k2 |p|²) p.
    d_pixel_d_p = f * (distortion * eye + jnp.outer(p, 2.0 * (k1 + 2.0 * k2 * r2) * p))
    # p = -P[:2]/P[2]: ∂p/∂P[:2] = -I/P[2], ∂p/∂P[2] = P[:2]/P[2]² = -p/P[2].
    d_pixel_d_P = small_matmul(d_pixel_d_p, jnp.concatenate([-inv_z * eye, (-inv_z * p)[:, None]], axis=1))
    J_camera = jnp.concatenate([small_matmul(d_pixel_d_P, d_rotated), d_pixel_d_P, (distortion * p)[:, None],
                                (f * r2 * p)[:, None], (f * r2 * r2 * p)[:, None]], axis=1)
    return residual, (J_camera, small_matmul(d_pixel_d_P, R))


def snavely_value_and_jacobians(camera: Float[Array, "9"], p_world: Float[Array, "3"],
                                observation: Float[Array, "2"]):
    """``(r, (J_camera, J_point))``: the BAL residual ``snavely_project(camera, p_world) -
    observation`` (to rounding) and its ``2×9`` and ``2×3`` Jacobians, in closed form."""
    return snavely_value_and_jacobians_from_constants(snavely_camera_constants(camera), p_world, observation)


class SnavelyReprojection(eqx.Module):
    """The BAL reprojection error: 9 numbers per camera, ``(angle_axis, t, f, k1, k2)``, all
    Euclidean (the angle-axis is updated by addition, as in Ceres' BAL example)."""

    camera_manifold: AbstractManifold = Euclidean()
    camera_dim: ClassVar[int] = 9
    observation_shape: ClassVar[tuple] = (2,)

    def __call__(self, camera, point, observation):
        return snavely_project(camera, point) - observation

    def value_and_jacobians(self, camera, point, observation):
        """The residual and its Jacobians in the camera's stored coordinates and the point's,
        in closed form (`snavely_value_and_jacobians`). jaxba linearizes with this closed form,
        through `camera_constants` and `value_and_jacobians_from_constants`, instead of
        ``jax.jacrev`` of `__call__`, where the camera rows are `Euclidean` and the problem has
        no parameter groups (`closed_form_jacobians`). A subclass that overrides `__call__` is
        linearized by ``jax.jacrev`` unless it defines this method too, and one that overrides
        this method by it alone unless it also defines the other two."""
        return snavely_value_and_jacobians(camera, point, observation)

    def camera_constants(self, camera):
        """What `value_and_jacobians_from_constants` needs of a camera (see
        `snavely_camera_constants`): jaxba computes it once per camera, not per observation."""
        return snavely_camera_constants(camera)

    def value_and_jacobians_from_constants(self, constants, point, observation):
        """`value_and_jacobians` of the camera whose `camera_constants` are `constants`."""
        return snavely_value_and_jacobians_from_constants(constants, point, observation)


class SnavelySE3Reprojection(eqx.Module):
    """The BAL model with the pose on SE(3): 10 stored numbers per camera,
    ``(qw, qx, qy, qz, tx, ty, tz, f, k1, k2)`` = ``T_cam_world`` then intrinsics; 9 tangent."""

    camera_manifold: AbstractManifold = SE3Prefix()
    camera_dim: ClassVar[int] = 10
    observation_shape: ClassVar[tuple] = (2,)

    def __call__(self, camera, point, observation):
        p_cam = se3_act(camera[:7], point)
        return snavely_distort_project(p_cam, camera[7], camera[8], camera[9]) - observation


class PinholeReprojection(eqx.Module):
    """A pinhole camera with fixed intrinsics, looking down +z (the OpenCV/COLMAP convention).

    Camera rows are ``(angle_axis(3), t(3))`` = ``T_cam_world``; ``fx, fy, cx, cy`` are fields,
    so they are traced (differentiable) values, not parameters of the solve.
    """

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    camera_manifold: AbstractManifold = Euclidean()
    camera_dim: ClassVar[int] = 6
    observation_shape: ClassVar[tuple] = (2,)

    def __init__(self, fx, fy, cx, cy):
        self.fx, self.fy = jnp.asarray(fx), jnp.asarray(fy)
        self.cx, self.cy = jnp.asarray(cx), jnp.asarray(cy)

    def __call__(self, camera, point, observation):
        p_cam = angle_axis_rotate(camera[:3], point) + camera[3:6]
        u = self.fx * p_cam[0] / p_cam[2] + self.cx
        v = self.fy * p_cam[1] / p_cam[2] + self.cy
        return jnp.stack([u, v]) - observation


class PinholeIntrinsicsReprojection(eqx.Module):
    """A pinhole camera whose intrinsics are a parameter group, looking down +z.

    Camera rows are ``(angle_axis(3), t(3))`` = ``T_cam_world``; the row of the group
    ``"intrinsics"`` is ``(fx, fy, cx, cy)``, or ``(fx, fy, cx, cy, k1, k2)`` with
    ``radial=True`` (``p' = p·(1 + k1·|p|² + k2·|p|⁴)`` on the normalised coordinates ``p``).
    Index the group per camera to share one row among the images of one physical camera, or
    give every camera its own row.
    """

    radial: bool = eqx.field(static=True, default=False)
    camera_manifold: AbstractManifold = Euclidean()
    observation_shape: ClassVar[tuple] = (2,)

    def __call__(self, camera, point, observation, intrinsics):
        p_cam = angle_axis_rotate(camera[:3], point) + camera[3:6]
        p = p_cam[:2] / p_cam[2]
        if self.radial:
            r2 = jnp.dot(p, p)
            p = p * (1.0 + r2 * (intrinsics[4] + intrinsics[5] * r2))
        return intrinsics[:2] * p + intrinsics[2:4] - observation


# ---------------------------------------------------------------------------------------
# COLMAP's camera models (jaxba.colmap); the models themselves are in jaxba._colmap_cameras
# ---------------------------------------------------------------------------------------


def colmap_pixels(model: str, p_cam: Float[Array, "3"], intrinsics) -> Float[Array, "2"]:
    """The pixel of the camera-frame point `p_cam` under the COLMAP camera `model` with
    `intrinsics` in COLMAP order: ``(x, y) = P[:2]/P[2]``, distorted and scaled as COLMAP
    does."""
    u, v = colmap_distort_to_pixels(model, p_cam[0] / p_cam[2], p_cam[1] / p_cam[2], intrinsics)
    return jnp.stack([u, v])


class ColmapReprojection(eqx.Module):
    """The reprojection error of one observation under a COLMAP camera model.

    Camera rows are ``(qw, qx, qy, qz, tx, ty, tz)`` = ``T_cam_world`` (retracted on SE(3));
    the row of the group ``"intrinsics"`` is the model's COLMAP parameters in COLMAP order. The
    camera looks down +z: ``x = P[:2]/P[2]`` with ``P = R·X + t``, distorted as COLMAP does,
    then ``u = fx·x_d + cx``, ``v = fy·y_d + cy`` (``f`` for both in the SIMPLE_* models and
    RADIAL)."""

    model: str = eqx.field(static=True)
    camera_manifold: AbstractManifold = SE3Prefix()
    camera_dim: ClassVar[int] = 7
    observation_shape: ClassVar[tuple] = (2,)
    # The groups whose Jacobians `value_and_jacobians` returns (`_jacobian._closed_form_applies`).
    closed_form_groups: ClassVar[tuple] = ("intrinsics",)

    def __check_init__(self):
        colmap_model_params(self.model)

    def __call__(self, camera, point, observation, intrinsics):
        return self.camera_frame_residual(se3_act(camera[:7], point), intrinsics, observation)

    def camera_frame_residual(self, p_cam, intrinsics, observation):
        """The residual of the camera-frame point `p_cam`."""
        return colmap_pixels(self.model, p_cam, intrinsics) - observation

    def value_and_jacobians(self, camera, point, observation, intrinsics):
        """``(r, (J_camera, J_point, {"intrinsics": J_intrinsics}))``: the residual and its
        Jacobians with respect to the camera's tangent (`SE3Prefix`: ``T ∘ exp(δ)``, ``δ = (ρ,
        φ)``), the point and the intrinsics row. jaxba linearizes with these instead of
        ``jax.jacrev`` of `__call__` where the problem's camera manifold is this class's default
        `SE3Prefix` and its only group is the Euclidean ``"intrinsics"``
        (`closed_form_jacobians`); see `se3_pixel_jacobians` for the pose part."""
        r, J_camera, J_point, J_intrinsics = se3_pixel_jacobians(
            camera, point, intrinsics, lambda p, k: self.camera_frame_residual(p, k, observation))
        return r, (J_camera, J_point, {"intrinsics": J_intrinsics})


def se3_pixel_jacobians(camera, point, intrinsics, pixels):
    """``(uv, J_camera, J_point, J_intrinsics)`` of ``uv = pixels(P, intrinsics)`` (the pixel, or
    the residual: jaxba's classes pass their `camera_frame_residual`) with ``P =
    T_cam_world X`` for a camera row ``(qw, qx, qy, qz, tx, ty, tz, …)`` retracted by
    `SE3Prefix` (``T ∘ exp(δ)``, ``δ = (ρ, φ)``; numbers past the pose get zero columns). The
    pose part is in closed form: ``P`` moves by ``R ρ - R hat(X) φ`` and by ``R`` per unit of
    ``X``. `pixels`, a function of ``P`` and the intrinsics alone, is differentiated by
    ``jax.jacrev`` (two passes, one per pixel coordinate; forward mode over the 11 inputs of an
    OPENCV camera took 40 % longer). The derivatives are those of `SE3Prefix`'s retraction as it
    is computed, also for a quaternion that is not of unit norm (see `_retracted_pose`)."""
    pose = _retracted_pose(camera)
    p_cam = se3_act(pose.T, point)
    uv = pixels(p_cam, intrinsics)
    d_uv_d_P, d_uv_d_k = jax.jacrev(pixels, argnums=(0, 1))(p_cam, intrinsics)
    J_camera, d_uv_d_X = pose.jacobians(d_uv_d_P, point, camera.shape[0])
    return uv, J_camera, d_uv_d_X, d_uv_d_k


class _RetractedPose(eqx.Module):
    """A pose row as `SE3Prefix`'s ``T ∘ exp(0)`` leaves it (`_retracted_pose`), with what the
    Jacobians of a point it moves need."""

    T: Array  # (7,), the quaternion normalised
    R: Array  # (3, 3)
    s: Array  # |q|² of the stored quaternion

    def jacobians(self, d_uv_d_P, X, row_dim: int):
        """``(d uv/d δ, d uv/d X)`` of ``uv(P)`` with ``P = T X`` and the pose retracted by
        ``T ∘ exp(δ)``, from ``d uv/d P``; `row_dim` numbers in the row (those past the pose get
        zero columns)."""
        d_uv_d_X = small_matmul(d_uv_d_P, self.R)
        J_pose = jnp.concatenate([(1 - self.s) * d_uv_d_P + self.s * d_uv_d_X,
                                  -small_matmul(d_uv_d_X, hat(X)),
                                  jnp.zeros((d_uv_d_P.shape[0], row_dim - 7), d_uv_d_P.dtype)], axis=1)
        return J_pose, d_uv_d_X


def _retracted_pose(row) -> _RetractedPose:
    """The pose of a row ``(qw, qx, qy, qz, tx, ty, tz, …)`` as `SE3Prefix`'s ``T ∘ exp(0)``
    leaves it: its quaternion normalised. ``ρ`` moves ``t`` by ``so3_act(q, ρ)`` of the stored
    ``q``, which for ``|q|² = s`` is ``((1 - s) I + s R) ρ``; hence `s` beside ``R``."""
    s = jnp.dot(row[:4], row[:4])
    q = row[:4] / jnp.sqrt(s)
    return _RetractedPose(jnp.concatenate([q, row[4:7]]), so3_to_matrix(q), s)


class MixedColmapReprojection(eqx.Module):
    """The reprojection error of one observation when the images' cameras have different
    COLMAP models (a photo collection, say).

    As `ColmapReprojection`, but the observation is ``{"pixel": (2,), "model": ()}``, where
    ``model`` indexes `models`, and the row of the group ``"intrinsics"`` holds the model's
    parameters in COLMAP order followed by zeros up to the widest model's count (those padded
    coordinates are held fixed by `jaxba.colmap.to_problem`). Every model is evaluated and the
    observation's one selected, so that a batch of observations stays one vectorised
    computation; each model sees zeros in place of another model's parameters, for which all
    of COLMAP's models are finite and differentiable."""

    models: tuple = eqx.field(static=True)
    camera_manifold: AbstractManifold = SE3Prefix()
    camera_dim: ClassVar[int] = 7
    # The groups whose Jacobians `value_and_jacobians` returns (`_jacobian._closed_form_applies`).
    closed_form_groups: ClassVar[tuple] = ("intrinsics",)

    def __check_init__(self):
        if not self.models or len(set(self.models)) != len(self.models):
            raise ValueError(f"models must be distinct COLMAP model names, got {self.models!r}.")
        for model in self.models:
            colmap_model_params(model)

    def pixels(self, p_cam, intrinsics, model_code):
        """The pixel of the camera-frame point `p_cam` under the model `models[model_code]`."""
        x = p_cam[0] / p_cam[2]
        y = p_cam[1] / p_cam[2]
        pixel = jnp.zeros(2, p_cam.dtype)
        for i, model in enumerate(self.models):
            mine = model_code == i
            u, v = colmap_distort_to_pixels(model, x, y, jnp.where(mine, intrinsics, 0.0))
            pixel = jnp.where(mine, jnp.stack([u, v]), pixel)
        return pixel

    def __call__(self, camera, point, observation, intrinsics):
        return self.camera_frame_residual(se3_act(camera[:7], point), intrinsics, observation)

    def camera_frame_residual(self, p_cam, intrinsics, observation):
        """The residual of the camera-frame point `p_cam`."""
        return self.pixels(p_cam, intrinsics, observation["model"]) - observation["pixel"]

    def value_and_jacobians(self, camera, point, observation, intrinsics):
        """As `ColmapReprojection.value_and_jacobians`: the pose part in closed form
        (`se3_pixel_jacobians`), the projection by every model, the observation's selected, by
        ``jax.jacrev``."""
        r, J_camera, J_point, J_intrinsics = se3_pixel_jacobians(
            camera, point, intrinsics, lambda p, k: self.camera_frame_residual(p, k, observation))
        return r, (J_camera, J_point, {"intrinsics": J_intrinsics})


class RigColmapReprojection(eqx.Module):
    """The reprojection error of one observation by a camera of a COLMAP rig (COLMAP 3.12+).

    Camera rows are the frames' ``rig_from_world`` poses ``(qw, qx, qy, qz, tx, ty, tz)``
    (retracted on SE(3)); the row of the group ``"sensor_from_rig"`` is the pose of the
    observation's camera in its rig (identity for the rig's reference camera), so the image's
    pose is ``sensor_from_rig ∘ rig_from_world`` and the images of one frame move together.
    `image_residual` (`ColmapReprojection` or `MixedColmapReprojection`) takes it from there,
    with the group ``"intrinsics"``."""

    image_residual: eqx.Module
    camera_manifold: AbstractManifold = SE3Prefix()
    camera_dim: ClassVar[int] = 7
    # The groups whose Jacobians `value_and_jacobians` returns, and the manifold of each that
    # is not updated by addition (`_jacobian._closed_form_applies`).
    closed_form_groups: ClassVar[tuple] = ("intrinsics", "sensor_from_rig")
    closed_form_group_manifolds: ClassVar[dict] = {"sensor_from_rig": SE3Prefix}

    @property
    def observation_shape(self):
        return getattr(self.image_residual, "observation_shape", None)

    @property
    def closed_form_applies(self) -> bool:
        """Whether `value_and_jacobians` is this residual's Jacobian: an image residual of
        jaxba's own COLMAP classes (a subclass could compute another residual than its
        `camera_frame_residual`)."""
        return type(self.image_residual) in (ColmapReprojection, MixedColmapReprojection)

    def __call__(self, camera, point, observation, intrinsics, sensor_from_rig):
        T_cam_world = se3_compose(sensor_from_rig[:7], camera[:7])
        return self.image_residual(T_cam_world, point, observation, intrinsics)

    def value_and_jacobians(self, camera, point, observation, intrinsics, sensor_from_rig):
        """``(r, (J_camera, J_point, {"intrinsics": J_intrinsics, "sensor_from_rig": J_sensor}))``:
        the pose parts in closed form, both poses retracted by `SE3Prefix`. With ``Y = T_rig X``
        (the point in the rig's frame) and ``P = T_sensor Y``, ``P`` moves by ``R_s`` per unit of
        ``Y``, so the rig's pose and the point take `se3_pixel_jacobians`' form with ``d uv/d Y =
        d uv/d P · R_s``, and the sensor's pose the same form in ``Y``. The image residual's
        projection is differentiated by ``jax.jacrev``, as for one pose."""
        rig, sensor = _retracted_pose(camera), _retracted_pose(sensor_from_rig)
        p_rig = se3_act(rig.T, point)
        p_cam = se3_act(sensor.T, p_rig)
        residual = lambda p, k: self.image_residual.camera_frame_residual(p, k, observation)
        r = residual(p_cam, intrinsics)
        d_r_d_P, J_intrinsics = jax.jacrev(residual, argnums=(0, 1))(p_cam, intrinsics)
        J_sensor, d_r_d_Y = sensor.jacobians(d_r_d_P, p_rig, sensor_from_rig.shape[0])
        J_camera, J_point = rig.jacobians(d_r_d_Y, point, camera.shape[0])
        return r, (J_camera, J_point, {"intrinsics": J_intrinsics, "sensor_from_rig": J_sensor})
