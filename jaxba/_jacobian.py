"""The block-sparse Jacobian and the normal equations built from it (tier 2 of the design).

One ``r×dc`` camera block and one ``r×3`` point block per observation, from
``vmap(jacrev(residual))`` over gathered camera/point pairs, in tangent coordinates. The normal
equations ``JᵀJ`` are kept as blocks: ``U`` (camera-camera, one per camera), ``V`` (point-point,
one per point) and ``W`` (camera-point, one per observation), accumulated with ``segment_sum``.

Products of the small blocks go through `_blocks.py` (see there why).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import sparse
from jaxtyping import Array, Float

from . import _blocks as blocks
from ._loss import robustify
from ._problem import BAParams, Problem, is_plain_least_squares


class Linearization(eqx.Module):
    """Residuals, Jacobian blocks and normal-equation blocks at one parameter value.

    With a robust loss or weights, `residuals`, `J_cam` and `J_pt` are the corrected ones (see
    `_loss.robustify`) and `cost` is the robust cost.
    """

    cost: Float[Array, ""]
    residuals: Float[Array, "n_obs r"]
    J_cam: Float[Array, "n_obs r dc"]
    J_pt: Float[Array, "n_obs r 3"]
    U: Float[Array, "n_cam dc dc"]
    V: Float[Array, "n_pt 3 3"]
    W: Float[Array, "n_obs dc 3"]
    g_cam: Float[Array, "n_cam dc"]
    g_pt: Float[Array, "n_pt 3"]


def _transpose_times(A, B):
    """``Aᵀ B`` per observation: ``(n, r, a), (n, r, b) -> (n, a, b)``."""
    return blocks.matmul_at(A, B)


def _transpose_times_vector(A, v):
    """``Aᵀ v`` per observation: ``(n, r, a), (n, r) -> (n, a)``."""
    return blocks.rmatvec(A, v)


def _times_vector(A, x):
    """``A x`` per observation: ``(n, r, a), (n, a) -> (n, r)``."""
    return blocks.matvec(A, x)


def sum_per_camera(problem: Problem, values):
    return jax.ops.segment_sum(values, problem.camera_index, num_segments=problem.num_cameras)


def sum_per_point(problem: Problem, values):
    return jax.ops.segment_sum(
        values, problem.point_index, num_segments=problem.num_points, indices_are_sorted=True
    )


def jacobian_blocks(problem: Problem, params: BAParams):
    """Residuals ``(n, r)`` and tangent-space blocks ``J_cam (n, r, dc)``, ``J_pt (n, r, 3)``."""
    cameras = params.cameras[problem.camera_index]
    points = params.points[problem.point_index]
    retract = problem.camera_manifold.retract
    dc = problem.camera_manifold.tangent_dim(params.cameras.shape[1])

    def residual_at(delta_camera, delta_point, camera, point, observation):
        r = problem.residual(retract(camera, delta_camera), point + delta_point, observation)
        return r, r

    jac = jax.jacrev(residual_at, argnums=(0, 1), has_aux=True)
    zero_cam = jnp.zeros((dc,), params.cameras.dtype)
    zero_pt = jnp.zeros((3,), params.points.dtype)
    (J_cam, J_pt), r = jax.vmap(jac, in_axes=(None, None, 0, 0, 0))(
        zero_cam, zero_pt, cameras, points, problem.observations
    )
    return r, J_cam, J_pt


def linearize(problem: Problem, params: BAParams) -> Linearization:
    """Residuals, Jacobian blocks, and the blocks of ``JᵀJ`` and ``Jᵀr``."""
    r, J_cam, J_pt = jacobian_blocks(problem, params)
    if is_plain_least_squares(problem):
        total = 0.5 * jnp.sum(r * r)
    else:
        r, J_cam, J_pt, per_observation = robustify(problem.loss, problem.weights, r, J_cam, J_pt)
        total = jnp.sum(per_observation)
    return Linearization(
        cost=total,
        residuals=r,
        J_cam=J_cam,
        J_pt=J_pt,
        U=sum_per_camera(problem, _transpose_times(J_cam, J_cam)),
        V=sum_per_point(problem, _transpose_times(J_pt, J_pt)),
        W=_transpose_times(J_cam, J_pt),
        g_cam=sum_per_camera(problem, _transpose_times_vector(J_cam, r)),
        g_pt=sum_per_point(problem, _transpose_times_vector(J_pt, r)),
    )


def jacobian_matvec(problem: Problem, lin: Linearization, delta_cameras, delta_points):
    """``J δ`` as one ``r``-vector per observation."""
    return _times_vector(lin.J_cam, delta_cameras[problem.camera_index]) + _times_vector(
        lin.J_pt, delta_points[problem.point_index]
    )


def jacobian_rmatvec(problem: Problem, lin: Linearization, y):
    """``Jᵀ y`` for one ``r``-vector per observation: ``(δ_cameras, δ_points)``."""
    return (
        sum_per_camera(problem, _transpose_times_vector(lin.J_cam, y)),
        sum_per_point(problem, _transpose_times_vector(lin.J_pt, y)),
    )


# ---------------------------------------------------------------------------------------
# Export as jax.experimental.sparse matrices (interchange; not on the hot path)
# ---------------------------------------------------------------------------------------
# Columns are ordered cameras first (camera i owns columns i·dc .. i·dc+dc-1), then points.


def _block_coordinates(block_row, block_col, rows, cols, row_offset=0, col_offset=0):
    """Row and column indices of every entry of a stack of ``rows×cols`` blocks."""
    i = np.arange(rows)[:, None]
    j = np.arange(cols)[None, :]
    r = row_offset + np.asarray(block_row)[:, None, None] * rows + i
    c = col_offset + np.asarray(block_col)[:, None, None] * cols + j
    return np.stack(np.broadcast_arrays(r, c), axis=-1).reshape(-1, 2)


def jacobian_bcoo(problem: Problem, lin: Linearization) -> sparse.BCOO:
    """The Jacobian ``J`` (rows: observations × r; columns: cameras × dc, then points × 3)."""
    n_obs, r_dim, dc = lin.J_cam.shape
    n_cols = problem.num_cameras * dc + problem.num_points * 3
    obs = np.arange(n_obs)
    cam_idx = _block_coordinates(obs, np.asarray(problem.camera_index), r_dim, dc)
    pt_idx = _block_coordinates(
        obs, np.asarray(problem.point_index), r_dim, 3, col_offset=problem.num_cameras * dc
    )
    data = jnp.concatenate([lin.J_cam.reshape(-1), lin.J_pt.reshape(-1)])
    indices = jnp.asarray(np.concatenate([cam_idx, pt_idx]).astype(np.int32))
    return sparse.BCOO((data, indices), shape=(n_obs * r_dim, n_cols))


def normal_matrix_bcoo(problem: Problem, lin: Linearization) -> sparse.BCOO:
    """``JᵀJ`` from its blocks ``U``, ``V``, ``W`` and ``Wᵀ``; duplicates are summed."""
    dc = lin.U.shape[-1]
    off = problem.num_cameras * dc
    n = off + problem.num_points * 3
    cams = np.arange(problem.num_cameras)
    pts = np.arange(problem.num_points)
    cam_of_obs = np.asarray(problem.camera_index)
    pt_of_obs = np.asarray(problem.point_index)
    index = np.concatenate(
        [
            _block_coordinates(cams, cams, dc, dc),
            _block_coordinates(pts, pts, 3, 3, off, off),
            _block_coordinates(cam_of_obs, pt_of_obs, dc, 3, 0, off),
            _block_coordinates(pt_of_obs, cam_of_obs, 3, dc, off, 0),
        ]
    )
    data = jnp.concatenate(
        [
            lin.U.reshape(-1),
            lin.V.reshape(-1),
            lin.W.reshape(-1),
            jnp.swapaxes(lin.W, 1, 2).reshape(-1),
        ]
    )
    matrix = sparse.BCOO((data, jnp.asarray(index.astype(np.int32))), shape=(n, n))
    return matrix.sum_duplicates(nse=int(index.shape[0]))


def normal_matrix_bcsr(problem: Problem, lin: Linearization) -> sparse.BCSR:
    """``JᵀJ`` as BCSR (rows sorted, duplicates summed)."""
    return sparse.BCSR.from_bcoo(normal_matrix_bcoo(problem, lin).sort_indices())
