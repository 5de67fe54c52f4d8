"""Residual terms over cameras alone: priors on one camera, relative constraints between two.

A problem's main term relates one camera and one point per observation (the reprojections).
A `CameraTerm` adds rows that touch cameras only: a position prior touches one camera per
row, a relative pose two. Such rows enter the reduced camera system directly, without a
Schur complement: their Gauss-Newton blocks ``J_sᵀ J_s'`` between the row's cameras ``s`` and
``s'`` are stored per row (`TermBlocks`; ``k·d`` square for ``k`` cameras of tangent
dimension ``d``), the diagonal ones summed into each camera's block, the others placed off the
diagonal of ``S``. Each term has its own residual function, robust loss and weights.
"""

from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._host import device_array
from . import _blocks as blocks
from ._geometry import angle_axis_rotate, so3_act, so3_inverse
from ._loss import AbstractLoss, TrivialLoss, robustify


class _StaticFunction(eqx.Module):
    """A plain function held as static data, so that a term is a pytree of arrays only."""

    function: Callable = eqx.field(static=True)

    def __call__(self, *args):
        return self.function(*args)


class CameraTerm(eqx.Module):
    """Rows of a residual over cameras only, added to a problem's cost:
    ``½·Σ_i w_i·ρ(‖residual(camera[camera_index[i, 0]], ..., data[i])‖²)``.

    Build it with `CameraTerm.build`. `camera_index` is ``(rows, k)``: the ``k`` cameras of
    each row (1 for a prior, 2 for a relative pose); the residual is called as
    ``residual(camera_a, data_row)`` or ``residual(camera_a, camera_b, data_row)`` on stored
    camera rows, and returns one vector per row.
    """

    residual: Callable
    camera_index: Int[Array, "rows k"]
    data: object
    loss: AbstractLoss
    weights: Optional[Float[Array, " rows"]]
    name: str = eqx.field(static=True, default="term")

    @classmethod
    def build(cls, residual: Callable, camera_index, data, *, loss: Optional[AbstractLoss] = None,
              weights=None, name: str = "term") -> "CameraTerm":
        """Check the rows on the host and make the term.

        - `residual`: a function or an Equinox module (whose array fields stay traced and
          differentiable), ``residual(*cameras, data_row) -> (r,)``.
        - `camera_index`: ``(rows,)`` for one camera per row, or ``(rows, k)``.
        - `data`: an array or pytree of arrays with one leading entry per row.
        - `loss`, `weights`: as for the reprojections (``weights``: one per row, ≥ 0; for a
          prior of standard deviation σ, ``1/σ²``).
        - `name`: how errors and reports name the term.

        `Problem.build(..., terms=[...])` checks the indices against the number of cameras.
        """
        index = np.asarray(camera_index)
        if index.ndim == 1:
            index = index[:, None]
        if index.ndim != 2 or index.shape[1] not in (1, 2) or not np.issubdtype(index.dtype, np.integer):
            raise ValueError(f"term {name!r}: camera_index must be (rows,) or (rows, 1 or 2) integers, "
                             f"got shape {np.shape(camera_index)} and dtype {index.dtype}.")
        rows = index.shape[0]
        if rows == 0:
            raise ValueError(f"term {name!r} has no rows.")
        if index.shape[1] == 2 and (index[:, 0] == index[:, 1]).any():
            k = int(np.flatnonzero(index[:, 0] == index[:, 1])[0])
            raise ValueError(f"term {name!r}: row {k} relates camera {int(index[k, 0])} to itself.")
        for leaf in jax.tree_util.tree_leaves(data):
            if np.shape(leaf)[:1] != (rows,):
                raise ValueError(f"term {name!r}: every data array needs one entry per row ({rows}), "
                                 f"got shape {np.shape(leaf)}.")
        if weights is not None:
            weights = np.asarray(weights)
            if weights.shape != (rows,):
                raise ValueError(f"term {name!r}: weights must have shape ({rows},), got {weights.shape}.")
            weights = device_array(weights)
        term = cls(
            residual=residual if isinstance(residual, eqx.Module) else _StaticFunction(residual),
            camera_index=device_array(index, np.int32),
            data=jax.tree_util.tree_map(device_array, data),
            loss=TrivialLoss() if loss is None else loss,
            weights=weights,
            name=name,
        )
        term.check_values()  # finite data, finite non-negative weights, named by row
        return term

    @property
    def arity(self) -> int:
        return self.camera_index.shape[1]

    @property
    def num_rows(self) -> int:
        return self.camera_index.shape[0]

    def residuals(self, cameras: Float[Array, "n_cam dc"]) -> Float[Array, "rows r"]:
        return jax.vmap(lambda *args: self.residual(*args))(*_rows_of(cameras, self.camera_index), self.data)

    def cost(self, cameras: Float[Array, "n_cam dc"]) -> Float[Array, ""]:
        r = self.residuals(cameras)
        s = jnp.sum(r * r, axis=-1)
        if isinstance(self.loss, TrivialLoss) and self.weights is None:
            return 0.5 * jnp.sum(s)
        w = 1.0 if self.weights is None else self.weights
        return 0.5 * jnp.sum(w * self.loss(s)[0])

    def check_values(self, cameras=None, where: str = "") -> None:
        """Raise `ValueError` naming the first row whose data or weight is not finite (or
        negative), or, given the `cameras`, whose residual is not finite there."""
        rows = self.num_rows
        for leaf in jax.tree_util.tree_leaves(self.data):
            leaf = np.asarray(leaf)
            if np.issubdtype(leaf.dtype, np.inexact):
                bad = ~np.isfinite(leaf.reshape(rows, int(np.prod(leaf.shape[1:])))).all(axis=1)
                if bad.any():
                    raise ValueError(f"{where}term {self.name!r}: data of row {int(np.flatnonzero(bad)[0])} is not finite.")
        if self.weights is not None:
            weights = np.asarray(self.weights)
            bad = ~np.isfinite(weights) | (weights < 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{where}term {self.name!r}: the weight of row {k} must be finite and >= 0, got {weights[k]}.")
        if cameras is not None:
            r = np.asarray(_term_residuals_jit(self, cameras))
            bad = ~np.isfinite(r.reshape(rows, int(np.prod(r.shape[1:])))).all(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{where}term {self.name!r}: the residual of row {k} (cameras "
                                 f"{np.asarray(self.camera_index[k]).tolist()}) is not finite at the initial parameters.")

    def check_indices(self, num_cameras: int, where: str = "") -> None:
        """Raise `ValueError` naming the first row whose camera lies outside ``0..num_cameras-1``."""
        index = np.asarray(self.camera_index)
        bad = (index < 0) | (index >= num_cameras)
        if bad.any():
            k, s = (int(v) for v in np.argwhere(bad)[0])
            raise ValueError(f"{where}term {self.name!r}: row {k} names camera {int(index[k, s])}, "
                             f"outside 0..{num_cameras - 1}.")


_term_residuals_jit = eqx.filter_jit(lambda term, cameras: term.residuals(cameras))


def _rows_of(x, camera_index) -> tuple:
    """Each row's cameras' rows of `x` (``(n_cam, d)``), one ``(rows, d)`` array per slot."""
    return tuple(x[camera_index[:, s]] for s in range(camera_index.shape[1]))


def _sum_into_cameras(per_row, camera_index, num_cameras: int):
    """``(rows, k·d)`` values, slot ``s`` of each row added into its camera ``camera_index[:, s]``:
    ``(num_cameras, d)``."""
    k = camera_index.shape[1]
    d = per_row.shape[1] // k
    out = jnp.zeros((num_cameras, d), per_row.dtype)
    for s in range(k):
        out = out.at[camera_index[:, s]].add(per_row[:, s * d:(s + 1) * d])
    return out


class TermBlocks(eqx.Module):
    """A term's normal-equation blocks: one ``(k·d)×(k·d)`` matrix per row over its ``k``
    cameras (Gauss-Newton ``JᵀJ`` or the exact Hessian of the row's cost)."""

    camera_index: Int[Array, "rows k"]
    H: Float[Array, "rows kd kd"]
    num_cameras: int = eqx.field(static=True)

    @property
    def dim(self) -> int:
        return self.H.shape[-1] // self.camera_index.shape[1]

    def block(self, s: int, t: int) -> Float[Array, "rows d d"]:
        d = self.dim
        return self.H[:, s * d:(s + 1) * d, t * d:(t + 1) * d]

    def times(self, x: Float[Array, "n_cam d"]) -> Float[Array, "n_cam d"]:
        """``H x`` summed into the cameras' rows."""
        Hy = blocks.matvec(self.H, jnp.concatenate(_rows_of(x, self.camera_index), axis=1))
        return _sum_into_cameras(Hy, self.camera_index, self.num_cameras)

    def diagonal_blocks(self) -> Float[Array, "n_cam d d"]:
        """The rows' ``d×d`` diagonal blocks summed per camera."""
        total = jnp.zeros((self.num_cameras, self.dim, self.dim), self.H.dtype)
        for s in range(self.camera_index.shape[1]):
            total = total.at[self.camera_index[:, s]].add(self.block(s, s))
        return total

    def off_diagonal(self):
        """``(blocks, row camera, column camera)`` for every ordered pair of a row's distinct
        cameras: the blocks these rows add off the diagonal of the camera matrix."""
        k = self.camera_index.shape[1]
        return [(self.block(s, t), self.camera_index[:, s], self.camera_index[:, t])
                for s in range(k) for t in range(k) if s != t]


class TermLinearization(eqx.Module):
    """A term at one parameter value: corrected residuals ``(rows, r)`` and the Jacobian
    ``(rows, r, k·d)`` with respect to the row's cameras' tangents, in row-camera order."""

    residuals: Float[Array, "rows r"]
    J: Float[Array, "rows r kd"]
    camera_index: Int[Array, "rows k"]
    num_cameras: int = eqx.field(static=True)

    def mv(self, x: Float[Array, "n_cam d"]) -> Float[Array, "rows r"]:
        return blocks.matvec(self.J, jnp.concatenate(_rows_of(x, self.camera_index), axis=1))

    def rmv(self, y: Float[Array, "rows r"]) -> Float[Array, "n_cam d"]:
        return _sum_into_cameras(blocks.rmatvec(self.J, y), self.camera_index, self.num_cameras)

    def gauss_newton(self) -> TermBlocks:
        return TermBlocks(self.camera_index, blocks.matmul_at(self.J, self.J), self.num_cameras)


def _row_function(term: CameraTerm, manifold, dim: int, value_of_residual):
    """``f(delta, camera_rows, data_row)``: the row's residual at its cameras moved by the flat
    tangent step `delta` (``k·d``)."""

    def f(delta, camera_rows, data_row):
        moved = [manifold.retract(row, delta[s * dim:(s + 1) * dim]) for s, row in enumerate(camera_rows)]
        return value_of_residual(term.residual(*moved, data_row))

    return f


def _free_columns(term: CameraTerm, camera_mask, dim: int, dtype):
    """``(rows, k·d)``: 1 where the row's camera coordinate is free."""
    if camera_mask is None:
        return None
    return 1 - jnp.concatenate(_rows_of(camera_mask, term.camera_index), axis=1).astype(dtype)


def linearize_term(term: CameraTerm, manifold, dim: int, cameras, num_cameras: int,
                   camera_mask=None) -> tuple:
    """``(cost, TermLinearization)`` of `term` at `cameras`; fixed columns are zero."""
    f = _row_function(term, manifold, dim, lambda r: (r, r))
    rows = _rows_of(cameras, term.camera_index)
    delta = jnp.zeros((term.arity * dim,), cameras.dtype)
    J, r = jax.vmap(jax.jacrev(f, has_aux=True), in_axes=(None, 0, 0))(delta, rows, term.data)
    free = _free_columns(term, camera_mask, dim, J.dtype)
    if free is not None:
        J = J * free[:, None, :]
    if isinstance(term.loss, TrivialLoss) and term.weights is None:
        total = 0.5 * jnp.sum(r * r)
    else:
        r, J, per_row = robustify(term.loss, term.weights, r, J)
        total = jnp.sum(per_row)
    return total, TermLinearization(r, J, term.camera_index, num_cameras)


def zero_term_linearization(term: CameraTerm, dim: int, stored_dim: int, num_cameras: int, dtype):
    """A `TermLinearization` of zeros in the shapes `linearize_term` returns."""
    one = jax.ShapeDtypeStruct((stored_dim,), dtype)
    data = jax.tree_util.tree_map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype), term.data)
    r_dim = jax.eval_shape(lambda *args: term.residual(*args), *([one] * term.arity), data).shape[0]
    n = term.num_rows
    return TermLinearization(jnp.zeros((n, r_dim), dtype), jnp.zeros((n, r_dim, term.arity * dim), dtype),
                             term.camera_index, num_cameras)


