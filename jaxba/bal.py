"""Bundle Adjustment in the Large (BAL) files: read, write, normalise and perturb.

The format (Agarwal et al., ECCV 2010): a header ``num_cameras num_points num_observations``,
one ``camera_index point_index x y`` line per observation, then 9 values per camera
(angle-axis (3), translation (3), f, k1, k2) and 3 per point. Plain, ``.bz2`` and ``.gz`` files
are read (compression is detected from the file's first bytes, not its name).

Every malformed input raises `ValueError` naming the file, the line and what was expected;
nothing is silently dropped.
"""

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Optional

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from ._host import device_array
from ._camera import SnavelyReprojection, SnavelySE3Reprojection
from ._files import odd_number_token, text_lines, write_atomically
from ._geometry import angle_axis_rotate, angle_axis_to_quaternion, quaternion_to_angle_axis
from ._problem import BAParams, Problem, float_dtype
from ._shard import AXIS_NAME as SHARD_AXIS, _point_runs_of_counts as point_runs_of_counts, addressable_shards, \
    array_from_shards, one_axis_mesh, shard_part

__all__ = ["BALData", "read", "load", "load_sharded", "to_problem", "from_params", "write", "save", "camera_centers",
           "normalize", "denormalize", "offset_ratio", "perturb"]

# Compiled once per shape: op by op, a vmapped rotation of a new camera count compiled each of
# its operations apart, about 1 s on CPU, which every `jaxba solve` paid to write its cameras.
_quaternions_of = jax.jit(jax.vmap(angle_axis_to_quaternion))
_angle_axes_of = jax.jit(jax.vmap(quaternion_to_angle_axis))
_rotated = jax.jit(jax.vmap(angle_axis_rotate))


class BALData:
    """The raw contents of a BAL file, as numpy arrays, in file order."""

    def __init__(self, camera_index, point_index, observations, cameras, points):
        self.cameras = _float_rows("cameras", cameras, 9, "angle-axis (3), translation (3), f, k1, k2")
        self.points = _float_rows("points", points, 3, "x, y, z")
        self.observations = _float_rows("observations", observations, 2, "x, y")
        n_obs = self.observations.shape[0]
        self.camera_index = _index("camera_index", camera_index, n_obs, self.cameras.shape[0])
        self.point_index = _index("point_index", point_index, n_obs, self.points.shape[0])

    @property
    def num_cameras(self):
        return self.cameras.shape[0]

    @property
    def num_points(self):
        return self.points.shape[0]

    @property
    def num_observations(self):
        return self.observations.shape[0]


def _float_rows(name: str, values, width: int, layout: str) -> np.ndarray:
    """`values` as float64 rows of `width`, refused (naming `name`) in any other shape: a
    camera of 8 values would otherwise read its ninth from the next row."""
    array = np.asarray(values)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise ValueError(f"BALData {name} must hold numbers, got dtype {array.dtype}.")
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"BALData {name} must have shape (n, {width}) ({layout}), got {array.shape}.")
    return array.astype(np.float64, copy=False)


def _index(name: str, values, n_obs: int, size: int) -> np.ndarray:
    """`values` as int64 indices, one per observation, each in ``0..size-1``; float indices are
    refused rather than truncated (0.7 would become camera 0)."""
    array = np.asarray(values)
    if array.dtype == bool or not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"BALData {name} must hold integers, got dtype {array.dtype}.")
    if array.shape != (n_obs,):
        raise ValueError(f"BALData {name} must have shape ({n_obs},), one entry per observation, got {array.shape}.")
    array = array.astype(np.int64, copy=False)
    if n_obs:
        bad = np.flatnonzero((array < 0) | (array >= size))
        if bad.size:
            raise ValueError(f"BALData {name}[{int(bad[0])}] = {int(array[bad[0]])} is outside 0..{size - 1} "
                             f"({bad.size} such entries).")
    return array


def read(path) -> BALData:
    """Parse a BAL file into `BALData`, checking everything the format promises."""
    path = Path(path)
    lines = _Lines(path)
    n_cam, n_pt, n_obs = _header(lines)
    camera_index, point_index, observations, _ = _observations(lines, n_cam, n_pt, n_obs)
    cameras, points = _parameters(lines, n_cam, n_pt)
    _check_all_used(path, camera_index, point_index, n_cam, n_pt)
    return BALData(camera_index, point_index, observations, cameras, points)


