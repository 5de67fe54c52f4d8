"""COLMAP sparse models (``cameras``, ``images``, ``points3D``, text or binary): read, write,
check, and turn into a bundle-adjustment `Problem` and back.

The pose convention is COLMAP's: ``X_cam = R(q)·X_world + t`` with ``q = (w, x, y, z)``, so a
camera row ``(qw, qx, qy, qz, tx, ty, tz)`` is ``T_cam_world``. Pixel coordinates put the centre
of the upper-left pixel at ``(0.5, 0.5)``; nothing here shifts them.

Observations are keyed by ``(IMAGE_ID, POINT2D_IDX)``, one per track element, never by
``(IMAGE_ID, POINT3D_ID)``: COLMAP's track merging can leave one point observed twice in one
image through two different keypoints, and both observations are kept.

Every malformed input raises `ValueError` saying what is wrong and where: ``file:line`` for
text, ``file at byte N`` for binary. Writers refuse to replace existing files unless
``overwrite=True`` and write each file under a temporary name first, so a failure never leaves
half a file. Everything here is numpy on the host except the residual, which is pure jnp.
"""

import dataclasses
import os
import re
import secrets
import struct
from pathlib import Path
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._geometry import se3_act
from ._manifold import AbstractManifold, SE3Prefix
from ._problem import BAParams, ParameterGroup, Problem, float_dtype

__all__ = [
    "CAMERA_MODELS",
    "Camera",
    "Image",
    "Point3D",
    "Reconstruction",
    "ProblemIndex",
    "ColmapReprojection",
    "read",
    "read_text",
    "read_binary",
    "write_text",
    "write_binary",
    "check",
    "differences",
    "to_problem",
    "from_params",
    "reprojection_errors",
    "mean_reprojection_errors",
]

# name -> (COLMAP model id, parameter names in COLMAP order)
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
}
_MODEL_BY_ID = {model_id: name for name, (model_id, _) in CAMERA_MODELS.items()}
# COLMAP models jaxba does not implement, named in error messages.
_UNSUPPORTED_MODELS = {
    5: "FULL_OPENCV",
    6: "FOV",
    7: "SIMPLE_RADIAL_FISHEYE",
    8: "RADIAL_FISHEYE",
    9: "OPENCV_FISHEYE",
    10: "THIN_PRISM_FISHEYE",
    11: "RAD_TAN_THIN_PRISM_FISHEYE",
}
_SUPPORTED = ", ".join(CAMERA_MODELS)

_INT32_MAX = 2**31 - 1
_INT64_MAX = 2**63 - 1
_NAMES = ("cameras", "images", "points3D")


def _model_params(model: str) -> tuple:
    if model not in CAMERA_MODELS:
        known = " (a COLMAP model jaxba does not implement)" if model in _UNSUPPORTED_MODELS.values() else ""
        raise ValueError(f"unsupported camera model {model!r}{known}; jaxba supports {_SUPPORTED}.")
    return CAMERA_MODELS[model][1]


# ---------------------------------------------------------------------------------------
# Data classes
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class Camera:
    """One COLMAP camera: ``params`` are the model's parameters in COLMAP order."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self):
        self.id, self.width, self.height = int(self.id), int(self.width), int(self.height)
        self.model = str(self.model)
        self.params = np.asarray(self.params, dtype=np.float64).reshape(-1)

    def __eq__(self, other):
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            (self.id, self.model, self.width, self.height)
            == (other.id, other.model, other.width, other.height)
            and np.array_equal(self.params, other.params)
        )


@dataclasses.dataclass(eq=False)
class Image:
    """One registered image: the pose ``T_cam_world`` as ``qvec = (w, x, y, z)`` and ``tvec``,
    its camera, its keypoints ``xys`` and, per keypoint, the point3D id (``-1``: none)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3D_ids: np.ndarray

    def __post_init__(self):
        self.id, self.camera_id, self.name = int(self.id), int(self.camera_id), str(self.name)
        self.qvec = np.asarray(self.qvec, dtype=np.float64).reshape(-1)
        self.tvec = np.asarray(self.tvec, dtype=np.float64).reshape(-1)
        self.xys = np.asarray(self.xys, dtype=np.float64).reshape(-1, 2)
        self.point3D_ids = np.asarray(self.point3D_ids, dtype=np.int64).reshape(-1)

    def __eq__(self, other):
        if not isinstance(other, Image):
            return NotImplemented
        return not _image_differences(self, other, 0.0)


@dataclasses.dataclass(eq=False)
class Point3D:
    """One triangulated point: position, colour, COLMAP's ERROR (mean reprojection error in
    pixels) and its track, as parallel arrays of image ids and keypoint indices."""

    id: int
    xyz: np.ndarray
    rgb: np.ndarray
    error: float
    image_ids: np.ndarray
    point2D_idxs: np.ndarray

    def __post_init__(self):
        self.id, self.error = int(self.id), float(self.error)
        self.xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1)
        rgb = np.asarray(self.rgb)
        if rgb.dtype != np.uint8:
            if rgb.size and (np.any(rgb < 0) or np.any(rgb > 255) or np.any(rgb != np.round(rgb))):
                raise ValueError(f"point3D {self.id}: rgb must be integers in 0..255, got {rgb.tolist()}.")
            rgb = rgb.astype(np.uint8)
        self.rgb = rgb.reshape(-1)
        self.image_ids = np.asarray(self.image_ids, dtype=np.int64).reshape(-1)
        self.point2D_idxs = np.asarray(self.point2D_idxs, dtype=np.int64).reshape(-1)

    @property
    def track_length(self) -> int:
        return int(self.image_ids.shape[0])

    def __eq__(self, other):
        if not isinstance(other, Point3D):
            return NotImplemented
        return not _point_differences(self, other)


@dataclasses.dataclass(eq=False)
class Reconstruction:
    """A COLMAP sparse model: dicts keyed by COLMAP id (ids need not be contiguous)."""

    cameras: dict
    images: dict
    points3D: dict

    @property
    def num_observations(self) -> int:
        """The number of track elements (= triangulated keypoints in a consistent model)."""
        return sum(p.track_length for p in self.points3D.values())

    @property
    def num_points2D(self) -> int:
        return sum(im.xys.shape[0] for im in self.images.values())

    def __eq__(self, other):
        if not isinstance(other, Reconstruction):
            return NotImplemented
        return not differences(self, other)

    def __repr__(self):
        return (f"Reconstruction({len(self.cameras)} cameras, {len(self.images)} images, "
                f"{len(self.points3D)} points3D, {self.num_observations} observations)")


