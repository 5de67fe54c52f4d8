"""Pose graphs: relative-pose (between) residuals on SE(3) and SE(2), and problems of poses
alone, solved by the same engine as bundle adjustment.

A pose graph is a problem with no points: its poses are the "cameras" (one row each, on the
`SE3Prefix` or `SE2` manifold), and its edges are one `CameraTerm` of between residuals. With
nothing to eliminate, the reduced camera system is the whole normal equations.

The residual follows GTSAM's `BetweenFactor` (so that costs compare): for an edge ``i → j``
measuring ``Z ≈ T_i⁻¹·T_j``, ``r = Log(Z⁻¹·T_i⁻¹·T_j)``, whitened by the square root of the
edge's information matrix ``Ω`` (``r_w = Lᵀr`` with ``Ω = L·Lᵀ``), so the cost is
``½·Σ rᵀΩr``. jaxba's SE(3) tangent order is (translation, rotation), g2o's order of ``Ω``, so
the file's matrices are used as they are; GTSAM swaps both the residual and ``Ω`` into
(rotation, translation), which gives the same number.
"""


import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._host import device_array
from ._geometry import se2_compose, se2_inverse, se2_log, se3_compose, se3_inverse, se3_log
from ._manifold import SE2, SE3Prefix
from ._terms import CameraTerm


class BetweenSE3(eqx.Module):
    """``Lᵀ·Log(Z⁻¹·T_i⁻¹·T_j)`` for poses stored as ``(qw, qx, qy, qz, tx, ty, tz)``: the data
    of a row is ``{"measurement": Z (7,), "sqrt_information": Lᵀ (6, 6)}``, in jaxba's (and
    g2o's) tangent order (translation, rotation)."""

    def __call__(self, T_i, T_j, data):
        relative = se3_compose(se3_inverse(T_i[:7]), T_j[:7])
        error = se3_log(se3_compose(se3_inverse(data["measurement"]), relative))
        return data["sqrt_information"] @ error


class BetweenSE2(eqx.Module):
    """``Lᵀ·Log(Z⁻¹·T_i⁻¹·T_j)`` for planar poses ``(x, y, θ)`` (GTSAM's ``Pose2`` between
    factor, the angle of the error wrapped into ``(-π, π]``): the data of a row is
    ``{"measurement": Z (3,), "sqrt_information": Lᵀ (3, 3)}``, in the order (x, y, θ)."""

    def __call__(self, T_i, T_j, data):
        relative = se2_compose(se2_inverse(T_i), T_j)
        error = se2_log(se2_compose(se2_inverse(data["measurement"]), relative))
        return data["sqrt_information"] @ error


# LevenbergMarquardt starts with Ceres' trust region of 1e4, the damping 1e-4·diag(JᵀJ) that suits
# bundle adjustment. A pose graph's JᵀJ spans many orders of magnitude (along a long chain its
# smallest eigenvalue, the chain bending as a whole, is tiny beside the diagonal), so that damping
# holds back exactly the large, smooth corrections; its steps still predict the decrease almost
# exactly (ρ ≈ 1), so the radius then only triples per iteration. Starting near Gauss-Newton, as
# GTSAM's λ = 1e-5·I does for these information matrices, measured on the shared g2o files: intel
# 12 → 5 iterations, manhattan 43 → 6, MIT 228 → 37, ais2klinik 69 → 25; same final costs.
POSE_GRAPH_INITIAL_RADIUS = 1e10


def pose_graph_solver(**options):
    """`LevenbergMarquardt` for pose graphs: `initial_radius` ``1e10`` (near Gauss-Newton; see
    `POSE_GRAPH_INITIAL_RADIUS`) unless given; every other option as `LevenbergMarquardt`'s."""
    from ._solve import LevenbergMarquardt

    options.setdefault("initial_radius", POSE_GRAPH_INITIAL_RADIUS)
    return LevenbergMarquardt(**options)


def sqrt_information(information: np.ndarray, where) -> np.ndarray:
    """``Lᵀ`` with ``Ω = L·Lᵀ`` for each ``(n, d, d)`` information matrix; `ValueError` naming
    the first that is not symmetric positive definite (`where(k)` says which it is)."""
    information = np.asarray(information, dtype=np.float64)
    out = np.empty_like(information)
    for k, omega in enumerate(information):
        if not np.allclose(omega, omega.T, rtol=1e-12, atol=0):
            raise ValueError(f"{where(k)}: the information matrix is not symmetric.")
        try:
            out[k] = np.linalg.cholesky(omega).T
        except np.linalg.LinAlgError:
            smallest = float(np.linalg.eigvalsh(omega).min())
            raise ValueError(f"{where(k)}: the information matrix is not positive definite (smallest "
                             f"eigenvalue {smallest:.3g}).") from None
    return out


def pose_graph_problem(poses, edges, measurements, information, *, fixed=(0,), dtype=None,
                       where=None):
    """``(problem, params)`` of a pose graph: `poses` ``(n, 7)`` SE(3) ``(qw, qx, qy, qz, t)`` or
    ``(n, 3)`` SE(2) ``(x, y, θ)``; `edges` ``(m, 2)`` vertex indices ``i → j``;
    `measurements` ``(m, 7)`` or ``(m, 3)``, each ``≈ T_i⁻¹·T_j``; `information` ``(m, d, d)`` in
    the tangent order of `BetweenSE3`/`BetweenSE2`. `fixed`: the poses held at their values
    (the first one by default, as GTSAM's prior and g2o's FIX do)."""
    from ._problem import BAParams, Problem, float_dtype

    poses = np.asarray(poses, dtype=np.float64)
    edges = np.asarray(edges)
    measurements = np.asarray(measurements, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] not in (3, 7):
        raise ValueError(f"poses must be (n, 7) SE(3) or (n, 3) SE(2) rows, got shape {poses.shape}.")
    planar = poses.shape[1] == 3
    d = 3 if planar else 6
    if measurements.shape != (edges.shape[0], poses.shape[1]):
        raise ValueError(f"measurements must have shape ({edges.shape[0]}, {poses.shape[1]}), got {measurements.shape}.")
    if np.shape(information) != (edges.shape[0], d, d):
        raise ValueError(f"information must have shape ({edges.shape[0]}, {d}, {d}), got {np.shape(information)}.")
    dtype = float_dtype(dtype, "jaxba.pose_graph_problem")
    where = (lambda k: f"edge {k}") if where is None else where
    data = {"measurement": measurements.astype(dtype),
            "sqrt_information": sqrt_information(information, where).astype(dtype)}
    term = CameraTerm.build(BetweenSE2() if planar else BetweenSE3(), edges, data, name="between")
    problem = Problem.build_without_points(
        [term], num_cameras=poses.shape[0], camera_manifold=SE2() if planar else SE3Prefix(),
        camera_dim=poses.shape[1], fixed=None if fixed is None or len(fixed) == 0 else {"cameras": list(fixed)})
    params = BAParams(device_array(poses, dtype), jnp.zeros((0, 3), dtype))
    return problem, params
