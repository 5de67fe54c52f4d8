"""Covariance of a solution: marginal covariances of cameras, parameter-group rows and chosen
points, from the Gauss-Newton normal matrix ``H = JᵀJ`` at the solution, through the Schur
complement, without forming anything of size points × points.

In blocks, ``H = [[U, W], [Wᵀ, V]]`` over the reduced coordinates (cameras and group rows) and
the points, ``V`` block-diagonal (3×3 per point), and ``S = U - W V⁻¹ Wᵀ``. With ``S⁻`` a
generalised inverse of ``S``,

    G = [[S⁻, -S⁻ W V⁻¹], [-V⁻¹ Wᵀ S⁻, V⁻¹ + V⁻¹ Wᵀ S⁻ W V⁻¹]]

is one of ``H`` (``H G H = H``). When ``H`` is regular (enough parameters fixed) ``G = H⁻¹``.
When it is not (a free gauge: 7 dimensions for a similarity, 6 with known scale), its
null space is ``N = [m; -V⁻¹ Wᵀ m]`` for the null vectors ``m`` of ``S``, and with ``Q`` an
orthonormal basis of it and ``P = I - Q Qᵀ``, the Moore-Penrose pseudo-inverse is
``H⁺ = P G P`` (true of every generalised inverse of a symmetric matrix). Its blocks need
``G Q`` (``k`` solves) and ``Qᵀ G Q`` (``k×k``) only.

``S`` is formed explicitly and diagonalised after Jacobi scaling (``D S D`` with
``D = diag(S)^-1/2``), whose eigenvalues below ``rtol·max`` are the gauge's; that is a dense
``n×n`` eigendecomposition of the reduced system, for problems whose reduced system `DenseSchur`
would factorise (a few thousand coordinates).
"""


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._host import device_array
from . import _blocks as blocks
from ._jacobian import linearize
from ._problem import BAParams, Problem, _check_groups
from ._schur import ReducedSystem
from ._structure import fixed_masks, structure_of


class Covariance(eqx.Module):
    """Marginal covariances at a solution, in tangent coordinates (the coordinates of each
    block's manifold: for `SE3Prefix` camera rows the tangent of `jaxba.se3_retract`, then the
    remaining Euclidean coordinates; for Euclidean rows the stored numbers). Fixed coordinates
    have zero rows and columns.

    - `cameras`: ``(num_cameras, d, d)``, one block per camera row.
    - `groups`: ``{name: (rows, d, d)}``, one block per row of each parameter group.
    - `points`: ``(k, 3, 3)`` for the point rows `point_rows`.
    - `reduced`: the covariance of all reduced coordinates (cameras, then the groups in
      ``problem.structure.blocks`` order, each row-major), ``(n, n)``: cross-covariances between
      cameras are its off-diagonal blocks.
    - `gauge_dimension`: the dimension of the null space removed (0: the fixed gauge, the
      inverse; 7: a free similarity; 6: known scale), and `spectrum`: the eigenvalues of the
      Jacobi-scaled reduced matrix, ascending, the first `gauge_dimension` of them the gauge's.
    """

    cameras: Float[Array, "cameras d d"]
    groups: dict
    points: Float[Array, "k 3 3"]
    point_rows: Int[Array, " k"]
    reduced: Float[Array, "n n"]
    spectrum: Float[Array, " n"]
    gauge_dimension: int = eqx.field(static=True)


def gauge_dimension_of(spectrum, rtol: float = 1e-8) -> int:
    """The null space's dimension from the ascending eigenvalues of a Jacobi-scaled matrix: of
    the eigenvalues at most ``rtol`` times the largest (the candidates), cut where the next one
    is the most times larger. The gauge's eigenvalues are zero only to the rounding of the Schur
    complement, which is ``1e-16`` on well-triangulated problems but reaches ``1e-9`` on
    problem-49 at its solution (whose next eigenvalue is ``3e-5``): a threshold alone either
    misses them or takes a genuinely weak direction with them."""
    spectrum = np.asarray(spectrum, np.float64)
    top = spectrum[-1]
    candidates = int(np.sum(spectrum <= rtol * top))
    if candidates == 0:
        return 0
    floor = np.maximum(np.abs(spectrum), np.finfo(np.float64).eps * top)
    jumps = floor[1:candidates + 1] / floor[:candidates]
    return int(np.argmax(jumps)) + 1


