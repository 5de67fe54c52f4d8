"""g2o pose-graph files: read, turn into a problem, write.

The records read are ``VERTEX_SE3:QUAT id x y z qx qy qz qw``, ``EDGE_SE3:QUAT i j x y z qx qy
qz qw`` + the 21 upper-triangle entries of the 6×6 information (row-major, g2o's order:
translation, then rotation), ``VERTEX_SE2 id x y θ``, ``EDGE_SE2 i j x y θ`` + the 6 entries of
the 3×3 information (order x, y, θ), and ``FIX id``. An edge measures ``T_i⁻¹·T_j``.
Quaternions are normalised (as g2o and GTSAM do). Files with edges only get their initial
poses by chaining the edges from the identity, as GTSAM's ``readG2o`` does for 2-D files (jaxba
does it for 3-D ones too): an unseen ``i`` starts at the identity, an unseen ``j`` at ``T_i·Z``.
Blank lines are skipped. Anything else (an unknown tag, a wrong number of fields, a non-finite
number, 2-D and 3-D records mixed, an edge to an undeclared vertex in a file that declares
vertices, a declared vertex that no edge uses, a duplicate vertex) is refused by `read` with
``file:line``, and an information matrix that is not positive definite by `to_problem`.

`to_problem` gives GTSAM's cost convention, ``½·Σ rᵀΩr`` with ``r = Log(Z⁻¹·T_i⁻¹·T_j)``, so
final costs compare with GTSAM's ``graph.error``. g2o's χ² differs: it has no ½, and its SE(3)
rotation error is the quaternion's vector part (about half the rotation vector), so its
rotational terms are about a quarter of these (see docs/file-formats.md).
"""

import dataclasses
import functools
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._chordal import chordal_poses
from ._files import odd_number_token, read_text, write_atomically
from ._geometry import se2_compose, se3_compose, unit_quaternion
from ._pose_graph import pose_graph_problem

_FIELDS = {"VERTEX_SE3:QUAT": 9, "EDGE_SE3:QUAT": 31, "VERTEX_SE2": 5, "EDGE_SE2": 12, "FIX": None}


@dataclasses.dataclass
class PoseGraph:
    """A pose graph as read from a g2o file (NumPy arrays).

    - `kind`: ``"se3"`` or ``"se2"``.
    - `vertex_ids`: the file's vertex ids, sorted; row ``k`` of `poses` is vertex
      ``vertex_ids[k]``.
    - `poses`: ``(n, 7)`` ``(qw, qx, qy, qz, x, y, z)`` or ``(n, 3)`` ``(x, y, θ)``.
    - `edges`: ``(m, 2)`` rows of `poses` (``i → j``), `measurements` ``(m, 7)`` or ``(m, 3)``,
      `information` ``(m, 6, 6)`` or ``(m, 3, 3)`` in g2o's order, `edge_lines` the line of each.
    - `fixed`: rows named by ``FIX`` lines.
    - `path`: the file read.
    """

    kind: str
    vertex_ids: np.ndarray
    poses: np.ndarray
    edges: np.ndarray
    measurements: np.ndarray
    information: np.ndarray
    edge_lines: np.ndarray
    fixed: np.ndarray
    path: Optional[Path] = None

    @property
    def num_vertices(self) -> int:
        return self.poses.shape[0]

    @property
    def num_edges(self) -> int:
        return self.edges.shape[0]


def _quaternion(values, where):
    x, y, z, w = values
    q = unit_quaternion([w, x, y, z])
    if not q.any():
        raise ValueError(f"{where}: the quaternion is zero.")
    return q


def _chain(edges, measurements, kind) -> dict:
    """Initial poses of a file of edges only: an unseen ``i`` at the identity, an unseen ``j`` at
    ``T_i·Z``, in file order. The order of the compositions is found on the host; they run as
    one `lax.scan` of `_geometry`'s compose, in float64 whatever JAX's x64 mode."""
    seen, steps = {}, []
    for k, (i, j) in enumerate(edges):
        seen.setdefault(i, len(seen))
        if j not in seen:
            seen[j] = len(seen)
            steps.append((seen[i], seen[j], k))
    identity = np.r_[1.0, 0, 0, 0, 0, 0, 0] if kind == "se3" else np.zeros(3)
    parent, child, k = (np.array(column, dtype=np.int32) for column in zip(*steps))
    with jax.enable_x64(True):
        poses = np.asarray(_chain_scan(device_array(np.tile(identity, (len(seen), 1))), parent, child,
                                       jnp.asarray(np.asarray(measurements)[k], jnp.float64), kind))
    return {v: poses[r] for v, r in seen.items()}


@functools.partial(jax.jit, static_argnames="kind")
def _chain_scan(poses, parent, child, measurements, kind):
    compose = se3_compose if kind == "se3" else se2_compose

    def step(poses, edge):
        i, j, z = edge
        return poses.at[j].set(compose(poses[i], z)), None

    return jax.lax.scan(step, poses, (parent, child, measurements))[0]