def _image_differences(a: Image, b: Image, pose_atol: float) -> list:
    out = []
    where = f"image {a.id}"
    if (a.id, a.camera_id, a.name) != (b.id, b.camera_id, b.name):
        out.append(f"{where}: (id, camera_id, name) {(a.id, a.camera_id, a.name)} != "
                   f"{(b.id, b.camera_id, b.name)}")
    for field in ("qvec", "tvec"):
        x, y = getattr(a, field), getattr(b, field)
        if x.shape != y.shape or not (np.abs(x - y) <= pose_atol).all():
            out.append(f"{where}: {field} {x.tolist()} != {y.tolist()}")
    if not np.array_equal(a.xys, b.xys):
        out.append(f"{where}: keypoint coordinates differ")
    if not np.array_equal(a.point3D_ids, b.point3D_ids):
        out.append(f"{where}: keypoint point3D ids differ")
    return out


def _point_differences(a: Point3D, b: Point3D, error_atol: float = 0.0) -> list:
    out = []
    where = f"point3D {a.id}"
    if a.id != b.id:
        out.append(f"{where}: id != {b.id}")
    if not np.array_equal(a.xyz, b.xyz):
        out.append(f"{where}: xyz {a.xyz.tolist()} != {b.xyz.tolist()}")
    if not np.array_equal(a.rgb, b.rgb):
        out.append(f"{where}: rgb {a.rgb.tolist()} != {b.rgb.tolist()}")
    if not abs(a.error - b.error) <= error_atol:
        out.append(f"{where}: error {a.error!r} != {b.error!r}")
    if not (np.array_equal(a.image_ids, b.image_ids) and np.array_equal(a.point2D_idxs, b.point2D_idxs)):
        out.append(f"{where}: tracks differ")
    return out


def differences(a: Reconstruction, b: Reconstruction, *, pose_atol: float = 0.0,
                error_atol: float = 0.0) -> list:
    """What differs between two reconstructions, as readable lines (empty when equal).

    Everything is compared exactly except image poses (``qvec``, ``tvec``: to `pose_atol`) and
    the ERROR field (to `error_atol`)."""
    out = []
    for kind in _NAMES:
        da, db = getattr(a, kind), getattr(b, kind)
        if set(da) != set(db):
            only_a, only_b = sorted(set(da) - set(db)), sorted(set(db) - set(da))
            out.append(f"{kind}: ids only in the first {only_a[:5]}, only in the second {only_b[:5]}")
        for key in sorted(set(da) & set(db)):
            x, y = da[key], db[key]
            if kind == "cameras":
                if x != y:
                    out.append(f"camera {key}: {x} != {y}")
            elif kind == "images":
                out.extend(_image_differences(x, y, pose_atol))
            else:
                out.extend(_point_differences(x, y, error_atol))
    return out


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


class _Locator:
    """Where a record came from, for error messages: ``file:line`` or ``file at byte N``."""

    def __init__(self, paths=None, binary=False):
        self.paths = paths or {}
        self.binary = binary
        self.where = {kind: {} for kind in _NAMES}

    def __call__(self, kind: str, record_id: int, second_line: bool = False) -> str:
        path = self.paths.get(kind)
        pos = self.where[kind].get(record_id)
        if path is None or pos is None:
            return f"{kind} record {record_id}"
        if self.binary:
            return f"{path} at byte {pos}"
        return f"{path}:{pos + 1 if second_line else pos}"


def _check_records(rec: Reconstruction, locate: _Locator) -> None:
    """Per-record checks of a reconstruction (shapes, finiteness, ids, models)."""
    for kind in _NAMES:
        for key, value in getattr(rec, kind).items():
            if key != value.id:
                raise ValueError(f"{locate(kind, value.id)}: {kind}[{key}] holds a record with id {value.id}.")
    for cam in rec.cameras.values():
        where = locate("cameras", cam.id)
        names = _model_params(cam.model) if cam.model in CAMERA_MODELS else None
        if names is None:
            raise ValueError(f"{where}: camera {cam.id} has unsupported camera model {cam.model!r}; "
                             f"jaxba supports {_SUPPORTED}.")
        if cam.params.shape != (len(names),):
            raise ValueError(f"{where}: camera {cam.id} ({cam.model}) needs {len(names)} parameters "
                             f"({' '.join(names)}), got {cam.params.size}.")
        if not np.isfinite(cam.params).all():
            raise ValueError(f"{where}: camera {cam.id} has a non-finite parameter {cam.params.tolist()}.")
        if not 0 <= cam.id <= _INT32_MAX:
            raise ValueError(f"{where}: camera id {cam.id} is outside 0..{_INT32_MAX}.")
        if cam.width <= 0 or cam.height <= 0:
            raise ValueError(f"{where}: camera {cam.id} has a non-positive size {cam.width}x{cam.height}.")
    for im in rec.images.values():
        where = locate("images", im.id)
        if not 0 <= im.id <= _INT32_MAX:
            raise ValueError(f"{where}: image id {im.id} is outside 0..{_INT32_MAX}.")
        if im.qvec.shape != (4,) or im.tvec.shape != (3,):
            raise ValueError(f"{where}: image {im.id} needs a qvec of 4 and a tvec of 3 numbers.")
        if not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all()):
            raise ValueError(f"{where}: image {im.id} has a non-finite pose.")
        if not np.linalg.norm(im.qvec) > 0:
            raise ValueError(f"{where}: image {im.id} has a zero quaternion.")
        if im.xys.shape[0] != im.point3D_ids.shape[0]:
            raise ValueError(f"{where}: image {im.id} has {im.xys.shape[0]} keypoints but "
                             f"{im.point3D_ids.shape[0]} point3D ids.")
        if not np.isfinite(im.xys).all():
            k = int(np.flatnonzero(~np.isfinite(im.xys).all(axis=1))[0])
            raise ValueError(f"{locate('images', im.id, True)}: keypoint {k} of image {im.id} is not finite.")
        if (im.point3D_ids < -1).any():
            k = int(np.flatnonzero(im.point3D_ids < -1)[0])
            raise ValueError(f"{locate('images', im.id, True)}: keypoint {k} of image {im.id} names "
                             f"point3D {int(im.point3D_ids[k])}; ids are >= 0, or -1 for none.")
    for pt in rec.points3D.values():
        where = locate("points3D", pt.id)
        if not 0 <= pt.id:
            raise ValueError(f"{where}: point3D id {pt.id} is negative.")
        if pt.xyz.shape != (3,) or not np.isfinite(pt.xyz).all():
            raise ValueError(f"{where}: point3D {pt.id} needs 3 finite coordinates, got {pt.xyz.tolist()}.")
        if pt.rgb.shape != (3,):
            raise ValueError(f"{where}: point3D {pt.id} needs 3 colour values, got {pt.rgb.tolist()}.")
        if not np.isfinite(pt.error):
            raise ValueError(f"{where}: point3D {pt.id} has a non-finite error {pt.error}.")
        if pt.image_ids.shape != pt.point2D_idxs.shape:
            raise ValueError(f"{where}: point3D {pt.id} has {pt.image_ids.size} track image ids but "
                             f"{pt.point2D_idxs.size} keypoint indices.")


