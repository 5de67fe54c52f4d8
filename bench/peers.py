"""jaxba and peer solvers side by side on one BAL problem.

    python bench/peers.py PROBLEM [--max-iterations 50] [--peers jaxba,ceres-cpp,pycolmap,scipy,gtsam]
                          [--json out.json] [--threads 2] [--eta 0.1] [--repeats 1]
                          [--blas-threads 1] [--timeout 900]

PROBLEM is a path, or a name found in ../shared/data/bal/ or data/ (``problem-21-11315-pre``,
``bal-ladybug-problem-49-7776-pre-shrink-1800``, ...). Every solver starts from the file's values,
with the same iteration limit and tolerances (function 1e-6, gradient 1e-10, parameter 1e-8 by
default), one at a time, each in its own process:

- ``jaxba``: `jaxba.solve` with `LevenbergMarquardt` (linear solver chosen as `bench/bal.py`
  does: DenseSchur when the problem has camera-pair lists and is small, else SchurPCG), and
  ``jaxba-pcg`` (SchurPCG, eta) where the first row was not already PCG. Compiled first; the
  second run is timed.
- ``ceres-cpp``: bench/peers/build/ceres_bal (``bash bench/peers/build.sh``), Ceres' BAL example
  setup against the system Ceres: ITERATIVE_SCHUR + SCHUR_JACOBI and SPARSE_SCHUR.
- ``pycolmap``: Ceres as embedded in pycolmap (RADIAL camera, principal point fixed at 0),
  ITERATIVE_SCHUR + SCHUR_JACOBI and SPARSE_SCHUR.
- ``scipy``: `scipy.optimize.least_squares` (trf, lsmr, x_scale='jac', finite differences with
  jac_sparsity), numpy residual.
- ``gtsam``: GTSAM's LevenbergMarquardtOptimizer with `LevenbergMarquardtParams.CeresDefaults()`
  (diagonal damping), GeneralSFMFactorCal3Bundler.

A peer that is not installed (or not built) is skipped with a note. The final cost of every row
is recomputed with `jaxba.cost` on the parameters the solver returned (the true BAL cost, so
solvers that drop observations behind the camera are compared fairly); each solver's own costs
are shown too. Peak memory is the peak resident set size (VmHWM of /proc/PID/status, read by
the solver's process itself just before it exits) of the whole process: interpreter, imports,
reading, setup, compilation (jaxba) and solve. Every solver process runs with BLAS limited to
--blas-threads threads (OPENBLAS/OMP/MKL_NUM_THREADS; default 1).
"""