GAUGE_CONDITIONS = ("cameras", "minimum-norm")


def covariance(problem: Problem, params: BAParams, *, points=None, gauge="auto", gauge_condition: str = "cameras",
               rtol: float = 1e-8, point_chunk: int = 256) -> Covariance:
    """Marginal covariances of the camera rows, the parameter-group rows and the point rows
    `points` of ``(problem, params)`` (a solution, say), from the Gauss-Newton matrix ``JᵀJ``
    there (with a robust loss, Ceres' corrected Jacobian, as the solver uses; weights included).
    The cost is taken to be ``½ Σ ‖r‖²`` with residuals in units of their standard deviation:
    scale the result by ``2·cost/(residuals - parameters)`` for an estimate of the pixel noise.

    - `points`: point rows whose 3×3 covariance is wanted (``None``: none; ``"all"``).
    - `gauge`: ``"auto"`` removes the null space found (`gauge_dimension_of`: among the
      eigenvalues of the Jacobi-scaled reduced matrix at most ``rtol`` times the largest, up to
      the largest jump to the next); an integer ``k`` removes the ``k`` smallest
      (7 for a free similarity, 6 when the scale is known, 0 to insist on the inverse). With
      fixed parameters holding the gauge the matrix is regular and ``"auto"`` finds 0.
    - `gauge_condition`, where a null space is removed, which of the covariances it leaves
      (they differ by the choice of gauge only; camera-centre distances, say, agree):
      ``"cameras"`` (the default) holds the reduced coordinates' deviation orthogonal to the
      gauge directions in the metric ``diag(S)``, that is the pseudo-inverse of the Jacobi-scaled
      reduced system, with the points following the cameras. It is unchanged by a change of any
      coordinate's unit and not swayed by the points. ``"minimum-norm"`` is the Moore-Penrose
      pseudo-inverse of ``JᵀJ`` over every tangent coordinate, points included; its gauge is set
      by plain Euclidean norms, so distant points dominate it (on problem-49, whose farthest point
      lies 9e5 from the origin, camera rotations get standard deviations of 200 rad, against
      4e-4 rad in the other gauges).

    Decides the gauge on the host, so it is not traceable itself; its two steps are compiled.
    """
    if gauge_condition not in GAUGE_CONDITIONS:
        raise ValueError(f"gauge_condition must be one of {GAUGE_CONDITIONS}, got {gauge_condition!r}.")
    _check_groups(problem, params)
    structure = structure_of(problem, params)
    n = sum(block.size for block in structure.blocks)
    if isinstance(points, str) and points == "all":
        point_rows = np.arange(problem.num_points, dtype=np.int32)
    else:
        point_rows = _rows(points, problem.num_points, "points", "None, 'all'")
    spectrum, vectors, scale = _scaled_spectrum(problem, params, structure)
    spectrum_host = np.asarray(spectrum)
    if not np.isfinite(spectrum_host).all():
        raise ValueError("the reduced matrix at these parameters is not finite; covariance needs finite "
                         "residuals and Jacobians.")
    found = gauge_dimension_of(spectrum_host, rtol)
    if isinstance(gauge, str):
        if gauge != "auto":
            raise ValueError(f"gauge must be 'auto' or a number of dimensions, got {gauge!r}.")
        k = found
    else:
        k = int(gauge)
        if not 0 <= k < n:
            raise ValueError(f"gauge={gauge} must lie in 0..{n - 1} (the reduced system has {n} coordinates).")
        if k < found:
            raise ValueError(f"gauge={k} leaves {found - k} eigenvalue{'s' if found - k > 1 else ''} of the null "
                             f"space in the scaled reduced matrix ({spectrum_host[k]:.3g} against a largest of "
                             f"{spectrum_host[-1]:.3g}), whose inverse would swamp the covariance: it has {found} "
                             f"dimensions; pass gauge={found} or 'auto', or fix parameters.")
    if spectrum_host[k] <= 0:
        raise ValueError(f"the reduced matrix has {int(np.sum(spectrum_host <= 0))} non-positive eigenvalues after "
                         f"removing {k} gauge dimensions (smallest kept {spectrum_host[k]:.3g}): the covariance is "
                         f"undefined; fix parameters or pass gauge= the null space's dimension.")
    projected = k if gauge_condition == "minimum-norm" else 0
    point_rows = device_array(point_rows)
    cameras, groups, point_blocks, reduced = _blocks_of(problem, params, structure, spectrum, vectors, scale,
                                                        point_rows, k, projected, int(point_chunk))
    return Covariance(cameras, groups, point_blocks, point_rows, reduced, spectrum, k)