def _check_links(rec: Reconstruction, locate: _Locator) -> None:
    """The cross-references: cameras of images, points of keypoints, and tracks, which must be
    the exact inverse of the keypoints' point3D ids."""
    for im in rec.images.values():
        if im.camera_id not in rec.cameras:
            raise ValueError(f"{locate('images', im.id)}: image {im.id} ({im.name}) names camera "
                             f"{im.camera_id}, which is not in the cameras.")
    point_ids = np.fromiter(rec.points3D, dtype=np.int64, count=len(rec.points3D))
    for im in rec.images.values():
        named = im.point3D_ids >= 0
        missing = named & ~np.isin(im.point3D_ids, point_ids)
        if missing.any():
            k = int(np.flatnonzero(missing)[0])
            raise ValueError(f"{locate('images', im.id, True)}: keypoint {k} of image {im.id} names "
                             f"point3D {int(im.point3D_ids[k])}, which is not in the points3D "
                             f"({int(missing.sum())} such keypoints in this image).")
    seen = set()
    for pt in rec.points3D.values():
        where = locate("points3D", pt.id)
        for j, (image_id, idx) in enumerate(zip(pt.image_ids.tolist(), pt.point2D_idxs.tolist())):
            im = rec.images.get(image_id)
            if im is None:
                raise ValueError(f"{where}: track element {j} of point3D {pt.id} names image "
                                 f"{image_id}, which is not in the images.")
            n = im.point3D_ids.shape[0]
            if not 0 <= idx < n:
                raise ValueError(f"{where}: track element {j} of point3D {pt.id} names POINT2D_IDX "
                                 f"{idx} of image {image_id}, outside 0..{n - 1}.")
            linked = int(im.point3D_ids[idx])
            if linked != pt.id:
                other = "no point3D (-1)" if linked < 0 else f"point3D {linked}"
                raise ValueError(f"{where}: track element {j} of point3D {pt.id} is (image {image_id}, "
                                 f"POINT2D_IDX {idx}), but that keypoint names {other} "
                                 f"({locate('images', image_id, True)}); the links are not each "
                                 f"other's inverse.")
            if (image_id, idx) in seen:
                raise ValueError(f"{where}: track element {j} of point3D {pt.id} repeats (image "
                                 f"{image_id}, POINT2D_IDX {idx}).")
            seen.add((image_id, idx))
    for im in rec.images.values():
        for k in np.flatnonzero(im.point3D_ids >= 0).tolist():
            if (im.id, k) not in seen:
                pid = int(im.point3D_ids[k])
                raise ValueError(f"{locate('images', im.id, True)}: keypoint {k} of image {im.id} "
                                 f"names point3D {pid}, whose track has no element (image {im.id}, "
                                 f"POINT2D_IDX {k}) ({locate('points3D', pid)}); the links are not "
                                 f"each other's inverse.")


def check(rec: Reconstruction) -> None:
    """Raise `ValueError` unless `rec` is a consistent COLMAP model: supported models with the
    right parameter counts, finite values, images naming existing cameras, keypoints naming
    existing points, and tracks that are exactly the inverse of the keypoints' point3D ids."""
    locate = _Locator()
    _check_records(rec, locate)
    _check_links(rec, locate)


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------


def _files(directory: Path, suffix: str) -> dict:
    return {name: directory / f"{name}{suffix}" for name in _NAMES}


def read(path, format: Optional[str] = None) -> Reconstruction:
    """Read a COLMAP model from a directory holding ``cameras``, ``images`` and ``points3D``
    as ``.bin`` or ``.txt``. `format` is ``"binary"``, ``"text"`` or ``None`` (detect; binary
    is preferred when both are complete)."""
    directory = Path(path)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory holding a COLMAP model "
                                f"(cameras, images, points3D as .bin or .txt).")
    if format == "binary":
        return read_binary(directory)
    if format == "text":
        return read_text(directory)
    if format is not None:
        raise ValueError(f"format must be 'binary', 'text' or None, got {format!r}.")
    have = {suffix: [p.exists() for p in _files(directory, suffix).values()] for suffix in (".bin", ".txt")}
    if all(have[".bin"]):
        return read_binary(directory)
    if all(have[".txt"]):
        return read_text(directory)
    found = [f"{name}{suffix}" for suffix in (".bin", ".txt")
             for name, ok in zip(_NAMES, have[suffix]) if ok]
    raise FileNotFoundError(
        f"{directory}: no complete COLMAP model: need cameras, images and points3D, all .bin or "
        f"all .txt; found {', '.join(found) if found else 'none of them'}."
    )


def _check_exists(paths: dict) -> None:
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file (a COLMAP model needs cameras, images and points3D).")


# --- text ------------------------------------------------------------------------------


class _TextFile:
    """Lines of a text file, with helpers that name ``file:line`` in errors."""

    _HEADER = re.compile(r"#\s*Number of (cameras|images|points)\s*:\s*(\d+)")

    def __init__(self, path: Path, kind: str):
        self.path = path
        try:
            self.lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as e:
            raise ValueError(f"{path}: is not UTF-8 text ({e}); is it a binary file?") from e
        self.kind = kind
        self.claimed = None  # (count, line) from a "# Number of ...: N" comment

    def records(self):
        """(line number, tokens) of each data line, skipping comments and blank lines; the line
        after an image header is always yielded (it may be empty: an image with no keypoints)."""
        i = 0
        n = len(self.lines)
        while i < n:
            line = self.lines[i].strip()
            i += 1
            if not line:
                continue
            if line.startswith("#"):
                m = self._HEADER.match(line)
                if m and self.claimed is None and m.group(1) == self.kind:
                    self.claimed = (int(m.group(2)), i)
                continue
            yield i, line.split()
            if self.kind == "images":
                if i >= n:
                    raise ValueError(f"{self.path}:{i}: the file ends after this image line; expected "
                                     f"a line of POINTS2D (X Y POINT3D_ID triples; empty for none).")
                yield i + 1, self.lines[i].split()
                i += 1

    def check_count(self, count: int):
        if self.claimed is not None and self.claimed[0] != count:
            what = {"cameras": "cameras", "images": "images", "points": "points"}[self.kind]
            raise ValueError(f"{self.path}:{self.claimed[1]}: the header says {self.claimed[0]} {what} "
                             f"but the file holds {count} (truncated?).")

    def where(self, line_no):
        return f"{self.path}:{line_no}"


