"""The COLMAP text format: parsing ``cameras.txt``, ``images.txt``, ``points3D.txt`` and (COLMAP
3.12+) ``rigs.txt`` and ``frames.txt`` with errors at ``file:line``, and writing them with floats
that read back exactly."""

import re
from pathlib import Path

import numpy as np

from .._colmap_cameras import COLMAP_CAMERA_MODELS, COLMAP_SUPPORTED, colmap_unsupported_hint
from .._files import odd_number_token
from ._checks import INT32_MAX, UINT32_MAX, Locator
from ._model import SENSOR_TYPES, Camera, Frame, Image, Point3D, Reconstruction, Rig, RigSensor


class _TextFile:
    """Lines of a text file, with helpers that name ``file:line`` in errors."""

    _HEADER = re.compile(r"#\s*Number of (cameras|images|points|rigs|frames)\s*:\s*(\d+)")

    def __init__(self, path: Path, kind: str):
        self.path = path
        try:
            # utf-8-sig: a byte-order mark, as some Windows editors write, is not part of the first line.
            self.lines = path.read_text(encoding="utf-8-sig").splitlines()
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
            raise ValueError(f"{self.path}:{self.claimed[1]}: the header says {self.claimed[0]} {self.kind} "
                             f"but the file holds {count} (truncated?).")

    def where(self, line_no):
        return f"{self.path}:{line_no}"


def _refuse_odd_numbers(tokens, where, what):
    odd = odd_number_token(tokens)
    if odd is not None:
        raise ValueError(f"{where}: {what} must be a plain number (ASCII digits, no '_'), got {odd!r}.")


def _parse_ints(tokens, where, what, low=None, high=None):
    _refuse_odd_numbers(tokens, where, what)
    try:
        values = np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError):
        for t in tokens:
            try:
                value = int(t)
            except ValueError:
                raise ValueError(f"{where}: {what} must be an integer, got {t!r}.") from None
            if not -2**63 <= value < 2**63:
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
    _refuse_odd_numbers(tokens, where, what)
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


def _read_cameras(path: Path, locate: Locator) -> dict:
    f = _TextFile(path, "cameras")
    cameras = {}
    for line_no, tokens in f.records():
        where = f.where(line_no)
        if len(tokens) < 4:
            raise ValueError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., found "
                             f"{len(tokens)} values.")
        cid = _parse_int(tokens[0], where, "CAMERA_ID", 0, INT32_MAX)
        model = tokens[1]
        if model not in COLMAP_CAMERA_MODELS:
            raise ValueError(f"{where}: unknown camera model {model!r}{colmap_unsupported_hint(model)}; "
                             f"jaxba supports {COLMAP_SUPPORTED}.")
        names = COLMAP_CAMERA_MODELS[model][1]
        width = _parse_int(tokens[2], where, "WIDTH", 1)
        height = _parse_int(tokens[3], where, "HEIGHT", 1)
        if len(tokens) - 4 != len(names):
            raise ValueError(f"{where}: camera {cid} ({model}) needs {len(names)} parameters "
                             f"({' '.join(names)}), found {len(tokens) - 4}.")
        params = _parse_floats(tokens[4:], where, f"a parameter of camera {cid}")
        locate.add("cameras", cid, line_no, where, f.where)
        cameras[cid] = Camera(cid, model, width, height, params)
    f.check_count(len(cameras))
    return cameras


def _read_images(path: Path, locate: Locator) -> dict:
    f = _TextFile(path, "images")
    images = {}
    records = f.records()
    for line_no, tokens in records:
        where = f.where(line_no)
        if len(tokens) != 10:
            raise ValueError(f"{where}: expected 10 values (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                             f"NAME; names cannot contain spaces), found {len(tokens)}.")
        iid = _parse_int(tokens[0], where, "IMAGE_ID", 0, INT32_MAX)
        pose = _parse_floats(tokens[1:8], where, f"the pose of image {iid}")
        cid = _parse_int(tokens[8], where, "CAMERA_ID", 0, INT32_MAX)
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
        locate.add("images", iid, line_no, where, f.where)
        images[iid] = Image(iid, pose[:4], pose[4:], cid, name, xys, ids)
    f.check_count(len(images))
    return images


