"""The block-sparse Jacobian and the normal equations built from it (tier 2 of the design).

One ``r×dc`` camera block and one ``r×3`` point block per observation, from
``vmap(jacrev(residual))`` over gathered camera/point pairs, in tangent coordinates. The normal
equations ``JᵀJ`` are kept as blocks: ``U`` (camera-camera, one per camera) and ``V``
(point-point, one per point), accumulated with ``segment_sum``; the camera-point blocks
``W = J_camᵀ J_pt`` (one per observation) are applied through the Jacobian blocks, not stored.

Products of the small blocks go through `_blocks.py` (see there why).
"""

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import sparse
from jaxtyping import Array, Float, Int

from . import _blocks as blocks
from ._loss import robustify
from ._problem import BAParams, Problem, _check_groups, gathered, is_plain_least_squares
from ._structure import FixedMasks, Structure, fixed_masks, group_flat_index, structure_of


class Linearization(eqx.Module):
    """Residuals, Jacobian blocks and normal-equation blocks at one parameter value.

    With a robust loss or weights, `residuals` and the Jacobian blocks are the corrected ones
    (see `_loss.robustify`) and `cost` is the robust cost. Fixed coordinates have zero Jacobian
    columns. The ``*_grp`` fields are ``None`` unless the problem has further parameter groups;
    their ``K`` columns are an observation's group rows (see `_problem.group_flat_index`), and
    their blocks join the cameras' in the reduced system.

    The camera-point blocks ``W`` of ``JᵀJ`` are not stored (``W is None``): products with them
    go through ``J_cam`` and ``J_pt`` (`camera_point_matvec`), which is cheaper for residuals of
    dimension 2 and saves 216 MB per copy at 1M observations. An exact Hessian stores them.
    """

    cost: Float[Array, ""]
    residuals: Optional[Float[Array, "n_obs r"]]
    J_cam: Optional[Float[Array, "n_obs r dc"]]
    J_pt: Optional[Float[Array, "n_obs r 3"]]
    U: Float[Array, "n_cam dc dc"]
    V: Float[Array, "n_pt 3 3"]
    W: Optional[Float[Array, "n_obs dc 3"]]  # None: W_k = J_cam_kᵀ J_pt_k, never stored
    g_cam: Float[Array, "n_cam dc"]
    g_pt: Float[Array, "n_pt 3"]
    J_grp: Optional[Float[Array, "n_obs r K"]] = None
    W_grp: Optional[Float[Array, "n_obs K 3"]] = None
    U_cg: Optional[Float[Array, "n_obs dc K"]] = None
    U_gg: Optional[Float[Array, "n_obs K K"]] = None
    g_grp: Optional[Float[Array, " n_grp"]] = None
    group_index: Optional[Int[Array, "n_obs K"]] = None
    num_group_unknowns: int = eqx.field(static=True, default=0)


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


def camera_point_blocks(lin: Linearization, k):
    """The camera-point blocks ``W_k`` (``dc×3``) of observations `k`: stored, or
    ``J_cam_kᵀ J_pt_k``."""
    if lin.W is not None:
        return lin.W[k]
    return blocks.matmul_at(lin.J_cam[k], lin.J_pt[k])


def camera_point_matvec(lin: Linearization, x):
    """``W_k x_k`` per observation: ``(n, 3) -> (n, dc)``."""
    if lin.W is not None:
        return blocks.matvec(lin.W, x)
    return blocks.rmatvec(lin.J_cam, blocks.matvec(lin.J_pt, x))


def camera_point_rmatvec(lin: Linearization, y):
    """``W_kᵀ y_k`` per observation: ``(n, dc) -> (n, 3)``."""
    if lin.W is not None:
        return blocks.rmatvec(lin.W, y)
    return blocks.rmatvec(lin.J_pt, blocks.matvec(lin.J_cam, y))


def sum_of_products_per_camera(problem: Problem, A, B):
    """``Σ_k A_kᵀ B_k`` over each camera's observations, a chunk of observations at a time: the
    per-observation ``dc×dc`` products of a 1M-observation problem alone would be 650 MB (see
    `_blocks.chunked_segment_sum`)."""
    return blocks.chunked_segment_sum(
        lambda k: blocks.matmul_at(A[k], B[k]), problem.camera_index, problem.num_cameras
    )