def _parse_ints(tokens, where, what, low=None, high=None):
    try:
        values = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        for t in tokens:
            try:
                int(t)
            except ValueError:
                raise ValueError(f"{where}: {what} must be an integer, got {t!r}.") from None
            raise ValueError(f"{where}: {what} {t} does not fit in 64 bits.") from None
        raise
    values = values.reshape(-1)
    if low is not None and (values < low).any():
        v = int(values[values < low][0])
        raise ValueError(f"{where}: {what} must be >= {low}, got {v}.")
    if high is not None and (values > high).any():
        v = int(values[values > high][0])
        raise ValueError(f"{where}: {what} must be <= {high}, got {v}.")
    return values


def _parse_floats(tokens, where, what):
    try:
        values = np.array(tokens, dtype=np.float64).reshape(-1)
    except ValueError:
        for t in tokens:
            try:
                float(t)
            except ValueError:
                raise ValueError(f"{where}: {what} must be a number, got {t!r}.") from None
        raise
    if not np.isfinite(values).all():
        bad = [t for t, v in zip(tokens, values) if not np.isfinite(v)]
        raise ValueError(f"{where}: {what} must be finite, got {bad[0]!r}.")
    return values


def _parse_int(token, where, what, low=None, high=None) -> int:
    return int(_parse_ints([token], where, what, low, high)[0])


def _register(seen: dict, record_id, where_now, where_first, what):
    if record_id in seen:
        raise ValueError(f"{where_now}: duplicate {what} id {record_id} (first at {where_first(seen[record_id])}).")


def _read_cameras_text(path: Path, locate: _Locator) -> dict:
    f = _TextFile(path, "cameras")
    cameras = {}
    for line_no, tokens in f.records():
        where = f.where(line_no)
        if len(tokens) < 4:
            raise ValueError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., found "
                             f"{len(tokens)} values.")
        cid = _parse_int(tokens[0], where, "CAMERA_ID", 0, _INT32_MAX)
        model = tokens[1]
        if model not in CAMERA_MODELS:
            hint = " (a COLMAP model jaxba does not implement)" if model in _UNSUPPORTED_MODELS.values() else ""
            raise ValueError(f"{where}: unknown camera model {model!r}{hint}; jaxba supports {_SUPPORTED}.")
        names = CAMERA_MODELS[model][1]
        width = _parse_int(tokens[2], where, "WIDTH", 1)
        height = _parse_int(tokens[3], where, "HEIGHT", 1)
        if len(tokens) - 4 != len(names):
            raise ValueError(f"{where}: camera {cid} ({model}) needs {len(names)} parameters "
                             f"({' '.join(names)}), found {len(tokens) - 4}.")
        params = _parse_floats(tokens[4:], where, f"a parameter of camera {cid}")
        _register(locate.where["cameras"], cid, where, f.where, "camera")
        locate.where["cameras"][cid] = line_no
        cameras[cid] = Camera(cid, model, width, height, params)
    f.check_count(len(cameras))
    return cameras


def _read_images_text(path: Path, locate: _Locator) -> dict:
    f = _TextFile(path, "images")
    images = {}
    records = f.records()
    for line_no, tokens in records:
        where = f.where(line_no)
        if len(tokens) != 10:
            raise ValueError(f"{where}: expected 10 values (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                             f"NAME; names cannot contain spaces), found {len(tokens)}.")
        iid = _parse_int(tokens[0], where, "IMAGE_ID", 0, _INT32_MAX)
        pose = _parse_floats(tokens[1:8], where, f"the pose of image {iid}")
        cid = _parse_int(tokens[8], where, "CAMERA_ID", 0, _INT32_MAX)
        name = tokens[9]
        points_line, ptokens = next(records)
        pwhere = f.where(points_line)
        if len(ptokens) % 3:
            raise ValueError(f"{pwhere}: expected the POINTS2D of image {iid} as X Y POINT3D_ID "
                             f"triples, found {len(ptokens)} values (not a multiple of 3).")
        xys = _parse_floats(ptokens[0::3] + ptokens[1::3], pwhere, f"a keypoint coordinate of image {iid}")
        n = len(ptokens) // 3
        xys = np.stack([xys[:n], xys[n:]], axis=1) if n else np.zeros((0, 2))
        ids = _parse_ints(ptokens[2::3], pwhere, f"a POINT3D_ID of image {iid}", -1)
        if not np.linalg.norm(pose[:4]) > 0:
            raise ValueError(f"{where}: image {iid} has a zero quaternion.")
        _register(locate.where["images"], iid, where, f.where, "image")
        locate.where["images"][iid] = line_no
        images[iid] = Image(iid, pose[:4], pose[4:], cid, name, xys, ids)
    f.check_count(len(images))
    return images


def _read_points_text(path: Path, locate: _Locator) -> dict:
    f = _TextFile(path, "points")
    points = {}
    for line_no, tokens in f.records():
        where = f.where(line_no)
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise ValueError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR then (IMAGE_ID "
                             f"POINT2D_IDX) pairs, found {len(tokens)} values.")
        pid = _parse_int(tokens[0], where, "POINT3D_ID", 0)
        xyz = _parse_floats(tokens[1:4], where, f"a coordinate of point3D {pid}")
        rgb = _parse_ints(tokens[4:7], where, f"a colour of point3D {pid}", 0, 255)
        error = _parse_floats(tokens[7:8], where, f"the ERROR of point3D {pid}")[0]
        image_ids = _parse_ints(tokens[8::2], where, f"a track IMAGE_ID of point3D {pid}", 0, _INT32_MAX)
        idxs = _parse_ints(tokens[9::2], where, f"a track POINT2D_IDX of point3D {pid}", 0, _INT32_MAX)
        _register(locate.where["points3D"], pid, where, f.where, "point3D")
        locate.where["points3D"][pid] = line_no
        points[pid] = Point3D(pid, xyz, rgb.astype(np.uint8), error, image_ids, idxs)
    f.check_count(len(points))
    return points