def _read_points(path: Path, locate: Locator) -> dict:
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
        image_ids = _parse_ints(tokens[8::2], where, f"a track IMAGE_ID of point3D {pid}", 0, INT32_MAX)
        idxs = _parse_ints(tokens[9::2], where, f"a track POINT2D_IDX of point3D {pid}", 0, INT32_MAX)
        locate.add("points3D", pid, line_no, where, f.where)
        points[pid] = Point3D(pid, xyz, rgb.astype(np.uint8), error, image_ids, idxs)
    f.check_count(len(points))
    return points


# The readers of the three files, in the order of KINDS.
READERS = (_read_cameras, _read_images, _read_points)


def _sensor_type(token, where, what) -> str:
    if token not in SENSOR_TYPES:
        raise ValueError(f"{where}: {what} must be one of {', '.join(SENSOR_TYPES)}, got {token!r}.")
    return token


def _read_rigs(path: Path, locate: Locator) -> dict:
    f = _TextFile(path, "rigs")
    rigs = {}
    for line_no, tokens in f.records():
        where = f.where(line_no)
        if len(tokens) < 2:
            raise ValueError(f"{where}: expected RIG_ID NUM_SENSORS [REF_SENSOR_TYPE REF_SENSOR_ID "
                             f"then (SENSOR_TYPE SENSOR_ID HAS_POSE [QW QX QY QZ TX TY TZ]) per other "
                             f"sensor], found {len(tokens)} values.")
        rid = _parse_int(tokens[0], where, "RIG_ID", 0, UINT32_MAX)
        count = _parse_int(tokens[1], where, f"NUM_SENSORS of rig {rid}", 0, UINT32_MAX)
        ref, sensors, k = None, [], 2
        if count:
            if len(tokens) < 4:
                raise ValueError(f"{where}: rig {rid} has {count} sensors but no REF_SENSOR_TYPE "
                                 f"REF_SENSOR_ID.")
            ref = (_sensor_type(tokens[2], where, f"the REF_SENSOR_TYPE of rig {rid}"),
                   _parse_int(tokens[3], where, f"the REF_SENSOR_ID of rig {rid}", 0, UINT32_MAX))
            k = 4
        for j in range(1, count):
            what = f"sensor {j} of rig {rid}"
            if len(tokens) < k + 3:
                raise ValueError(f"{where}: rig {rid} has {count} sensors, but the line ends before "
                                 f"{what} (SENSOR_TYPE SENSOR_ID HAS_POSE).")
            kind = _sensor_type(tokens[k], where, f"the SENSOR_TYPE of {what}")
            sid = _parse_int(tokens[k + 1], where, f"the SENSOR_ID of {what}", 0, UINT32_MAX)
            has_pose = _parse_int(tokens[k + 2], where, f"HAS_POSE of {what}", 0, 1)
            k += 3
            pose = None
            if has_pose:
                if len(tokens) < k + 7:
                    raise ValueError(f"{where}: {what} has HAS_POSE 1 but fewer than 7 pose values "
                                     f"(QW QX QY QZ TX TY TZ) follow.")
                pose = _parse_floats(tokens[k:k + 7], where, f"the sensor_from_rig pose of {what}")
                if not np.linalg.norm(pose[:4]) > 0:
                    raise ValueError(f"{where}: {what} has a zero quaternion.")
                k += 7
            sensors.append(RigSensor(kind, sid, *((pose[:4], pose[4:]) if has_pose else (None, None))))
        if k != len(tokens):
            raise ValueError(f"{where}: {len(tokens) - k} values after the {count} sensors of rig "
                             f"{rid} (is NUM_SENSORS right?).")
        locate.add("rigs", rid, line_no, where, f.where)
        rigs[rid] = Rig(rid, ref, sensors)
    f.check_count(len(rigs))
    return rigs


