"""Time and accuracy of `jaxba.covariance`: all camera blocks of a solved BAL problem and of a
1M-observation synthetic one, the blocks against Ceres' `Covariance` (pyceres) on one small
problem, fixed gauge and free, and `jaxba.selected_covariance` (CG solves for chosen cameras)
against the dense blocks on problem-49 in a fixed gauge.

    python bench/covariance.py                   # problem-49 (shipped), 1M synthetic, pyceres
    python bench/covariance.py --skip-large --json out.json

Each covariance is computed twice; the first call compiles (reported as compile), the second is
the warm time. The Ceres comparison needs ``pip install pyceres`` (skipped with a note
otherwise): the same Snavely residual as a Python cost function with jaxba's Jacobian, Ceres'
``DENSE_SVD`` algorithm (``null_space_rank=7`` for the free gauge, the Moore-Penrose
pseudo-inverse) and ``SPARSE_QR`` for the fixed one (camera 0 and point 0 constant).
"""

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

import jaxba

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from _timing import compile_and_solve  # noqa: E402


def timed_covariance(problem, params, **kwargs):
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        cov = jax.block_until_ready(jaxba.covariance(problem, params, **kwargs))
        times.append(time.perf_counter() - t0)
    return cov, times[0], times[1]


def peak_rss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def bal_problem49():
    problem, params = jaxba.bal.load(ROOT / "data" / "problem-49-7776-pre.txt.bz2")
    solution, _, solve_s = compile_and_solve(problem, params, jaxba.LevenbergMarquardt())
    cov, first, warm = timed_covariance(problem, solution.value)
    minimum_norm = jaxba.covariance(problem, solution.value, gauge_condition="minimum-norm")
    out = {"problem": "problem-49-7776", "cameras": problem.num_cameras, "observations": problem.num_observations,
           "reduced_size": int(cov.reduced.shape[0]), "gauge_dimension": cov.gauge_dimension,
           "gauge_gap": float(cov.spectrum[cov.gauge_dimension] / cov.spectrum[-1]),
           "solve_s": solve_s, "covariance_first_s": first, "covariance_warm_s": warm}
    # Unit: residuals of standard deviation 1 px. The focal length does not move with the gauge.
    for name, c in (("cameras_gauge", cov), ("minimum_norm", minimum_norm)):
        sigma = np.sqrt(np.diagonal(np.asarray(c.cameras), axis1=1, axis2=2))
        out[f"median_sigma_rotation_rad_{name}"] = float(np.median(sigma[:, :3]))
        out[f"median_sigma_focal_px_{name}"] = float(np.median(sigma[:, 6]))
    return out


def synthetic_1m():
    n_obs = 1_000_000
    n_points = n_obs // 7
    n_cameras = int(min(max(10, (n_obs / 1000) ** 0.75), 5000))  # as bench/scaling.py
    data, _ = jaxba.synthetic.bal_scene(seed=0, num_cameras=n_cameras, num_points=n_points)
    problem, params = jaxba.bal.to_problem(data, camera_pairs=True)
    cov, first, warm = timed_covariance(problem, params)
    return {"problem": "synthetic bal_scene", "cameras": problem.num_cameras,
            "observations": problem.num_observations, "reduced_size": int(cov.reduced.shape[0]),
            "gauge_dimension": cov.gauge_dimension, "covariance_first_s": first, "covariance_warm_s": warm,
            "peak_rss_gb": peak_rss_gb()}


def selected_49(rows=(5, 20, 40), rtol=1e-8):
    """`selected_covariance` (CG solves, nothing n x n) for three cameras of problem-49 solved in
    a fixed gauge (camera 0 and point 0 held), against `covariance`'s dense blocks of the same."""
    path = ROOT / "data" / "problem-49-7776-pre.txt.bz2"
    held = jaxba.bal.to_problem(jaxba.bal.read(path), camera_pairs=True, fixed={"cameras": [0], "points": [0]})[0]
    _, params = jaxba.bal.load(path)
    solution, _, _ = compile_and_solve(held, params, jaxba.LevenbergMarquardt())
    rows = np.asarray(rows)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        selected = jax.block_until_ready(jaxba.selected_covariance(held, solution.value, cameras=rows, rtol=rtol))
        times.append(time.perf_counter() - t0)
    dense, first, warm = timed_covariance(held, solution.value)
    expected = np.asarray(dense.cameras)[rows]
    return {"problem": "problem-49-7776, fixed gauge", "reduced_size": int(dense.reduced.shape[0]),
            "selected_cameras": rows.tolist(), "rtol": rtol, "selected_first_s": times[0], "selected_warm_s": times[1],
            "cg_iterations": int(selected.iterations), "cg_residual": float(selected.residual),
            "dense_all_cameras_first_s": first, "dense_all_cameras_warm_s": warm,
            "max_rel_diff": float(np.abs(np.asarray(selected.cameras) - expected).max() / np.abs(expected).max())}