def read(path) -> PoseGraph:
    """Read a g2o file (plain, ``.bz2`` or ``.gz``); see the module docstring."""
    path = Path(path)
    text = read_text(path, "g2o file")
    kinds = set()
    vertices, vertex_lines = {}, {}
    edges, measurements, information, edge_lines, fixed = [], [], [], [], []
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        where = f"{path}:{number}"
        tag = fields[0]
        if tag not in _FIELDS:
            raise ValueError(f"{where}: unsupported record {tag!r} (jaxba reads {', '.join(_FIELDS)}).")
        if tag == "FIX" and len(fields) < 2:
            raise ValueError(f"{where}: FIX needs at least one vertex id.")
        if tag != "FIX" and len(fields) != _FIELDS[tag]:
            raise ValueError(f"{where}: {tag} needs {_FIELDS[tag] - 1} values, got {len(fields) - 1}.")
        odd = odd_number_token(fields[1:])
        if odd is not None:
            raise ValueError(f"{where}: {tag} holds {odd!r}, which is not a plain number (ASCII digits, no '_').")
        try:
            ids = [int(f) for f in (fields[1:] if tag == "FIX" else fields[1:3 if tag.startswith("EDGE") else 2])]
            values = np.array([float(f) for f in fields[3 if tag.startswith("EDGE") else 2:]])
        except ValueError:
            raise ValueError(f"{where}: {tag} holds a value that is not a number: {line.strip()!r}.") from None
        if not np.isfinite(values).all():
            raise ValueError(f"{where}: {tag} holds a value that is not finite.")
        if any(i < 0 for i in ids):
            raise ValueError(f"{where}: vertex ids must be >= 0, got {ids}.")
        if tag == "FIX":  # g2o allows several ids on one FIX line
            fixed += [(v, where) for v in ids]
            continue
        kind = "se3" if tag.endswith("SE3:QUAT") else "se2"
        kinds.add(kind)
        if len(kinds) > 1:
            raise ValueError(f"{where}: {tag} in a file of {'SE(2)' if kind == 'se3' else 'SE(3)'} records; "
                             "jaxba reads 2-D and 3-D pose graphs, not both in one file.")
        if tag.startswith("VERTEX"):
            if ids[0] in vertices:
                raise ValueError(f"{where}: vertex {ids[0]} was already declared at line {vertex_lines[ids[0]]}.")
            pose = (np.r_[_quaternion(values[3:7], where), values[:3]] if kind == "se3" else values)
            vertices[ids[0]], vertex_lines[ids[0]] = pose, number
            continue
        i, j = ids
        if i == j:
            raise ValueError(f"{where}: the edge relates vertex {i} to itself.")
        d = 6 if kind == "se3" else 3
        upper = values[7:] if kind == "se3" else values[3:]
        omega = np.zeros((d, d))
        omega[np.triu_indices(d)] = upper
        omega = omega + omega.T - np.diag(np.diag(omega))
        edges.append((i, j))
        measurements.append(np.r_[_quaternion(values[3:7], where), values[:3]] if kind == "se3" else values[:3])
        information.append(omega)
        edge_lines.append(number)
    if not edges:
        raise ValueError(f"{path}: no edges (EDGE_SE3:QUAT or EDGE_SE2 records).")
    kind = kinds.pop()
    if vertices:
        for (i, j), number in zip(edges, edge_lines):
            missing = [v for v in (i, j) if v not in vertices]
            if missing:
                raise ValueError(f"{path}:{number}: the edge names vertex {missing[0]}, which no VERTEX line declares.")
        used = {v for edge in edges for v in edge}
        lonely = sorted(set(vertices) - used)
        if lonely:
            raise ValueError(f"{path}:{vertex_lines[lonely[0]]}: vertex {lonely[0]} is in no edge "
                             f"({len(lonely)} such vertices); its pose has no defined solution.")
    else:
        # Edges only: chain them from the identity, as GTSAM's readG2o does.
        vertices = _chain(edges, measurements, kind)
    ids = np.array(sorted(vertices))
    row = {v: k for k, v in enumerate(ids)}
    for v, where in fixed:
        if v not in row:
            raise ValueError(f"{where}: FIX names vertex {v}, which is in no record.")
    return PoseGraph(
        kind=kind, vertex_ids=ids, poses=np.array([vertices[v] for v in ids]),
        edges=np.array([(row[i], row[j]) for i, j in edges], dtype=np.int64),
        measurements=np.array(measurements), information=np.array(information),
        edge_lines=np.array(edge_lines), fixed=np.array(sorted({row[v] for v, _ in fixed}), dtype=np.int64),
        path=path,
    )


def to_problem(graph: PoseGraph, *, fixed=None, dtype=None):
    """``(problem, params)`` for `jaxba.solve`: the poses are the problem's cameras (on `SE3Prefix`
    or `SE2`), the edges one `CameraTerm` of between residuals in GTSAM's convention (the file's
    information matrices, whose order matches jaxba's tangents). `fixed`: the rows held at their
    values; by default the file's ``FIX`` vertices, or the first vertex when there are none (the
    gauge GTSAM's reference runs fix with a prior). An information matrix that is not positive
    definite is refused, naming its line."""
    chosen_by_default = fixed is None
    fixed = _fixed_or_default(graph, fixed)
    if chosen_by_default:
        _check_gauge(graph, fixed)
    return pose_graph_problem(graph.poses, graph.edges, graph.measurements, graph.information,
                              fixed=tuple(int(v) for v in fixed), dtype=dtype, where=_edge_line(graph))


