"""Validation of a COLMAP model: supported camera models, finite values, ids in range, links
(images to cameras, keypoints to points, tracks) that are each other's inverse, and rigs and
frames that hold the images consistently, with errors located at ``file:line`` or ``file at
byte N`` when the model was read from files."""

import numpy as np

from .._colmap_cameras import COLMAP_CAMERA_MODELS, COLMAP_SUPPORTED
from .._geometry import unit_quaternion
from ._model import KINDS, RIG_KINDS, SENSOR_TYPES, Reconstruction, image_pose_in_frame

INT32_MAX = 2**31 - 1
UINT32_MAX = 2**32 - 1
INT64_MAX = 2**63 - 1
UINT64_MAX = 2**64 - 1
_SINGULAR = {"cameras": "camera", "images": "image", "points3D": "point3D", "rigs": "rig", "frames": "frame"}
# How far an image's stored pose may lie from its frame's pose composed with its sensor's
# (quaternion entries; translation relative to 1 + its size): COLMAP writes both from one
# computation with 17 digits, so anything above rounding means the files disagree.
_POSE_RTOL = 1e-6


class Locator:
    """Where a record came from, for error messages: ``file:line`` or ``file at byte N``."""

    def __init__(self, paths=None, binary=False):
        self.paths = paths or {}
        self.binary = binary
        self.where = {kind: {} for kind in KINDS + RIG_KINDS}

    def __call__(self, kind: str, record_id: int, second_line: bool = False) -> str:
        path = self.paths.get(kind)
        pos = self.where[kind].get(record_id)
        if path is None or pos is None:
            return f"{kind} record {record_id}"
        if self.binary:
            return f"{path} at byte {pos}"
        return f"{path}:{pos + 1 if second_line else pos}"

    def add(self, kind: str, record_id: int, pos: int, where: str, where_at) -> None:
        """Record that `record_id` was read at `pos` (`where`); a duplicate id raises, naming
        where the first was (`where_at(pos)` formats a position)."""
        seen = self.where[kind]
        if record_id in seen:
            raise ValueError(f"{where}: duplicate {_SINGULAR[kind]} id {record_id} (first at "
                             f"{where_at(seen[record_id])}).")
        seen[record_id] = pos


def _check_records(rec: Reconstruction, locate: Locator) -> None:
    """Per-record checks of a reconstruction (shapes, finiteness, ids, models)."""
    for kind in KINDS:
        for key, value in getattr(rec, kind).items():
            if key != value.id:
                raise ValueError(f"{locate(kind, value.id)}: {kind}[{key}] holds a record with id {value.id}.")
    for cam in rec.cameras.values():
        where = locate("cameras", cam.id)
        if cam.model not in COLMAP_CAMERA_MODELS:
            raise ValueError(f"{where}: camera {cam.id} has unsupported camera model {cam.model!r}; "
                             f"jaxba supports {COLMAP_SUPPORTED}.")
        names = COLMAP_CAMERA_MODELS[cam.model][1]
        if cam.params.shape != (len(names),):
            raise ValueError(f"{where}: camera {cam.id} ({cam.model}) needs {len(names)} parameters "
                             f"({' '.join(names)}), got {cam.params.size}.")
        if not np.isfinite(cam.params).all():
            raise ValueError(f"{where}: camera {cam.id} has a non-finite parameter {cam.params.tolist()}.")
        if not 0 <= cam.id <= INT32_MAX:
            raise ValueError(f"{where}: camera id {cam.id} is outside 0..{INT32_MAX}.")
        if cam.width <= 0 or cam.height <= 0:
            raise ValueError(f"{where}: camera {cam.id} has a non-positive size {cam.width}x{cam.height}.")
    for im in rec.images.values():
        where = locate("images", im.id)
        if not 0 <= im.id <= INT32_MAX:
            raise ValueError(f"{where}: image id {im.id} is outside 0..{INT32_MAX}.")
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


def _check_links(rec: Reconstruction, locate: Locator) -> None:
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


