"""The problem: parameters, observations and the host-side structure built once per problem.

``Problem.build`` is tier 1 of the design: it validates indices on the host (numpy), sorts the
observations by point, and precomputes the camera-pair lists that the dense Schur solver needs.
Everything it returns that depends on values (indices, observations) is a traced array; only
sizes are static, so a new problem of the same sizes does not recompile.
"""

import warnings
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._loss import AbstractLoss, TrivialLoss
from ._manifold import AbstractManifold, Euclidean

# The dense Schur solver builds one d×d block per pair of observations of the same point; above
# this many pairs the pair lists cost more memory than they are worth and PCG is the choice.
MAX_CAMERA_PAIRS = 20_000_000
# Reduced camera systems up to this size are solved by dense Cholesky when the solver is chosen
# automatically. Measured with bench/bal.py on 2 CPU cores: dense Schur is faster than PCG at 73
# BAL cameras (657) and reaches Ceres' SPARSE_SCHUR cost where truncated PCG stops 0.3% above
# it; PCG is ~1.2x faster at 49 cameras. jaxls and GTSAM put the cross-over near 1000-2000.
DENSE_SCHUR_MAX_SIZE = 1000


class BAParams(eqx.Module):
    """The optimisation variable: one row per camera and one per point."""

    cameras: Float[Array, "n_cam dc"]
    points: Float[Array, "n_pt 3"]


class CameraPairs(eqx.Module):
    """For each pair ``a < b`` of observations of one point, the off-diagonal block
    ``(camera_index[a], camera_index[b])`` of the reduced camera matrix it adds to. Sorted by
    block. ``S`` is symmetric, so the pairs ``b > a`` are implied (their blocks are the
    transposes), and the pairs ``a == a`` are the Schur-Jacobi diagonal."""

    observation_a: Int[Array, " n_pairs"]
    observation_b: Int[Array, " n_pairs"]
    block_index: Int[Array, " n_pairs"]
    block_row: Int[Array, " n_blocks"]
    block_col: Int[Array, " n_blocks"]
    num_blocks: int = eqx.field(static=True)