def read_text(path) -> Reconstruction:
    """Read ``cameras.txt``, ``images.txt`` and ``points3D.txt`` from a directory."""
    return _read(path, ".txt", (_read_cameras_text, _read_images_text, _read_points_text))


def _read(path, suffix, readers) -> Reconstruction:
    """Read the three files with `readers` (cameras, images, points3D), then check the model."""
    paths = _files(Path(path), suffix)
    _check_exists(paths)
    locate = _Locator(paths, binary=suffix == ".bin")
    read_cameras, read_images, read_points = readers
    rec = Reconstruction(
        read_cameras(paths["cameras"], locate),
        read_images(paths["images"], locate),
        read_points(paths["points3D"], locate),
    )
    _check_records(rec, locate)
    _check_links(rec, locate)
    return rec


# --- binary ----------------------------------------------------------------------------

_KEYPOINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("idx", "<i4")])


class _BinaryFile:
    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def where(self, pos=None):
        return f"{self.path} at byte {self.pos if pos is None else pos}"

    def _need(self, size, what):
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.where()}: the file is truncated: reading {what} needs {size} "
                             f"bytes but only {len(self.data) - self.pos} remain (file size "
                             f"{len(self.data)}).")

    def unpack(self, fmt, what):
        size = struct.calcsize(fmt)
        self._need(size, what)
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def array(self, dtype, count, what):
        size = dtype.itemsize * count
        self._need(size, what)
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos).copy()
        self.pos += size
        return out

    def cstring(self, what):
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ValueError(f"{self.where()}: the file is truncated: {what} has no terminating NUL.")
        raw = self.data[self.pos:end]
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"{self.where()}: {what} is not UTF-8 ({e}).") from None
        self.pos = end + 1
        return text

    def finish(self, what):
        if self.pos != len(self.data):
            raise ValueError(f"{self.where()}: {len(self.data) - self.pos} trailing bytes after the "
                             f"last {what} (the header count is wrong, or the file is not a COLMAP "
                             f"{self.path.stem} file).")


def _finite(values, f, pos, what):
    values = np.asarray(values, dtype=np.float64)
    if not np.isfinite(values).all():
        raise ValueError(f"{f.where(pos)}: {what} is not finite: {values.tolist()}.")
    return values


def _read_cameras_binary(path: Path, locate: _Locator) -> dict:
    f = _BinaryFile(path)
    (count,) = f.unpack("<Q", "the number of cameras")
    cameras = {}
    for i in range(count):
        start = f.pos
        cid, model_id, width, height = f.unpack("<iiQQ", f"camera {i} of {count}")
        if cid < 0:
            raise ValueError(f"{f.where(start)}: camera {i} has a negative CAMERA_ID {cid}.")
        if model_id not in _MODEL_BY_ID:
            name = _UNSUPPORTED_MODELS.get(model_id)
            what = f"camera model {name} (id {model_id})" if name else f"unknown camera model id {model_id}"
            raise ValueError(f"{f.where(start + 4)}: camera {cid} has {what}; jaxba supports "
                             f"{', '.join(f'{n} ({m})' for n, (m, _) in CAMERA_MODELS.items())}.")
        model = _MODEL_BY_ID[model_id]
        if width == 0 or height == 0 or width > _INT64_MAX or height > _INT64_MAX:
            raise ValueError(f"{f.where(start + 8)}: camera {cid} has an invalid size {width}x{height}.")
        n = len(CAMERA_MODELS[model][1])
        ppos = f.pos
        params = _finite(f.unpack(f"<{n}d", f"the {n} parameters of camera {cid} ({model})"), f, ppos,
                         f"a parameter of camera {cid}")
        _register(locate.where["cameras"], cid, f.where(start), f.where, "camera")
        locate.where["cameras"][cid] = start
        cameras[cid] = Camera(cid, model, width, height, params)
    f.finish("camera")
    return cameras


def _read_images_binary(path: Path, locate: _Locator) -> dict:
    f = _BinaryFile(path)
    (count,) = f.unpack("<Q", "the number of images")
    images = {}
    for i in range(count):
        start = f.pos
        values = f.unpack("<i7di", f"image {i} of {count}")
        iid, pose, cid = values[0], values[1:8], values[8]
        if iid < 0:
            raise ValueError(f"{f.where(start)}: image {i} has a negative IMAGE_ID {iid}.")
        if cid < 0:
            raise ValueError(f"{f.where(start + 60)}: image {iid} has a negative CAMERA_ID {cid}.")
        pose = _finite(pose, f, start + 4, f"the pose of image {iid}")
        if not np.linalg.norm(pose[:4]) > 0:
            raise ValueError(f"{f.where(start + 4)}: image {iid} has a zero quaternion.")
        name = f.cstring(f"the name of image {iid}")
        (n,) = f.unpack("<Q", f"the number of keypoints of image {iid}")
        kpos = f.pos
        keypoints = f.array(_KEYPOINT, n, f"the {n} keypoints of image {iid}")
        xys = np.stack([keypoints["x"], keypoints["y"]], axis=1).astype(np.float64)
        bad = ~np.isfinite(xys).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"{f.where(kpos + 24 * k)}: keypoint {k} of image {iid} is not finite.")
        ids = keypoints["id"].astype(np.int64)
        if (ids < -1).any():
            k = int(np.flatnonzero(ids < -1)[0])
            raise ValueError(f"{f.where(kpos + 24 * k + 16)}: keypoint {k} of image {iid} names "
                             f"point3D {int(ids[k])}; ids are >= 0, or -1 for none.")
        _register(locate.where["images"], iid, f.where(start), f.where, "image")
        locate.where["images"][iid] = start
        images[iid] = Image(iid, pose[:4], pose[4:], cid, name, xys, ids)
    f.finish("image")
    return images