@eqx.filter_jit
def _scaled_spectrum(problem, params, structure):
    """The eigen-decomposition of ``D S D`` (``S`` undamped, ``D = diag(S)^-1/2``) and ``D``."""
    masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    system = _system(problem, params, structure, masks)
    S = _reduced_matrix(system, structure)
    scale = 1.0 / jnp.sqrt(jnp.clip(jnp.diagonal(S), jnp.finfo(S.dtype).tiny))
    spectrum, vectors = jnp.linalg.eigh(scale[:, None] * S * scale[None, :])
    return spectrum, vectors, scale


def _system(problem, params, structure, masks):
    lin = linearize(problem, params, structure, masks)
    zero = jax.tree_util.tree_map(jnp.zeros_like, lin.gradient)
    return ReducedSystem.build(structure, problem.camera_pairs, lin.normal, zero, zero, 0.0, masks)


def _reduced_matrix(system, structure):
    if system.camera_pairs is not None:
        return system.matrix()
    # Without the pair lists, column by column through the matrix-free product.
    n = sum(block.size for block in structure.blocks)
    columns = jax.lax.map(lambda e: _flat(system.S_times(_unflat(structure, e))), jnp.eye(n, dtype=system.V_inv.dtype))
    return 0.5 * (columns + columns.T)


def _flat(reduced: tuple):
    return jnp.concatenate([x.reshape(x.shape[:-2] + (-1,)) for x in reduced], axis=-1)


def _unflat(structure, x):
    out, start = [], 0
    for block in structure.blocks:
        out.append(x[..., start:start + block.size].reshape(x.shape[:-1] + (block.rows, block.dim)))
        start += block.size
    return tuple(out)


def _couplings(system, structure):
    """``(to_points, to_reduced)``: ``x ↦ Wᵀ x`` per point, ``(num_points, 3)``, for a flat
    reduced vector, and ``z ↦ W z`` flat, for a point vector ``(num_points, 3)``."""
    normal, incidence = system.normal, system.normal.incidence

    def to_points(x_flat):
        return incidence.sum_points(normal.point_coupling(incidence.gather(_unflat(structure, x_flat))))

    def to_reduced(z_points):
        return _flat(normal.reduced_from_points(z_points[incidence.point_index]))

    return to_points, to_reduced


