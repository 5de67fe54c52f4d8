"""Initial poses of a pose graph by chordal relaxation: rotations, then translations, each from
one sparse linear least-squares problem.

Local optimisation of a pose graph from the odometry chain can end in a poor local minimum or
take hundreds of iterations (torus3D, sphere_bignoise_vertex3 in ../shared/data/g2o). The chordal
relaxation (Martinec & Pajdla 2007; Carlone et al., "Initialization techniques for 3D SLAM",
ICRA 2015) drops the orthogonality of the rotation matrices, so that every edge ``Z ≈ T_i⁻¹·T_j``
gives linear equations ``R_j = R_i·R_Z`` in their entries. Their least-squares solution,
projected onto SO(d), is a global estimate of the rotations that depends on no starting point.
With those rotations held, ``t_j − t_i = R_i·t_Z`` is linear in the translations. This is what
GTSAM's ``InitializePose3`` starts from (it then takes one Gauss-Newton step of the whole graph
from those rotations and zero translations, where jaxba solves for the translations).

Each edge is weighted as it is in the cost: the rotation equations by the mean diagonal of the
rotation block of its information matrix (the chordal distance is isotropic), the translation
equations, in the measurement's frame, by the square root of the translation block. The gauge: the `fixed` poses keep their
values, and so does the first pose of any connected part of the graph with none fixed. Runs on
the host with SciPy (like reading a file), in float64.
"""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg

from ._geometry import so3_from_matrix, so3_to_matrix
from ._pose_graph import sqrt_information


def chordal_poses(poses, edges, measurements, information, *, fixed=(0,), where=None) -> np.ndarray:
    """Poses like `poses` (``(n, 7)`` SE(3) ``(qw, qx, qy, qz, t)`` or ``(n, 3)`` SE(2)
    ``(x, y, θ)``) from the chordal relaxation of the graph's `edges` ``(m, 2)``, `measurements`
    (``≈ T_i⁻¹·T_j``, rows like `poses`) and `information` ``(m, d, d)`` (in `BetweenSE3`'s
    or `BetweenSE2`'s tangent order). Only the poses in `fixed`, and the first pose of each
    connected part of the graph that has none fixed, are read: they anchor the solution and are
    returned unchanged. `where(k)` names edge ``k`` in errors."""
    poses = np.asarray(poses, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    measurements = np.asarray(measurements, dtype=np.float64)
    information = np.asarray(information, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] not in (3, 7):
        raise ValueError(f"poses must be (n, 7) SE(3) or (n, 3) SE(2) rows, got shape {poses.shape}.")
    planar = poses.shape[1] == 3
    d = 2 if planar else 3  # the dimension of the rotations and of the translations
    n, m = poses.shape[0], edges.shape[0]
    if measurements.shape != (m, poses.shape[1]) or information.shape != (m, 3 * d - 3, 3 * d - 3):
        raise ValueError(f"measurements must be ({m}, {poses.shape[1]}) and information ({m}, {3 * d - 3}, "
                         f"{3 * d - 3}), got {measurements.shape} and {information.shape}.")
    if m and (edges.min() < 0 or edges.max() >= n):
        raise ValueError(f"edges must index the {n} poses, got indices from {edges.min()} to {edges.max()}.")
    where = (lambda k: f"edge {k}") if where is None else where
    sqrt_information(information, where)  # each Ω symmetric positive definite, or the edge is named
    rotation, translation = _split(poses, planar)
    z_rotation, z_translation = _split(measurements, planar)
    translation_block = slice(0, d)
    rotation_block = slice(d, 3 * d - 3)
    anchors = _anchors(n, edges, fixed)
    i = edges[:, 0]

    # Rotations: with X = Rᵀ, each edge gives X_j − R_Zᵀ·X_i = 0, d right-hand sides at once.
    weight = np.sqrt(np.trace(information[:, rotation_block, rotation_block], axis1=1, axis2=2) / (2 * d - 3))
    eye = np.broadcast_to(np.eye(d), (m, d, d))
    A = _edge_matrix(edges, n, d, weight[:, None, None] * eye, -weight[:, None, None] * z_rotation.transpose(0, 2, 1))
    X = _solve_anchored(A, np.zeros((m * d, d)), rotation.transpose(0, 2, 1).reshape(n * d, d), anchors, d,
                        "the rotations")
    rotation_out = _nearest_rotations(X.reshape(n, d, d).transpose(0, 2, 1))
    rotation_out[anchors] = rotation[anchors]  # the translations below are solved with these

    # Translations, with those rotations. The translation of Z⁻¹·T_i⁻¹·T_j is
    # R_Zᵀ·(R_iᵀ·(t_j − t_i) − t_Z), weighted by Ω_tt = L_t·L_tᵀ (a principal block of a positive
    # definite Ω, so positive definite): W·R_iᵀ·(t_j − t_i) = W·t_Z with W = L_tᵀ·R_Zᵀ.
    root = np.linalg.cholesky(information[:, translation_block, translation_block]).transpose(0, 2, 1)
    root = root @ z_rotation.transpose(0, 2, 1)
    B = root @ rotation_out[i].transpose(0, 2, 1)
    A = _edge_matrix(edges, n, d, B, -B)
    rhs = np.einsum("kab,kb->ka", root, z_translation).reshape(m * d, 1)
    t = _solve_anchored(A, rhs, translation.reshape(n * d, 1), anchors, d, "the translations").reshape(n, d)
    out = _join(rotation_out, t, planar)
    out[anchors] = poses[anchors]  # exactly, not through a rotation matrix and back
    return out


def _split(rows, planar):
    """``(R (n, d, d), t (n, d))`` of pose rows."""
    if planar:
        c, s = np.cos(rows[:, 2]), np.sin(rows[:, 2])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2), rows[:, :2].copy()
    q = rows[:, :4] / np.linalg.norm(rows[:, :4], axis=1, keepdims=True)  # as the reader and the residual do
    with jax.enable_x64(True):
        R = np.asarray(_matrices(jnp.asarray(q, jnp.float64)))
    return R, rows[:, 4:7].copy()