def against_ceres():
    try:
        import pyceres
    except ImportError:
        return {"skipped": "pyceres is not installed (pip install pyceres)"}
    data, _ = jaxba.synthetic.bal_scene(seed=2, num_cameras=6, num_points=60)
    results = {}
    for gauge in ("fixed", "free"):
        fixed = {"cameras": [0], "points": [0]} if gauge == "fixed" else None
        problem, params = jaxba.bal.to_problem(data, camera_pairs=True, fixed=fixed)
        solution, _, _ = compile_and_solve(problem, params, jaxba.LevenbergMarquardt())
        cameras = np.array(solution.value.cameras, np.float64)
        points = np.array(solution.value.points, np.float64)
        t0 = time.perf_counter()
        cov = jax.block_until_ready(jaxba.covariance(problem, solution.value, points="all",
                                                     gauge_condition="minimum-norm"))
        jaxba_s = time.perf_counter() - t0
        ceres_cams, ceres_pts, ceres_s = _ceres_covariance(pyceres, data, cameras, points, gauge)
        ours_c, ours_p = np.asarray(cov.cameras), np.asarray(cov.points)
        results[gauge] = {
            "gauge_dimension": cov.gauge_dimension,
            "cameras_rel_diff": float(np.abs(ours_c - ceres_cams).max() / np.abs(ceres_cams).max()),
            "points_rel_diff": float(np.abs(ours_p - ceres_pts).max() / np.abs(ceres_pts).max()),
            "jaxba_s_incl_compile": jaxba_s, "ceres_s": ceres_s}
    results["pyceres"] = pyceres.__version__
    return results


def _ceres_covariance(pyceres, data, cameras, points, gauge):
    """Ceres' covariance blocks of `cameras` and `points`, with the Snavely residual as a
    Python cost function whose Jacobian is jaxba's (jitted)."""
    residual_and_jacobian = jax.jit(jax.vmap(lambda c, p, o: (
        jaxba.snavely_project(c, p) - o, *jax.jacfwd(jaxba.snavely_project, argnums=(0, 1))(c, p))))

    class Reprojection(pyceres.CostFunction):
        def __init__(self, observation):
            super().__init__()
            self.set_num_residuals(2)
            self.set_parameter_block_sizes([9, 3])
            self.observation = observation

        def Evaluate(self, parameters, residuals, jacobians):
            r, J_c, J_p = residual_and_jacobian(parameters[0][None], parameters[1][None], self.observation[None])
            residuals[:] = np.asarray(r[0])
            if jacobians is not None:
                if jacobians[0] is not None:
                    jacobians[0][:] = np.asarray(J_c[0]).ravel()
                if jacobians[1] is not None:
                    jacobians[1][:] = np.asarray(J_p[0]).ravel()
            return True

    problem = pyceres.Problem()
    observations = np.asarray(data.observations, np.float64)
    for k in range(observations.shape[0]):
        problem.add_residual_block(Reprojection(observations[k]), None,
                                   [cameras[data.camera_index[k]], points[data.point_index[k]]])
    options = pyceres.CovarianceOptions()
    if gauge == "fixed":
        problem.set_parameter_block_constant(cameras[0])
        problem.set_parameter_block_constant(points[0])
        options.algorithm_type = pyceres.CovarianceAlgorithmType.SPARSE_QR
    else:
        options.algorithm_type = pyceres.CovarianceAlgorithmType.DENSE_SVD
        options.null_space_rank = 7
    covariance = pyceres.Covariance(options)
    blocks = [(c, c) for c in cameras] + [(p, p) for p in points]
    if gauge == "fixed":
        blocks = [(c, c) for c in cameras[1:]] + [(p, p) for p in points[1:]]
    t0 = time.perf_counter()
    assert covariance.compute(blocks, problem), "Ceres' covariance failed"
    ceres_s = time.perf_counter() - t0
    zero_c, zero_p = np.zeros((9, 9)), np.zeros((3, 3))
    cams = [zero_c if gauge == "fixed" and i == 0 else covariance.get_covariance_block(c, c)
            for i, c in enumerate(cameras)]
    pts = [zero_p if gauge == "fixed" and j == 0 else covariance.get_covariance_block(p, p)
           for j, p in enumerate(points)]
    return np.stack(cams), np.stack(pts), ceres_s


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skip-large", action="store_true", help="leave out the 1M-observation problem")
    parser.add_argument("--json", help="write the results to this new file")
    args = parser.parse_args()
    out = {"device": jax.devices()[0].device_kind, "problem_49": bal_problem49()}
    print(json.dumps(out["problem_49"], indent=1), flush=True)
    out["selected_49"] = selected_49()
    print(json.dumps(out["selected_49"], indent=1), flush=True)
    out["ceres"] = against_ceres()
    print(json.dumps(out["ceres"], indent=1), flush=True)
    if not args.skip_large:
        out["synthetic_1m"] = synthetic_1m()
        print(json.dumps(out["synthetic_1m"], indent=1), flush=True)

    if args.json:
        with open(args.json, "x") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