import argparse
import bz2
import dataclasses
import gzip
import importlib.metadata
import importlib.util
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "bal"
CERES_BIN = ROOT / "bench" / "peers" / "build" / "ceres_bal"
GROUPS = {
    "jaxba": ["jaxba", "jaxba-pcg"],
    "ceres-cpp": ["ceres-cpp-iterative", "ceres-cpp-sparse"],
    "pycolmap": ["pycolmap-iterative", "pycolmap-sparse"],
    "scipy": ["scipy-trf"],
    "gtsam": ["gtsam-lm-diag"],
}
ROW_GROUP = {row: group for group, rows in GROUPS.items() for row in rows}
# BAL camera frame (looks down -z, image y up) -> COLMAP/GTSAM camera frame (looks down +z,
# image y down): a 180° turn about the camera's x axis.
FLIP = np.diag([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------------------------
# numpy-only helpers (the peers' processes import no jax, so their memory is their own)


def angle_axis_to_matrix(aa):
    """Rotation matrices (n, 3, 3) of angle-axis vectors (n, 3) (Rodrigues)."""
    aa = np.asarray(aa, np.float64)
    theta = np.linalg.norm(aa, axis=1)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    k = aa / safe[:, None]
    K = np.zeros((len(aa), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    # First order for tiny angles: I + [aa]x.
    Ks = np.zeros_like(K)
    Ks[:, 0, 1], Ks[:, 0, 2], Ks[:, 1, 2] = -aa[:, 2], aa[:, 1], -aa[:, 0]
    Ks[:, 1, 0], Ks[:, 2, 0], Ks[:, 2, 1] = aa[:, 2], -aa[:, 1], aa[:, 0]
    R[small] = np.eye(3) + Ks[small]
    return R


def matrix_to_angle_axis(R):
    """Angle-axis vectors (n, 3) of rotation matrices (n, 3, 3), through unit quaternions
    (Shepperd's method, stable for every angle up to pi)."""
    R = np.asarray(R, np.float64)
    q = np.empty((len(R), 4))  # w, x, y, z
    for n, m in enumerate(R):
        tr = np.trace(m)
        i = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            q[n] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q[n] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif i == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q[n] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q[n] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quaternion_to_angle_axis(q)


def quaternion_to_angle_axis(q):
    """Angle-axis vectors of unit quaternions (n, 4) ordered (w, x, y, z)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, :1] < 0, -q, q)
    v = q[:, 1:]
    sin_half = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(sin_half, q[:, 0])
    factor = np.where(sin_half > 1e-12, angle / np.where(sin_half > 1e-12, sin_half, 1.0), 2.0)
    return v * factor[:, None]


def camera_frame_points(cameras, points, camera_index, point_index):
    """``P = R(aa)·X + t`` for every observation, in BAL's camera frame."""
    R = angle_axis_to_matrix(cameras[:, :3])
    return np.einsum("nij,nj->ni", R[camera_index], points[point_index]) + cameras[camera_index, 3:6]


def bal_residuals(cameras, points, camera_index, point_index, observations):
    P = camera_frame_points(cameras, points, camera_index, point_index)
    p = -P[:, :2] / P[:, 2:3]
    r2 = np.sum(p * p, axis=1)
    c = cameras[camera_index]
    scale = c[:, 6] * (1.0 + r2 * (c[:, 7] + c[:, 8] * r2))
    return scale[:, None] * p - observations


def behind(cameras, points, camera_index, point_index):
    """Observations whose point is behind its camera (BAL cameras look down -z)."""
    return int(np.sum(camera_frame_points(cameras, points, camera_index, point_index)[:, 2] >= 0))


def peak_rss_mib(pid="self"):
    """The process's resident-set high-water mark (VmHWM) in MiB, or None."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def loaded_library(name):
    try:
        return any(name in line for line in Path("/proc/self/maps").read_text().splitlines())
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# Workers: each runs in its own process, reads the problem from an .npz, writes the refined
# parameters and a metadata dict to another .npz.


def worker_jaxba(data, cfg, variant):
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    import jaxba
    from jaxba import bal
    from _timing import compiled_solve

    bal_data = bal.BALData(data["camera_index"], data["point_index"], data["observations"],
                           data["cameras"], data["points"])
    if variant == "jaxba-pcg":
        problem, params = bal.to_problem(bal_data, camera_pairs=False)
        linear_solver = jaxba.SchurPCG(eta=cfg["eta"])
    else:
        # LevenbergMarquardt's own choice (as bench/bal.py runs it), made explicit so that PCG
        # gets --eta: DenseSchur for small reduced systems with camera-pair lists, else SchurPCG.
        problem, params = bal.to_problem(bal_data, camera_pairs="auto")
        linear_solver = problem.structure.linear_solver
        if isinstance(linear_solver, jaxba.SchurPCG):
            linear_solver = jaxba.SchurPCG(eta=cfg["eta"])
    solver = jaxba.LevenbergMarquardt(
        linear_solver=linear_solver, max_iterations=cfg["max_iterations"],
        function_tolerance=cfg["function_tolerance"], gradient_tolerance=cfg["gradient_tolerance"],
        parameter_tolerance=cfg["parameter_tolerance"])
    t0 = time.perf_counter()
    compiled = compiled_solve(problem, params, solver)
    compile_s = time.perf_counter() - t0
    extras = cfg.get("extras", True)  # the cached compile and the traced run
    cached_compile_s = None
    if extras:
        # A fresh persistent compilation cache, filled by one more compile; after
        # jax.clear_caches() the next compile loads it, as a later `jaxba solve
        # --compilation-cache DIR` run would.
        cache_dir = tempfile.mkdtemp(prefix="jaxba-xla-cache-")
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        for _ in range(2):
            jax.clear_caches()
            t0 = time.perf_counter()
            compiled_solve(problem, params, solver)
            cached_compile_s = time.perf_counter() - t0
        jax.config.update("jax_compilation_cache_dir", None)
        shutil.rmtree(cache_dir, ignore_errors=True)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(problem, params))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(cfg["repeats"]):  # warm: the runs after the first are timed
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(problem, params))
        times.append(time.perf_counter() - t0)
    solve_s = min(times)
    trace, trace_total_s = traced_run(jax, jaxba, problem, params, solver) if extras else (None, None)
    n = int(sol.iterations)
    name = type(linear_solver).__name__
    if isinstance(linear_solver, jaxba.SchurPCG):
        eta = linear_solver.forcing_tolerance(params.points.dtype)
        name += f"(eta={eta}, max {linear_solver.max_iterations} CG it)"
    meta = dict(
        version=f"jaxba {jaxba.__version__}, jax {jax.__version__}",
        linear_solver=name, threads=f"XLA CPU, {os.cpu_count()} cores",
        initial_cost=float(sol.initial_cost), final_cost=float(sol.final_cost), iterations=n, solve_times_s=times,
        linear_iterations=int(sol.stats.linear_iterations),
        termination=sol.result_name, solve_s=solve_s, compile_s=compile_s, first_run_s=first_s,
        cached_compile_s=cached_compile_s,
        trace=trace, trace_total_s=trace_total_s,
        settings=(f"LM, {name}, angle-axis + addition, float64, XLA CPU ({os.cpu_count()} cores); "
                  f"compiled, run once, then timed" + (f" (min of {cfg['repeats']})" if cfg["repeats"] > 1 else "")),
    )
    return np.asarray(sol.params.cameras), np.asarray(sol.params.points), meta


def traced_run(jax, jaxba, problem, params, solver):
    """Cost against time: one more warm solve whose callback notes the host clock after every
    iteration (the same solver with a callback, compiled apart). Returns the trace
    ``[[seconds, cost, accepted], ...]`` (entry 0: the start) and that run's total seconds; the
    callbacks make it slower than the timed runs (the difference is printed)."""
    from _timing import compiled_solve

    trace = []

    def note(info):
        trace.append([time.perf_counter(), float(info.cost), bool(info.accepted)])

    traced = compiled_solve(problem, params, dataclasses.replace(solver, callback=note))
    jax.block_until_ready(traced(problem, params))
    trace.clear()
    t0 = time.perf_counter()
    sol = jax.block_until_ready(traced(problem, params))
    total = time.perf_counter() - t0
    return [[0.0, float(sol.initial_cost), True]] + [[t - t0, c, a] for t, c, a in trace], total


def worker_scipy(data, cfg, variant):
    import scipy
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix

    cam_idx, pt_idx, obs = data["camera_index"], data["point_index"], data["observations"]
    n_cam, n_pt, n_obs = len(data["cameras"]), len(data["points"]), len(obs)

    def fun(x):
        cams = x[: 9 * n_cam].reshape(n_cam, 9)
        pts = x[9 * n_cam:].reshape(n_pt, 3)
        return bal_residuals(cams, pts, cam_idx, pt_idx, obs).ravel()

    rows = np.repeat(np.arange(2 * n_obs), 12)
    cols = np.concatenate([9 * cam_idx[:, None] + np.arange(9), 9 * n_cam + 3 * pt_idx[:, None] + np.arange(3)], 1)
    cols = np.repeat(cols, 2, axis=0).ravel()
    sparsity = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(2 * n_obs, 9 * n_cam + 3 * n_pt)).tocsr()
    x0 = np.concatenate([data["cameras"].ravel(), data["points"].ravel()])
    t0 = time.perf_counter()
    res = least_squares(fun, x0, jac_sparsity=sparsity, x_scale="jac", method="trf", tr_solver="lsmr",
                        ftol=cfg["function_tolerance"], xtol=cfg["parameter_tolerance"],
                        gtol=cfg["gradient_tolerance"], max_nfev=cfg["max_iterations"])
    solve_s = time.perf_counter() - t0
    meta = dict(
        version=f"scipy {scipy.__version__}", threads="1",
        initial_cost=float(0.5 * np.sum(fun(x0) ** 2)), final_cost=float(res.cost), iterations=int(res.nfev),
        jacobian_evaluations=int(res.njev), termination=f"status {res.status}: {res.message}", solve_s=solve_s,
        settings=(f"least_squares trf, tr_solver=lsmr, x_scale='jac', 2-point finite differences with "
                  f"jac_sparsity, numpy residual, max_nfev={cfg['max_iterations']}, "
                  f"ftol={cfg['function_tolerance']:g} xtol={cfg['parameter_tolerance']:g} "
                  f"gtol={cfg['gradient_tolerance']:g} (scaled-gradient test), 1 thread"),
    )
    cams = res.x[: 9 * n_cam].reshape(n_cam, 9)
    pts = res.x[9 * n_cam:].reshape(n_pt, 3)
    return cams, pts, meta


def worker_pycolmap(data, cfg, variant):
    import pycolmap
    from pycolmap._core import pyceres

    cam_idx, pt_idx, obs = data["camera_index"], data["point_index"], data["observations"]
    cameras, points = data["cameras"], data["points"]
    n_cam, n_pt = len(cameras), len(points)
    size = int(2 * np.ceil(np.abs(obs).max()) + 2)
    R = FLIP @ angle_axis_to_matrix(cameras[:, :3])
    t = cameras[:, 3:6] @ FLIP.T
    rec = pycolmap.Reconstruction()
    # Index of each observation within its image (the image's keypoint list).
    local = np.empty(len(obs), np.int64)
    for i in range(n_cam):
        mine = np.flatnonzero(cam_idx == i)
        local[mine] = np.arange(mine.size)
        f, k1, k2 = cameras[i, 6:9]
        cam = pycolmap.Camera(model="RADIAL", width=size, height=size, params=[f, 0.0, 0.0, k1, k2],
                              camera_id=i + 1)
        rec.add_camera_with_trivial_rig(cam)
        # COLMAP's image y points down: negate BAL's v.
        keypoints = np.stack([obs[mine, 0], -obs[mine, 1]], axis=1)
        image = pycolmap.Image(name=f"{i}", keypoints=keypoints, camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R[i]), t[i]))
    order = np.argsort(pt_idx, kind="stable")
    starts = np.searchsorted(pt_idx[order], np.arange(n_pt + 1))
    point_ids = np.empty(n_pt, np.int64)
    for j in range(n_pt):
        ks = order[starts[j]:starts[j + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(cam_idx[k]) + 1, int(local[k])) for k in ks])
        point_ids[j] = rec.add_point3D(points[j], track)

    config = pycolmap.BundleAdjustmentConfig()
    for i in range(n_cam):
        config.add_image(i + 1)  # no gauge fixed, every camera and point refined
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = True
    options.refine_extra_params = True
    options.refine_principal_point = False
    options.refine_rig_from_world = True
    options.refine_points3D = True
    options.ceres.auto_select_solver_type = False
    options.ceres.min_num_residuals_for_cpu_multi_threading = 0
    so = options.ceres.solver_options
    if variant == "pycolmap-iterative":
        so.linear_solver_type = pyceres.LinearSolverType.ITERATIVE_SCHUR
        so.preconditioner_type = pyceres.PreconditionerType.SCHUR_JACOBI
    else:
        so.linear_solver_type = pyceres.LinearSolverType.SPARSE_SCHUR
    so.trust_region_strategy_type = pyceres.TrustRegionStrategyType.LEVENBERG_MARQUARDT
    so.max_num_iterations = cfg["max_iterations"]
    so.function_tolerance = cfg["function_tolerance"]
    so.gradient_tolerance = cfg["gradient_tolerance"]
    so.parameter_tolerance = cfg["parameter_tolerance"]
    so.num_threads = cfg["threads"]
    so.eta = cfg["eta"]
    # Ceres' own defaults where COLMAP changes them (so both Ceres rows run the same solver).
    so.max_linear_solver_iterations = 500
    so.max_num_consecutive_invalid_steps = 5
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
    t0 = time.perf_counter()
    summary = adjuster.solve()
    wall_s = time.perf_counter() - t0
    cs = summary.ceres_summary
    refined = np.empty_like(cameras)
    for i in range(n_cam):
        image = rec.image(i + 1)
        pose = image.cam_from_world()
        Rc = np.asarray(pose.rotation.matrix())
        refined[i, :3] = matrix_to_angle_axis((FLIP @ Rc)[None])[0]
        refined[i, 3:6] = FLIP @ np.asarray(pose.translation)
        f, cx, cy, k1, k2 = np.asarray(rec.camera(i + 1).params)
        refined[i, 6:9] = f, k1, k2
    refined_points = np.stack([np.asarray(rec.point3D(int(pid)).xyz) for pid in point_ids])
    solver = str(cs.linear_solver_type_used).split(".")[-1]
    if "ITERATIVE" in solver:
        solver += f"+{str(cs.preconditioner_type_used).split('.')[-1]}, eta={cfg['eta']}"
    else:
        solver += f" ({str(cs.sparse_linear_algebra_library_type).split('.')[-1]})"
    ceres = getattr(pycolmap, "__ceres_version__", "?")
    meta = dict(
        version=f"pycolmap {pycolmap.__version__}, Ceres {ceres}", threads=str(cs.num_threads_used),
        initial_cost=float(cs.initial_cost), final_cost=float(cs.final_cost),
        iterations=int(cs.num_successful_steps + cs.num_unsuccessful_steps),
        termination=f"{str(cs.termination_type).split('.')[-1]}: {cs.message}",
        solve_s=float(cs.total_time_in_seconds), wall_s=wall_s,
        settings=(f"Ceres {ceres} in pycolmap {pycolmap.__version__}: LM, {solver}, {cs.num_threads_used} "
                  f"threads, RADIAL camera (principal point fixed at 0), quaternion pose, no gauge fixed"),
    )
    return refined, refined_points, meta


def worker_gtsam(data, cfg, variant):
    import gtsam

    cam_idx, pt_idx, obs = data["camera_index"], data["point_index"], data["observations"]
    cameras, points = data["cameras"], data["points"]
    n_cam, n_pt = len(cameras), len(points)
    R = FLIP @ angle_axis_to_matrix(cameras[:, :3])  # camera-from-world, GTSAM camera frame
    t = cameras[:, 3:6] @ FLIP.T
    C = gtsam.symbol_shorthand.C
    P = gtsam.symbol_shorthand.P
    values = gtsam.Values()
    for i in range(n_cam):
        pose = gtsam.Pose3(gtsam.Rot3(R[i].T), -R[i].T @ t[i])  # world-from-camera
        cal = gtsam.Cal3Bundler(cameras[i, 6], cameras[i, 7], cameras[i, 8], 0.0, 0.0)
        values.insert(C(i), gtsam.PinholeCameraCal3Bundler(pose, cal))
    for j in range(n_pt):
        values.insert(P(j), gtsam.Point3(points[j]))
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Unit.Create(2)
    for k in range(len(obs)):
        graph.add(gtsam.GeneralSFMFactorCal3Bundler(np.array([obs[k, 0], -obs[k, 1]]), noise,
                                                    C(int(cam_idx[k])), P(int(pt_idx[k]))))
    params = gtsam.LevenbergMarquardtParams.CeresDefaults()
    params.setMaxIterations(cfg["max_iterations"])
    params.setRelativeErrorTol(cfg["function_tolerance"])
    params.setAbsoluteErrorTol(0.0)
    params.setDiagonalDamping(True)
    initial_error = graph.error(values)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    t0 = time.perf_counter()
    result = optimizer.optimize()
    solve_s = time.perf_counter() - t0
    refined = np.empty_like(cameras)
    for i in range(n_cam):
        cam = result.atPinholeCameraCal3Bundler(C(i))
        wRc = cam.pose().rotation().matrix()
        wtc = np.asarray(cam.pose().translation())
        Rc, tc = wRc.T, -wRc.T @ wtc
        refined[i, :3] = matrix_to_angle_axis((FLIP @ Rc)[None])[0]
        refined[i, 3:6] = FLIP @ tc
        k = cam.calibration()
        refined[i, 6:9] = k.fx(), k.k1(), k.k2()
    refined_points = np.stack([np.asarray(result.atPoint3(P(j))) for j in range(n_pt)])
    tbb = loaded_library("libtbb")
    threads = "TBB" if tbb else "1 (wheel without TBB)"
    meta = dict(
        version=f"gtsam {importlib.metadata.version('gtsam')}", threads=threads,
        initial_cost=float(initial_error), final_cost=float(optimizer.error()),
        iterations=int(optimizer.iterations()), termination=f"lambda {optimizer.lambda_():.3g}",
        solve_s=solve_s,
        settings=(f"LevenbergMarquardtParams.CeresDefaults() (diagonal damping, lambda0 1e-4, factor 2), "
                  f"maxIterations={cfg['max_iterations']}, relativeErrorTol={cfg['function_tolerance']:g}, "
                  f"absoluteErrorTol=0, multifrontal Cholesky, COLAMD; GeneralSFMFactorCal3Bundler, "
                  f"Pose3 + Cal3Bundler(f, k1, k2, u0=v0=0), {threads} thread(s)"),
    )
    return refined, refined_points, meta


WORKERS = {"jaxba": worker_jaxba, "scipy": worker_scipy, "pycolmap": worker_pycolmap, "gtsam": worker_gtsam}


def worker_main(args):
    data = dict(np.load(args.data))
    cfg = json.loads(args.config)
    cameras, points, meta = WORKERS[ROW_GROUP[args.worker]](data, cfg, args.worker)
    meta["peak_rss_mib"] = peak_rss_mib()
    np.savez(args.out, cameras=np.asarray(cameras, np.float64), points=np.asarray(points, np.float64),
             meta=json.dumps(meta))


# ---------------------------------------------------------------------------------------------
# The driver.


def resolve(problem):
    path = Path(problem)
    if path.is_file():
        return path
    for folder in (SHARED, ROOT / "data"):
        for suffix in ("", ".txt", ".txt.bz2", ".bz2", ".txt.gz"):
            candidate = folder / (problem + suffix)
            if candidate.is_file():
                return candidate
    sys.exit(f"error: {problem!r} is neither a file nor a BAL problem in {SHARED} or {ROOT / 'data'}")


def plain_text(path, tmp):
    """A plain-text copy of `path` for the C++ program (decompressing .bz2/.gz)."""
    with open(path, "rb") as f:
        magic = f.read(3)
    opener = bz2.open if magic[:3] == b"BZh" else gzip.open if magic[:2] == b"\x1f\x8b" else None
    if opener is None:
        return path
    out = Path(tmp) / "problem.txt"
    with opener(path, "rb") as src, open(out, "wb") as dst:
        shutil.copyfileobj(src, dst)
    return out


def run_child(cmd, timeout, env=None):
    """Run `cmd` alone; return (returncode or None on timeout, stdout, stderr, peak RSS MiB, wall s).

    The peak RSS returned here is the child's VmHWM polled from /proc while it runs (a lower
    bound, used only if the child does not report its own VmHWM at exit). ``ru_maxrss`` from
    `os.wait4`/``RUSAGE_CHILDREN`` is not used: on Linux a child started by fork+exec inherits the
    parent's high-water mark (here the driver's, with jax loaded) into its ``ru_maxrss``."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=ROOT, env=env)
        timed_out = False
        polled = None
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            now = peak_rss_mib(proc.pid)
            polled = now if now is not None else polled
            if time.perf_counter() - t0 > timeout:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                timed_out = True
                break
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return (None if timed_out else proc.returncode, out.read().decode(errors="replace"),
                err.read().decode(errors="replace"), polled, wall)


def availability(row):
    group = ROW_GROUP[row]
    if group == "ceres-cpp":
        if os.access(CERES_BIN, os.X_OK):
            return None
        return f"{CERES_BIN.relative_to(ROOT)} not built (run: bash bench/peers/build.sh)"
    module = {"jaxba": "jax", "scipy": "scipy", "pycolmap": "pycolmap", "gtsam": "gtsam"}[group]
    if importlib.util.find_spec(module) is None:
        return f"python package {module!r} not installed (pip install -r bench/requirements-peers.txt)"
    return None


def fmt_mib(x):
    return "n/a" if x is None else f"{x:.0f}"


def fmt_s(t):
    """Seconds to three decimals, or to three significant digits below 0.1 s: the Dubrovnik
    fragments solve in 0.3-4 ms, where three decimals would print 0.000-0.004 and hide the
    ratio that the JSON keeps at full precision."""
    return f"{t:.3f}" if t >= 0.1 else f"{t:.3g}"


def tail(text, n=600):
    text = text.strip()
    return text if len(text) <= n else "..." + text[-n:]


def run_row(row, files, cfg, timeout, tmp):
    """Run one solver (jaxba repeats inside its process; the others are rerun `repeats` times and
    the run with the smallest solve time is kept)."""
    if ROW_GROUP[row] == "jaxba" or cfg["repeats"] <= 1:
        return run_once(row, files, cfg, timeout, tmp)
    runs = []
    for _ in range(cfg["repeats"]):
        r = run_once(row, files, cfg, timeout, tmp)
        if "skipped" in r:
            return r
        runs.append(r)
    best = min(runs, key=lambda r: r["solve_s"])
    best["solve_times_s"] = [r["solve_s"] for r in runs]
    return best


def run_once(row, files, cfg, timeout, tmp):
    out = Path(tmp) / f"{row}.npz"
    if ROW_GROUP[row] == "ceres-cpp":
        params = Path(tmp) / f"{row}.bin"
        cmd = [str(CERES_BIN), str(files["text"]),
               "--linear-solver", "iterative_schur" if row.endswith("iterative") else "sparse_schur",
               "--max-iterations", str(cfg["max_iterations"]),
               "--function-tolerance", repr(cfg["function_tolerance"]),
               "--gradient-tolerance", repr(cfg["gradient_tolerance"]),
               "--parameter-tolerance", repr(cfg["parameter_tolerance"]),
               "--threads", str(cfg["threads"]), "--eta", repr(cfg["eta"]), "--output", str(params)]
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", row, "--data", str(files["npz"]),
               "--out", str(out), "--config", json.dumps(cfg)]
    env = None
    if cfg["blas_threads"] > 0:
        # The BLAS/LAPACK behind numpy, scipy and jax's CPU linear algebra (OpenBLAS in the wheels)
        # starts a thread per core by default; its idle threads spin, and on 2 shared cores that
        # slowed jaxba's dense Cholesky ~20x. Every peer runs with the same setting; the solvers'
        # own threads (XLA's pool, Ceres' num_threads) are not affected.
        n = str(cfg["blas_threads"])
        env = dict(os.environ, OPENBLAS_NUM_THREADS=n, OMP_NUM_THREADS=n, MKL_NUM_THREADS=n)
    rc, stdout, stderr, rss, wall = run_child(cmd, timeout, env)
    if rc is None:
        return dict(solver=row, skipped=f"timed out after {timeout:.0f} s (--timeout)", peak_rss_mib=rss)
    if rc != 0 and not (ROW_GROUP[row] == "ceres-cpp" and rc == 1 and stdout.strip()):
        return dict(solver=row, skipped=f"failed (exit {rc}): {tail(stderr or stdout)}", peak_rss_mib=rss)
    n_cam, n_pt = files["n_cam"], files["n_pt"]
    if ROW_GROUP[row] == "ceres-cpp":
        info = json.loads(stdout.strip().splitlines()[-1])
        x = np.fromfile(params, dtype="<f8")
        cameras, points = x[: 9 * n_cam].reshape(n_cam, 9), x[9 * n_cam:].reshape(n_pt, 3)
        solver = info["linear_solver"]
        if solver == "ITERATIVE_SCHUR":
            solver += f"+{info['preconditioner']}, eta={info['eta']:g}"
        else:
            solver += f" ({info['sparse_library']})"
        meta = dict(
            version=f"Ceres {info['ceres_version']} (system)", threads=str(info["threads"]),
            initial_cost=info["initial_cost"], final_cost=info["final_cost"], iterations=info["iterations"],
            termination=f"{info['termination']}: {info['message']}", solve_s=info["solve_seconds"],
            trace=info.get("trace"),
            peak_rss_mib=info["peak_rss_kib"] / 1024.0 if info.get("peak_rss_kib", -1) > 0 else rss,
            settings=(f"Ceres {info['ceres_version']} C++ (bench/peers/ceres_bal): LM, {solver}, "
                      f"{info['threads']} threads, autodiff Snavely, 9-vector cameras, points eliminated first"),
        )
    else:
        result = np.load(out)
        cameras, points, meta = result["cameras"], result["points"], json.loads(str(result["meta"]))
    if meta.get("peak_rss_mib") is None:
        meta["peak_rss_mib"] = rss
    return dict(solver=row, cameras=cameras, points=points, process_wall_s=wall, **meta)


TARGET_TOLERANCE = 1e-3  # "Ceres' final cost within 0.1 %"


def time_to_reach(trace, target):
    """The first time in `trace` ([[seconds, cost, accepted, ...], ...]) at which the cost is at most
    `target`, or None."""
    k = iterations_to_reach(trace, target)
    return None if k is None else trace[k][0]


def iterations_to_reach(trace, target):
    """The first iteration of `trace` whose cost is at most `target`, or None."""
    return next((i for i, (_, cost, *_) in enumerate(trace or ()) if cost <= target), None)


def compute_time_to_target(results, rerun_jaxba):
    """Seconds until each traced solver's cost is within 0.1 % of the best final cost of the
    Ceres rows. Ceres: from its iteration summaries. jaxba: the iteration k at which its trace
    reaches the target, then the warm time of the same solve stopped after k iterations
    (`rerun_jaxba(row, k)`; LM is deterministic, so those are the same k iterations), so that no
    callback is timed. Returns the target cost, or None without a Ceres row."""
    ceres = [r for r in results if "skipped" not in r and r["solver"].startswith("ceres-cpp")]
    if not ceres:
        return None
    target = min(r["bal_cost"] for r in ceres) * (1 + TARGET_TOLERANCE)
    for r in results:
        if "skipped" in r or not r.get("trace"):
            continue
        k = iterations_to_reach(r["trace"], target)
        r["iterations_to_target"] = k
        if k is None:
            r["time_to_target_s"] = None
        elif r["solver"].startswith("jaxba"):
            r["time_to_target_s"] = r["solve_s"] if k >= r["iterations"] else rerun_jaxba(r, k)
        else:
            r["time_to_target_s"] = r["trace"][k][0]
    return target


def print_time_to_target(results, target):
    """The table of `compute_time_to_target`, with ratios to the fastest Ceres row."""
    if target is None:
        print("(time to target: needs a Ceres C++ row)")
        return
    reached = [r["time_to_target_s"] for r in results
               if r["solver"].startswith("ceres-cpp") and r.get("time_to_target_s") is not None]
    best_ceres = min(reached) if reached else None
    print(f"Time to reach Ceres' best final cost within {TARGET_TOLERANCE:.1%} (cost <= {target:.8g}); "
          f"Ceres: its IterationSummary::cumulative_time_in_seconds at the first such iteration; jaxba: "
          f"the warm solve time with max_iterations set to that iteration:")
    print()
    print("| solver | iterations to target | seconds to target | / fastest Ceres |")
    print("|---|---:|---:|---:|")
    for r in results:
        if "iterations_to_target" not in r:
            continue
        t = r["time_to_target_s"]
        if t is None:
            print(f"| {r['solver']} | not reached | | |")
            continue
        ratio = f"{t / best_ceres:.2f}" if best_ceres else "n/a"
        r["time_to_target_ratio"] = t / best_ceres if best_ceres else None
        print(f"| {r['solver']} | {r['iterations_to_target']} | {fmt_s(t)} | {ratio} |")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("problem", nargs="?", help="a BAL file, or a name in ../shared/data/bal or data/")
    parser.add_argument("--max-iterations", type=int, default=50)
    parser.add_argument("--function-tolerance", type=float, default=1e-6)
    parser.add_argument("--gradient-tolerance", type=float, default=1e-10)
    parser.add_argument("--parameter-tolerance", type=float, default=1e-8)
    parser.add_argument("--eta", type=float, default=0.1, help="forcing term of the PCG solvers (Ceres' default)")
    parser.add_argument("--threads", type=int, default=2, help="threads for the Ceres peers")
    parser.add_argument("--peers", default="jaxba,ceres-cpp,pycolmap,scipy,gtsam",
                        help="comma-separated groups (" + ", ".join(GROUPS) + ") or rows (" +
                             ", ".join(ROW_GROUP) + ")")
    parser.add_argument("--repeats", type=int, default=1,
                        help="timed solves per solver, the fastest reported (jaxba: warm runs in one process "
                             "after compiling and one untimed run; others: separate processes)")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="OPENBLAS/OMP/MKL_NUM_THREADS for every solver process (0: leave the environment)")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per solver process")
    parser.add_argument("--json", help="also write the results as JSON to this file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--data", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--config", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker_main(args)
    if not args.problem:
        parser.error("PROBLEM is required")

    rows_wanted = []
    for name in args.peers.split(","):
        name = name.strip()
        if not name:
            continue
        if name in GROUPS:
            rows_wanted += GROUPS[name]
        elif name in ROW_GROUP:
            rows_wanted.append(name)
        else:
            parser.error(f"unknown peer {name!r}; choose from {', '.join(GROUPS)} or {', '.join(ROW_GROUP)}")
    rows_wanted = list(dict.fromkeys(rows_wanted))

    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT))
    import jax.numpy as jnp

    import jaxba
    from jaxba import bal

    path = resolve(args.problem)
    data = bal.read(path)
    problem, _ = bal.to_problem(data, camera_pairs=False)
    cost = jax.jit(jaxba.cost)

    def bal_cost(cameras, points):
        return float(cost(problem, jaxba.BAParams(cameras=jnp.asarray(cameras), points=jnp.asarray(points))))

    initial_cost = bal_cost(data.cameras, data.points)
    initial_behind = behind(data.cameras, data.points, data.camera_index, data.point_index)
    cfg = dict(max_iterations=args.max_iterations, function_tolerance=args.function_tolerance,
               gradient_tolerance=args.gradient_tolerance, parameter_tolerance=args.parameter_tolerance,
               eta=args.eta, threads=args.threads, repeats=max(1, args.repeats), blas_threads=args.blas_threads)
    name = path.name
    for suffix in (".bz2", ".gz", ".txt"):
        name = name.removesuffix(suffix)
    print(f"**{name}** — {data.num_cameras} cameras, {data.num_points} points, {data.num_observations} "
          f"observations; initial BAL cost {initial_cost:.8g} ({initial_behind} observations behind their camera)")
    print(f"common settings: from the file's values, max {args.max_iterations} iterations, function tolerance "
          f"{args.function_tolerance:g}, gradient {args.gradient_tolerance:g}, parameter "
          f"{args.parameter_tolerance:g}, float64, no loss function, no gauge fixing; BLAS threads "
          f"{args.blas_threads if args.blas_threads > 0 else 'as the environment sets'} in every solver process; "
          f"{os.cpu_count()} CPU cores, {platform.processor() or platform.machine()}, load average "
          f"{os.getloadavg()[0]:.2f} at start", flush=True)
    print(file=sys.stderr)

    results, notes = [], []
    with tempfile.TemporaryDirectory(prefix="jaxba-peers-") as tmp:
        npz = Path(tmp) / "problem.npz"
        np.savez(npz, camera_index=data.camera_index, point_index=data.point_index,
                 observations=data.observations, cameras=data.cameras, points=data.points)
        files = dict(npz=npz, n_cam=data.num_cameras, n_pt=data.num_points, text=None)
        for row in rows_wanted:
            missing = availability(row)
            if missing:
                results.append(dict(solver=row, skipped=missing))
                print(f"note: {row} skipped: {missing}", file=sys.stderr, flush=True)
                continue
            if row == "jaxba-pcg" and any(r.get("linear_solver", "").startswith("SchurPCG")
                                          for r in results if r["solver"] == "jaxba"):
                continue  # the first jaxba row already used PCG
            if ROW_GROUP[row] == "ceres-cpp" and files["text"] is None:
                files["text"] = plain_text(path, tmp)
            print(f"running {row} ...", file=sys.stderr, flush=True)
            r = run_row(row, files, cfg, args.timeout, tmp)
            if "skipped" in r:
                print(f"note: {row} skipped: {r['skipped']}", file=sys.stderr, flush=True)
            else:
                cams, pts = r.pop("cameras"), r.pop("points")
                r["bal_cost"] = bal_cost(cams, pts)
                r["behind_at_end"] = behind(cams, pts, data.camera_index, data.point_index)
                print(f"  {row}: BAL cost {r['bal_cost']:.8g}, {r['iterations']} iterations, "
                      f"{fmt_s(r['solve_s'])} s, peak RSS {fmt_mib(r['peak_rss_mib'])} MiB", file=sys.stderr, flush=True)
            results.append(r)

        def rerun_jaxba(row, k):
            print(f"running {row['solver']} stopped after {k} iterations (time to target) ...",
                  file=sys.stderr, flush=True)
            again = run_once(row["solver"], files, dict(cfg, max_iterations=k, extras=False), args.timeout, tmp)
            return None if "skipped" in again else again["solve_s"]

        target = compute_time_to_target(results, rerun_jaxba)

    base = next((r for r in results if r["solver"] == "jaxba" and "skipped" not in r), None)
    print()
    print("| solver | settings | initial cost (own) | final cost (own) | BAL cost of result (jaxba.cost) | "
          "behind at end | iterations | solve s | peak RSS MiB | time / jaxba |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        if "skipped" in r:
            # One line in the table (a failing worker's message is a traceback's tail; the JSON
            # keeps all of it).
            lines = [line.strip() for line in r["skipped"].splitlines() if line.strip()]
            why = lines[0] if len(lines) == 1 else f"{lines[0]} ... {lines[-1]}"
            print(f"| {r['solver']} | skipped: {why.replace('|', '/')} | | | | | | | | |")
            continue
        ratio = f"{r['solve_s'] / base['solve_s']:.2f}" if base and base["solve_s"] > 0 else "n/a"
        r["time_ratio_to_jaxba"] = None if ratio == "n/a" else r["solve_s"] / base["solve_s"]
        print(f"| {r['solver']} | {r['settings']} | {r['initial_cost']:.8g} | {r['final_cost']:.8g} | "
              f"{r['bal_cost']:.8g} | {r['behind_at_end']} | {r['iterations']} | {fmt_s(r['solve_s'])} | "
              f"{fmt_mib(r['peak_rss_mib'])} | {ratio} |")
    print()
    print_time_to_target(results, target)
    print()
    for r in results:
        if "compile_s" in r:
            timed = ", ".join(fmt_s(t) for t in r["solve_times_s"])
            note = (f"{r['solver']}: compile {r['compile_s']:.2f} s (from a warm persistent cache "
                    f"{r['cached_compile_s']:.2f} s), first run {fmt_s(r['first_run_s'])} s, "
                    f"timed run(s) {timed} s")
            if r["linear_solver"].startswith("SchurPCG"):
                note += f"; {r['linear_iterations']} PCG iterations"
            if r.get("trace_total_s"):
                note += f"; the traced run (a host callback per iteration) took {r['trace_total_s']:.3f} s"
            notes.append(note)
        elif len(r.get("solve_times_s", [])) > 1:
            notes.append(f"{r['solver']}: solve s of the {len(r['solve_times_s'])} runs: "
                         + ", ".join(fmt_s(t) for t in r["solve_times_s"]))
        if "termination" in r:
            notes.append(f"{r['solver']} ({r['version']}): {r['termination']}")
        if "jacobian_evaluations" in r:
            notes.append(f"{r['solver']}: iterations = function evaluations (nfev; trf counts rejected steps "
                         f"there), {r['jacobian_evaluations']} Jacobian evaluations")
    for note in notes:
        print(f"- {note}")
    if args.json:
        out = dict(problem=name, path=str(path), loadavg_end=os.getloadavg(), cameras=data.num_cameras,
                   points=data.num_points, observations=data.num_observations, initial_bal_cost=initial_cost,
                   initial_behind=initial_behind, settings=cfg, cpu_count=os.cpu_count(),
                   python=sys.version.split()[0], rows=results)
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"\nwrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