def exact_term_hessian(term: CameraTerm, manifold, dim: int, cameras, num_cameras: int,
                       camera_mask=None) -> TermBlocks:
    """The exact Hessian of each row's (robust, weighted) cost over its cameras' tangents."""
    f = _row_function(term, manifold, dim, lambda r: r)
    plain = isinstance(term.loss, TrivialLoss) and term.weights is None

    def row_cost(delta, camera_rows, data_row, weight):
        r = f(delta, camera_rows, data_row)
        s = jnp.sum(r * r)
        return 0.5 * s if plain else 0.5 * weight * term.loss(s)[0]

    rows = _rows_of(cameras, term.camera_index)
    weights = jnp.ones((term.num_rows,), cameras.dtype) if term.weights is None else term.weights
    delta = jnp.zeros((term.arity * dim,), cameras.dtype)
    H = jax.vmap(jax.hessian(row_cost), in_axes=(None, 0, 0, 0))(delta, rows, term.data, weights)
    free = _free_columns(term, camera_mask, dim, H.dtype)
    if free is not None:
        H = H * free[:, :, None] * free[:, None, :]
    return TermBlocks(term.camera_index, H, num_cameras)


# ---------------------------------------------------------------------------------------
# Ready-made residuals
# ---------------------------------------------------------------------------------------


