"""The COLMAP binary format: parsing ``cameras.bin``, ``images.bin``, ``points3D.bin`` and
(COLMAP 3.12+) ``rigs.bin`` and ``frames.bin`` with errors at ``file at byte N``, and writing
them byte for byte as COLMAP does."""

import struct
from pathlib import Path

import numpy as np

from .._colmap_cameras import COLMAP_CAMERA_MODELS, COLMAP_MODEL_BY_ID, COLMAP_UNSUPPORTED_MODELS
from ._checks import INT64_MAX, Locator
from ._model import SENSOR_TYPES, Camera, Frame, Image, Point3D, Reconstruction, Rig, RigSensor

_KEYPOINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<i4"), ("idx", "<i4")])


class _BinaryFile:
    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0
        self.hint = None  # added to the message of a truncated read

    def where(self, pos=None):
        return f"{self.path} at byte {self.pos if pos is None else pos}"

    def _need(self, size, what):
        if self.pos + size > len(self.data):
            raise ValueError(f"{self.where()}: the file is truncated: reading {what} needs {size} "
                             f"bytes but only {len(self.data) - self.pos} remain (file size "
                             f"{len(self.data)})" + (f"; {self.hint}." if self.hint else "."))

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
        control = next((i for i, byte in enumerate(raw) if byte < 0x20), None)
        if control is not None:
            # Names are file paths. Where a name's NUL is missing, the next NUL lies in the binary
            # records after it, whose small integers are control bytes.
            raise ValueError(f"{self.where()}: {what} holds the control byte 0x{raw[control]:02x} at its "
                             f"byte {control}: its terminating NUL is missing, or the file is damaged.")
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


def _reader(kind: str, counted: str, last: str, parse, smallest: str):
    """The reader of one binary file: a u64 count of records, then `parse(f, i, count)` of
    each, whose position goes to the locator (where a duplicate id raises). `smallest` is the
    struct format of a record's fixed part, its least size."""

    def read(path: Path, locate: Locator) -> dict:
        f = _BinaryFile(path)
        (count,) = f.unpack("<Q", f"the number of {counted}")
        room = (len(f.data) - f.pos) // struct.calcsize(smallest)
        if count > room:
            # Truncation then says why: a big-endian count, or a damaged one, reads as ~1e17.
            f.hint = (f"the file claims {count} {counted}, more than its {len(f.data)} bytes can hold "
                      f"({room}): it is truncated, its count is damaged, or it is not a little-endian "
                      f"COLMAP {kind}.bin")
        records = {}
        for i in range(count):
            start = f.pos
            record = parse(f, i, count)
            locate.add(kind, record.id, start, f.where(start), f.where)
            records[record.id] = record
        f.finish(last)
        return records

    return read


def _camera(f: _BinaryFile, i: int, count: int) -> Camera:
    start = f.pos
    cid, model_id, width, height = f.unpack("<iiQQ", f"camera {i} of {count}")
    if cid < 0:
        raise ValueError(f"{f.where(start)}: camera {i} has a negative CAMERA_ID {cid}.")
    if model_id not in COLMAP_MODEL_BY_ID:
        name = COLMAP_UNSUPPORTED_MODELS.get(model_id)
        what = f"camera model {name} (id {model_id})" if name else f"unknown camera model id {model_id}"
        raise ValueError(f"{f.where(start + 4)}: camera {cid} has {what}; jaxba supports "
                         f"{', '.join(f'{n} ({m})' for n, (m, _) in COLMAP_CAMERA_MODELS.items())}.")
    model = COLMAP_MODEL_BY_ID[model_id]
    if width == 0 or height == 0 or width > INT64_MAX or height > INT64_MAX:
        raise ValueError(f"{f.where(start + 8)}: camera {cid} has an invalid size {width}x{height}.")
    n = len(COLMAP_CAMERA_MODELS[model][1])
    ppos = f.pos
    params = _finite(f.unpack(f"<{n}d", f"the {n} parameters of camera {cid} ({model})"), f, ppos,
                     f"a parameter of camera {cid}")
    return Camera(cid, model, width, height, params)


def _image(f: _BinaryFile, i: int, count: int) -> Image:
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
    return Image(iid, pose[:4], pose[4:], cid, name, xys, ids)


def _point(f: _BinaryFile, i: int, count: int) -> Point3D:
    start = f.pos
    values = f.unpack("<Q3d3BdQ", f"point3D {i} of {count}")
    pid, xyz, rgb, error, length = values[0], values[1:4], values[4:7], values[7], values[8]
    if pid > INT64_MAX:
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
    return Point3D(pid, xyz, np.array(rgb, dtype=np.uint8), error,
                   track["image_id"].astype(np.int64), track["idx"].astype(np.int64))


