"""The problem: parameters, observations and the host-side structure built once per problem.

``Problem.build`` is tier 1 of the design: it validates indices on the host (numpy), sorts the
observations by point, and precomputes the camera-pair lists that the dense Schur solver needs.
Everything it returns that depends on values (indices, observations) is a traced array; only
sizes are static, so a new problem of the same sizes does not recompile.
"""

import dataclasses
import warnings
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._host import device_array
from . import _blocks as blocks
from ._loss import AbstractLoss, TrivialLoss
from ._manifold import AbstractManifold, Euclidean
from ._terms import CameraTerm
from ._structure import (
    FixedMasks,
    Structure,
    Tangent,
    block_manifolds,
    block_values,
    make_structure,
    no_fixed,
    problem_structure,
)

# The dense Schur solver sums one d×d block per pair of observations of the same point (a chunk
# of pairs at a time); its pair lists hold 12 bytes per pair on the device and ~40 while
# Problem.build makes them. Above this many pairs (1.2 GB of lists) PCG is the choice.
MAX_CAMERA_PAIRS = 100_000_000

_warned_float32 = False


def float_dtype(dtype=None, caller: str = "jaxba") -> np.dtype:
    """The floating-point dtype a loader builds its problem in, made explicit.

    ``None`` means float64, the precision bundle adjustment wants; with JAX's x64 mode off that
    cannot be had, so it means float32 and says so once per process (float32 BA may stop at
    the iteration limit at a worse cost). An explicit float64 with x64 off is refused rather
    than silently truncated.
    """
    global _warned_float32
    x64 = bool(jax.config.jax_enable_x64)
    if dtype is None:
        if x64:
            return np.dtype(np.float64)
        if not _warned_float32:
            _warned_float32 = True
            warnings.warn(
                f"{caller}: JAX's x64 mode is off, so the problem is built in float32; call "
                "jax.config.update('jax_enable_x64', True) first for float64 bundle adjustment, "
                "or pass dtype=numpy.float32 to choose float32 explicitly.",
                stacklevel=3,
            )
        return np.dtype(np.float32)
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise ValueError(f"{caller}: dtype must be float32 or float64, got {dtype}.")
    if dtype == np.float64 and not x64:
        raise ValueError(
            f"{caller}: dtype=float64 needs JAX's x64 mode; call "
            "jax.config.update('jax_enable_x64', True) before building the problem."
        )
    return dtype


class BAParams(eqx.Module):
    """The optimisation variable: one row per camera, one per point, and one per row of each
    further parameter group (``groups[name]``, e.g. intrinsics shared by several cameras)."""

    cameras: Float[Array, "n_cam dc"]
    points: Float[Array, "n_pt 3"]
    groups: dict = eqx.field(default_factory=dict)


class ParameterGroup(eqx.Module):
    """A further parameter group of a problem, kept in the reduced system with the cameras.

    - `index`: which row of the group each observation uses; with ``per="camera"`` one entry per
      camera instead (all observations of camera ``i`` use row ``index[i]``), e.g. the
      physical camera that took each image.
    - `manifold`: how rows are updated (`Euclidean()` by default).

    The residual receives the row as a keyword argument named after the group:
    ``residual(camera, point, observation, intrinsics=row)``.
    """

    index: Int[Array, " n"]
    per: str = eqx.field(static=True, default="observation")
    manifold: Optional[AbstractManifold] = None

    def __check_init__(self):
        if self.per not in ("observation", "camera"):
            raise ValueError(f"ParameterGroup.per must be 'observation' or 'camera', got {self.per!r}.")


class Fix(eqx.Module):
    """Which parameters of one group are held fixed: `rows` (``None``: all rows) and, of those,
    the tangent `coordinates` (``None``: all of them). ``Fix(rows=[0])`` holds camera 0;
    ``Fix(coordinates=(0,))`` holds coordinate 0 (say, the focal length) of every row.

    `Problem.build(fixed=...)` also accepts, per group, ``True`` (everything), a list of row
    indices, a boolean row mask, or a boolean ``(rows, tangent_dim)`` mask.
    """

    rows: Optional[Int[Array, " k"]] = None
    coordinates: Optional[tuple] = eqx.field(static=True, default=None)
    mask: Optional[Array] = None

    def resolve(self, num_rows: int, dim: int, dtype, xp=jnp) -> Float[Array, "rows dim"]:
        """The mask as ``1.0`` (fixed) / ``0.0`` (free), shape ``(num_rows, dim)``. `xp` is the
        array module to build it with: `jax.numpy` (traced or not), or `numpy` for concrete
        specifications (`jaxba.pad` on the host, which then compiles nothing)."""
        if self.mask is not None:
            if self.mask.shape != (num_rows, dim):
                raise ValueError(
                    f"a fixed-parameter mask must have shape ({num_rows}, {dim}) (rows, tangent "
                    f"dimension), got {self.mask.shape}."
                )
            return xp.asarray(self.mask).astype(dtype)
        if self.coordinates is None:
            coordinates = xp.ones((dim,), bool)
        else:
            bad = [c for c in self.coordinates if not -dim <= c < dim]
            if bad:
                raise ValueError(f"fixed coordinate {bad[0]} is outside 0..{dim - 1}.")
            coordinates = xp.isin(xp.arange(dim), xp.asarray([c % dim for c in self.coordinates]))
        # Problem.build has checked that the rows lie in 0..num_rows-1.
        rows = xp.ones((num_rows,), bool) if self.rows is None else xp.isin(xp.arange(num_rows), self.rows)
        return (rows[:, None] & coordinates[None, :]).astype(dtype)


class FunctionResidual(eqx.Module):
    """A residual given as a plain function, held as static data.

    A function is no JAX type, so as a leaf of `Problem` it made ``jax.jit(jaxba.solve)`` and
    ``jax.vmap`` refuse the problem; `Problem.build` wraps it in this. Residuals that are
    Equinox modules stay pytrees, so their array fields remain traced and differentiable."""

    function: Callable = eqx.field(static=True)

    @property
    def camera_manifold(self):
        return getattr(self.function, "camera_manifold", Euclidean())

    def __call__(self, camera, point, observation, **group_rows):
        return self.function(camera, point, observation, **group_rows)