class _Lines:
    """The lines of a BAL file, read as a stream, as ``(line number from 1, line)``; every loop
    over it goes on where the last stopped."""

    def __init__(self, path: Path):
        self.path = path
        self.numbered = enumerate(text_lines(path, "BAL file"), 1)

    def __iter__(self):
        return self.numbered

    def at(self, line_no: int) -> str:
        return f"{self.path}:{line_no}"


def _header(lines: _Lines) -> tuple:
    """``(num_cameras, num_points, num_observations)`` from the first non-blank line."""
    header, line_no = None, 0
    for line_no, line in lines:
        header = line.split()
        if header:
            break
    if not header:
        raise ValueError(f"{lines.path}: the file is empty; expected a header 'num_cameras num_points "
                         f"num_observations'.")
    if "_" in line:
        _refuse_separator(lines, line_no, header)
    if len(header) != 3:
        raise ValueError(f"{lines.at(line_no)}: expected a header of 3 integers "
                         f"(num_cameras num_points num_observations), found {len(header)} values.")
    sizes = []
    for name, token in zip(("num_cameras", "num_points", "num_observations"), header):
        try:
            value = int(token)
        except ValueError:
            raise ValueError(f"{lines.at(line_no)}: {name} must be an integer, got {token!r}.") from None
        if value <= 0:
            raise ValueError(f"{lines.at(line_no)}: {name} must be positive, got {value}; a BAL "
                             f"problem needs at least one camera, point and observation.")
        sizes.append(value)
    return tuple(sizes)


def _refuse_separator(lines: _Lines, line_no: int, parts):
    """A BAL file holds plain numbers; Python would read ``1e5_0`` as 1e50."""
    raise ValueError(f"{lines.at(line_no)}: expected a number, got {odd_number_token(parts)!r}; digit "
                     f"separators ('_') are not part of the BAL format.")


@contextlib.contextmanager
def _header_sized(lines: _Lines, what: str):
    """Allocation of arrays of the header's sizes, whose failure blames the header: a damaged
    or foreign file can claim more than any machine holds, long before it ends."""
    try:
        yield
    except MemoryError:
        raise ValueError(f"{lines.path}: the header claims {what}, more than this machine's memory holds; "
                         f"is this a BAL file, and is its header right?") from None


def _observations(lines: _Lines, n_cam: int, n_pt: int, n_obs: int, keep=None, kept: Optional[int] = None,
                  values: bool = True):
    """The observation lines, every one checked: ``(camera_index, point_index, xy, position)``.

    With `keep` (a mask of the points) only the `kept` observations of those points are stored,
    with their `position` in the file's order; without `values` no coordinates are stored."""
    size = n_obs if keep is None else kept
    with _header_sized(lines, f"{n_obs} observations"):
        camera_index = np.empty(size, np.int64)
        point_index = np.empty(size, np.int64)
        observations = np.empty((size, 2), np.float64) if values else None
        position = None if keep is None else np.empty(size, np.int64)
    k = stored = 0
    for line_no, line in lines:
        parts = line.split()
        if not parts:
            continue
        if "_" in line:
            _refuse_separator(lines, line_no, parts)
        if len(parts) != 4:
            raise ValueError(f"{lines.at(line_no)}: expected 4 values for observation {k} "
                             f"(camera_index point_index x y), found {len(parts)}.")
        try:
            c, p = int(parts[0]), int(parts[1])
        except ValueError:
            raise ValueError(f"{lines.at(line_no)}: camera and point indices must be integers, got "
                             f"{parts[0]!r} {parts[1]!r}.") from None
        if not 0 <= c < n_cam:
            raise ValueError(f"{lines.at(line_no)}: camera index {c} is outside 0..{n_cam - 1}.")
        if not 0 <= p < n_pt:
            raise ValueError(f"{lines.at(line_no)}: point index {p} is outside 0..{n_pt - 1}.")
        try:
            x, y = float(parts[2]), float(parts[3])
        except ValueError:
            raise ValueError(f"{lines.at(line_no)}: observation {k} has a non-numeric coordinate in "
                             f"{parts[2]!r} {parts[3]!r}.") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"{lines.at(line_no)}: observation {k} is not finite ({x}, {y}).")
        if keep is None or keep[p]:
            camera_index[stored], point_index[stored] = c, p
            if values:
                observations[stored] = x, y
            if position is not None:
                position[stored] = k
            stored += 1
        k += 1
        if k == n_obs:
            break
    if k < n_obs:
        raise ValueError(f"{lines.path}: the file ends after {k} of {n_obs} observations "
                         f"(truncated?).")
    return camera_index, point_index, observations, position


