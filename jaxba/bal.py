"""Bundle Adjustment in the Large (BAL) files: read, write, normalise and perturb.

The format (Agarwal et al., ECCV 2010): a header ``num_cameras num_points num_observations``,
one ``camera_index point_index x y`` line per observation, then 9 values per camera
(angle-axis (3), translation (3), f, k1, k2) and 3 per point. Plain, ``.bz2`` and ``.gz`` files
are read (compression is detected from the file's first bytes, not its name).

Every malformed input raises `ValueError` naming the file, the line and what was expected;
nothing is silently dropped.
"""

from pathlib import Path
from typing import Optional

import jax
import numpy as np

from ._camera import SnavelyReprojection, SnavelySE3Reprojection
from ._files import read_text, write_atomically
from ._geometry import angle_axis_rotate, angle_axis_to_quaternion, quaternion_to_angle_axis
from ._problem import BAParams, Problem, float_dtype

__all__ = ["BALData", "read", "load", "to_problem", "from_params", "write", "save", "camera_centers",
           "normalize", "denormalize", "offset_ratio", "perturb"]


class BALData:
    """The raw contents of a BAL file, as numpy arrays, in file order."""

    def __init__(self, camera_index, point_index, observations, cameras, points):
        self.camera_index = np.asarray(camera_index, dtype=np.int64)
        self.point_index = np.asarray(point_index, dtype=np.int64)
        self.observations = np.asarray(observations, dtype=np.float64)
        self.cameras = np.asarray(cameras, dtype=np.float64)
        self.points = np.asarray(points, dtype=np.float64)

    @property
    def num_cameras(self):
        return self.cameras.shape[0]

    @property
    def num_points(self):
        return self.points.shape[0]

    @property
    def num_observations(self):
        return self.observations.shape[0]


def _read_text(path: Path) -> str:
    return read_text(path, "BAL file")


def read(path) -> BALData:
    """Parse a BAL file into `BALData`, checking everything the format promises."""
    path = Path(path)
    lines = _read_text(path).splitlines()
    where = lambda line_no: f"{path}:{line_no}"

    # Header: the first non-blank line.
    n = 0
    while n < len(lines) and not lines[n].split():
        n += 1
    if n == len(lines):
        raise ValueError(f"{path}: the file is empty; expected a header 'num_cameras num_points "
                         f"num_observations'.")
    header = lines[n].split()
    header_line = n + 1
    if len(header) != 3:
        raise ValueError(f"{where(header_line)}: expected a header of 3 integers "
                         f"(num_cameras num_points num_observations), found {len(header)} values.")
    sizes = []
    for name, token in zip(("num_cameras", "num_points", "num_observations"), header):
        try:
            value = int(token)
        except ValueError:
            raise ValueError(f"{where(header_line)}: {name} must be an integer, got {token!r}.") from None
        if value <= 0:
            raise ValueError(f"{where(header_line)}: {name} must be positive, got {value}; a BAL "
                             f"problem needs at least one camera, point and observation.")
        sizes.append(value)
    n_cam, n_pt, n_obs = sizes

    # Observations: one line each, exactly 4 values.
    camera_index = np.empty(n_obs, np.int64)
    point_index = np.empty(n_obs, np.int64)
    observations = np.empty((n_obs, 2), np.float64)
    line_no = header_line
    k = 0
    while k < n_obs:
        if line_no >= len(lines):
            raise ValueError(f"{path}: the file ends after {k} of {n_obs} observations "
                             f"(truncated?).")
        parts = lines[line_no].split()
        line_no += 1
        if not parts:
            continue
        if len(parts) != 4:
            raise ValueError(f"{where(line_no)}: expected 4 values for observation {k} "
                             f"(camera_index point_index x y), found {len(parts)}.")
        try:
            c, p = int(parts[0]), int(parts[1])
        except ValueError:
            raise ValueError(f"{where(line_no)}: camera and point indices must be integers, got "
                             f"{parts[0]!r} {parts[1]!r}.") from None
        if not 0 <= c < n_cam:
            raise ValueError(f"{where(line_no)}: camera index {c} is outside 0..{n_cam - 1}.")
        if not 0 <= p < n_pt:
            raise ValueError(f"{where(line_no)}: point index {p} is outside 0..{n_pt - 1}.")
        try:
            x, y = float(parts[2]), float(parts[3])
        except ValueError:
            raise ValueError(f"{where(line_no)}: observation {k} has a non-numeric coordinate in "
                             f"{parts[2]!r} {parts[3]!r}.") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise ValueError(f"{where(line_no)}: observation {k} is not finite ({x}, {y}).")
        camera_index[k], point_index[k] = c, p
        observations[k] = x, y
        k += 1

    # Parameters: 9 per camera then 3 per point, laid out over any number of lines.
    n_values = 9 * n_cam + 3 * n_pt
    tokens, token_lines = [], []
    for i in range(line_no, len(lines)):
        parts = lines[i].split()
        tokens.extend(parts)
        token_lines.extend([i + 1] * len(parts))
    if len(tokens) < n_values:
        raise ValueError(f"{path}: the file ends after {len(tokens)} of the {n_values} camera and "
                         f"point values (9 per camera, 3 per point; truncated?).")
    if len(tokens) > n_values:
        raise ValueError(f"{where(token_lines[n_values])}: unexpected value {tokens[n_values]!r} "
                         f"after the last point ({len(tokens) - n_values} extra values).")
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        for t, ln in zip(tokens, token_lines):
            try:
                float(t)
            except ValueError:
                raise ValueError(f"{where(ln)}: expected a number, got {t!r}.") from None
        raise
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        what = f"camera {i // 9}" if i < 9 * n_cam else f"point {(i - 9 * n_cam) // 3}"
        raise ValueError(f"{where(token_lines[i])}: {what} has a non-finite value {tokens[i]!r}.")
    cameras = values[: 9 * n_cam].reshape(n_cam, 9)
    points = values[9 * n_cam :].reshape(n_pt, 3)

    for what, index, size in (("camera", camera_index, n_cam), ("point", point_index, n_pt)):
        used = np.zeros(size, bool)
        used[index] = True
        if not used.all():
            missing = np.flatnonzero(~used)
            raise ValueError(f"{path}: {what} {int(missing[0])} is used by no observation "
                             f"({missing.size} unused {what}s); it cannot be adjusted.")
    return BALData(camera_index, point_index, observations, cameras, points)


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
    dtype = float_dtype(dtype, "jaxba.bal")
    if pose == "angle_axis":
        residual, cameras = SnavelyReprojection(), data.cameras
    elif pose == "se3":
        q = np.asarray(jax.vmap(angle_axis_to_quaternion)(data.cameras[:, :3]))
        residual = SnavelySE3Reprojection()
        cameras = np.concatenate([q, data.cameras[:, 3:]], axis=1)
    else:
        raise ValueError(f"pose must be 'angle_axis' or 'se3', got {pose!r}.")
    params = BAParams(cameras=jax.numpy.asarray(cameras, dtype), points=jax.numpy.asarray(data.points, dtype))
    problem = Problem.build(
        residual,
        data.camera_index,
        data.point_index,
        data.observations.astype(dtype),
        num_cameras=data.num_cameras,
        num_points=data.num_points,
        camera_pairs=camera_pairs,
        params=params,
        fixed=fixed,
        loss=loss,
    )
    return problem, params