class CameraPairs(eqx.Module):
    """For each pair ``a < b`` of observations of one point, the off-diagonal block
    ``(camera_index[a], camera_index[b])`` of the reduced camera matrix it adds to. ``S`` is
    symmetric, so the pairs ``b > a`` are implied (their blocks are the transposes), and the
    pairs ``a == a`` are the Schur-Jacobi diagonal.

    The blocks are numbered in the order of their ``(row, column)``. The pairs are sorted by
    block (`sorted_by_block`) or lie in the order of their observations, point by point (see
    `build_camera_pairs`); each block's pairs come in the same order either way."""

    observation_a: Int[Array, " n_pairs"]
    observation_b: Int[Array, " n_pairs"]
    block_index: Int[Array, " n_pairs"]
    block_row: Int[Array, " n_blocks"]
    block_col: Int[Array, " n_blocks"]
    num_blocks: int = eqx.field(static=True)
    sorted_by_block: bool = eqx.field(static=True, default=True)
    # In padded pair lists (`jaxba.pad`), the index of the first padded pair, a traced int32
    # scalar (so that problems of one size class share a solver): the padded pairs lie at the
    # end, their products are zero, and the loop over chunks of pairs skips those chunks.
    padding_start: Optional[Int[Array, ""]] = None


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
    group_index: dict
    group_manifolds: dict
    fixed: dict
    num_cameras: int = eqx.field(static=True)
    num_points: int = eqx.field(static=True)
    group_rows: tuple = eqx.field(static=True, default=())
    # Groups declared with a row per camera (ParameterGroup(per="camera")): an observation's row
    # is its camera's, so their pair products go with the cameras' (DenseSchur).
    per_camera_groups: tuple = eqx.field(static=True, default=())
    # Groups each of whose rows serves the observations of one camera alone, which use no other
    # row (one intrinsics row per image, whatever `per` declared): PCG's preconditioner joins
    # each camera with its row (`_schur.BlockJacobi`).
    camera_owned_groups: tuple = eqx.field(static=True, default=())
    # (camera_dim, ((group name, dim), ...)): stored dimensions, when Problem.build knew them.
    stored_dims: Optional[tuple] = eqx.field(static=True, default=None)
    # Inside a sharded solve (`jaxba.shard`), the mesh axis over which this problem's points and
    # their observations are split: every sum over observations or points is completed across it.
    axis_name: Optional[str] = eqx.field(static=True, default=None)
    # Further residual terms over cameras alone (priors, relative poses): `CameraTerm`s.
    terms: tuple = ()
    # In a padded problem (`jaxba.pad`), the index of its first padded observation, a traced
    # int32 scalar: the observations from there on have weight zero, and the loops over chunks
    # of observations (the Jacobian, the cost, the blocks of JᵀJ) skip those chunks, so that
    # padding to a size class costs little per iteration.
    padding_start: Optional[Int[Array, ""]] = None

    @property
    def num_observations(self) -> int:
        return self.camera_index.shape[0]

    @property
    def structure(self) -> Structure:
        """The problem's `Structure` (sizes, group layout, the automatic linear solver). Needs
        the stored dimensions, which `Problem.build` records when given ``params=`` or
        ``camera_dim=`` (and ``group_dims=``), or when the residual declares ``camera_dim``;
        `jaxba.bal` and `jaxba.colmap` always do."""
        if self.stored_dims is None:
            raise ValueError(
                "this problem does not know its parameter dimensions; pass params= (or "
                "camera_dim= and group_dims=) to Problem.build, or use "
                "jaxba.structure_of(problem, params)."
            )
        camera_dim, group_dims = self.stored_dims
        return problem_structure(self, camera_dim, dict(group_dims))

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
        group_dims: Optional[dict] = None,
        params: Optional["BAParams"] = None,
        loss: Optional[AbstractLoss] = None,
        weights=None,
        groups: Optional[dict] = None,
        fixed: Optional[dict] = None,
        terms: tuple = (),
    ) -> "Problem":
        """Check the inputs, sort the observations by point and build the problem.

        **Arguments:**

        - `residual`: ``residual(camera, point, observation, **group_rows) -> r`` for one
          observation: a pure function of any camera dimension and any residual dimension.
        - `camera_index`, `point_index`: integer arrays, one entry per observation.
        - `observations`: one row per observation, or a pytree (a dict, say) of arrays with a
          leading observation axis, for per-observation constants the residual needs.
        - `num_cameras`, `num_points`: the sizes; by default one more than the largest index.
        - `camera_manifold`: how camera rows are updated; by default `residual.camera_manifold`
          or `Euclidean()`.
        - `camera_pairs`: whether to precompute the pair lists for `DenseSchur`: ``True``,
          ``False`` or ``"auto"`` (when the reduced system, cameras and group rows, is small
          enough for dense Cholesky; needs the dimensions below).
        - `params`: an example of the parameters (the initial values, say), from which the
          stored dimensions of cameras and group rows are read; or give them as
          `camera_dim` (stored dimension of a camera row; by default ``residual.camera_dim``
          where the residual declares it) and `group_dims` (``{name: stored dimension}``).
          They make ``problem.structure`` available and let ``camera_pairs="auto"`` decide;
          without them ``"auto"`` builds no pair lists (with a warning) and `SchurPCG` is used.
        - `loss`: a robust loss (`HuberLoss(scale)`, `CauchyLoss(scale)`, ...); least squares
          by default. It enters the normal equations through Ceres' corrector.
        - `weights`: optional non-negative per-observation weights: the cost of observation
          ``k`` is ``½·weights[k]·ρ(‖r_k‖²)``.
        - `groups`: further parameter groups, ``{name: ParameterGroup(index, per=...)}``; their
          rows live in ``BAParams.groups[name]`` and are solved with the cameras.
        - `fixed`: parameters held at their initial values, ``{"cameras": ..., "points": ...,
          name: ...}``, each a `Fix`, ``True``, row indices or a boolean mask. Fixed parameters
          are not updated, are removed from the linear system (their Jacobian columns are
          zeroed and their rows replaced by the identity, so their step is exactly zero), and
          remain differentiable inputs of the solution.
        - `terms`: further residual terms over cameras alone, `CameraTerm`s (priors on camera
          centres, relative poses), each with its own residual, loss and weights; their cost is
          added to the reprojections'. A camera used by a term row counts as used.

        **Returns:** a `Problem` whose observations are sorted by point (stable);
        `observation_order[k]` is the position of its observation ``k`` in the input.

        Raises `ValueError`, naming the offending observation, for indices that are not
        integers, negative or out of range, non-finite observations, mismatched lengths, and
        cameras or points that no observation uses.
        """
        return cls._build(residual, camera_index, point_index, observations, num_cameras=num_cameras,
                          num_points=num_points, camera_manifold=camera_manifold, camera_pairs=camera_pairs,
                          camera_dim=camera_dim, group_dims=group_dims, params=params, loss=loss,
                          weights=weights, groups=groups, fixed=fixed, terms=terms)

    @classmethod
    def _build(cls, residual, camera_index, point_index, observations, *, num_cameras, num_points,
               camera_manifold, camera_pairs, camera_dim, group_dims, params, loss, weights, groups, fixed,
               terms, every_camera_observed: bool = True) -> "Problem":
        """`build`; without `every_camera_observed`, for the part of a problem that one process of
        a sharded solve holds (`jaxba.bal.load_sharded`), a camera may have no observation here
        (the whole problem was checked to use it)."""
        if not callable(residual):
            raise TypeError(f"residual must be a function of one observation, got {type(residual).__name__}.")
        camera_index = np.asarray(camera_index)
        point_index = np.asarray(point_index)
        if isinstance(observations, list) and all(
                isinstance(leaf, (int, float)) for leaf in jax.tree_util.tree_leaves(observations)):
            # A nested list of numbers is one array, as numpy reads it, not a pytree of scalars.
            observations = np.asarray(observations, dtype=np.float64)
        observations = jax.tree_util.tree_map(np.asarray, observations)
        obs_leaves = jax.tree_util.tree_leaves(observations)
        if not obs_leaves:
            raise ValueError("observations must hold at least one array.")
        _check_indices(camera_index, point_index, obs_leaves[0])
        n_obs = camera_index.shape[0]
        for leaf in obs_leaves:
            if leaf.shape[:1] != (n_obs,):
                raise ValueError(
                    f"every observations array needs one entry per observation ({n_obs}), got "
                    f"shape {leaf.shape}."
                )
        for name, size in (("num_cameras", num_cameras), ("num_points", num_points)):
            if size is not None and (isinstance(size, bool) or not isinstance(size, (int, np.integer))):
                raise TypeError(f"{name} must be an int, got {type(size).__name__} {size!r}.")
        if num_cameras is None:
            # A camera may be named by a term row only.
            num_cameras = max([int(camera_index.max())] + [int(np.max(t.camera_index)) for t in terms
                                                           if isinstance(t, CameraTerm)]) + 1
        if num_points is None:
            num_points = int(point_index.max()) + 1
        _check_range(camera_index, num_cameras, "camera")
        _check_range(point_index, num_points, "point")
        terms = _checked_terms(terms, num_cameras)
        if every_camera_observed:
            _check_all_used(np.concatenate([camera_index] + [np.asarray(t.camera_index).ravel() for t in terms]),
                            num_cameras, "camera", "observation" + (" or term row" if terms else ""))
        _check_all_used(point_index, num_points, "point")
        for leaf in obs_leaves:
            k = _first_non_finite(leaf) if np.issubdtype(leaf.dtype, np.inexact) else None
            if k is not None:
                raise ValueError(f"observation {k} is not finite: {leaf[k]}.")

        if weights is not None:
            weights = np.asarray(weights)
            if weights.shape != (n_obs,):
                raise ValueError(f"weights must have shape ({n_obs},), got {weights.shape}.")
            k = _first_bad_weight(weights)
            if k is not None:
                raise ValueError(f"weight {k} must be finite and >= 0, got {weights[k]}.")

        group_index, group_manifolds, group_rows = {}, {}, []
        for name, group in sorted((groups or {}).items()):
            index, rows = _group_index(name, group, camera_index, num_cameras)
            group_index[name] = index
            group_manifolds[name] = Euclidean() if group.manifold is None else group.manifold
            group_rows.append((name, rows))
        camera_owned_groups = tuple(name for name in sorted(group_index)
                                    if _owned_by_cameras(camera_index, group_index[name], dict(group_rows)[name]))
        sizes = {"cameras": num_cameras, "points": num_points, **dict(group_rows)}
        fixed = {name: _as_fix(name, spec, sizes) for name, spec in (fixed or {}).items()}

        order = np.argsort(point_index, kind="stable")
        camera_index = camera_index[order].astype(np.int32)
        point_index = point_index[order].astype(np.int32)
        observations = jax.tree_util.tree_map(lambda leaf: leaf[order], observations)
        group_index = {name: device_array(index[order]) for name, index in group_index.items()}

        if camera_manifold is None:
            camera_manifold = getattr(residual, "camera_manifold", Euclidean())
        stored_dims = _stored_dims(residual, params, camera_dim, group_dims, tuple(group_rows))
        _check_residual_shapes(residual, observations, stored_dims)
        for term in terms:
            _check_term_shapes(term, stored_dims)
        auto_pairs = camera_pairs == "auto"
        if auto_pairs:
            if stored_dims is None:
                warnings.warn(
                    "jaxba: Problem.build(camera_pairs='auto') does not know the parameter "
                    "dimensions, so it builds no camera-pair lists and solves will use SchurPCG; "
                    "pass params= (or camera_dim= and group_dims=), or camera_pairs=True/False.",
                    stacklevel=3,
                )
                camera_pairs = False
            else:
                sizing = make_structure(
                    num_cameras=num_cameras, num_points=num_points, num_observations=n_obs,
                    camera_manifold=camera_manifold, group_rows=tuple(group_rows),
                    group_manifolds=group_manifolds, has_camera_pairs=True,
                    camera_dim=stored_dims[0], group_dims=dict(stored_dims[1]),
                )
                # Only for the solver the automatic choice would take for this dtype (PCG in
                # float32), so that no pair list is built that nothing uses.
                float32 = any(leaf.dtype == np.float32 for leaf in obs_leaves) or not jax.config.jax_enable_x64
                chosen = sizing.automatic_linear_solver(np.float32 if float32 else np.float64)
                camera_pairs = chosen.needs_camera_pairs
        pairs = None
        if camera_pairs:
            try:
                pairs = build_camera_pairs(camera_index, point_index, num_cameras, num_points)
            except ValueError:
                if not auto_pairs:
                    raise
        if any(leaf.dtype == np.float64 for leaf in obs_leaves) and not jax.config.jax_enable_x64:
            warnings.warn(
                "jaxba: float64 observations are being converted to float32 because JAX's "
                "x64 mode is off; call jax.config.update('jax_enable_x64', True) first for "
                "float64 bundle adjustment.",
                stacklevel=3,
            )
        problem = cls(
            residual=residual if isinstance(residual, eqx.Module) else FunctionResidual(residual),
            camera_index=device_array(camera_index),
            point_index=device_array(point_index),
            observations=jax.tree_util.tree_map(device_array, observations),
            observation_order=device_array(order, np.int32),
            camera_manifold=camera_manifold,
            camera_pairs=pairs,
            loss=TrivialLoss() if loss is None else loss,
            weights=None if weights is None else device_array(weights[order]),
            group_index=group_index,
            group_manifolds=group_manifolds,
            fixed=fixed,
            num_cameras=int(num_cameras),
            num_points=int(num_points),
            group_rows=tuple(group_rows),
            per_camera_groups=tuple(name for name, group in sorted((groups or {}).items()) if group.per == "camera"),
            camera_owned_groups=camera_owned_groups,
            stored_dims=stored_dims,
            terms=terms,
        )
        return problem

    @classmethod
    def build_without_points(cls, terms, *, num_cameras: int, camera_manifold: AbstractManifold,
                             camera_dim: int, fixed: Optional[dict] = None) -> "Problem":
        """A problem of cameras (poses) and camera-only `terms` alone, with no points and no
        observations: a pose graph (see `jaxba.g2o`). Every camera must be used by a term
        row; `fixed` may name ``"cameras"`` only. Its (empty) camera-pair lists let
        `DenseSchur` solve it; the reduced system is then the whole normal equations."""
        terms = _checked_terms(terms, num_cameras)
        if not terms:
            raise ValueError("a problem without points needs at least one term.")
        _check_all_used(np.concatenate([np.asarray(t.camera_index).ravel() for t in terms]), num_cameras,
                        "camera", "term row")
        if set(fixed or {}) - {"cameras"}:
            raise ValueError(f"a problem without points can fix 'cameras' only, got {sorted(fixed)}.")
        fixed = {name: _as_fix(name, spec, {"cameras": num_cameras}) for name, spec in (fixed or {}).items()}
        stored_dims = (int(camera_dim), ())
        for term in terms:
            _check_term_shapes(term, stored_dims)
        dtype = jax.tree_util.tree_leaves(terms[0].data)[0].dtype
        empty = np.zeros((0,), np.int32)
        return cls(
            residual=FunctionResidual(_no_residual),
            camera_index=device_array(empty), point_index=device_array(empty),
            observations=jnp.zeros((0, 1), dtype), observation_order=device_array(empty),
            camera_manifold=camera_manifold,
            camera_pairs=build_camera_pairs(empty, empty, num_cameras, 0),
            loss=TrivialLoss(), weights=None, group_index={}, group_manifolds={}, fixed=fixed,
            num_cameras=int(num_cameras), num_points=0, group_rows=(), stored_dims=stored_dims,
            terms=terms,
        )

    @property
    def group_names(self) -> tuple:
        return tuple(name for name, _ in self.group_rows)


