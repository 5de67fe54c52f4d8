"""Camera models: the residual of one observation, for the BAL/Snavely, pinhole and COLMAP
cameras.

A residual is a pure function ``residual(camera, point, observation) -> r`` of one observation;
jaxba gathers and vmaps it. Each residual class names the update rule of its camera rows in
``camera_manifold`` and, where it is fixed, their stored dimension in ``camera_dim`` (which lets
`Problem.build` know the problem's `Structure` without an example of the parameters).
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._geometry import angle_axis_rotate, se3_act
from ._manifold import AbstractManifold, Euclidean, SE3Prefix


def snavely_distort_project(p_cam: Float[Array, "3"], f, k1, k2) -> Float[Array, "2"]:
    """Bundler's projection: the camera looks down -z, ``p = -P[:2]/P[2]``, and
    ``pixel = f·(1 + k1·|p|² + k2·|p|⁴)·p``.

    Points behind the camera (``P[2] > 0``) still get a residual, as in Ceres' BAL example; a
    point exactly on the camera plane gives a non-finite residual, which the solver treats as a
    failed step.
    """
    p = -p_cam[:2] / p_cam[2]
    r2 = jnp.dot(p, p)
    distortion = 1.0 + r2 * (k1 + k2 * r2)
    return f * distortion * p


def snavely_project(camera: Float[Array, "9"], p_world: Float[Array, "3"]) -> Float[Array, "2"]:
    """Project ``p_world`` with a BAL camera ``(angle_axis(3), t(3), f, k1, k2)``:
    ``P = R(angle_axis)·X + t``."""
    p_cam = angle_axis_rotate(camera[:3], p_world) + camera[3:6]
    return snavely_distort_project(p_cam, camera[6], camera[7], camera[8])


class SnavelyReprojection(eqx.Module):
    """The BAL reprojection error: 9 numbers per camera, ``(angle_axis, t, f, k1, k2)``, all
    Euclidean (the angle-axis is updated by addition, as in Ceres' BAL example)."""

    camera_manifold: AbstractManifold = Euclidean()
    camera_dim: ClassVar[int] = 9
    observation_shape: ClassVar[tuple] = (2,)

    def __call__(self, camera, point, observation):
        return snavely_project(camera, point) - observation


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
# COLMAP's camera models (jaxba.colmap)
# ---------------------------------------------------------------------------------------

# name -> (COLMAP model id, parameter names in COLMAP order)
COLMAP_CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
}
COLMAP_MODEL_BY_ID = {model_id: name for name, (model_id, _) in COLMAP_CAMERA_MODELS.items()}
# COLMAP models jaxba does not implement, named in error messages.
COLMAP_UNSUPPORTED_MODELS = {
    5: "FULL_OPENCV",
    6: "FOV",
    7: "SIMPLE_RADIAL_FISHEYE",
    8: "RADIAL_FISHEYE",
    9: "OPENCV_FISHEYE",
    10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE",
}
COLMAP_SUPPORTED = ", ".join(COLMAP_CAMERA_MODELS)


def colmap_unsupported_hint(model: str) -> str:
    """What an error says after naming an unknown model: whether COLMAP has it."""
    return " (a COLMAP model jaxba does not implement)" if model in COLMAP_UNSUPPORTED_MODELS.values() else ""


def colmap_model_params(model: str) -> tuple:
    """The parameter names of a COLMAP camera model, in COLMAP order; `ValueError` for a
    model jaxba does not support."""
    if model not in COLMAP_CAMERA_MODELS:
        raise ValueError(f"unsupported camera model {model!r}{colmap_unsupported_hint(model)}; "
                         f"jaxba supports {COLMAP_SUPPORTED}.")
    return COLMAP_CAMERA_MODELS[model][1]


def colmap_distort_to_pixels(model: str, x, y, params):
    """Pixel coordinates of normalised coordinates ``(x, y)`` under a COLMAP camera model.

    Only arithmetic and indexing along the last axis, so it serves numpy arrays (many
    observations at once) and jnp scalars (one observation in a residual) alike."""
    p = lambda i: params[..., i]
    if model == "SIMPLE_PINHOLE":
        return p(0) * x + p(1), p(0) * y + p(2)
    if model == "PINHOLE":
        return p(0) * x + p(2), p(1) * y + p(3)
    if model == "SIMPLE_RADIAL":
        radial = 1.0 + p(3) * (x * x + y * y)
        return p(0) * radial * x + p(1), p(0) * radial * y + p(2)
    if model == "RADIAL":
        r2 = x * x + y * y
        radial = 1.0 + r2 * (p(3) + p(4) * r2)
        return p(0) * radial * x + p(1), p(0) * radial * y + p(2)
    if model == "OPENCV":
        k1, k2, p1, p2 = p(4), p(5), p(6), p(7)
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        radial = 1.0 + r2 * (k1 + k2 * r2)
        xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        yd = y * radial + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy
        return p(0) * xd + p(2), p(1) * yd + p(3)
    colmap_model_params(model)  # raises, naming the model
    raise AssertionError(model)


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

    def __check_init__(self):
        colmap_model_params(self.model)

    def __call__(self, camera, point, observation, intrinsics):
        p_cam = se3_act(camera[:7], point)
        x = p_cam[0] / p_cam[2]
        y = p_cam[1] / p_cam[2]
        u, v = colmap_distort_to_pixels(self.model, x, y, intrinsics)
        return jnp.stack([u, v]) - observation