def sum_of_products_per_point(problem: Problem, A, B):
    """``Σ_k A_kᵀ B_k`` over each point's observations, a chunk at a time."""
    return blocks.chunked_segment_sum(
        lambda k: blocks.matmul_at(A[k], B[k]), problem.point_index, problem.num_points,
        indices_are_sorted=True,
    )


def sum_per_group_unknown(lin: Linearization, values):
    """Scatter ``(n, K)`` per-observation group values into the flat group vector."""
    return jax.ops.segment_sum(
        values.reshape(-1), lin.group_index.reshape(-1), num_segments=lin.num_group_unknowns
    )


def observation_function(problem: Problem, params: BAParams, value_of_residual):
    """``f(δ_cam, δ_pt, δ_groups, cam, pt, obs, group_rows)`` applying `value_of_residual` to the
    residual at the retracted parameters; the common core of Jacobians and Hessians."""
    retract_cam = problem.camera_manifold.retract
    manifolds = problem.group_manifolds

    def f(delta_camera, delta_point, delta_groups, camera, point, observation, rows):
        moved = {name: manifolds[name].retract(rows[name], delta_groups[name]) for name in rows}
        r = problem.residual(retract_cam(camera, delta_camera), point + delta_point, observation, **moved)
        return value_of_residual(r)

    return f


def _tangent_zeros(structure: Structure, dtype):
    layout = structure.groups
    zero_groups = {name: jnp.zeros((dim,), dtype) for name, dim in zip(layout.names, layout.dims)}
    return jnp.zeros((structure.camera_tangent_dim,), dtype), jnp.zeros((3,), dtype), zero_groups


def _mask_columns(J, fixed, index):
    """Zero the Jacobian columns of fixed coordinates: ``fixed`` is ``(rows, d)`` (or the flat
    group mask, with ``index`` an observation's flat group indices), or ``None``."""
    if fixed is None or J is None:
        return J
    return J * (1 - fixed[index])[:, None, :]


def jacobian_blocks(problem: Problem, structure: Structure, params: BAParams, masks: FixedMasks):
    """Residuals ``(n, r)`` and tangent-space blocks ``J_cam (n, r, dc)``, ``J_pt (n, r, 3)`` and,
    with further groups, ``J_grp (n, r, K)`` (else ``None``); fixed columns are zero."""
    layout = structure.groups
    f = observation_function(problem, params, lambda r: (r, r))
    jac = jax.jacrev(f, argnums=(0, 1, 2), has_aux=True)
    zero_cam, zero_pt, zero_groups = _tangent_zeros(structure, params.points.dtype)
    cameras, points, rows = gathered(problem, params)
    (J_cam, J_pt, J_groups), r = jax.vmap(jac, in_axes=(None, None, None, 0, 0, 0, 0))(
        zero_cam, zero_pt, zero_groups, cameras, points, problem.observations, rows
    )
    J_cam = _mask_columns(J_cam, masks.cameras, problem.camera_index)
    J_pt = _mask_columns(J_pt, masks.points, problem.point_index)
    J_grp = None
    if layout.names:
        J_grp = jnp.concatenate([J_groups[name] for name in layout.names], axis=-1)
        J_grp = _mask_columns(J_grp, masks.groups, group_flat_index(problem, layout))
    return r, J_cam, J_pt, J_grp


def assemble(problem: Problem, structure: Structure, *, cost, residuals, J_cam, J_pt, J_grp,
             U, V, W, g_cam, g_pt, U_cg=None, U_gg=None, W_grp=None, g_grp=None) -> Linearization:
    """A `Linearization` from the camera and point blocks ``U`` and ``V`` (already summed), the
    per-observation blocks of the rest of the normal matrix (``JᵀJ`` or an exact Hessian; the
    names are `Linearization`'s) and the per-observation gradients, which are summed here per
    camera, point and group unknown (``None``: a zero gradient, for a Hessian whose right-hand
    sides come from elsewhere)."""
    layout = structure.groups
    groups = {}
    if layout.names:
        index = group_flat_index(problem, layout)
        g = (jnp.zeros((layout.size,), U.dtype) if g_grp is None else
             jax.ops.segment_sum(g_grp.reshape(-1), index.reshape(-1), num_segments=layout.size))
        groups = dict(J_grp=J_grp, W_grp=W_grp, U_cg=U_cg, U_gg=U_gg, g_grp=g,
                      group_index=index, num_group_unknowns=layout.size)
    zeros = lambda n, d: jnp.zeros((n, d), U.dtype)
    return Linearization(
        cost=cost,
        residuals=residuals,
        J_cam=J_cam,
        J_pt=J_pt,
        U=U,
        V=V,
        W=W,
        g_cam=zeros(*U.shape[:2]) if g_cam is None else sum_per_camera(problem, g_cam),
        g_pt=zeros(*V.shape[:2]) if g_pt is None else sum_per_point(problem, g_pt),
        **groups,
    )