def _no_residual(camera, point, observation):
    """The residual of the (empty) observations of a problem without points."""
    return jnp.zeros((1,), observation.dtype)


def _stored_dims(residual, params, camera_dim, group_dims, group_rows):
    """``(camera_dim, ((name, dim), ...))`` from an example of the parameters or the given
    dimensions; ``None`` where they are not known."""
    names = [name for name, _ in group_rows]
    if params is not None:
        if camera_dim is not None or group_dims is not None:
            raise ValueError("give the parameter dimensions once: params= or camera_dim=/group_dims=, not both.")
        camera_dim = np.shape(params.cameras)[-1]
        missing = sorted(set(names) - set(params.groups))
        if missing:
            raise ValueError(f"params.groups lacks the parameter groups {missing}.")
        group_dims = {name: np.shape(params.groups[name])[-1] for name in names}
    if camera_dim is None:
        camera_dim = getattr(residual, "camera_dim", None)
    group_dims = {} if group_dims is None and not names else group_dims
    if camera_dim is None or group_dims is None:
        return None
    if sorted(group_dims) != sorted(names):
        raise ValueError(f"group_dims names {sorted(group_dims)}, but the parameter groups are {sorted(names)}.")
    return int(camera_dim), tuple((name, int(group_dims[name])) for name in names)