def _parameters(lines: _Lines, n_cam: int, n_pt: int, keep=None):
    """9 values per camera then 3 per point, laid out over any number of lines, every one
    checked: ``(cameras, points)``, the points only those of `keep` (a mask) if given."""
    n_values = 9 * n_cam + 3 * n_pt
    with _header_sized(lines, f"{n_cam} cameras and {n_pt} points"):
        cameras = np.empty(9 * n_cam, np.float64)
        points = np.empty((n_pt if keep is None else int(np.count_nonzero(keep)), 3), np.float64)
    rank = None if keep is None else np.cumsum(keep) - 1
    tokens, token_lines, done = [], [], 0

    def convert():
        nonlocal done
        try:
            chunk = np.array(tokens, dtype=np.float64)
        except ValueError:
            for t, ln in zip(tokens, token_lines):
                try:
                    float(t)
                except ValueError:
                    raise ValueError(f"{lines.at(ln)}: expected a number, got {t!r}.") from None
            raise
        bad = ~np.isfinite(chunk)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            i = done + j
            what = f"camera {i // 9}" if i < 9 * n_cam else f"point {(i - 9 * n_cam) // 3}"
            raise ValueError(f"{lines.at(token_lines[j])}: {what} has a non-finite value {tokens[j]!r}.")
        at = done + np.arange(chunk.shape[0])
        on_camera = at < 9 * n_cam
        cameras[at[on_camera]] = chunk[on_camera]
        point_value = at[~on_camera] - 9 * n_cam
        point, coordinate = point_value // 3, point_value % 3
        chunk = chunk[~on_camera]
        if keep is not None:
            mine = keep[point]
            point, coordinate, chunk = rank[point[mine]], coordinate[mine], chunk[mine]
        points[point, coordinate] = chunk
        done += len(tokens)
        tokens.clear()
        token_lines.clear()

    extra = None
    for line_no, line in lines:
        parts = line.split()
        if not parts:
            continue
        if "_" in line:
            _refuse_separator(lines, line_no, parts)
        if done + len(tokens) + len(parts) > n_values:
            fits = n_values - done - len(tokens)
            tokens.extend(parts[:fits])
            token_lines.extend([line_no] * fits)
            extra = (line_no, parts[fits], len(parts) - fits)
            break
        tokens.extend(parts)
        token_lines.extend([line_no] * len(parts))
        if len(tokens) >= _PARAMETER_CHUNK:
            convert()
    if done + len(tokens) < n_values:
        raise ValueError(f"{lines.path}: the file ends after {done + len(tokens)} of the {n_values} camera and "
                         f"point values (9 per camera, 3 per point; truncated?).")
    convert()
    if extra is not None:
        line_no, value, count = extra
        count += sum(len(line.split()) for _, line in lines)
        raise ValueError(f"{lines.at(line_no)}: unexpected value {value!r} "
                         f"after the last point ({count} extra values).")
    return cameras.reshape(n_cam, 9), points


_PARAMETER_CHUNK = 1 << 16  # values converted at a time: bounds the strings held


def _check_all_used(path: Path, camera_index, point_index, n_cam: int, n_pt: int):
    for what, index, size in (("camera", camera_index, n_cam), ("point", point_index, n_pt)):
        used = np.zeros(size, bool)
        used[index] = True
        if not used.all():
            missing = np.flatnonzero(~used)
            raise ValueError(f"{path}: {what} {int(missing[0])} is used by no observation "
                             f"({missing.size} unused {what}s); it cannot be adjusted.")