def load(path, pose: str = "angle_axis", camera_pairs="auto", dtype=None):
    """Read a BAL file and return ``(problem, params)``; see `read` and `to_problem`."""
    return to_problem(read(path), pose=pose, camera_pairs=camera_pairs, dtype=dtype)


def from_params(problem: Problem, params: BAParams) -> BALData:
    """`BALData` holding `params` (SE(3) cameras are converted back to angle-axis)."""
    cameras = np.asarray(params.cameras, dtype=np.float64)
    if cameras.shape[1] == 10:
        aa = np.asarray(jax.vmap(quaternion_to_angle_axis)(jax.numpy.asarray(cameras[:, :4])))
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
    def contents(f):
        f.write(f"{data.num_cameras} {data.num_points} {data.num_observations}\n")
        for c, p, (x, y) in zip(data.camera_index, data.point_index, data.observations):
            f.write(f"{int(c)} {int(p)} {float(x)!r} {float(y)!r}\n")
        np.savetxt(f, data.cameras.reshape(-1, 1), fmt="%.17g")
        np.savetxt(f, data.points.reshape(-1, 1), fmt="%.17g")

    return write_atomically(path, contents, overwrite, encoding="ascii")


def save(path, problem: Problem, params: BAParams, overwrite: bool = False) -> Path:
    """Write a problem and its parameters as a BAL file (see `write`)."""
    return write(path, from_params(problem, params), overwrite=overwrite)


def camera_centers(cameras: np.ndarray) -> np.ndarray:
    """Camera centres ``c = -Rᵀ t`` of BAL (angle-axis) cameras."""
    cameras = jax.numpy.asarray(cameras)
    return np.asarray(jax.vmap(lambda c: angle_axis_rotate(-c[:3], -c[3:6]))(cameras))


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
    angle_axis = jax.numpy.asarray(data.cameras[:, :3])
    cameras = data.cameras.copy()
    cameras[:, 3:6] = -np.asarray(jax.vmap(angle_axis_rotate)(angle_axis, jax.numpy.asarray(centers)))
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
    aa = jax.numpy.asarray(cameras[:, :3])
    cameras[:, 3:6] = -np.asarray(jax.vmap(angle_axis_rotate)(aa, jax.numpy.asarray(centers)))
    return BALData(data.camera_index, data.point_index, data.observations, cameras, points)


def _add_noise(rng: np.random.Generator, *terms) -> list:
    """Each ``(array, sigma)`` of `terms` plus Gaussian noise of standard deviation `sigma` (a
    scalar, or one per column), drawn from `rng` in the order of `terms`: the seeded noise of
    `perturb`, `jaxba.synthetic.perturb` and the initial values of `jaxba.synthetic.bal_scene`
    (the same draws, so the same numbers, as each drew before)."""
    return [array + np.asarray(sigma) * rng.standard_normal(array.shape) for array, sigma in terms]