def _check_residual_shapes(residual, observations, stored_dims):
    """Evaluate the residual abstractly on one observation (`jax.eval_shape`, nothing runs), so
    that wrong widths are refused here, naming the shapes, rather than solved silently (JAX
    clamps out-of-range reads of a too-narrow camera row and broadcasts a too-narrow
    observation) or failing deep inside XLA."""
    expected = getattr(residual, "observation_shape", None)
    if expected is not None and isinstance(observations, np.ndarray) and observations.shape[1:] != tuple(expected):
        raise ValueError(
            f"{type(residual).__name__} expects observations of shape (n, {', '.join(map(str, expected))}), "
            f"got {observations.shape}."
        )
    if stored_dims is None:
        return
    camera_dim, group_dims = stored_dims
    dtype = jax.dtypes.canonicalize_dtype(np.float64)
    one = jax.tree_util.tree_map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype), observations)
    rows = {name: jax.ShapeDtypeStruct((dim,), dtype) for name, dim in group_dims}
    # Each check traces the residual (23 ms of a 41 ms bal.to_problem of 22,000 observations),
    # and a growing problem is built again and again with the same residual and widths.
    try:
        key = (residual, camera_dim, group_dims, dtype, jax.tree_util.tree_structure(one),
               tuple((leaf.shape, leaf.dtype) for leaf in jax.tree_util.tree_leaves(one)))
        hash(key)
    except TypeError:  # a residual holding arrays
        key = None
    if key is not None and key in _RESIDUAL_SHAPES_CHECKED:
        return
    try:
        out = jax.eval_shape(lambda c, p, o, g: residual(c, p, o, **g), jax.ShapeDtypeStruct((camera_dim,), dtype),
                             jax.ShapeDtypeStruct((3,), dtype), one, rows)
    except Exception as e:
        raise ValueError(
            f"the residual fails on one observation with a camera row of width {camera_dim}, a point "
            f"of width 3, an observation of shape {jax.tree_util.tree_map(lambda s: s.shape, one)} and "
            f"group rows {dict(group_dims)}: {type(e).__name__}: {e}"
        ) from e
    if not hasattr(out, "shape") or len(out.shape) != 1:
        raise ValueError(
            f"the residual must return one vector per observation (shape (r,)), got "
            f"{getattr(out, 'shape', type(out).__name__)}."
        )
    if key is not None:
        if len(_RESIDUAL_SHAPES_CHECKED) >= 256:
            _RESIDUAL_SHAPES_CHECKED.clear()
        _RESIDUAL_SHAPES_CHECKED.add(key)