def to_problem(data: BALData, pose: str = "angle_axis", camera_pairs="auto", dtype=None, fixed=None,
               loss=None):
    """A `Problem` and initial `BAParams` from `BALData`.

    `pose="angle_axis"` keeps BAL's 9-number cameras, updated by addition (as Ceres' BAL
    example); `pose="se3"` stores ``(quaternion, t, f, k1, k2)`` and retracts on SE(3).
    `dtype`: float64 by default (float32, with a warning, when JAX's x64 mode is off);
    ``numpy.float32`` chooses float32; float64 with x64 off raises `ValueError`. `fixed` is
    passed to `Problem.build` (for example ``{"cameras": [0]}`` to hold camera 0 as a gauge
    anchor), and so is `loss` (a robust loss such as ``jaxba.HuberLoss(1.0)`` on the squared
    pixel error; plain least squares by default).
    """
    return _to_problem(data, pose, camera_pairs, dtype, fixed, loss)


def _to_problem(data: BALData, pose, camera_pairs, dtype, fixed, loss, every_camera_observed: bool = True):
    """`to_problem`; without `every_camera_observed` for one process's part (`load_sharded`)."""
    dtype = float_dtype(dtype, "jaxba.bal")
    if pose == "angle_axis":
        residual, cameras = SnavelyReprojection(), data.cameras
    elif pose == "se3":
        q = np.asarray(_quaternions_of(data.cameras[:, :3]))
        residual = SnavelySE3Reprojection()
        cameras = np.concatenate([q, data.cameras[:, 3:]], axis=1)
    else:
        raise ValueError(f"pose must be 'angle_axis' or 'se3', got {pose!r}.")
    params = BAParams(cameras=device_array(cameras, dtype), points=device_array(data.points, dtype))
    problem = Problem._build(
        residual, data.camera_index, data.point_index, data.observations.astype(dtype),
        num_cameras=data.num_cameras, num_points=data.num_points, camera_manifold=None,
        camera_pairs=camera_pairs, camera_dim=None, group_dims=None, params=params, loss=loss, weights=None,
        groups=None, fixed=fixed, terms=(), every_camera_observed=every_camera_observed,
    )
    return problem, params


def load(path, pose: str = "angle_axis", camera_pairs="auto", dtype=None):
    """Read a BAL file and return ``(problem, params)``; see `read` and `to_problem`."""
    return to_problem(read(path), pose=pose, camera_pairs=camera_pairs, dtype=dtype)


def load_sharded(path, mesh=None, pose: str = "angle_axis", camera_pairs="auto", dtype=None):
    """Read the part of a BAL file that this process's devices of `mesh` solve, and return
    ``(sharded, params)`` for `jaxba.solve`: ``jaxba.shard(problem, mesh)`` of the whole
    problem, and its initial parameters, without this process ever holding the others' parts.

    For a solve over several processes (hosts, `jax.distributed`): every process calls it with
    the same file and the same global `mesh` (default: every device of ``jax.devices()``). The
    file is read twice: once for the observations' indices, from which every process computes
    the same partition (`jaxba.shard`'s), then for the observations, cameras and points of this
    process's shards; every line is checked in both passes, in every process, so a bad file is
    the same error everywhere. `params.points` come laid out by shards (``(num_shards *
    points_per_shard, 3)``, each shard's run padded with copies of its last point), and the
    solution's points are laid out likewise: `ShardedProblem.addressable_points` gives this
    process's, with their indices in the file. `pose`, `camera_pairs`, `dtype`: as for `load`.
    """
    path = Path(path)
    mesh = one_axis_mesh(mesh, SHARD_AXIS)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such BAL file.")
    if not path.is_file():
        raise ValueError(f"{path}: jaxba.bal.load_sharded reads the file twice, so it takes a regular file, "
                         f"not a pipe or a directory.")
    lines = _Lines(path)
    n_cam, n_pt, n_obs = _header(lines)
    camera_index, point_index, _, _ = _observations(lines, n_cam, n_pt, n_obs, values=False)
    _check_all_used(path, camera_index, point_index, n_cam, n_pt)
    del camera_index
    if n_pt < mesh.size:
        raise ValueError(f"{path}: a problem with {n_pt} points cannot be split over {mesh.size} devices "
                         f"(each shard needs at least one point).")
    per_point = np.bincount(point_index, minlength=n_pt)
    starts = point_runs_of_counts(per_point, mesh.size)
    del point_index
    ends = np.append(starts[1:], n_pt)
    observations_before = np.concatenate([[0], np.cumsum(per_point)])
    observation_counts = observations_before[ends] - observations_before[starts]
    keep = np.zeros(n_pt, bool)
    for k in addressable_shards(mesh):
        keep[starts[k]:ends[k]] = True

    lines = _Lines(path)
    _header(lines)
    camera_index, point_index, observations, position = _observations(
        lines, n_cam, n_pt, n_obs, keep=keep, kept=int(per_point[keep].sum()))
    cameras, points = _parameters(lines, n_cam, n_pt, keep=keep)
    local_point = (np.cumsum(keep) - 1)[point_index]
    problem, params = _to_problem(BALData(camera_index, local_point, observations, cameras, points), pose,
                                  camera_pairs, dtype, None, None, every_camera_observed=False)
    # Observations are named by their position in the file, as in the whole problem.
    problem = dataclasses.replace(problem, observation_order=device_array(
        position[np.asarray(problem.observation_order)].astype(np.int32)))
    sharded = shard_part(problem, mesh, starts, n_pt, observation_counts)
    return sharded, _laid_out_params(sharded, params, mesh)