class CameraCentrePrior(eqx.Module):
    """A prior on a camera's centre (where it is in the world, say from GPS): the residual
    ``c(camera) - c_prior``, with ``c = -Rᵀt`` for the pose ``T_cam_world = (R, t)``. Give it
    ``weights = 1/σ²`` for a prior of standard deviation σ per axis. The data of each row is
    the prior centre, ``(3,)``.

    `pose` says how the camera row stores its pose: ``"angle-axis"`` (``(angle_axis, t, ...)``:
    BAL's cameras and `PinholeReprojection`'s) or ``"se3"`` (``(qw, qx, qy, qz, t, ...)``:
    `SnavelySE3Reprojection`, COLMAP images)."""

    pose: str = eqx.field(static=True, default="angle-axis")

    def __check_init__(self):
        if self.pose not in ("angle-axis", "se3"):
            raise ValueError(f"CameraCentrePrior.pose must be 'angle-axis' or 'se3', got {self.pose!r}.")

    def __call__(self, camera, centre):
        return camera_centre(camera, self.pose) - centre


def camera_centre(camera: Float[Array, " dc"], pose: str = "angle-axis") -> Float[Array, "3"]:
    """The centre ``-Rᵀt`` of a camera row whose pose is stored as `pose` (see
    `CameraCentrePrior`)."""
    if pose == "angle-axis":
        return -angle_axis_rotate(-camera[:3], camera[3:6])
    return -so3_act(so3_inverse(camera[:4]), camera[4:7])