class Problem(eqx.Module):
    """A bundle adjustment problem: one residual function and the observations it is applied to.

    Build it with `Problem.build`, which checks the inputs and sorts observations by point;
    observation ``k`` relates camera ``camera_index[k]`` and point ``point_index[k]``.
    """

    residual: Callable
    camera_index: Int[Array, " n_obs"]
    point_index: Int[Array, " n_obs"]
    observations: Float[Array, "n_obs ..."]
    observation_order: Int[Array, " n_obs"]
    camera_manifold: AbstractManifold
    camera_pairs: Optional[CameraPairs]
    loss: AbstractLoss
    weights: Optional[Float[Array, " n_obs"]]
    num_cameras: int = eqx.field(static=True)
    num_points: int = eqx.field(static=True)

    @property
    def num_observations(self) -> int:
        return self.camera_index.shape[0]

    @classmethod
    def build(
        cls,
        residual: Callable,
        camera_index,
        point_index,
        observations,
        *,
        num_cameras: Optional[int] = None,
        num_points: Optional[int] = None,
        camera_manifold: Optional[AbstractManifold] = None,
        camera_pairs: str | bool = "auto",
        camera_dim: Optional[int] = None,
        loss: Optional[AbstractLoss] = None,
        weights=None,
    ) -> "Problem":
        """Check the inputs, sort the observations by point and build the problem.

        **Arguments:**

        - `residual`: ``residual(camera, point, observation) -> r`` for one observation.
        - `camera_index`, `point_index`: integer arrays, one entry per observation.
        - `observations`: one row per observation.
        - `num_cameras`, `num_points`: the sizes; by default one more than the largest index.
        - `camera_manifold`: how camera rows are updated; by default `residual.camera_manifold`
          or `Euclidean()`.
        - `camera_pairs`: whether to precompute the pair lists for `DenseSchur`: ``True``,
          ``False`` or ``"auto"`` (when the reduced system is small enough for dense Cholesky;
          needs `camera_dim`, the tangent dimension of a camera).
        - `loss`: a robust loss (`HuberLoss(scale)`, `CauchyLoss(scale)`, ...); least squares
          by default. It enters the normal equations through Ceres' corrector.
        - `weights`: optional non-negative per-observation weights: the cost of observation
          ``k`` is ``½·weights[k]·ρ(‖r_k‖²)``.

        **Returns:** a `Problem` whose observations are sorted by point (stable);
        `observation_order[k]` is the position of its observation ``k`` in the input.

        Raises `ValueError`, naming the offending observation, for indices that are not
        integers, negative or out of range, non-finite observations, mismatched lengths, and
        cameras or points that no observation uses.
        """
        camera_index = np.asarray(camera_index)
        point_index = np.asarray(point_index)
        observations = np.asarray(observations)
        _check_indices(camera_index, point_index, observations)
        n_obs = camera_index.shape[0]
        if num_cameras is None:
            num_cameras = int(camera_index.max()) + 1
        if num_points is None:
            num_points = int(point_index.max()) + 1
        _check_range(camera_index, num_cameras, "camera")
        _check_range(point_index, num_points, "point")
        _check_all_used(camera_index, num_cameras, "camera")
        _check_all_used(point_index, num_points, "point")
        bad = ~np.isfinite(observations.reshape(n_obs, -1)).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"observation {k} is not finite: {observations[k]}.")

        if weights is not None:
            weights = np.asarray(weights)
            if weights.shape != (n_obs,):
                raise ValueError(f"weights must have shape ({n_obs},), got {weights.shape}.")
            bad = ~np.isfinite(weights) | (weights < 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ValueError(f"weight {k} must be finite and >= 0, got {weights[k]}.")

        order = np.argsort(point_index, kind="stable")
        camera_index = camera_index[order].astype(np.int32)
        point_index = point_index[order].astype(np.int32)
        observations = observations[order]

        if camera_manifold is None:
            camera_manifold = getattr(residual, "camera_manifold", Euclidean())
        auto_pairs = camera_pairs == "auto"
        if auto_pairs:
            size = None if camera_dim is None else num_cameras * camera_dim
            camera_pairs = size is not None and size <= DENSE_SCHUR_MAX_SIZE
        pairs = None
        if camera_pairs:
            try:
                pairs = build_camera_pairs(camera_index, point_index, num_cameras, num_points)
            except ValueError:
                if not auto_pairs:
                    raise
        if observations.dtype == np.float64 and not jax.config.jax_enable_x64:
            warnings.warn(
                "jaxba: float64 observations are being converted to float32 because JAX's "
                "x64 mode is off; call jax.config.update('jax_enable_x64', True) first for "
                "float64 bundle adjustment.",
                stacklevel=2,
            )
        return cls(
            residual=residual,
            camera_index=jnp.asarray(camera_index),
            point_index=jnp.asarray(point_index),
            observations=jnp.asarray(observations),
            observation_order=jnp.asarray(order.astype(np.int32)),
            camera_manifold=camera_manifold,
            camera_pairs=pairs,
            loss=TrivialLoss() if loss is None else loss,
            weights=None if weights is None else jnp.asarray(weights[order]),
            num_cameras=int(num_cameras),
            num_points=int(num_points),
        )


def _check_indices(camera_index, point_index, observations):
    for name, index in (("camera_index", camera_index), ("point_index", point_index)):
        if index.ndim != 1:
            raise ValueError(f"{name} must be one-dimensional, got shape {index.shape}.")
        if not np.issubdtype(index.dtype, np.integer):
            raise ValueError(f"{name} must hold integers, got dtype {index.dtype}.")
    n_obs = camera_index.shape[0]
    if n_obs == 0:
        raise ValueError("the problem has no observations.")
    if point_index.shape[0] != n_obs or observations.shape[:1] != (n_obs,):
        raise ValueError(
            f"camera_index, point_index and observations must have one entry per observation; "
            f"got lengths {n_obs}, {point_index.shape[0]} and shape {observations.shape}."
        )


def _check_range(index, size, what):
    bad = (index < 0) | (index >= size)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"observation {k} names {what} {int(index[k])}, outside 0..{size - 1}."
        )