def _check_gauge(graph: PoseGraph, fixed) -> None:
    """Refuse a graph whose default gauge leaves a connected component without a fixed vertex:
    that component could move rigidly at no cost, so its poses have no defined solution (GTSAM
    calls such a system indeterminant). An explicit `fixed` is the caller's choice of gauge."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = graph.poses.shape[0]
    i, j = graph.edges.T
    count, label = connected_components(coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)), directed=False)
    loose = sorted(set(range(count)) - set(label[fixed].tolist()))
    if loose:
        members = np.flatnonzero(label == loose[0])
        where = f"{graph.path}: " if graph.path else ""
        holds = "holds" if len(loose) == 1 else "hold"
        raise ValueError(
            f"{where}the graph has {count} connected parts, and {len(loose)} of them {holds} no fixed vertex "
            f"(vertex {graph.vertex_ids[members[0]]} and {members.size - 1} others are joined to none); their "
            f"poses are defined only up to a rigid motion. Add a FIX line for a vertex of each part, or pass "
            f"fixed= (the rows to hold; fixed=[] leaves the gauge free).")


def _fixed_or_default(graph: PoseGraph, fixed) -> np.ndarray:
    """The rows to hold: `fixed`, else the file's ``FIX`` vertices, else the first vertex."""
    if fixed is None:
        fixed = graph.fixed if graph.fixed.size else np.array([0])
    return np.atleast_1d(fixed)


def _edge_line(graph: PoseGraph):
    """``where(k)`` for errors about edge ``k``: its ``file:line``."""
    return lambda k: f"{graph.path or 'graph'}:{int(graph.edge_lines[k])}"


def chordal_initialization(graph: PoseGraph, *, fixed=None) -> PoseGraph:
    """A copy of `graph` whose poses come from the chordal relaxation (`jaxba.chordal_poses`):
    rotations estimated globally, then translations, with the `fixed` vertices (by default as in
    `to_problem`) at their values. A better start than the file's poses where those are far off:
    on torus3D, LM from here reaches a cost 2.5× lower in a few iterations."""
    poses = chordal_poses(graph.poses, graph.edges, graph.measurements, graph.information,
                          fixed=_fixed_or_default(graph, fixed), where=_edge_line(graph))
    return dataclasses.replace(graph, poses=poses)


def write(path, graph: PoseGraph, poses=None, overwrite: bool = False) -> Path:
    """Write `graph` as a g2o file, with `poses` (the refined ones, ``(n, 7)`` or ``(n, 3)``) in
    place of its own when given, its edges and ``FIX`` lines, and the file's vertex ids.
    Refuses to replace an existing file unless `overwrite`; all or nothing."""
    poses = graph.poses if poses is None else np.asarray(poses, dtype=np.float64)
    if poses.shape != graph.poses.shape:
        raise ValueError(f"poses must have shape {graph.poses.shape}, got {poses.shape}.")
    bad = np.flatnonzero(~np.isfinite(poses).all(axis=1))
    if bad.size:
        raise ValueError(f"pose {int(bad[0])} (vertex {graph.vertex_ids[bad[0]]}) is not finite: "
                         f"{poses[bad[0]].tolist()}; a g2o file holds finite values only ({bad.size} such poses).")
    if graph.kind == "se3" and not all(unit_quaternion(pose[:4]).any() for pose in poses):
        raise ValueError("a pose has a zero quaternion; it stands for no rotation.")
    ids = graph.vertex_ids
    g = lambda x: format(float(x), ".17g")

    def contents(f):
        for v, pose in zip(ids, poses):
            if graph.kind == "se3":
                q = unit_quaternion(pose[:4])
                f.write(f"VERTEX_SE3:QUAT {v} " + " ".join(map(g, [*pose[4:7], q[1], q[2], q[3], q[0]])) + "\n")
            else:
                f.write(f"VERTEX_SE2 {v} " + " ".join(map(g, pose)) + "\n")
        d = 6 if graph.kind == "se3" else 3
        upper = np.triu_indices(d)
        for (i, j), z, omega in zip(graph.edges, graph.measurements, graph.information):
            if graph.kind == "se3":
                numbers = [*z[4:7], z[1], z[2], z[3], z[0]]
                tag = "EDGE_SE3:QUAT"
            else:
                numbers, tag = list(z), "EDGE_SE2"
            f.write(f"{tag} {ids[i]} {ids[j]} " + " ".join(map(g, [*numbers, *omega[upper]])) + "\n")
        for k in graph.fixed:
            f.write(f"FIX {ids[k]}\n")

    return write_atomically(path, contents, overwrite, encoding="ascii")