# The residuals and widths `_check_residual_shapes` has passed in this process.
_RESIDUAL_SHAPES_CHECKED: set = set()


def _checked_terms(terms, num_cameras: int) -> tuple:
    """`terms` as a tuple of `CameraTerm`s with distinct names and cameras in range."""
    terms = tuple(terms)
    for term in terms:
        if not isinstance(term, CameraTerm):
            raise TypeError(f"terms must hold jaxba.CameraTerm objects, got {type(term).__name__}.")
        term.check_indices(num_cameras)
    names = [term.name for term in terms]
    if len(set(names)) != len(names):
        raise ValueError(f"terms need distinct names, got {names}.")
    return terms


def _check_term_shapes(term: CameraTerm, stored_dims):
    """The term's residual evaluated abstractly on one row, as `_check_residual_shapes` does."""
    if stored_dims is None:
        return
    dtype = jax.dtypes.canonicalize_dtype(np.float64)
    camera = jax.ShapeDtypeStruct((stored_dims[0],), dtype)
    data = jax.tree_util.tree_map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape[1:], leaf.dtype), term.data)
    try:
        out = jax.eval_shape(lambda *args: term.residual(*args), *([camera] * term.arity), data)
    except Exception as e:
        raise ValueError(
            f"the residual of term {term.name!r} fails on one row with {term.arity} camera row(s) of "
            f"width {stored_dims[0]} and data of shape {jax.tree_util.tree_map(lambda x: x.shape, data)}: "
            f"{type(e).__name__}: {e}"
        ) from e
    if not hasattr(out, "shape") or len(out.shape) != 1:
        raise ValueError(f"the residual of term {term.name!r} must return one vector per row (shape (r,)), "
                         f"got {getattr(out, 'shape', type(out).__name__)}.")


def _owned_by_cameras(camera_index, row_index, rows: int) -> bool:
    """Whether the observations of each camera use one row of a group and each row serves one
    camera: then the distinct (camera, row) pairs are as many as the cameras and as the rows."""
    if camera_index.shape[0] == 0:
        return False
    pairs = np.unique(camera_index.astype(np.int64) * rows + row_index)
    return pairs.size == np.unique(camera_index).size == np.unique(row_index).size


def _group_index(name, group, camera_index, num_cameras):
    """The per-observation row index of a group (validated) and its number of rows."""
    if not isinstance(group, ParameterGroup):
        raise TypeError(f"groups[{name!r}] must be a jaxba.ParameterGroup, got {type(group).__name__}.")
    if name in ("cameras", "points"):
        raise ValueError(f"a parameter group cannot be called {name!r}.")
    index = np.asarray(group.index)
    expected = num_cameras if group.per == "camera" else camera_index.shape[0]
    what = "camera" if group.per == "camera" else "observation"
    if index.shape != (expected,) or not np.issubdtype(index.dtype, np.integer):
        raise ValueError(
            f"groups[{name!r}].index must hold one integer per {what} ({expected}), got "
            f"shape {index.shape} and dtype {index.dtype}."
        )
    if (index < 0).any():
        k = int(np.flatnonzero(index < 0)[0])
        raise ValueError(f"groups[{name!r}].index[{k}] is negative ({int(index[k])}).")
    if group.per == "camera":
        index = index[camera_index]
    rows = int(index.max()) + 1
    _check_all_used(index, rows, f"row of group {name!r}")
    return index.astype(np.int32), rows


def _as_fix(name, spec, sizes) -> Fix:
    """Normalise one entry of ``fixed=`` to a `Fix`, checking row indices against the size."""
    if name not in sizes:
        raise ValueError(
            f"fixed names {name!r}, which is not 'cameras', 'points' or a parameter group "
            f"({', '.join(sorted(sizes))})."
        )
    n = sizes[name]
    if isinstance(spec, Fix):
        rows = spec.rows
        fix = spec
    elif spec is True:
        return Fix()
    else:
        array = np.asarray(spec)
        if array.dtype == bool and array.ndim == 2:
            if array.shape[0] != n:
                raise ValueError(f"fixed[{name!r}] mask has {array.shape[0]} rows, expected {n}.")
            return Fix(mask=device_array(array))
        if array.dtype == bool:
            if array.shape != (n,):
                raise ValueError(f"fixed[{name!r}] row mask must have shape ({n},), got {array.shape}.")
            array = np.flatnonzero(array)
        rows, fix = array, None
    if rows is not None:
        rows = np.asarray(rows)
        if rows.ndim != 1 or not (np.issubdtype(rows.dtype, np.integer) or rows.size == 0):
            raise ValueError(f"fixed[{name!r}] rows must be a list of integer indices, got {rows!r}.")
        bad = (rows < 0) | (rows >= n)
        if bad.any():
            raise ValueError(f"fixed[{name!r}] names row {int(rows[bad][0])}, outside 0..{n - 1}.")
        rows = device_array(rows, np.int32)
    if fix is None:
        return Fix(rows=rows)
    return Fix(rows=rows, coordinates=fix.coordinates, mask=fix.mask)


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