def _read_frames(path: Path, locate: Locator) -> dict:
    f = _TextFile(path, "frames")
    frames = {}
    for line_no, tokens in f.records():
        where = f.where(line_no)
        if len(tokens) < 10:
            raise ValueError(f"{where}: expected FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS "
                             f"then (SENSOR_TYPE SENSOR_ID DATA_ID) triples, found {len(tokens)} values.")
        fid = _parse_int(tokens[0], where, "FRAME_ID", 0, UINT32_MAX)
        rid = _parse_int(tokens[1], where, f"the RIG_ID of frame {fid}", 0, UINT32_MAX)
        pose = _parse_floats(tokens[2:9], where, f"the rig_from_world pose of frame {fid}")
        if not np.linalg.norm(pose[:4]) > 0:
            raise ValueError(f"{where}: frame {fid} has a zero quaternion.")
        count = _parse_int(tokens[9], where, f"NUM_DATA_IDS of frame {fid}", 0)
        if len(tokens) != 10 + 3 * count:
            raise ValueError(f"{where}: frame {fid} has NUM_DATA_IDS {count}, so {10 + 3 * count} "
                             f"values, found {len(tokens)}.")
        data = [(_sensor_type(tokens[k], where, f"a SENSOR_TYPE of frame {fid}"),
                 _parse_int(tokens[k + 1], where, f"a SENSOR_ID of frame {fid}", 0, UINT32_MAX),
                 _parse_int(tokens[k + 2], where, f"a DATA_ID of frame {fid}", 0))
                for k in range(10, len(tokens), 3)]
        locate.add("frames", fid, line_no, where, f.where)
        frames[fid] = Frame(fid, rid, pose[:4], pose[4:], data)
    f.check_count(len(frames))
    return frames


# The readers of rigs.txt and frames.txt, in the order of RIG_KINDS.
RIG_READERS = (_read_rigs, _read_frames)


def _comments(*lines) -> list:
    """The header lines of a file, as COLMAP writes them."""
    return [f"# {line}\n" for line in lines]


def contents(rec: Reconstruction) -> dict:
    """The three files of `rec` as ``{kind: bytes}``."""
    cams = _comments("Camera list with one line of data per camera:",
                     "  CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                     f"Number of cameras: {len(rec.cameras)}")
    for cid in rec.cameras:
        c = rec.cameras[cid]
        cams.append(f"{c.id} {c.model} {c.width} {c.height} {' '.join(map(repr, c.params.tolist()))}\n")

    n_img = len(rec.images)
    n_obs = sum(int((im.point3D_ids >= 0).sum()) for im in rec.images.values())
    mean_obs = n_obs / n_img if n_img else 0.0
    imgs = _comments("Image list with two lines of data per image:",
                     "  IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                     "  POINTS2D[] as (X, Y, POINT3D_ID)",
                     f"Number of images: {n_img}, mean observations per image: {mean_obs!r}")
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
    pts = _comments("3D point list with one line of data per point:",
                    "  POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                    f"Number of points: {n_pt}, mean track length: {mean_track!r}")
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

def rig_contents(rec: Reconstruction) -> dict:
    """``rigs.txt`` and ``frames.txt`` of `rec` as ``{kind: bytes}``."""
    rigs = _comments("Rig calib list with one line of data per calib:",
                     "  RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, "
                     "SENSOR_ID, HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])",
                     f"Number of rigs: {len(rec.rigs)}")
    for rig in rec.rigs.values():
        fields = [str(rig.id), str(len(rig.sensors) + (rig.ref_sensor is not None))]
        if rig.ref_sensor is not None:
            fields += [rig.ref_sensor[0], str(rig.ref_sensor[1])]
        for s in rig.sensors:
            fields += [s.type, str(s.id), str(int(s.has_pose))]
            if s.has_pose:
                fields += map(repr, s.qvec.tolist() + s.tvec.tolist())
        rigs.append(" ".join(fields) + "\n")
    frames = _comments("Frame list with one line of data per frame:",
                       "  FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, "
                       "DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)",
                       f"Number of frames: {len(rec.frames)}")
    for fr in rec.frames.values():
        pose = " ".join(map(repr, fr.qvec.tolist() + fr.tvec.tolist()))
        data = "".join(f" {t} {s} {d}" for t, s, d in fr.data_ids)
        frames.append(f"{fr.id} {fr.rig_id} {pose} {len(fr.data_ids)}{data}\n")
    return {"rigs": "".join(rigs).encode("utf-8"), "frames": "".join(frames).encode("utf-8")}