def _laid_out_params(sharded, params: BAParams, mesh) -> BAParams:
    """`params` of one process's part (all cameras, its shards' points) as global arrays over
    `mesh`: the cameras whole on every device, the points laid out by shards."""
    points = np.asarray(params.points)
    n = sharded.points_per_shard
    parts, done = {}, 0
    for k in addressable_shards(mesh):
        count = sharded.point_counts[k]
        parts[k] = points[done + np.minimum(np.arange(n), count - 1)]
        done += count
    cameras = jax.device_put(np.asarray(params.cameras), NamedSharding(mesh, PartitionSpec()))
    return BAParams(cameras, array_from_shards(mesh, parts), {})


def from_params(problem: Problem, params: BAParams) -> BALData:
    """`BALData` holding `params` (SE(3) cameras are converted back to angle-axis)."""
    cameras = np.asarray(params.cameras, dtype=np.float64)
    if cameras.shape[1] == 10:
        aa = np.asarray(_angle_axes_of(cameras[:, :4]))
        cameras = np.concatenate([aa, cameras[:, 4:]], axis=1)
    if cameras.shape[1] != 9:
        raise ValueError(f"BAL cameras have 9 values, got rows of {cameras.shape[1]}.")
    return BALData(
        np.asarray(problem.camera_index),
        np.asarray(problem.point_index),
        np.asarray(problem.observations),
        cameras,
        np.asarray(params.points, dtype=np.float64),
    )


def write(path, data: BALData, overwrite: bool = False) -> Path:
    """Write `data` as a plain-text BAL file. Refuses to replace an existing file unless
    `overwrite` is set; writes to a temporary name first so a failure never leaves half a file
    (`jaxba._files.write_atomically`)."""
    _check_writable(data)

    def contents(f):
        f.write(f"{data.num_cameras} {data.num_points} {data.num_observations}\n")
        for c, p, (x, y) in zip(data.camera_index, data.point_index, data.observations):
            f.write(f"{int(c)} {int(p)} {float(x)!r} {float(y)!r}\n")
        np.savetxt(f, data.cameras.reshape(-1, 1), fmt="%.17g")
        np.savetxt(f, data.points.reshape(-1, 1), fmt="%.17g")

    return write_atomically(path, contents, overwrite, encoding="ascii")


def _check_writable(data: BALData):
    """Refuse what `read` would refuse, before anything is written: non-finite values, unused
    cameras or points, an empty problem."""
    if data.num_observations == 0:
        raise ValueError("cannot write a BAL file without observations: the format needs at least one.")
    for name in ("observations", "cameras", "points"):
        values = getattr(data, name)
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            raise ValueError(f"cannot write {name} row {int(bad[0])} ({values[bad[0]].tolist()}): a BAL file "
                             f"holds finite values only ({bad.size} such rows).")
    _check_all_used("BALData", data.camera_index, data.point_index, data.num_cameras, data.num_points)


def save(path, problem: Problem, params: BAParams, overwrite: bool = False) -> Path:
    """Write a problem and its parameters as a BAL file (see `write`)."""
    return write(path, from_params(problem, params), overwrite=overwrite)