def _check_rigs(rec: Reconstruction, locate: Locator) -> None:
    """Rigs and frames (COLMAP 3.12+), when the model has them: sensors that exist and belong
    to one rig, frames of existing rigs holding their rig's sensors, every image in exactly one
    frame, and image poses that equal ``sensor_from_rig ∘ rig_from_world``."""
    if not rec.rigs and not rec.frames:
        return
    for kind in RIG_KINDS:
        for key, value in getattr(rec, kind).items():
            if key != value.id:
                raise ValueError(f"{locate(kind, value.id)}: {kind}[{key}] holds a record with id {value.id}.")
    rig_of_camera = {}
    for rig in rec.rigs.values():
        where = locate("rigs", rig.id)
        if not 0 <= rig.id <= UINT32_MAX:
            raise ValueError(f"{where}: rig id {rig.id} is outside 0..{UINT32_MAX}.")
        keys = ([rig.ref_sensor] if rig.ref_sensor is not None else []) + [s.key for s in rig.sensors]
        if rig.ref_sensor is None and rig.sensors:
            raise ValueError(f"{where}: rig {rig.id} has sensors but no reference sensor.")
        if len(set(keys)) != len(keys):
            repeated = next(k for k in keys if keys.count(k) > 1)
            raise ValueError(f"{where}: rig {rig.id} names sensor {repeated[0]} {repeated[1]} twice.")
        for kind, sid in keys:
            if kind not in SENSOR_TYPES:
                raise ValueError(f"{where}: rig {rig.id} has a sensor of type {kind!r}; COLMAP's are "
                                 f"{', '.join(SENSOR_TYPES)}.")
            if not 0 <= sid <= UINT32_MAX:
                raise ValueError(f"{where}: rig {rig.id} has {kind} id {sid}, outside 0..{UINT32_MAX}.")
            if kind == "CAMERA":
                if sid not in rec.cameras:
                    raise ValueError(f"{where}: rig {rig.id} names camera {sid}, which is not in the cameras.")
                if sid in rig_of_camera:
                    raise ValueError(f"{where}: camera {sid} is a sensor of rig {rig.id} and of rig "
                                     f"{rig_of_camera[sid]} ({locate('rigs', rig_of_camera[sid])}); a "
                                     f"camera belongs to one rig.")
                rig_of_camera[sid] = rig.id
        for s in rig.sensors:
            if s.has_pose and not (s.qvec.shape == (4,) and s.tvec.shape == (3,)
                                   and np.isfinite(s.qvec).all() and np.isfinite(s.tvec).all()
                                   and np.linalg.norm(s.qvec) > 0):
                raise ValueError(f"{where}: the sensor_from_rig pose of {s.type} {s.id} in rig {rig.id} "
                                 f"needs a non-zero qvec of 4 and a tvec of 3 finite numbers.")
    frame_of_image = {}
    for fr in rec.frames.values():
        where = locate("frames", fr.id)
        if not 0 <= fr.id <= UINT32_MAX:
            raise ValueError(f"{where}: frame id {fr.id} is outside 0..{UINT32_MAX}.")
        rig = rec.rigs.get(fr.rig_id)
        if rig is None:
            raise ValueError(f"{where}: frame {fr.id} names rig {fr.rig_id}, which is not in the rigs.")
        if not (fr.qvec.shape == (4,) and fr.tvec.shape == (3,) and np.isfinite(fr.qvec).all()
                and np.isfinite(fr.tvec).all() and np.linalg.norm(fr.qvec) > 0):
            raise ValueError(f"{where}: frame {fr.id} needs a non-zero qvec of 4 and a tvec of 3 finite numbers.")
        for kind, sid, data_id in fr.data_ids:
            if not 0 <= data_id <= UINT64_MAX:
                raise ValueError(f"{where}: frame {fr.id} has data id {data_id}, outside 0..{UINT64_MAX}.")
            if (kind, sid) != rig.ref_sensor and rig.sensor((kind, sid)) is None:
                raise ValueError(f"{where}: frame {fr.id} holds data of {kind} {sid}, which is not a "
                                 f"sensor of its rig {rig.id}.")
            if kind != "CAMERA":
                continue
            image = rec.images.get(data_id)
            if image is None:
                raise ValueError(f"{where}: frame {fr.id} names image {data_id}, which is not in the images.")
            if image.camera_id != sid:
                raise ValueError(f"{where}: frame {fr.id} names image {data_id} as taken by camera "
                                 f"{sid}, but the image's camera is {image.camera_id} "
                                 f"({locate('images', data_id)}).")
            if data_id in frame_of_image:
                first = frame_of_image[data_id]
                raise ValueError(f"{where}: image {data_id} is in frame {fr.id} and in frame {first} "
                                 f"({locate('frames', first)}); an image belongs to one frame.")
            frame_of_image[data_id] = fr.id
    for im in rec.images.values():
        fid = frame_of_image.get(im.id)
        if fid is None:
            raise ValueError(f"{locate('images', im.id)}: image {im.id} ({im.name}) is in no frame; "
                             f"with rigs and frames, every image belongs to one frame.")
        fr = rec.frames[fid]
        rig = rec.rigs[fr.rig_id]
        key = ("CAMERA", im.camera_id)
        sensor = None if key == rig.ref_sensor else rig.sensor(key)
        if sensor is not None and not sensor.has_pose:
            continue  # COLMAP knows no sensor_from_rig: the image's pose stands alone
        expected = image_pose_in_frame(fr, sensor)
        q = unit_quaternion(im.qvec)
        rotation_gap = min(np.abs(q - expected[:4]).max(), np.abs(q + expected[:4]).max())
        translation_gap = np.abs(im.tvec - expected[4:]).max()
        if rotation_gap > _POSE_RTOL or translation_gap > _POSE_RTOL * (1.0 + np.abs(expected[4:]).max()):
            raise ValueError(f"{locate('images', im.id)}: the pose of image {im.id} is not its frame "
                             f"{fid}'s rig_from_world composed with camera {im.camera_id}'s "
                             f"sensor_from_rig (rig {rig.id}): quaternion off by {rotation_gap:.3g}, "
                             f"translation by {translation_gap:.3g} ({locate('frames', fid)}).")


def check(rec: Reconstruction) -> None:
    """Raise `ValueError` unless `rec` is a consistent COLMAP model: supported models with the
    right parameter counts, finite values, images naming existing cameras, keypoints naming
    existing points, tracks that are exactly the inverse of the keypoints' point3D ids, and
    (COLMAP 3.12+) rigs whose sensors exist and belong to one rig, and frames that hold every
    image once, with the image's pose equal to ``sensor_from_rig ∘ rig_from_world``."""
    check_located(rec, Locator())


def check_located(rec: Reconstruction, locate: Locator) -> None:
    """`check`, naming in errors where `locate` says each record was read."""
    _check_records(rec, locate)
    _check_links(rec, locate)
    _check_rigs(rec, locate)
