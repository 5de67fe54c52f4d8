"""PLY export of point clouds (ASCII), for viewing results in MeshLab, CloudCompare or Open3D."""

from pathlib import Path
from typing import Optional

import numpy as np

from ._files import write_atomically


def write_points(path, points, colors: Optional[np.ndarray] = None, overwrite: bool = False) -> Path:
    """Write ``points`` (n, 3) and optional ``colors`` (n, 3, values 0-255) as an ASCII PLY file.

    Refuses to replace an existing file unless `overwrite` is set; writes to a temporary name
    first so a failure never leaves half a file (`jaxba._files.write_atomically`).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}.")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors must have shape {points.shape}, got {colors.shape}.")
        if colors.min() < 0 or colors.max() > 255:
            raise ValueError("colors must lie in 0..255.")
        colors = colors.astype(np.uint8)
    header = ["ply", "format ascii 1.0", f"element vertex {points.shape[0]}",
              "property double x", "property double y", "property double z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")

    def contents(f):
        f.write("\n".join(header) + "\n")
        if colors is None:
            np.savetxt(f, points, fmt="%.10g")
        else:
            for p, c in zip(points, colors):
                f.write(f"{p[0]:.10g} {p[1]:.10g} {p[2]:.10g} {c[0]} {c[1]} {c[2]}\n")

    return write_atomically(path, contents, overwrite, encoding="ascii")


def write_cameras(path, centers, color=(255, 64, 0), overwrite: bool = False) -> Path:
    """Write camera centres ``(n, 3)`` as a PLY point cloud of one colour (orange by default),
    to view next to the points."""
    centers = np.asarray(centers, dtype=np.float64)
    if centers.ndim != 2 or centers.shape[1] != 3:
        raise ValueError(f"camera centres must have shape (n, 3), got {centers.shape}.")
    colors = np.broadcast_to(np.asarray(color), centers.shape)
    return write_points(path, centers, colors, overwrite=overwrite)


def read_points(path) -> np.ndarray:
    """Read the vertex positions of an ASCII PLY file written by `write_points`."""
    path = Path(path)
    with open(path, encoding="ascii") as f:
        if f.readline().strip() != "ply":
            raise ValueError(f"{path}:1: not a PLY file.")
        n = None
        for line_no, line in enumerate(f, start=2):
            if line.startswith("element vertex"):
                n = int(line.split()[2])
            if line.strip() == "end_header":
                break
        if n is None:
            raise ValueError(f"{path}: no 'element vertex' line in the header.")
        data = np.loadtxt(f, ndmin=2, max_rows=n)
    return data[:, :3]