def linearize(problem: Problem, params: BAParams, structure: Optional[Structure] = None,
              masks: Optional[FixedMasks] = None) -> Linearization:
    """Residuals, Jacobian blocks, and the blocks of ``JᵀJ`` and ``Jᵀr``.

    `structure` and `masks` are those of ``(problem, params)``; the solver passes the ones it
    built once, a direct call derives them."""
    if structure is None:
        _check_groups(problem, params)
        structure = structure_of(problem, params)
    if masks is None:
        masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    r, J_cam, J_pt, J_grp = jacobian_blocks(problem, structure, params, masks)
    if is_plain_least_squares(problem):
        total = 0.5 * jnp.sum(r * r)
    else:
        r, J_cam, J_pt, J_grp, per_observation = robustify(
            problem.loss, problem.weights, r, J_cam, J_pt, J_grp
        )
        total = jnp.sum(per_observation)
    grp = {}
    if J_grp is not None:
        grp = dict(
            U_cg=_transpose_times(J_cam, J_grp),
            U_gg=_transpose_times(J_grp, J_grp),
            W_grp=_transpose_times(J_grp, J_pt),
            g_grp=_transpose_times_vector(J_grp, r),
        )
    return assemble(
        problem, structure, cost=total, residuals=r, J_cam=J_cam, J_pt=J_pt, J_grp=J_grp,
        U=sum_of_products_per_camera(problem, J_cam, J_cam),
        V=sum_of_products_per_point(problem, J_pt, J_pt),
        W=None,  # W_k = J_cam_kᵀ J_pt_k, applied through the Jacobian blocks
        g_cam=_transpose_times_vector(J_cam, r),
        g_pt=_transpose_times_vector(J_pt, r),
        **grp,
    )


def jacobian_matvec(problem: Problem, lin: Linearization, delta_cameras, delta_points, delta_groups=None):
    """``J δ`` as one ``r``-vector per observation."""
    out = _times_vector(lin.J_cam, delta_cameras[problem.camera_index]) + _times_vector(
        lin.J_pt, delta_points[problem.point_index]
    )
    if lin.J_grp is not None:
        out = out + _times_vector(lin.J_grp, delta_groups[lin.group_index])
    return out


def jacobian_rmatvec(problem: Problem, lin: Linearization, y):
    """``Jᵀ y`` for one ``r``-vector per observation: ``(δ_cameras, δ_points[, δ_groups])``."""
    out = (
        sum_per_camera(problem, _transpose_times_vector(lin.J_cam, y)),
        sum_per_point(problem, _transpose_times_vector(lin.J_pt, y)),
    )
    if lin.J_grp is not None:
        out = out + (sum_per_group_unknown(lin, _transpose_times_vector(lin.J_grp, y)),)
    return out


# ---------------------------------------------------------------------------------------
# Export as jax.experimental.sparse matrices (interchange; not on the hot path)
# ---------------------------------------------------------------------------------------
# Columns are ordered cameras first (camera i owns columns i·dc .. i·dc+dc-1), then points.
# Parameter groups are not exported (their columns would follow the points); fixed coordinates
# appear as zero columns.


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
    W = camera_point_blocks(lin, jnp.arange(problem.num_observations))
    data = jnp.concatenate(
        [
            lin.U.reshape(-1),
            lin.V.reshape(-1),
            W.reshape(-1),
            jnp.swapaxes(W, 1, 2).reshape(-1),
        ]
    )
    matrix = sparse.BCOO((data, jnp.asarray(index.astype(np.int32))), shape=(n, n))
    return matrix.sum_duplicates(nse=int(index.shape[0]))


def normal_matrix_bcsr(problem: Problem, lin: Linearization) -> sparse.BCSR:
    """``JᵀJ`` as BCSR (rows sorted, duplicates summed)."""
    return sparse.BCSR.from_bcoo(normal_matrix_bcoo(problem, lin).sort_indices())