def _first(bad) -> Optional[int]:
    """The first index where the boolean array `bad` holds, or ``None``."""
    return int(np.flatnonzero(bad)[0]) if bad.any() else None


def _first_non_finite(rows) -> Optional[int]:
    """The first row (leading axis) of `rows` with a non-finite entry, or ``None``."""
    rows = np.asarray(rows)
    return _first(~np.isfinite(rows.reshape(rows.shape[0], int(np.prod(rows.shape[1:])))).all(axis=1))


def _first_bad_weight(weights) -> Optional[int]:
    return _first(~np.isfinite(weights) | (weights < 0))


def _check_range(index, size, what):
    k = _first((index < 0) | (index >= size))
    if k is not None:
        raise ValueError(
            f"observation {k} names {what} {int(index[k])}, outside 0..{size - 1}."
        )


def _check_all_used(index, size, what, by="observation"):
    used = np.zeros(size, dtype=bool)
    used[index] = True
    if not used.all():
        missing = np.flatnonzero(~used)
        raise ValueError(
            f"{what} {int(missing[0])} is used by no {by} ({missing.size} {what}s "
            f"unused); an unobserved {what} has no defined solution."
        )


# The most camera-pair blocks for which `build_camera_pairs` leaves the pairs in observation
# order on CPU: 1024 blocks of 9×9 float64 sums are 650 KB, within a core's 1 MiB L2 cache.
POINT_ORDER_MAX_BLOCKS = 1024


def build_camera_pairs(camera_index, point_index, num_cameras, num_points,
                       sorted_by_block: Optional[bool] = None) -> CameraPairs:
    """All pairs ``a < b`` of observations that share a point, and the camera block of each.

    ``camera_index``/``point_index`` must be sorted by point (as `Problem.build` leaves them).
    `sorted_by_block`: the pairs sorted by block, or left in observation order, point by
    point; ``None`` chooses the latter on CPU for at most `POINT_ORDER_MAX_BLOCKS` blocks or
    where the pair products come from per-observation factors (`pair_factors`), the former
    otherwise (`default_pair_order`). A pair's product gathers the rows of its two
    observations, which in observation order lie next to those of the pairs before it, and adds
    into its block's sum, which is then written in no order: cheap while every block's sum
    stays in the L2 cache. Measured on 2 cores, solves of 10 iterations (`bench/pair_order.py`):
    0.85× the time of block order on problem-16 (120 blocks), 0.98-0.99× on problem-21 and -49;
    on the COLMAP models (2,119 and 8,874 blocks) 1.07-1.11× with the products gathered from
    the Jacobian, 0.92-0.96× from the factors they now use. The matrix is the same to the bit
    (each block sums its pairs in the same order). Accelerators keep block order, whose sorted
    scatter-add was not measured against the other there.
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
    unique_blocks, block_index = np.unique(block, return_inverse=True)
    if sorted_by_block is None:
        sorted_by_block = default_pair_order(int(unique_blocks.shape[0]), n_pairs, int(point_index.shape[0]))
    if sorted_by_block:  # they were made in observation order
        order = _pair_permutation(obs_a, obs_b, block_index, True)
        obs_a, obs_b, block_index = obs_a[order], obs_b[order], block_index[order]
    return CameraPairs(
        observation_a=device_array(obs_a, np.int32),
        observation_b=device_array(obs_b, np.int32),
        block_index=device_array(block_index, np.int32),
        block_row=device_array(unique_blocks // num_cameras, np.int32),
        block_col=device_array(unique_blocks % num_cameras, np.int32),
        num_blocks=int(unique_blocks.shape[0]),
        sorted_by_block=bool(sorted_by_block),
    )


def default_pair_order(num_blocks: int, num_pairs: int = 0, num_observations: int = 0) -> bool:
    """`CameraPairs.sorted_by_block` for pair lists of `num_blocks` blocks, `num_pairs` pairs
    of `num_observations` observations (`build_camera_pairs`; `jaxba.pad` applies it to the
    padded counts, so that problems padded alike agree). Where the pair products come from
    per-observation factors (`pair_factors`), observation order is faster on CPU whatever the
    block count: 10 iterations on coke-scene2mesh (8,874 blocks) 0.92-0.94× the time of block
    order, mouse-myhan1023 (2,119) 0.95-0.96× (`bench/pair_order.py`, 2026-12-21)."""
    if jax.default_backend() != "cpu":
        return True
    return num_blocks > POINT_ORDER_MAX_BLOCKS and not pair_factors(num_pairs, num_observations)


# Where points are seen by many cameras (long tracks), a camera-pair product ``W_a V*⁻¹ W_bᵀ``
# is cheaper from factors formed once per observation, ``W_a V*⁻¹`` and ``W_bᵀ``
# (`NormalBlocks.coupling_factors`): it gathers two rows instead of seven (both observations'
# Jacobian blocks, the point's index and its ``V*⁻¹``). Forming the factors costs about what a
# pair costs, per observation, so they pay from a few pairs per observation on. The camera
# pairs alone (2 cores, 2026-12-21, minima of 25, alternating in one process): coke-scene2mesh
# (14 pairs per observation) 21.0 -> 17.2 ms, mouse-myhan1023 (4.1) 8.8 -> 7.4 ms, problem-49
# (2.9) 10.4 against 11.0 ms, problem-16 (2.0, 9×9 blocks) 12 against 28 ms.
FACTOR_MIN_PAIRS_PER_OBSERVATION = 3.5
# The factors hold 6·D floats per observation: 226 MB for 2**19 BAL observations (9-dim
# cameras), 350 MB for COLMAP cameras stacked with their intrinsics (D = 14), beside the
# ~400 MB of temporaries such a solve has (and under `vmap` each problem of a batch holds its
# own); past that the pair gathers hold nothing per observation, and the low-memory solves of
# large problems (from 2**21 observations per device on) could not spare the factors at all.
FACTOR_MAX_OBSERVATIONS = 1 << 19


def pair_factors(num_pairs: int, num_observations: int) -> bool:
    """Whether the camera-pair products of `num_pairs` pairs of `num_observations` observations
    are formed from per-observation factors (see above)."""
    return (0 < num_observations <= FACTOR_MAX_OBSERVATIONS
            and num_pairs >= FACTOR_MIN_PAIRS_PER_OBSERVATION * num_observations)


def order_pairs(pairs: CameraPairs, sorted_by_block: bool) -> CameraPairs:
    """`pairs` sorted by block, or in observation order (by first, then second observation);
    within each block the pairs keep their order either way."""
    if pairs.sorted_by_block == sorted_by_block:
        return pairs
    a, b, block = pairs.observation_a, pairs.observation_b, pairs.block_index
    if not any(isinstance(x, jax.core.Tracer) for x in (a, b, block)):
        a, b, block = np.asarray(a), np.asarray(b), np.asarray(block)
    order = _pair_permutation(a, b, block, sorted_by_block)
    return dataclasses.replace(pairs, observation_a=device_array(a[order]), observation_b=device_array(b[order]),
                               block_index=device_array(block[order]), sorted_by_block=bool(sorted_by_block))


def _pair_permutation(a, b, block, sorted_by_block: bool):
    """The permutation that sorts pairs by block (stably) or by observations, in NumPy for
    host arrays and in jax for traced ones."""
    if isinstance(a, np.ndarray):
        return np.argsort(block, kind="stable") if sorted_by_block else np.lexsort((b, a))
    return jnp.argsort(block, stable=True) if sorted_by_block else jnp.lexsort((b, a))


def gathered(problem: Problem, params: BAParams, k=None):
    """Per observation (of the indices `k`; ``None``: all): its camera row, point row and a dict
    of its group rows."""
    of = (lambda index: index) if k is None else (lambda index: index[k])
    cameras = params.cameras[of(problem.camera_index)]
    points = params.points[of(problem.point_index)]
    rows = {name: params.groups[name][of(problem.group_index[name])] for name in problem.group_names}
    return cameras, points, rows


# `residuals` and `cost` are compiled: called op by op, they compiled each operation of the
# residual apart for every new problem size (2.3 s for problem-49's cost, 0.4 s compiled).
# jaxba's own code calls `_residuals` and `_cost`, inside its traces.
@eqx.filter_jit
def residuals(problem: Problem, params: BAParams) -> Float[Array, "n_obs r"]:
    """The residual of every observation, in the problem's (point-sorted) order."""
    _check_groups(problem, params)
    return _residuals(problem, params)