def _read_points_binary(path: Path, locate: _Locator) -> dict:
    f = _BinaryFile(path)
    (count,) = f.unpack("<Q", "the number of points")
    points = {}
    for i in range(count):
        start = f.pos
        values = f.unpack("<Q3d3BdQ", f"point3D {i} of {count}")
        pid, xyz, rgb, error, length = values[0], values[1:4], values[4:7], values[7], values[8]
        if pid > _INT64_MAX:
            raise ValueError(f"{f.where(start)}: point3D {i} has POINT3D_ID {pid}, which does not fit in int64.")
        xyz = _finite(xyz, f, start + 8, f"the position of point3D {pid}")
        _finite([error], f, start + 35, f"the ERROR of point3D {pid}")
        tpos = f.pos
        track = f.array(_TRACK, length, f"the {length} track elements of point3D {pid}")
        for field, what in (("image_id", "IMAGE_ID"), ("idx", "POINT2D_IDX")):
            bad = track[field] < 0
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{f.where(tpos + 8 * k)}: track element {k} of point3D {pid} has a "
                                 f"negative {what} {int(track[field][k])}.")
        _register(locate.where["points3D"], pid, f.where(start), f.where, "point3D")
        locate.where["points3D"][pid] = start
        points[pid] = Point3D(pid, xyz, np.array(rgb, dtype=np.uint8), error,
                              track["image_id"].astype(np.int64), track["idx"].astype(np.int64))
    f.finish("point3D")
    return points


def read_binary(path) -> Reconstruction:
    """Read ``cameras.bin``, ``images.bin`` and ``points3D.bin`` from a directory."""
    return _read(path, ".bin", (_read_cameras_binary, _read_images_binary, _read_points_binary))


# ---------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------


def _write_files(directory, contents: dict, suffix: str, overwrite: bool) -> Path:
    """Write ``{name: bytes}`` into `directory`, each through a temporary file and a rename.
    Nothing is written unless every target may be written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    targets = {name: directory / f"{name}{suffix}" for name in contents}
    for path in targets.values():
        if path.is_dir():
            raise IsADirectoryError(f"{path}: is a directory; cannot write a COLMAP file there.")
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path}: already exists; pass overwrite=True to replace it "
                                  f"(jaxba does not overwrite files by default).")
    for name, path in targets.items():
        tmp = directory / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.partial"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as fh:
                fh.write(contents[name])
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            if tmp.exists():
                tmp.unlink()
            raise
    return directory


def _r(x) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(x))


def _text_contents(rec: Reconstruction) -> dict:
    cams = [
        "# Camera list with one line of data per camera:\n",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
        f"# Number of cameras: {len(rec.cameras)}\n",
    ]
    for cid in rec.cameras:
        c = rec.cameras[cid]
        cams.append(f"{c.id} {c.model} {c.width} {c.height} {' '.join(map(repr, c.params.tolist()))}\n")

    n_img = len(rec.images)
    n_obs = sum(int((im.point3D_ids >= 0).sum()) for im in rec.images.values())
    mean_obs = n_obs / n_img if n_img else 0.0
    imgs = [
        "# Image list with two lines of data per image:\n",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
        f"# Number of images: {n_img}, mean observations per image: {mean_obs!r}\n",
    ]
    for iid in rec.images:
        im = rec.images[iid]
        if not im.name or any(ch.isspace() for ch in im.name):
            raise ValueError(f"image {iid}: its name {im.name!r} is empty or holds whitespace, which "
                             f"the COLMAP text format cannot store.")
        pose = " ".join(map(repr, im.qvec.tolist() + im.tvec.tolist()))
        imgs.append(f"{im.id} {pose} {im.camera_id} {im.name}\n")
        imgs.append(" ".join(f"{x!r} {y!r} {p}" for (x, y), p in zip(im.xys.tolist(), im.point3D_ids.tolist())))
        imgs.append("\n")

    n_pt = len(rec.points3D)
    mean_track = rec.num_observations / n_pt if n_pt else 0.0
    pts = [
        "# 3D point list with one line of data per point:\n",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n",
        f"# Number of points: {n_pt}, mean track length: {mean_track!r}\n",
    ]
    for pid in rec.points3D:
        p = rec.points3D[pid]
        head = f"{p.id} {' '.join(map(repr, p.xyz.tolist()))} {' '.join(map(str, p.rgb.tolist()))} {p.error!r}"
        track = "".join(f" {i} {k}" for i, k in zip(p.image_ids.tolist(), p.point2D_idxs.tolist()))
        pts.append(head + track + "\n")
    return {
        "cameras": "".join(cams).encode("utf-8"),
        "images": "".join(imgs).encode("utf-8"),
        "points3D": "".join(pts).encode("utf-8"),
    }


def write_text(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.txt``, ``images.txt`` and ``points3D.txt`` in directory `path`
    (created if needed). Floats are written with ``repr``, so reading back is exact. Records go
    in the dicts' order (a model read from disk keeps its file order). Refuses to replace
    existing files unless `overwrite`; `rec` is checked before anything is written."""
    check(rec)
    return _write_files(path, _text_contents(rec), ".txt", overwrite)


def _binary_contents(rec: Reconstruction) -> dict:
    cams = [struct.pack("<Q", len(rec.cameras))]
    for cid in rec.cameras:
        c = rec.cameras[cid]
        cams.append(struct.pack("<iiQQ", c.id, CAMERA_MODELS[c.model][0], c.width, c.height))
        cams.append(c.params.astype("<f8").tobytes())
    imgs = [struct.pack("<Q", len(rec.images))]
    for iid in rec.images:
        im = rec.images[iid]
        name = im.name.encode("utf-8")
        if b"\0" in name:
            raise ValueError(f"image {iid}: its name holds a NUL character, which the COLMAP binary "
                             f"format cannot store.")
        imgs.append(struct.pack("<i7di", im.id, *im.qvec.tolist(), *im.tvec.tolist(), im.camera_id))
        imgs.append(name + b"\0")
        keypoints = np.empty(im.xys.shape[0], _KEYPOINT)
        keypoints["x"], keypoints["y"], keypoints["id"] = im.xys[:, 0], im.xys[:, 1], im.point3D_ids
        imgs.append(struct.pack("<Q", keypoints.shape[0]))
        imgs.append(keypoints.tobytes())
    pts = [struct.pack("<Q", len(rec.points3D))]
    for pid in rec.points3D:
        p = rec.points3D[pid]
        pts.append(struct.pack("<Q3d3BdQ", p.id, *p.xyz.tolist(), *p.rgb.tolist(), p.error, p.track_length))
        track = np.empty(p.track_length, _TRACK)
        track["image_id"], track["idx"] = p.image_ids, p.point2D_idxs
        pts.append(track.tobytes())
    return {"cameras": b"".join(cams), "images": b"".join(imgs), "points3D": b"".join(pts)}