@eqx.filter_jit
def _blocks_of(problem, params, structure, spectrum, vectors, scale, point_rows, k, projected, point_chunk):
    """The blocks of ``G`` built on ``S⁻ = D (D S D)⁺ D`` without the `k` gauge eigenvalues,
    projected onto the complement of the null space when `projected` (the minimum-norm gauge)."""
    masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    system = _system(problem, params, structure, masks)
    to_points, to_reduced = _couplings(system, structure)

    V_inv = system.V_inv
    # S⁻ = R Rᵀ over the kept eigenvectors; the gauge's give the null vectors m of S.
    R = scale[:, None] * vectors[:, k:] / jnp.sqrt(spectrum[k:])[None, :]
    G_S = R @ R.T
    if projected:
        M = scale[:, None] * vectors[:, :k]
        N_points = -jax.vmap(lambda m: blocks.matvec(V_inv, to_points(m)), in_axes=1, out_axes=-1)(M)  # (p, 3, k)
        gram = M.T @ M + jnp.einsum("pik,pil->kl", N_points, N_points)
        L_inv_T = jnp.linalg.inv(jnp.linalg.cholesky(gram)).T
        Q_c, Q_p = M @ L_inv_T, jnp.einsum("pik,kl->pil", N_points, L_inv_T)

        def apply_G(r_c, r_p):
            x_c = G_S @ (r_c - to_reduced(blocks.matvec(V_inv, r_p)))
            return x_c, blocks.matvec(V_inv, r_p - to_points(x_c))

        A_c, A_p = jax.vmap(apply_G, in_axes=(1, 2), out_axes=(1, 2))(Q_c, Q_p)
        B = Q_c.T @ A_c + jnp.einsum("pik,pil->kl", Q_p, A_p)
        B = 0.5 * (B + B.T)
        reduced = G_S - Q_c @ A_c.T - A_c @ Q_c.T + Q_c @ B @ Q_c.T
    else:
        reduced = G_S
    free = 1.0 - _flat(tuple(jnp.zeros((b.rows, b.dim), reduced.dtype) if m is None else m
                             for b, m in zip(structure.blocks, masks.reduced)))
    reduced = 0.5 * (reduced + reduced.T) * free[:, None] * free[None, :]

    per_block = []
    for block in structure.blocks:
        sub = reduced[block.offset:block.offset + block.size, block.offset:block.offset + block.size]
        sub = sub.reshape(block.rows, block.dim, block.rows, block.dim)
        rows = jnp.arange(block.rows)
        per_block.append(sub[rows, :, rows, :])

    point_cov = (_point_blocks(V_inv, R, to_points, point_rows, point_chunk, (Q_p, A_p, B) if projected else None, masks)
                 if point_rows.shape[0] else jnp.zeros((0, 3, 3), reduced.dtype))
    groups = {block.name: per_block[b] for b, block in enumerate(structure.blocks) if b > 0}
    return per_block[0], groups, point_cov, reduced


def _point_blocks(V_inv, R, to_points, point_rows, point_chunk, gauge, masks):
    """The points' blocks ``G_pp = V⁻¹ + T Tᵀ`` with ``T = V⁻¹ (Wᵀ R)_p`` (the columns of ``R``
    a chunk at a time, so that ``n_obs × columns`` is never held), less the gauge's part."""
    V_inv_p = V_inv[point_rows]
    columns = R.shape[1]
    chunk = max(1, min(point_chunk, columns))
    pad = (-columns) % chunk
    R_chunks = jnp.pad(R, ((0, 0), (0, pad))).T.reshape(-1, chunk, R.shape[0])
    WR = jax.lax.map(lambda Rs: jax.vmap(lambda r: to_points(r)[point_rows])(Rs), R_chunks)
    WR = jnp.moveaxis(WR.reshape(-1, point_rows.shape[0], 3)[:columns], 0, -1)  # (k_p, 3, columns)
    T = jnp.einsum("pij,pjr->pir", V_inv_p, WR)
    point_cov = V_inv_p + jnp.einsum("pir,pjr->pij", T, T)
    if gauge is not None:
        Q_p, A_p, B = gauge
        Qp, Ap = Q_p[point_rows], A_p[point_rows]
        point_cov = (point_cov - jnp.einsum("pik,pjk->pij", Qp, Ap) - jnp.einsum("pik,pjk->pij", Ap, Qp)
                     + jnp.einsum("pik,kl,pjl->pij", Qp, B, Qp))
    point_cov = 0.5 * (point_cov + jnp.swapaxes(point_cov, -1, -2))
    if masks.points is not None:
        free_p = 1.0 - masks.points[point_rows]
        point_cov = point_cov * free_p[:, :, None] * free_p[:, None, :]
    return point_cov


