"""jaxba: differentiable, jit-compiled bundle adjustment in JAX."""

from . import bal as bal
from . import colmap as colmap
from . import g2o as g2o
from . import ply as ply
from . import synthetic as synthetic
from ._blas import limit_blas_threads as limit_blas_threads
from ._batch import (
    GrowingCapacity as GrowingCapacity,
    capacity_of as capacity_of,
    pad as pad,
    size_class as size_class,
    stack as stack,
    unpad as unpad,
)
from ._camera import (
    PinholeIntrinsicsReprojection as PinholeIntrinsicsReprojection,
    PinholeReprojection as PinholeReprojection,
    SnavelyReprojection as SnavelyReprojection,
    SnavelySE3Reprojection as SnavelySE3Reprojection,
    snavely_distort_project as snavely_distort_project,
    snavely_project as snavely_project,
)
from ._geometry import (
    angle_axis_rotate as angle_axis_rotate,
    angle_axis_to_matrix as angle_axis_to_matrix,
    se2_compose as se2_compose,
    se2_exp as se2_exp,
    se2_inverse as se2_inverse,
    se2_log as se2_log,
    se2_retract as se2_retract,
    se3_act as se3_act,
    se3_compose as se3_compose,
    se3_exp as se3_exp,
    se3_inverse as se3_inverse,
    se3_log as se3_log,
    se3_retract as se3_retract,
    so3_act as so3_act,
    so3_compose as so3_compose,
    so3_exp as so3_exp,
    so3_inverse as so3_inverse,
    so3_log as so3_log,
    so3_retract as so3_retract,
)
from ._implicit import ImplicitAdjoint as ImplicitAdjoint, UnrolledAdjoint as UnrolledAdjoint
from ._layer import BundleAdjustment as BundleAdjustment
from ._jacobian import (
    BlockJacobian as BlockJacobian,
    Linearization as Linearization,
    NormalBlocks as NormalBlocks,
    jacobian_bcoo as jacobian_bcoo,
    linearize as linearize,
    normal_matrix_bcoo as normal_matrix_bcoo,
    normal_matrix_bcsr as normal_matrix_bcsr,
)
from ._loss import (
    AbstractLoss as AbstractLoss,
    ArctanLoss as ArctanLoss,
    CauchyLoss as CauchyLoss,
    HuberLoss as HuberLoss,
    SoftL1Loss as SoftL1Loss,
    TrivialLoss as TrivialLoss,
    TukeyLoss as TukeyLoss,
)
from ._manifold import (
    SE2 as SE2,
    AbstractManifold as AbstractManifold,
    Euclidean as Euclidean,
    SE3Prefix as SE3Prefix,
)
from ._chordal import chordal_poses as chordal_poses
from ._covariance import (
    Covariance as Covariance,
    SelectedCovariance as SelectedCovariance,
    covariance as covariance,
    selected_covariance as selected_covariance,
)
from ._pose_graph import BetweenSE2 as BetweenSE2, BetweenSE3 as BetweenSE3, pose_graph_problem as pose_graph_problem, pose_graph_solver as pose_graph_solver, POSE_GRAPH_INITIAL_RADIUS as POSE_GRAPH_INITIAL_RADIUS
from ._problem import (
    BAParams as BAParams,
    Fix as Fix,
    ParameterGroup as ParameterGroup,
    Problem as Problem,
    check as check,
    cost as cost,
    residuals as residuals,
)
from ._linear_solvers import (
    AbstractReducedSolver as AbstractReducedSolver,
    DenseSchur as DenseSchur,
    SparseSchur as SparseSchur,
    SchurPCG as SchurPCG,
)
from ._structure import (
    ReducedBlock as ReducedBlock,
    Structure as Structure,
    Tangent as Tangent,
    structure_of as structure_of,
)
from ._terms import (
    CameraCentrePrior as CameraCentrePrior,
    CameraTerm as CameraTerm,
    camera_centre as camera_centre,
)
from ._report import (
    ProgressPrinter as ProgressPrinter,
    full_report as full_report,
    print_history as print_history,
)
from ._shard import ShardedProblem as ShardedProblem, shard as shard
from ._solve import (
    IterationInfo as IterationInfo,
    LevenbergMarquardt as LevenbergMarquardt,
    Solution as Solution,
    Monitor as Monitor,
    RESULTS as RESULTS,
    Stats as Stats,
    compiler_options as compiler_options,
    solve as solve,
)
from ._device_batch import solve_batch as solve_batch
from . import _executables


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("jaxba")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "0+unknown"


__version__ = _version()

# The modules whose constants (chunk sizes, thresholds) the solve reads while tracing, and so
# the keys of compiled solvers include: those that `import jaxba` loads, the same in every process.
_executables.record_engine_modules()