def _residuals(problem: Problem, params: BAParams, chunk_size: Optional[int] = None,
               skip_padding: bool = False):
    """`residuals`, evaluated `chunk_size` observations at a time if given (which bounds the
    temporaries of the evaluation to one chunk's; see `_blocks.chunked_map`). With
    `skip_padding`, a padded problem's chunks of padding alone are skipped and their rows left
    zero (for sums that weigh them by zero)."""
    evaluate = jax.vmap(lambda c, p, o, g: problem.residual(c, p, o, **g))

    def of(k):
        cameras, points, rows = gathered(problem, params, k)
        observations = (problem.observations if k is None
                        else jax.tree_util.tree_map(lambda o: o[k], problem.observations))
        return evaluate(cameras, points, observations, rows)

    return blocks.map_observations(of, problem.num_observations, chunk_size,
                                   problem.padding_start if skip_padding else None)


def check(problem: Problem, params: BAParams, residuals_too: bool = False) -> None:
    """Check a problem and its parameters on the host, raising `ValueError` that names the
    first offending observation or row: indices in range and sorted by point (as
    `Problem.build` leaves them), finite observations, weights and parameters, and (with
    `residuals_too`) finite residuals at `params`. `solve` runs it on concrete inputs; call it
    yourself on a problem edited with `eqx.tree_at` before solving it under `jax.jit`."""
    camera_index = np.asarray(problem.camera_index)
    point_index = np.asarray(problem.point_index)
    for name, index, size in (("camera_index", camera_index, problem.num_cameras),
                              ("point_index", point_index, problem.num_points)):
        k = _first((index < 0) | (index >= size))
        if k is not None:
            raise ValueError(f"problem.{name}[{k}] is {int(index[k])}, outside 0..{size - 1} "
                             f"(observation {int(problem.observation_order[k])} of the input).")
    for term in problem.terms:
        term.check_indices(problem.num_cameras, where="problem: ")
        term.check_values(params.cameras if residuals_too else None, where="problem: ")
    k = _first(np.diff(point_index) < 0)
    if k is not None:
        k += 1
        raise ValueError(f"problem.point_index is not sorted at {k} ({int(point_index[k - 1])} then "
                         f"{int(point_index[k])}); rebuild the problem with Problem.build, which sorts it.")
    for leaf in jax.tree_util.tree_leaves(problem.observations):
        leaf = np.asarray(leaf)
        k = _first_non_finite(leaf) if np.issubdtype(leaf.dtype, np.inexact) else None
        if k is not None:
            raise ValueError(f"observation {int(problem.observation_order[k])} (of the input) is "
                             f"not finite: {leaf[k]}.")
    if problem.weights is not None:
        weights = np.asarray(problem.weights)
        k = _first_bad_weight(weights)
        if k is not None:
            raise ValueError(f"the weight of observation {int(problem.observation_order[k])} (of the "
                             f"input) must be finite and >= 0, got {weights[k]}.")
    _check_padding(problem)
    named = [("cameras", params.cameras), ("points", params.points)]
    named += [(f"groups[{name!r}]", x) for name, x in sorted(params.groups.items())]
    for name, x in named:
        k = _first_non_finite(np.asarray(x))
        if k is not None:
            raise ValueError(f"params.{name}[{k}] is not finite: {np.asarray(x)[k]}.")
    if residuals_too:
        r = np.asarray(residuals(problem, params))
        r = r.reshape(problem.num_observations, int(np.prod(r.shape[1:])))
        k = _first_non_finite(r)
        if k is not None:
            raise ValueError(
                f"the residual of observation {int(problem.observation_order[k])} (of the input; "
                f"camera {int(camera_index[k])}, point {int(point_index[k])}) is not finite at the "
                f"initial parameters: {r[k]}."
            )