class SelectedCovariance(eqx.Module):
    """Marginal covariances of chosen camera rows and point rows, from `selected_covariance`
    (tangent coordinates, fixed coordinates zero, as in `Covariance`).

    - `cameras`: ``(k, d, d)`` for the camera rows `camera_rows`.
    - `points`: ``(m, 3, 3)`` for the point rows `point_rows`.
    - `iterations`: the conjugate-gradient iterations the solves took (all together).
    - `residual`: the largest relative residual ``‖S x - b‖ / ‖b‖`` the solves ended with
      (recomputed; at least about ``eps·cond(S)``, whatever `rtol` asked).
    - `converged`: whether every solve reached `rtol` (`selected_covariance` raises otherwise).
    """

    cameras: Float[Array, "k d d"]
    camera_rows: Int[Array, " k"]
    points: Float[Array, "m 3 3"]
    point_rows: Int[Array, " m"]
    iterations: Int[Array, ""]
    residual: Float[Array, ""]
    converged: Array


def _rows(rows, count, what, choices="None"):
    """`rows` (``None``: none) as checked int32 row indices of `what` (``"cameras"``,
    ``"points"``), of which there are `count`."""
    given = rows
    rows = np.zeros(0, np.int32) if rows is None else np.asarray(rows)
    if rows.ndim != 1 or not (rows.size == 0 or np.issubdtype(rows.dtype, np.integer)):
        raise ValueError(f"{what} must be {choices} or a 1-D array of {what[:-1]} rows, got {given!r}.")
    bad = rows[(rows < 0) | (rows >= count)]
    if bad.size:
        raise ValueError(f"{what[:-1]} row {int(bad[0])} is out of range 0..{count - 1}.")
    return rows.astype(np.int32)


def selected_covariance(problem: Problem, params: BAParams, *, cameras=None, points=None, rtol: float = 1e-8,
                        max_iterations: int = 2000) -> SelectedCovariance:
    """The marginal covariances of the camera rows `cameras` and the point rows `points` only,
    for reduced systems too large for `covariance` (which forms and diagonalises the reduced
    matrix ``S``, ``n×n``): each block comes from conjugate-gradient solves with ``S``
    (matrix-free, block-Jacobi preconditioned), ``d`` per camera (``S x = e_j``) and 3 per
    point (``S x = W V⁻¹ e_j``, then ``V⁻¹ + (W V⁻¹ e)ᵀ x``), all batched in one loop. Memory
    is that of the linearisation plus ``n`` per right-hand side.

    The gauge must be fixed (``JᵀJ`` regular over the free coordinates: hold camera 0's pose
    and one coordinate of another camera or point, say); in a free gauge ``S`` is singular and
    the solves do not converge, which raises `ValueError`. The blocks then equal those of
    `covariance` (whose fixed gauge is the inverse) to about `rtol` (or ``eps``, whichever is
    larger) times the condition number of ``S``. `max_iterations` bounds the two passes of the
    loop together; not reaching `rtol` in them raises.
    """
    _check_groups(problem, params)
    structure = structure_of(problem, params)
    camera_rows = _rows(cameras, problem.num_cameras, "cameras")
    point_rows = _rows(points, problem.num_points, "points")
    if camera_rows.size + point_rows.size == 0:
        raise ValueError("selected_covariance needs camera rows or point rows (cameras=..., points=...).")
    out = _selected(problem, params, structure, device_array(camera_rows), device_array(point_rows),
                    rtol, int(max_iterations))
    residual = float(out.residual)
    if not bool(out.converged):
        raise ValueError(f"the conjugate-gradient solves with the reduced matrix reached a relative residual of "
                         f"{residual:.3g} in {int(out.iterations)} iterations (asked: {rtol:g}): the gauge is "
                         f"probably free (S singular); fix parameters that hold it (camera 0's pose and one "
                         f"coordinate of another camera or point), or use jaxba.covariance, which removes it.")
    return out


