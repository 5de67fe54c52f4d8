"""The COLMAP model in memory: cameras, images, points3D, the rigs and frames of COLMAP 3.12+,
and a reconstruction of them, with exact equality and readable differences."""

import dataclasses
from typing import Optional

import numpy as np

from .._geometry import unit_quaternion

# The three parts every model has, in the order of its files.
KINDS = ("cameras", "images", "points3D")
# The two parts a COLMAP 3.12+ model adds: rigs of sensors, and frames (what one rig captured
# at one instant).
RIG_KINDS = ("rigs", "frames")
# The sensor types of a rig, as COLMAP numbers them (its SensorType; -1 is INVALID).
SENSOR_TYPES = {"CAMERA": 0, "IMU": 1}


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
        xys = np.asarray(self.xys, dtype=np.float64)
        if xys.size and (xys.ndim != 2 or xys.shape[1] != 2):
            # A reshape would pair (2, n) keypoints up wrongly without a word.
            raise ValueError(f"image {self.id}: xys must have shape (n, 2), one row (x, y) per keypoint, "
                             f"got {xys.shape}.")
        self.xys = xys.reshape(-1, 2)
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


def _pose_or_none(values):
    return None if values is None else np.asarray(values, dtype=np.float64).reshape(-1)


@dataclasses.dataclass(eq=False)
class RigSensor:
    """A sensor of a rig other than its reference: ``type`` ``"CAMERA"`` (``id`` a camera id)
    or ``"IMU"``, and its pose ``sensor_from_rig`` as ``qvec = (w, x, y, z)`` and ``tvec``, or
    both ``None`` where COLMAP does not know it (``HAS_POSE 0``)."""

    type: str
    id: int
    qvec: Optional[np.ndarray] = None
    tvec: Optional[np.ndarray] = None

    def __post_init__(self):
        self.type, self.id = str(self.type), int(self.id)
        self.qvec = _pose_or_none(self.qvec)
        self.tvec = _pose_or_none(self.tvec)

    @property
    def has_pose(self) -> bool:
        return self.qvec is not None

    @property
    def key(self) -> tuple:
        return (self.type, self.id)


@dataclasses.dataclass(eq=False)
class Rig:
    """A rig (COLMAP 3.12+): sensors mounted together. ``ref_sensor`` is ``(type, id)`` of the
    reference sensor, whose frame is the rig's (``None`` for a rig without sensors); ``sensors``
    are the others, each with its pose ``sensor_from_rig``, in file order."""

    id: int
    ref_sensor: Optional[tuple]
    sensors: list = ()

    def __post_init__(self):
        self.id = int(self.id)
        if self.ref_sensor is not None:
            self.ref_sensor = (str(self.ref_sensor[0]), int(self.ref_sensor[1]))
        self.sensors = list(self.sensors)

    def sensor(self, key) -> Optional[RigSensor]:
        """The non-reference sensor ``(type, id)``, or None."""
        return next((s for s in self.sensors if s.key == tuple(key)), None)

    def __eq__(self, other):
        if not isinstance(other, Rig):
            return NotImplemented
        return not _rig_differences(self, other, 0.0)


@dataclasses.dataclass(eq=False)
class Frame:
    """A frame (COLMAP 3.12+): what the sensors of one rig captured at one instant. Its pose
    ``rig_from_world`` is ``qvec = (w, x, y, z)`` and ``tvec``; ``data_ids`` are
    ``(sensor_type, sensor_id, data_id)`` triples, a camera's data id being an image id. An
    image's pose is then ``sensor_from_rig ∘ rig_from_world`` (identity for the reference
    sensor)."""

    id: int
    rig_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    data_ids: list = ()

    def __post_init__(self):
        self.id, self.rig_id = int(self.id), int(self.rig_id)
        self.qvec = np.asarray(self.qvec, dtype=np.float64).reshape(-1)
        self.tvec = np.asarray(self.tvec, dtype=np.float64).reshape(-1)
        self.data_ids = [(str(t), int(s), int(d)) for t, s, d in self.data_ids]

    @property
    def image_ids(self) -> list:
        return [d for t, _, d in self.data_ids if t == "CAMERA"]

    def __eq__(self, other):
        if not isinstance(other, Frame):
            return NotImplemented
        return not _frame_differences(self, other, 0.0)