def _check_padding(problem: Problem) -> None:
    """The solver skips what lies past a `padding_start` unseen, so a start must mark padding
    (`jaxba.pad`): observations of weight zero, and pairs of such observations alone."""
    n = problem.num_observations
    if problem.padding_start is not None:
        start = int(problem.padding_start)
        if not 0 <= start <= n:
            raise ValueError(f"problem.padding_start is {start}, outside 0..{n} (the observations).")
        weights = None if problem.weights is None else np.asarray(problem.weights)
        if start < n and (weights is None or np.any(weights[start:] != 0)):
            k = start if weights is None else start + int(np.flatnonzero(weights[start:] != 0)[0])
            raise ValueError(f"observation {k} (in the problem's order) lies past problem.padding_start "
                             f"({start}) but has weight {1.0 if weights is None else weights[k]}; padding has "
                             f"weight zero (jaxba.pad).")
    pairs = problem.camera_pairs
    if pairs is not None and pairs.padding_start is not None:
        start, num_pairs = int(pairs.padding_start), pairs.observation_a.shape[0]
        if not 0 <= start <= num_pairs:
            raise ValueError(f"problem.camera_pairs.padding_start is {start}, outside 0..{num_pairs}.")
        first_padded = n if problem.padding_start is None else int(problem.padding_start)
        observation_a = np.asarray(pairs.observation_a)
        past = np.flatnonzero(observation_a[start:] < first_padded)
        if past.size:
            k = start + int(past[0])
            raise ValueError(f"camera pair {k} lies past problem.camera_pairs.padding_start ({start}) but "
                             f"joins observation {int(observation_a[k])}, which is not padding.")


def _check_groups(problem: Problem, params: BAParams):
    have, want = set(params.groups), set(problem.group_names)
    if have != want:
        raise ValueError(
            f"params.groups has {sorted(have)} but the problem's parameter groups are "
            f"{sorted(want)}."
        )
    for name, rows in problem.group_rows:
        shape = params.groups[name].shape
        if len(shape) != 2 or shape[0] != rows:
            raise ValueError(f"params.groups[{name!r}] must have shape ({rows}, d), got {shape}.")


def across_shards(x, axis_name: Optional[str]):
    """`x`, a sum over this shard's observations or points, summed over every shard of a
    sharded solve (itself where the problem is not sharded)."""
    return x if axis_name is None else jax.lax.psum(x, axis_name)


def max_across_shards(x, axis_name: Optional[str]):
    """`x`, a maximum over this shard's observations or points, the maximum over every shard."""
    return x if axis_name is None else jax.lax.pmax(x, axis_name)


def is_plain_least_squares(problem: Problem) -> bool:
    return isinstance(problem.loss, TrivialLoss) and problem.weights is None


@eqx.filter_jit
def cost(problem: Problem, params: BAParams) -> Float[Array, ""]:
    """``½·Σ w·ρ(‖r‖²)``; for plain least squares ``0.5·Σ‖r‖²``, the convention Ceres reports.
    The costs of the problem's further `terms` are added."""
    _check_groups(problem, params)
    return _cost(problem, params)


def _cost(problem: Problem, params: BAParams, chunk_size: Optional[int] = None) -> Float[Array, ""]:
    """`cost`, its residuals evaluated `chunk_size` observations at a time if given."""
    r = _residuals(problem, params, chunk_size, skip_padding=True)
    r = r.reshape(r.shape[0], int(np.prod(r.shape[1:])))  # not -1: a problem may have no observations
    if is_plain_least_squares(problem):
        total = 0.5 * jnp.sum(r * r)
    else:
        rho, _, _ = problem.loss(jnp.sum(r * r, axis=-1))
        w = 1.0 if problem.weights is None else problem.weights
        total = 0.5 * jnp.sum(w * rho)
    total = across_shards(total, problem.axis_name)
    # The cameras' terms are whole on every shard: added once, after the sum.
    for term in problem.terms:
        total = total + term.cost(params.cameras)
    return total


def _retract_rows(manifold, rows, delta, fixed_rows):
    new = jax.vmap(manifold.retract)(rows, delta)
    if fixed_rows is None:
        return new
    # A wholly fixed row keeps its exact value (a zero step on a manifold may round).
    whole = jnp.all(fixed_rows > 0, axis=1)
    return jnp.where(whole[:, None], rows, new)


def retract(problem: Problem, structure: Structure, params: BAParams, delta: Tangent,
            masks: Optional[FixedMasks] = None) -> BAParams:
    """`params` moved by the tangent step `delta`, each reduced block on its manifold; fixed
    rows are kept exactly."""
    masks = no_fixed(structure) if masks is None else masks
    moved = tuple(
        _retract_rows(manifold, rows, step, fixed)
        for manifold, rows, step, fixed in zip(block_manifolds(problem, structure),
                                               block_values(params, structure), delta.reduced,
                                               masks.reduced)
    )
    points = params.points + delta.points
    if masks.points is not None:
        points = jnp.where(masks.points > 0, params.points, points)
    groups = {b.name: rows for b, rows in zip(structure.group_blocks, moved[1:])}
    return BAParams(cameras=moved[0], points=points, groups=groups)
