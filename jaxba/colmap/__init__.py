"""COLMAP sparse models (``cameras``, ``images``, ``points3D``, and COLMAP 3.12's ``rigs`` and
``frames``; text or binary): read, write, check, and turn into a bundle-adjustment `Problem`
and back.

The pose convention is COLMAP's: ``X_cam = R(q)·X_world + t`` with ``q = (w, x, y, z)``, so a
camera row ``(qw, qx, qy, qz, tx, ty, tz)`` is ``T_cam_world``. Pixel coordinates put the centre
of the upper-left pixel at ``(0.5, 0.5)``; nothing here shifts them.

Observations are keyed by ``(IMAGE_ID, POINT2D_IDX)``, one per track element, never by
``(IMAGE_ID, POINT3D_ID)``: COLMAP's track merging can leave one point observed twice in one
image through two different keypoints, and both observations are kept.

Every malformed input raises `ValueError` saying what is wrong and where: ``file:line`` for
text, ``file at byte N`` for binary. Writers refuse to replace existing files unless
``overwrite=True`` and write the model's files all or nothing, each under a temporary name first
(`jaxba._files`), so a failure never leaves half a file. Everything here is numpy on the host
except the residual, which is pure jnp.

The modules: `_model` (the data classes and `differences`), `_checks` (`check`), `_text` and
`_binary` (the two file formats, rigs and frames included), `_io` (reading and writing a model
directory), `_convert` (`to_problem`, `from_params` and the reprojection errors). The camera
models are in `jaxba._colmap_cameras`; their residuals `ColmapReprojection`,
`MixedColmapReprojection` and `RigColmapReprojection` live with jaxba's other residuals, in
`jaxba._camera`.
"""

from .._camera import ColmapReprojection, MixedColmapReprojection, RigColmapReprojection
from .._colmap_cameras import COLMAP_CAMERA_MODELS as CAMERA_MODELS
from ._checks import check
from ._convert import (
    ProblemIndex,
    camera_centers,
    from_params,
    intrinsics_coordinates,
    mean_reprojection_errors,
    moves_images_together,
    reprojection_errors,
    to_problem,
)
from ._io import read, read_binary, read_text, write_binary, write_text
from ._model import SENSOR_TYPES, Camera, Frame, Image, Point3D, Reconstruction, Rig, RigSensor, differences

__all__ = [
    "CAMERA_MODELS",
    "Camera",
    "Image",
    "Point3D",
    "Rig",
    "RigSensor",
    "Frame",
    "SENSOR_TYPES",
    "Reconstruction",
    "ProblemIndex",
    "ColmapReprojection",
    "MixedColmapReprojection",
    "RigColmapReprojection",
    "read",
    "read_text",
    "read_binary",
    "write_text",
    "write_binary",
    "check",
    "differences",
    "to_problem",
    "moves_images_together",
    "from_params",
    "intrinsics_coordinates",
    "reprojection_errors",
    "mean_reprojection_errors",
    "camera_centers",
]