@eqx.filter_jit
def _selected(problem, params, structure, camera_rows, point_rows, rtol, max_iterations):
    masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    system = _system(problem, params, structure, masks)
    dtype = system.V_inv.dtype
    n = sum(block.size for block in structure.blocks)
    camera_block = structure.blocks[0]
    d = camera_block.dim
    to_points, to_reduced = _couplings(system, structure)

    # Right-hand sides: the unit vectors of the chosen cameras' coordinates, then W V⁻¹ e_j of
    # the chosen points' coordinates.
    k, m = camera_rows.shape[0], point_rows.shape[0]
    unit = (camera_block.offset + camera_rows[:, None] * d + jnp.arange(d)[None, :]).reshape(-1)
    b_cameras = jax.nn.one_hot(unit, n, dtype=dtype)
    V_inv_p = system.V_inv[point_rows]  # (m, 3, 3)

    def point_rhs(row, column):
        z = jnp.zeros((problem.num_points, 3), dtype).at[row].set(column)
        return to_reduced(z)

    b_points = jax.vmap(lambda row, V: jax.vmap(lambda c: point_rhs(row, c), in_axes=1)(V))(point_rows, V_inv_p)
    b = jnp.concatenate([b_cameras, b_points.reshape(-1, n)], axis=0)

    block_jacobi = system.block_jacobi()

    def S_times(x):
        return _flat(system.S_times(_unflat(structure, x)))

    def precondition(r):
        return _flat(block_jacobi(_unflat(structure, r)))

    S_batch, M_batch = jax.vmap(S_times), jax.vmap(precondition)
    b_norm = jnp.linalg.norm(b, axis=1)
    target = rtol * jnp.where(b_norm > 0, b_norm, 1.0)

    def cond(state):
        _, r, _, _, _, it = state
        return (it < max_iterations) & jnp.any(jnp.linalg.norm(r, axis=1) > target)

    def body(state):
        x, r, z, p, rz, it = state
        Sp = S_batch(p)
        active = jnp.linalg.norm(r, axis=1) > target
        pSp = jnp.sum(p * Sp, axis=1)
        alpha = jnp.where(active & (pSp > 0), rz / jnp.where(pSp > 0, pSp, 1.0), 0.0)
        x = x + alpha[:, None] * p
        r = r - alpha[:, None] * Sp
        z = M_batch(r)
        rz_new = jnp.sum(r * z, axis=1)
        beta = jnp.where(active, rz_new / jnp.where(rz != 0, rz, 1.0), 0.0)
        p = jnp.where(active[:, None], z + beta[:, None] * p, p)
        return x, r, z, p, jnp.where(active, rz_new, rz), it + 1

    def conjugate_gradients(x, iterations):
        r = b - S_batch(x)
        z = M_batch(r)
        state = (x, r, z, z, jnp.sum(r * z, axis=1), iterations)
        x, r, *_, iterations = jax.lax.while_loop(cond, body, state)
        return x, iterations, jnp.all(jnp.linalg.norm(r, axis=1) <= target)

    # On an ill-conditioned S the recurrence's residual drifts from the true one; a second
    # pass from the true residual (iterative refinement) recovers what the first lost, down to
    # the floor of about eps·cond(S) that rounding leaves.
    x, iterations, _ = conjugate_gradients(jnp.zeros_like(b), jnp.zeros((), jnp.int32))
    x, iterations, converged = conjugate_gradients(x, iterations)
    true_residual = jnp.linalg.norm(b - S_batch(x), axis=1) / jnp.where(b_norm > 0, b_norm, 1.0)

    free = 1.0 - _flat(tuple(jnp.zeros((blk.rows, blk.dim), dtype) if mask is None else mask
                             for blk, mask in zip(structure.blocks, masks.reduced)))
    X_cameras = x[:k * d].reshape(k, d, n)
    camera_cov = jnp.take_along_axis(X_cameras, unit.reshape(k, 1, d), axis=2)  # (k, d, d): [c, j, i]
    free_c = free[unit].reshape(k, d)
    camera_cov = 0.5 * (camera_cov + jnp.swapaxes(camera_cov, 1, 2)) * free_c[:, :, None] * free_c[:, None, :]
    B_points = b_points.reshape(m, 3, n)
    X_points = x[k * d:].reshape(m, 3, n)
    point_cov = V_inv_p + jnp.einsum("pin,pjn->pij", B_points, X_points)
    point_cov = 0.5 * (point_cov + jnp.swapaxes(point_cov, 1, 2))
    if masks.points is not None:
        free_p = 1.0 - masks.points[point_rows]
        point_cov = point_cov * free_p[:, :, None] * free_p[:, None, :]
    return SelectedCovariance(camera_cov, camera_rows, point_cov, point_rows, iterations,
                              jnp.max(true_residual, initial=0.0), converged)