def camera_centers(cameras: np.ndarray) -> np.ndarray:
    """Camera centres ``c = -Rᵀ t`` of BAL (angle-axis) cameras."""
    cameras = np.asarray(cameras)
    return np.asarray(_rotated(-cameras[:, :3], -cameras[:, 3:6]))


def _median_and_spread(points):
    """The median point and the points' median absolute deviation (L1) from it."""
    median = np.median(points, axis=0)
    return median, np.median(np.abs(points - median).sum(axis=1))


def _similarity(data: BALData):
    """Ceres' normalisation of `data`: the median point and the factor that makes the points'
    median absolute deviation (L1) 100."""
    median, mad = _median_and_spread(data.points)
    if not mad > 0:
        raise ValueError("cannot normalise: the points' median absolute deviation is zero.")
    return median, 100.0 / mad


def _transformed(data: BALData, points, centers) -> BALData:
    """`data` with new points and camera centres (rotations and intrinsics kept)."""
    cameras = data.cameras.copy()
    cameras[:, 3:6] = -np.asarray(_rotated(data.cameras[:, :3], np.asarray(centers)))
    return BALData(data.camera_index, data.point_index, data.observations, cameras, points)


def normalize(data: BALData) -> BALData:
    """Ceres' ``BALProblem::Normalize``: move the median point to the origin and scale so that
    the median absolute deviation (L1) of the points is 100. Returns new data.

    Reprojection errors are unchanged (a similarity of the world), but Levenberg-Marquardt
    converges far better on the normalised scene when the coordinates are large, for example
    georeferenced: `denormalize` maps a solution back."""
    median, scale = _similarity(data)
    return _transformed(data, scale * (data.points - median), scale * (camera_centers(data.cameras) - median))


def denormalize(data: BALData, original: BALData) -> BALData:
    """Map `data` (a solution of ``normalize(original)``) back into the coordinates of
    `original`: the inverse of the similarity `normalize` applied to it. Returns new data."""
    median, scale = _similarity(original)
    return _transformed(data, data.points / scale + median, camera_centers(data.cameras) / scale + median)


def offset_ratio(data: BALData) -> float:
    """How far the scene lies from the origin, in units of its own size: the norm of the median
    point over the points' median absolute deviation (L1). About 1-2 on the shared BAL
    problems; georeferenced scenes reach 1e4 and more, where an unnormalised solve stalls."""
    median, mad = _median_and_spread(data.points)
    return float(np.linalg.norm(median) / mad) if mad > 0 else float("inf")


def perturb(
    data: BALData,
    seed: int,
    rotation_sigma: float = 0.0,
    translation_sigma: float = 0.0,
    point_sigma: float = 0.0,
) -> BALData:
    """Ceres' ``BALProblem::Perturb`` with a seeded generator: Gaussian noise on the points, on
    the camera rotations (angle-axis) and on the camera centres. Returns new data."""
    for name, s in (("rotation_sigma", rotation_sigma), ("translation_sigma", translation_sigma),
                    ("point_sigma", point_sigma)):
        if s < 0:
            raise ValueError(f"{name} must be >= 0, got {s}.")
    points, rotations, centers = _add_noise(
        np.random.default_rng(seed),
        (data.points, point_sigma),
        (data.cameras[:, :3], rotation_sigma),
        (camera_centers(data.cameras), translation_sigma),
    )
    cameras = data.cameras.copy()
    cameras[:, :3] = rotations
    cameras[:, 3:6] = -np.asarray(_rotated(cameras[:, :3], np.asarray(centers)))
    return BALData(data.camera_index, data.point_index, data.observations, cameras, points)


def _add_noise(rng: np.random.Generator, *terms) -> list:
    """Each ``(array, sigma)`` of `terms` plus Gaussian noise of standard deviation `sigma` (a
    scalar, or one per column), drawn from `rng` in the order of `terms`: the seeded noise of
    `perturb`, `jaxba.synthetic.perturb` and the initial values of `jaxba.synthetic.bal_scene`
    (the same draws, so the same numbers, as each drew before)."""
    return [array + np.asarray(sigma) * rng.standard_normal(array.shape) for array, sigma in terms]
