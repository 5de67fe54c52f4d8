"""PLY export of point clouds (ASCII), for viewing results in MeshLab, CloudCompare or Open3D."""

from pathlib import Path
from typing import Optional

import numpy as np

from ._files import odd_number_token, write_atomically


def write_points(path, points, colors: Optional[np.ndarray] = None, overwrite: bool = False) -> Path:
    """Write ``points`` (n, 3) and optional ``colors`` (n, 3, values 0-255) as an ASCII PLY file.

    Refuses to replace an existing file unless `overwrite` is set; writes to a temporary name
    first so a failure never leaves half a file (`jaxba._files.write_atomically`).
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {points.shape}.")
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        raise ValueError(f"points row {int(bad[0])} is not finite ({points[bad[0]].tolist()}; {bad.size} such rows).")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise ValueError(f"colors must have shape {points.shape}, got {colors.shape}.")
        # Refused rather than cast: 12.9 would become 12, and NaN 0.
        if colors.size and not (np.isfinite(colors).all() and (colors == np.round(colors)).all()
                                and colors.min() >= 0 and colors.max() <= 255):
            raise ValueError("colors must be whole numbers in 0..255.")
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
    """The vertex positions ``(n, 3)`` of an ASCII PLY file (as `write_points` writes): its
    vertex element must have ``x``, ``y`` and ``z`` properties, and the body exactly the rows its
    header declares. Anything else raises `ValueError` naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such PLY file." if not path.exists() else f"{path}: is not a file.")
    with open(path, "rb") as f:
        elements, line_no = _header(f, path)
        try:
            body = f.read().decode("ascii")
        except UnicodeDecodeError:
            raise ValueError(f"{path}: the body after line {line_no} is not ASCII text.") from None
    rows = iter(enumerate(body.splitlines(), start=line_no + 1))
    points = None
    for name, count, properties in elements:
        if name != "vertex":
            for _ in range(count):  # one line per row in ASCII PLY, list properties included
                if next(rows, None) is None:
                    raise ValueError(f"{path}: the file ends inside element {name!r} ({count} rows declared).")
            continue
        columns = [properties.index(axis) for axis in "xyz"]
        points = np.empty((count, 3))
        for k in range(count):
            row = next(rows, None)
            if row is None:
                raise ValueError(f"{path}: the file ends after {k} of the {count} vertices its header declares.")
            number, line = row
            values = line.split()
            if len(values) != len(properties):
                raise ValueError(f"{path}:{number}: vertex {k} has {len(values)} values, the header declares "
                                 f"{len(properties)} ({' '.join(properties)}).")
            odd = odd_number_token(values)
            try:
                if odd is not None:
                    raise ValueError
                points[k] = [float(values[c]) for c in columns]
            except ValueError:
                raise ValueError(f"{path}:{number}: vertex {k} holds a value that is not a plain number: "
                                 f"{line.strip()!r}.") from None
            if not np.isfinite(points[k]).all():
                raise ValueError(f"{path}:{number}: vertex {k} is not finite: {line.strip()!r}.")
    extra = next((row for row in rows if row[1].strip()), None)
    if extra is not None:
        raise ValueError(f"{path}:{extra[0]}: more rows than the header declares.")
    return points


def _header(f, path: Path):
    """The elements of a PLY header, ``[(name, count, [property names])]`` in file order, and
    the number of its last line (``end_header``)."""
    lines = iter(enumerate(f, start=1))
    _, first = next(lines, (1, b""))
    if first.strip() != b"ply":
        raise ValueError(f"{path}:1: not a PLY file (it must begin with a line 'ply').")
    elements = []
    for line_no, raw in lines:
        try:
            words = raw.decode("ascii").split()
        except UnicodeDecodeError:
            raise ValueError(f"{path}:{line_no}: the PLY header is not ASCII text.") from None
        where = f"{path}:{line_no}"
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if words[1:2] != ["ascii"]:
                raise ValueError(f"{where}: only ASCII PLY files are read, this one is {' '.join(words[1:2]) or '?'}.")
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{where}: expected 'element NAME COUNT', got {raw.decode().strip()!r}.")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{where}: a property before any element.")
            if words[1:2] == ["list"]:
                if elements[-1][0] == "vertex":
                    raise ValueError(f"{where}: list properties of vertices are not read.")
                elements[-1][2].append(words[-1])
            elif len(words) != 3:
                raise ValueError(f"{where}: expected 'property TYPE NAME', got {raw.decode().strip()!r}.")
            else:
                elements[-1][2].append(words[2])
        elif words[0] == "end_header":
            vertex = [e for e in elements if e[0] == "vertex"]
            if len(vertex) != 1:
                raise ValueError(f"{path}: the header declares {len(vertex)} vertex elements; expected one.")
            missing = [axis for axis in "xyz" if axis not in vertex[0][2]]
            if missing:
                raise ValueError(f"{path}: the vertex element has no {', '.join(missing)} "
                                 f"propert{'y' if len(missing) == 1 else 'ies'}.")
            return elements, line_no
        else:
            raise ValueError(f"{where}: unexpected header line {raw.decode('ascii', 'replace').strip()!r}.")
    raise ValueError(f"{path}: the header has no 'end_header' line.")