def write_binary(path, rec: Reconstruction, overwrite: bool = False) -> Path:
    """Write `rec` as ``cameras.bin``, ``images.bin`` and ``points3D.bin`` in directory `path`
    (created if needed). Records go in the dicts' order, so a model read from binary files is
    written back byte for byte. Refuses to replace existing files unless `overwrite`; `rec` is
    checked before anything is written."""
    check(rec)
    return _write_files(path, _binary_contents(rec), ".bin", overwrite)


# ---------------------------------------------------------------------------------------
# Projection
# ---------------------------------------------------------------------------------------


def _distort_to_pixels(model: str, x, y, params):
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
    _model_params(model)  # raises, naming the model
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

    def __check_init__(self):
        _model_params(self.model)

    def __call__(self, camera, point, observation, intrinsics):
        p_cam = se3_act(camera[:7], point)
        x = p_cam[0] / p_cam[2]
        y = p_cam[1] / p_cam[2]
        u, v = _distort_to_pixels(self.model, x, y, intrinsics)
        return jnp.stack([u, v]) - observation


def _quaternion_rotate(q, p):
    """Rotate rows of ``p`` by the rows of ``q`` (normalised here), as ``so3_act``."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, v = q[..., :1], q[..., 1:]
    uv = 2.0 * np.cross(v, p)
    return p + w * uv + np.cross(v, uv)


def camera_centers(rec: Reconstruction) -> np.ndarray:
    """Camera centres ``c = -Rᵀ t`` in world coordinates, one per image in id order."""
    ids = sorted(rec.images)
    q = np.stack([rec.images[i].qvec for i in ids])
    t = np.stack([rec.images[i].tvec for i in ids])
    conjugate = q * np.array([1.0, -1.0, -1.0, -1.0])
    return _quaternion_rotate(conjugate, -t)


def _observations(rec: Reconstruction, point_ids):
    """Per track element of the points `point_ids` (in that order, track order within):
    image id, keypoint index and the row of `point_ids`."""
    lengths = np.array([rec.points3D[pid].track_length for pid in point_ids], dtype=np.int64)
    if lengths.sum():
        image_ids = np.concatenate([rec.points3D[pid].image_ids for pid in point_ids])
        idxs = np.concatenate([rec.points3D[pid].point2D_idxs for pid in point_ids])
    else:
        image_ids = idxs = np.zeros(0, np.int64)
    rows = np.repeat(np.arange(len(point_ids)), lengths)
    return image_ids.astype(np.int64), idxs.astype(np.int64), rows


def reprojection_errors(rec: Reconstruction):
    """The reprojection error (pixels) of every observation, points in id order, tracks in
    order. Returns ``(point_ids (n,), image_ids (n,), point2D_idxs (n,), errors (n,))``."""
    check(rec)
    point_ids = sorted(rec.points3D)
    image_ids, idxs, rows = _observations(rec, point_ids)
    pid = np.asarray(point_ids, dtype=np.int64)[rows] if len(point_ids) else np.zeros(0, np.int64)
    errors = np.zeros(image_ids.shape[0])
    if not image_ids.size:
        return pid, image_ids, idxs, errors
    xyz = np.stack([rec.points3D[p].xyz for p in point_ids])[rows]
    q = np.stack([rec.images[i].qvec for i in image_ids.tolist()])
    t = np.stack([rec.images[i].tvec for i in image_ids.tolist()])
    observed = np.stack([rec.images[i].xys[k] for i, k in zip(image_ids.tolist(), idxs.tolist())])
    camera_ids = np.array([rec.images[i].camera_id for i in image_ids.tolist()])
    p_cam = _quaternion_rotate(q, xyz) + t
    x, y = p_cam[:, 0] / p_cam[:, 2], p_cam[:, 1] / p_cam[:, 2]
    for model in sorted({rec.cameras[c].model for c in np.unique(camera_ids).tolist()}):
        sel = np.array([rec.cameras[c].model == model for c in camera_ids.tolist()])
        params = np.stack([rec.cameras[c].params for c in camera_ids[sel].tolist()])
        u, v = _distort_to_pixels(model, x[sel], y[sel], params)
        errors[sel] = np.hypot(u - observed[sel, 0], v - observed[sel, 1])
    return pid, image_ids, idxs, errors


def mean_reprojection_errors(rec: Reconstruction) -> dict:
    """Each point's mean reprojection error in pixels (COLMAP's ERROR), ``{point3D_id: e}``.
    Points with an empty track get ``-1.0`` (COLMAP's "not computed")."""
    pid, _, _, errors = reprojection_errors(rec)
    ids, start, counts = np.unique(pid, return_index=True, return_counts=True)
    sums = np.add.reduceat(errors, start) if errors.size else np.zeros(0)
    means = {int(i): float(s / c) for i, s, c in zip(ids, sums, counts)}
    return {p: means.get(p, -1.0) for p in sorted(rec.points3D)}


# ---------------------------------------------------------------------------------------
# Problem <-> reconstruction
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class ProblemIndex:
    """How the rows of a `to_problem` problem map to COLMAP ids.

    - `image_ids[r]`: the COLMAP image of camera row ``r`` (sorted by id).
    - `point_ids[r]`: the COLMAP point3D of point row ``r`` (sorted by id).
    - `camera_ids[r]`: the COLMAP camera of row ``r`` of the group ``"intrinsics"``.
    - `observations[k]`: ``(image_id, point2D_idx)`` of observation ``k``, in the order given
      to `Problem.build` (points by id, each track in order).
    - `model`: the camera model of all the cameras.
    """

    image_ids: np.ndarray
    point_ids: np.ndarray
    camera_ids: np.ndarray
    observations: np.ndarray
    model: str

    def __getitem__(self, key):
        return getattr(self, key)


def to_problem(rec: Reconstruction, *, refine_intrinsics: bool = True, camera_pairs="auto", dtype=None):
    """A bundle-adjustment problem of a COLMAP model: ``(problem, params, index)``.

    One camera row per image, ``(qw, qx, qy, qz, tx, ty, tz)`` = ``T_cam_world`` on SE(3)
    (quaternions normalised); one point row per point3D; one row of the group ``"intrinsics"``
    per COLMAP camera that an image uses (its parameters in COLMAP order), shared by that
    camera's images; one observation per track element ``(image_id, point2D_idx)``, whose pixel
    is ``images[image_id].xys[point2D_idx]``. All cameras must have one model. With
    ``refine_intrinsics=False`` the intrinsics are held fixed. `index` is a `ProblemIndex`.
    `dtype` as for `jaxba.bal.to_problem` (float64 by default; float32 with a warning when
    JAX's x64 mode is off).
    """
    check(rec)
    image_ids = np.array(sorted(rec.images), dtype=np.int64)
    point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
    if not image_ids.size or not point_ids.size:
        raise ValueError(f"the reconstruction has {image_ids.size} images and {point_ids.size} points3D; "
                         f"a problem needs at least one of each.")
    camera_ids = np.array(sorted({rec.images[i].camera_id for i in image_ids.tolist()}), dtype=np.int64)
    models = {}
    for cid in camera_ids.tolist():
        models.setdefault(rec.cameras[cid].model, []).append(cid)
    if len(models) != 1:
        found = "; ".join(f"{m} (cameras {ids[:5]}{'...' if len(ids) > 5 else ''})" for m, ids in sorted(models.items()))
        raise ValueError(f"to_problem needs one camera model for the whole reconstruction, found "
                         f"{len(models)}: {found}.")
    (model,) = models
    for pid in point_ids.tolist():
        if rec.points3D[pid].track_length == 0:
            raise ValueError(f"point3D {pid} has an empty track; an unobserved point cannot be adjusted.")
    obs_image, obs_idx, point_index = _observations(rec, point_ids.tolist())
    image_row = {int(i): r for r, i in enumerate(image_ids.tolist())}
    camera_index = np.array([image_row[i] for i in obs_image.tolist()], dtype=np.int64)
    used = np.bincount(camera_index, minlength=image_ids.size)
    if (used == 0).any():
        i = int(image_ids[np.flatnonzero(used == 0)[0]])
        raise ValueError(f"image {i} ({rec.images[i].name}) observes no point3D; an image without "
                         f"observations cannot be adjusted.")
    pixels = np.stack([rec.images[i].xys[k] for i, k in zip(obs_image.tolist(), obs_idx.tolist())])

    camera_row = {int(c): r for r, c in enumerate(camera_ids.tolist())}
    intrinsics_index = np.array([camera_row[rec.images[i].camera_id] for i in image_ids.tolist()], np.int64)
    dtype = float_dtype(dtype, "jaxba.colmap")
    poses = np.stack([np.concatenate([rec.images[i].qvec / np.linalg.norm(rec.images[i].qvec),
                                      rec.images[i].tvec]) for i in image_ids.tolist()])
    points = np.stack([rec.points3D[p].xyz for p in point_ids.tolist()])
    intrinsics = np.stack([rec.cameras[c].params for c in camera_ids.tolist()])

    params = BAParams(
        cameras=jnp.asarray(poses, dtype),
        points=jnp.asarray(points, dtype),
        groups={"intrinsics": jnp.asarray(intrinsics, dtype)},
    )
    problem = Problem.build(
        ColmapReprojection(model),
        camera_index,
        point_index,
        pixels.astype(dtype),
        num_cameras=int(image_ids.size),
        num_points=int(point_ids.size),
        camera_pairs=camera_pairs,
        params=params,
        groups={"intrinsics": ParameterGroup(intrinsics_index, per="camera")},
        fixed=None if refine_intrinsics else {"intrinsics": True},
    )
    index = ProblemIndex(image_ids, point_ids, camera_ids, np.stack([obs_image, obs_idx], axis=1), model)
    return problem, params, index


def from_params(rec: Reconstruction, index: ProblemIndex, params: BAParams) -> Reconstruction:
    """A new reconstruction with the poses (quaternions normalised), intrinsics and point
    positions of `params`, and each point's ERROR recomputed as its mean reprojection error;
    names, colours, keypoints and tracks are those of `rec`."""
    cameras = np.asarray(params.cameras, dtype=np.float64)
    points = np.asarray(params.points, dtype=np.float64)
    if "intrinsics" not in params.groups:
        raise ValueError("params.groups has no 'intrinsics' (params of to_problem expected).")
    intrinsics = np.asarray(params.groups["intrinsics"], dtype=np.float64)
    n_par = len(_model_params(index.model))
    for what, array, shape in (("cameras", cameras, (index.image_ids.size, 7)),
                               ("points", points, (index.point_ids.size, 3)),
                               ("groups['intrinsics']", intrinsics, (index.camera_ids.size, n_par))):
        if array.shape != shape:
            raise ValueError(f"params.{what} has shape {array.shape}, but the index expects {shape}.")
        if not np.isfinite(array).all():
            raise ValueError(f"params.{what} holds non-finite values.")
    for what, ids, table in (("image", index.image_ids, rec.images), ("point3D", index.point_ids, rec.points3D),
                             ("camera", index.camera_ids, rec.cameras)):
        missing = [int(i) for i in ids.tolist() if int(i) not in table]
        if missing:
            raise ValueError(f"the index names {what} {missing[0]}, which is not in the reconstruction.")

    new_cameras = {cid: dataclasses.replace(c, params=c.params.copy()) for cid, c in rec.cameras.items()}
    for row, cid in enumerate(index.camera_ids.tolist()):
        if new_cameras[cid].model != index.model:
            raise ValueError(f"camera {cid} has model {new_cameras[cid].model}, the index {index.model}.")
        new_cameras[cid].params = intrinsics[row].copy()
    new_images = {iid: dataclasses.replace(im, qvec=im.qvec.copy(), tvec=im.tvec.copy(), xys=im.xys.copy(),
                                           point3D_ids=im.point3D_ids.copy())
                  for iid, im in rec.images.items()}
    for row, iid in enumerate(index.image_ids.tolist()):
        q = cameras[row, :4]
        norm = np.linalg.norm(q)
        if not norm > 0:
            raise ValueError(f"params.cameras[{row}] (image {iid}) has a zero quaternion.")
        new_images[iid].qvec = q / norm
        new_images[iid].tvec = cameras[row, 4:7].copy()
    new_points = {pid: dataclasses.replace(p, xyz=p.xyz.copy(), rgb=p.rgb.copy(), image_ids=p.image_ids.copy(),
                                           point2D_idxs=p.point2D_idxs.copy())
                  for pid, p in rec.points3D.items()}
    for row, pid in enumerate(index.point_ids.tolist()):
        new_points[pid].xyz = points[row].copy()
    out = Reconstruction(new_cameras, new_images, new_points)
    for pid, error in mean_reprojection_errors(out).items():
        out.points3D[pid].error = error
    return out