# The readers of the three files, in the order of KINDS.
READERS = (
    _reader("cameras", "cameras", "camera", _camera, "<iiQQ"),
    _reader("images", "images", "image", _image, "<i7dicQ"),
    _reader("points3D", "points", "point3D", _point, "<Q3d3BdQ"),
)


_SENSOR_TYPE_BY_CODE = {code: name for name, code in SENSOR_TYPES.items()}


def _sensor(f: _BinaryFile, what: str) -> tuple:
    pos = f.pos
    code, sid = f.unpack("<iI", what)
    if code not in _SENSOR_TYPE_BY_CODE:
        raise ValueError(f"{f.where(pos)}: {what} has sensor type {code}; COLMAP's are "
                         f"{', '.join(f'{n} ({c})' for n, c in SENSOR_TYPES.items())}.")
    return _SENSOR_TYPE_BY_CODE[code], sid


def _pose7(f: _BinaryFile, what: str) -> np.ndarray:
    pos = f.pos
    pose = _finite(f.unpack("<7d", what), f, pos, what)
    if not np.linalg.norm(pose[:4]) > 0:
        raise ValueError(f"{f.where(pos)}: {what} has a zero quaternion.")
    return pose


def _rig(f: _BinaryFile, i: int, count: int) -> Rig:
    rid, num_sensors = f.unpack("<II", f"rig {i} of {count}")
    ref = _sensor(f, f"the reference sensor of rig {rid}") if num_sensors else None
    sensors = []
    for j in range(1, num_sensors):
        what = f"sensor {j} of rig {rid}"
        kind, sid = _sensor(f, what)
        pos = f.pos
        (has_pose,) = f.unpack("<B", f"HAS_POSE of {what}")
        if has_pose > 1:
            raise ValueError(f"{f.where(pos)}: HAS_POSE of {what} is {has_pose}, not 0 or 1.")
        pose = _pose7(f, f"the sensor_from_rig pose of {what}") if has_pose else None
        sensors.append(RigSensor(kind, sid, *((pose[:4], pose[4:]) if has_pose else (None, None))))
    return Rig(rid, ref, sensors)


def _frame(f: _BinaryFile, i: int, count: int) -> Frame:
    fid, rid = f.unpack("<II", f"frame {i} of {count}")
    pose = _pose7(f, f"the rig_from_world pose of frame {fid}")
    (n,) = f.unpack("<I", f"NUM_DATA_IDS of frame {fid}")
    data = []
    for k in range(n):
        kind, sid = _sensor(f, f"data id {k} of frame {fid}")
        (data_id,) = f.unpack("<Q", f"data id {k} of frame {fid}")
        data.append((kind, sid, data_id))
    return Frame(fid, rid, pose[:4], pose[4:], data)


# The readers of rigs.bin and frames.bin, in the order of RIG_KINDS.
RIG_READERS = (_reader("rigs", "rigs", "rig", _rig, "<II"), _reader("frames", "frames", "frame", _frame, "<II7dI"))


def contents(rec: Reconstruction) -> dict:
    """The three files of `rec` as ``{kind: bytes}``."""
    cams = [struct.pack("<Q", len(rec.cameras))]
    for cid in rec.cameras:
        c = rec.cameras[cid]
        cams.append(struct.pack("<iiQQ", c.id, COLMAP_CAMERA_MODELS[c.model][0], c.width, c.height))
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

def rig_contents(rec: Reconstruction) -> dict:
    """``rigs.bin`` and ``frames.bin`` of `rec` as ``{kind: bytes}``."""
    rigs = [struct.pack("<Q", len(rec.rigs))]
    for rig in rec.rigs.values():
        rigs.append(struct.pack("<II", rig.id, len(rig.sensors) + (rig.ref_sensor is not None)))
        if rig.ref_sensor is not None:
            rigs.append(struct.pack("<iI", SENSOR_TYPES[rig.ref_sensor[0]], rig.ref_sensor[1]))
        for s in rig.sensors:
            rigs.append(struct.pack("<iIB", SENSOR_TYPES[s.type], s.id, int(s.has_pose)))
            if s.has_pose:
                rigs.append(struct.pack("<7d", *s.qvec.tolist(), *s.tvec.tolist()))
    frames = [struct.pack("<Q", len(rec.frames))]
    for fr in rec.frames.values():
        frames.append(struct.pack("<II7dI", fr.id, fr.rig_id, *fr.qvec.tolist(), *fr.tvec.tolist(),
                                  len(fr.data_ids)))
        frames.extend(struct.pack("<iIQ", SENSOR_TYPES[t], s, d) for t, s, d in fr.data_ids)
    return {"rigs": b"".join(rigs), "frames": b"".join(frames)}