def _quaternion_product(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rotate(q, v):
    return _quaternion_product(_quaternion_product(q, np.r_[0.0, v]), q * np.array([1, -1, -1, -1]))[1:]


def compose_poses(first, second) -> np.ndarray:
    """``first ∘ second`` of two poses ``(qw, qx, qy, qz, tx, ty, tz)`` (apply `second` first),
    quaternions normalised, in float64 on the host."""
    q1, q2 = unit_quaternion(first[:4]), unit_quaternion(second[:4])
    return np.r_[_quaternion_product(q1, q2), _rotate(q1, second[4:]) + first[4:]]


def image_pose_in_frame(frame: Frame, sensor: Optional[RigSensor]) -> np.ndarray:
    """The pose ``T_cam_world`` an image of `frame` taken by `sensor` has: ``sensor_from_rig ∘
    rig_from_world``, or the frame's own pose for the rig's reference sensor (`sensor` None)."""
    rig_from_world = np.r_[frame.qvec, frame.tvec]
    if sensor is None:
        return compose_poses(np.r_[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], rig_from_world)
    return compose_poses(np.r_[sensor.qvec, sensor.tvec], rig_from_world)


@dataclasses.dataclass(eq=False)
class Reconstruction:
    """A COLMAP sparse model: dicts keyed by COLMAP id (ids need not be contiguous). `rigs` and
    `frames` are empty for a model without them (COLMAP before 3.12)."""

    cameras: dict
    images: dict
    points3D: dict
    rigs: dict = None
    frames: dict = None

    def __post_init__(self):
        self.rigs = {} if self.rigs is None else self.rigs
        self.frames = {} if self.frames is None else self.frames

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
        rigs = f", {len(self.rigs)} rigs, {len(self.frames)} frames" if self.rigs or self.frames else ""
        return (f"Reconstruction({len(self.cameras)} cameras, {len(self.images)} images, "
                f"{len(self.points3D)} points3D, {self.num_observations} observations{rigs})")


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


def _close(x, y, atol) -> bool:
    if x is None or y is None:
        return x is None and y is None
    return x.shape == y.shape and bool((np.abs(x - y) <= atol).all())


def _rig_differences(a: Rig, b: Rig, pose_atol: float) -> list:
    where = f"rig {a.id}"
    if (a.id, a.ref_sensor) != (b.id, b.ref_sensor):
        return [f"{where}: (id, ref_sensor) {(a.id, a.ref_sensor)} != {(b.id, b.ref_sensor)}"]
    if [s.key for s in a.sensors] != [s.key for s in b.sensors]:
        return [f"{where}: sensors {[s.key for s in a.sensors]} != {[s.key for s in b.sensors]}"]
    pose = lambda s: None if s.qvec is None else s.qvec.tolist() + s.tvec.tolist()
    return [f"{where}: sensor {x.key} pose {pose(x)} != {pose(y)}"
            for x, y in zip(a.sensors, b.sensors)
            if not (_close(x.qvec, y.qvec, pose_atol) and _close(x.tvec, y.tvec, pose_atol))]


def _frame_differences(a: Frame, b: Frame, pose_atol: float) -> list:
    where = f"frame {a.id}"
    out = []
    if (a.id, a.rig_id, a.data_ids) != (b.id, b.rig_id, b.data_ids):
        out.append(f"{where}: (id, rig_id, data_ids) {(a.id, a.rig_id, a.data_ids)} != "
                   f"{(b.id, b.rig_id, b.data_ids)}")
    for field in ("qvec", "tvec"):
        if not _close(getattr(a, field), getattr(b, field), pose_atol):
            out.append(f"{where}: {field} {getattr(a, field).tolist()} != {getattr(b, field).tolist()}")
    return out


def differences(a: Reconstruction, b: Reconstruction, *, pose_atol: float = 0.0,
                error_atol: float = 0.0) -> list:
    """What differs between two reconstructions, as readable lines (empty when equal).

    Everything is compared exactly except poses (of images, frames and rig sensors: ``qvec``,
    ``tvec`` to `pose_atol`) and the ERROR field (to `error_atol`)."""
    out = []
    for kind in KINDS + RIG_KINDS:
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
            elif kind == "rigs":
                out.extend(_rig_differences(x, y, pose_atol))
            elif kind == "frames":
                out.extend(_frame_differences(x, y, pose_atol))
            else:
                out.extend(_point_differences(x, y, error_atol))
    return out
