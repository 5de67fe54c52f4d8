"""The COLMAP model in memory: cameras, images, points3D and a reconstruction of them, with
exact equality and readable differences."""

import dataclasses

import numpy as np

# The three parts of a model, in the order of its files.
KINDS = ("cameras", "images", "points3D")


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
    for kind in KINDS:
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