def _check_all_used(index, size, what):
    used = np.zeros(size, dtype=bool)
    used[index] = True
    if not used.all():
        missing = np.flatnonzero(~used)
        raise ValueError(
            f"{what} {int(missing[0])} is used by no observation ({missing.size} {what}s "
            f"unused); an unobserved {what} has no defined solution."
        )


def build_camera_pairs(camera_index, point_index, num_cameras, num_points) -> CameraPairs:
    """All pairs ``a < b`` of observations that share a point, grouped by camera block.

    ``camera_index``/``point_index`` must be sorted by point (as `Problem.build` leaves them).
    """
    camera_index = np.asarray(camera_index)
    point_index = np.asarray(point_index)
    counts = np.bincount(point_index, minlength=num_points)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # Observation a pairs with the observations of its point that come after it.
    position = np.arange(point_index.shape[0]) - starts[point_index]
    later = counts[point_index] - position - 1
    n_pairs = int(later.sum())
    if n_pairs > MAX_CAMERA_PAIRS:
        raise ValueError(
            f"the dense Schur solver would need {n_pairs} camera-pair blocks (more than "
            f"{MAX_CAMERA_PAIRS}); use SchurPCG for this problem."
        )
    obs_a = np.repeat(np.arange(point_index.shape[0]), later)
    first_of_group = np.repeat(np.cumsum(later) - later, later)
    obs_b = obs_a + 1 + (np.arange(n_pairs) - first_of_group)
    block = camera_index[obs_a].astype(np.int64) * num_cameras + camera_index[obs_b]
    order = np.argsort(block, kind="stable")
    obs_a, obs_b, block = obs_a[order], obs_b[order], block[order]
    unique_blocks, block_index = np.unique(block, return_inverse=True)
    return CameraPairs(
        observation_a=jnp.asarray(obs_a.astype(np.int32)),
        observation_b=jnp.asarray(obs_b.astype(np.int32)),
        block_index=jnp.asarray(block_index.astype(np.int32)),
        block_row=jnp.asarray((unique_blocks // num_cameras).astype(np.int32)),
        block_col=jnp.asarray((unique_blocks % num_cameras).astype(np.int32)),
        num_blocks=int(unique_blocks.shape[0]),
    )


def residuals(problem: Problem, params: BAParams) -> Float[Array, "n_obs r"]:
    """The residual of every observation, in the problem's (point-sorted) order."""
    cameras = params.cameras[problem.camera_index]
    points = params.points[problem.point_index]
    return jax.vmap(problem.residual)(cameras, points, problem.observations)


def is_plain_least_squares(problem: Problem) -> bool:
    return isinstance(problem.loss, TrivialLoss) and problem.weights is None


def cost(problem: Problem, params: BAParams) -> Float[Array, ""]:
    """``½·Σ w·ρ(‖r‖²)``; for plain least squares ``0.5·Σ‖r‖²``, the convention Ceres reports."""
    r = residuals(problem, params)
    if is_plain_least_squares(problem):
        return 0.5 * jnp.sum(r * r)
    rho, _, _ = problem.loss(jnp.sum(r * r, axis=-1))
    w = 1.0 if problem.weights is None else problem.weights
    return 0.5 * jnp.sum(w * rho)


def camera_tangent_dim(problem: Problem, params: BAParams) -> int:
    return problem.camera_manifold.tangent_dim(params.cameras.shape[1])


def retract(problem: Problem, params: BAParams, delta_cameras, delta_points) -> BAParams:
    cameras = jax.vmap(problem.camera_manifold.retract)(params.cameras, delta_cameras)
    return BAParams(cameras=cameras, points=params.points + delta_points)