def _join(R, t, planar):
    if planar:
        return np.concatenate([t, np.arctan2(R[:, 1, 0], R[:, 0, 0])[:, None]], axis=1)
    with jax.enable_x64(True):
        q = np.asarray(_quaternions(jnp.asarray(R, jnp.float64)))
    return np.concatenate([q, t], axis=1)


_matrices = jax.jit(jax.vmap(so3_to_matrix))
_quaternions = jax.jit(jax.vmap(so3_from_matrix))


def _anchors(n, edges, fixed) -> np.ndarray:
    """The poses held: `fixed`, plus the first pose of every connected part without one (else
    that part could move freely and the normal equations would be singular)."""
    fixed = np.unique(np.asarray(fixed if fixed is not None else (), dtype=np.int64).reshape(-1))
    if fixed.size and (fixed.min() < 0 or fixed.max() >= n):
        raise ValueError(f"fixed must index the {n} poses, got {fixed.tolist()}.")
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, part = scipy.sparse.csgraph.connected_components(graph, directed=False)
    held = np.zeros(n, dtype=bool)
    held[fixed] = True
    first_of_part = np.unique(part, return_index=True)[1]
    unanchored = np.setdiff1d(np.unique(part), part[fixed])
    held[first_of_part[unanchored]] = True
    return np.flatnonzero(held)


def _edge_matrix(edges, n, d, block_j, block_i):
    """The sparse ``(m·d, n·d)`` matrix whose block row ``k`` holds `block_j[k]` in the columns of
    pose ``j`` and `block_i[k]` in those of pose ``i``."""
    m = edges.shape[0]
    a, b = np.meshgrid(np.arange(d), np.arange(d), indexing="ij")
    rows = np.arange(m)[:, None, None] * d + a
    values, row_index, col_index = [], [], []
    for vertex, block in ((edges[:, 1], block_j), (edges[:, 0], block_i)):
        values.append(block.reshape(-1))
        row_index.append(np.broadcast_to(rows, (m, d, d)).reshape(-1))
        col_index.append((vertex[:, None, None] * d + b).reshape(-1))
    return scipy.sparse.csc_matrix((np.concatenate(values), (np.concatenate(row_index), np.concatenate(col_index))),
                                   shape=(m * d, n * d))


def _solve_anchored(A, rhs, known, anchors, d, what):
    """The least-squares solution of ``A·x = rhs`` with the anchors' entries of `x` held at
    `known`'s, by the normal equations of the others factorised with SuperLU (as `SparseSchur`
    does, with an ordering of the symmetric pattern and diagonal pivots)."""
    held = np.zeros(known.shape[0], dtype=bool)
    held[(anchors[:, None] * d + np.arange(d)).reshape(-1)] = True
    free = ~held
    x = known.copy()
    if not free.any():
        return x
    A_free = A[:, np.flatnonzero(free)]
    rhs = rhs - A[:, np.flatnonzero(held)] @ known[held]
    normal = (A_free.T @ A_free).tocsc()
    try:
        factor = scipy.sparse.linalg.splu(normal, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                          options={"SymmetricMode": True})
    except RuntimeError:
        unweighted = np.unique(np.flatnonzero(free)[normal.diagonal() == 0] // d)
        raise ValueError(f"chordal initialisation: {what} are not determined by the edges (poses "
                         f"{unweighted[:10].tolist()} get no weight from them).") from None
    x[free] = factor.solve(np.asarray(A_free.T @ rhs))
    return x


def _nearest_rotations(M):
    """The rotation nearest to each matrix in the Frobenius norm (``U·diag(1, …, det)·Vᵀ``)."""
    U, _, Vt = np.linalg.svd(M)
    sign = np.sign(np.linalg.det(U @ Vt))
    sign[sign == 0] = 1.0
    U[:, :, -1] *= sign[:, None]
    return U @ Vt
