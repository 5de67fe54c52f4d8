"""Benchmark jaxba on the BAL problems in ../shared/data/bal (and the one shipped in data/).

    python bench/bal.py [--peers scipy] [--linear-solver auto|pcg|dense] [--json FILE]

Prints a markdown table: problem, sizes, initial and final cost, iterations, compilation
seconds, warm solve seconds (a second solve of the same shapes, min of --repeats), and, where a
peer ran in the same process, its cost, seconds and the time ratio. The Ceres figures from
REFERENCE.md are printed alongside for the cost target (final ≤ 1.001 × best Ceres); they were
measured on another run of a similar machine, so their time ratio is only a guide.
"""


import os

# One OpenBLAS thread: see jaxba/_blas.py (busy-waiting BLAS threads on shared cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import jaxba  # noqa: E402
from jaxba import bal  # noqa: E402
from _timing import compiled_solve  # noqa: E402

SHARED = ROOT.parent / "shared" / "data" / "bal"

# Best Ceres (C++, Ceres' BAL example setup) BAL cost and seconds from REFERENCE.md.
CERES_REFERENCE = {
    "problem-49-7776-pre": (13344.317, 2.33),
    "problem-73-11032-pre": (17099.488, 1.16),
    "problem-21-11315-pre": (30378.638, 0.57),
    "problem-16-22106-pre": (18033.904, 1.28),
    "bal-ladybug-problem-49-7776-pre-shrink-1800": (3001.3593, 0.23),
    "dubrovnik-3-7-pre": (0.013455358, 0.00),
}


def problem_files():
    files = sorted(SHARED.glob("*.txt*")) if SHARED.exists() else []
    files = [f for f in files if "1-1-pre" not in f.name and "3-7-18" not in f.name]
    if not files:
        print(f"note: {SHARED} not found; benchmarking only the shipped problem", file=sys.stderr)
        files = [ROOT / "data" / "problem-49-7776-pre.txt.bz2"]
    return files


def stem(path):
    name = path.name
    for suffix in (".bz2", ".gz", ".txt"):
        name = name.removesuffix(suffix)
    return name


def run_jaxba(path, linear_solver, repeats, eta, pose="angle_axis"):
    pairs = {"auto": "auto", "dense": True, "pcg": False}[linear_solver]
    problem, params = bal.load(path, pose=pose, camera_pairs=pairs)
    ls = {"auto": None, "dense": jaxba.DenseSchur(), "pcg": jaxba.SchurPCG(eta=eta)}[linear_solver]
    if ls is None and not problem.structure.dense_schur_fits:
        ls = jaxba.SchurPCG(eta=eta)
    solver = jaxba.LevenbergMarquardt(linear_solver=ls)
    t0 = time.perf_counter()
    compiled = compiled_solve(problem, params, solver)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats + 1):  # the first run warms caches; the rest are timed
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(problem, params))
        times.append(time.perf_counter() - t0)
    n = int(sol.iterations)
    return dict(
        solver=type(sol.linear_solver).__name__,
        cameras=problem.num_cameras, points=problem.num_points, observations=problem.num_observations,
        initial_cost=float(sol.initial_cost), final_cost=float(sol.final_cost), iterations=n,
        linear_iterations=int(sol.stats.linear_iterations),
        termination=sol.result_name, compile_s=compile_s,
        warm_s=min(times[1:]) if repeats else times[0],
    )


def run_scipy(path):
    """SciPy's least_squares (trf, lsmr, sparse finite-difference Jacobian), 50 iterations."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    data = bal.read(path)
    n_cam, n_pt, n_obs = data.num_cameras, data.num_points, data.num_observations
    cam_idx, pt_idx = data.camera_index, data.point_index
    project = jax.jit(jax.vmap(jaxba.snavely_project))

    def fun(x):
        cams = x[: 9 * n_cam].reshape(n_cam, 9)
        pts = x[9 * n_cam:].reshape(n_pt, 3)
        return (np.asarray(project(cams[cam_idx], pts[pt_idx])) - data.observations).ravel()

    sparsity = lil_matrix((2 * n_obs, 9 * n_cam + 3 * n_pt), dtype=int)
    rows = np.arange(n_obs)
    for s in range(9):
        sparsity[2 * rows, cam_idx * 9 + s] = 1
        sparsity[2 * rows + 1, cam_idx * 9 + s] = 1
    for s in range(3):
        sparsity[2 * rows, n_cam * 9 + pt_idx * 3 + s] = 1
        sparsity[2 * rows + 1, n_cam * 9 + pt_idx * 3 + s] = 1
    x0 = np.concatenate([data.cameras.ravel(), data.points.ravel()])
    t0 = time.perf_counter()
    res = least_squares(fun, x0, jac_sparsity=sparsity, x_scale="jac", method="trf", tr_solver="lsmr",
                        ftol=1e-6, xtol=1e-8, gtol=1e-10, max_nfev=50)
    seconds = time.perf_counter() - t0
    return dict(final_cost=float(0.5 * np.sum(res.fun ** 2)), seconds=seconds, iterations=int(res.nfev))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--peers", nargs="*", default=[], choices=["scipy"])
    parser.add_argument("--linear-solver", default="auto", choices=["auto", "pcg", "dense"])
    parser.add_argument("--eta", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", help="also write the rows as JSON to this file")
    parser.add_argument("--only", help="run only problems whose name contains this")
    parser.add_argument("--pose", default="angle_axis", choices=["angle_axis", "se3", "both"],
                        help="camera pose parameterisation; 'both' runs each and compares final costs")
    args = parser.parse_args()
    poses = ["angle_axis", "se3"] if args.pose == "both" else [args.pose]
    print("note: Ceres columns are REFERENCE.md's figures; bench/peers.py runs Ceres (C++ and pycolmap), "
          "SciPy and GTSAM side by side in one run", file=sys.stderr)

    rows = []
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, float64, linear solver {args.linear_solver}, "
          f"pose {args.pose}")
    print()
    header = ("| problem | cams | points | obs | solver | initial cost | final cost | ceres best (ref) | "
              "final/ceres | iters | PCG iters | termination | compile s | warm s | ceres s (ref) |")
    if "scipy" in args.peers:
        header += " scipy cost | scipy s | scipy/jaxba |"
    print(header)
    print("|" + "|".join("---" for _ in range(header.count("|") - 1)) + "|")
    for path in problem_files():
        name = stem(path)
        if args.only and args.only not in name:
            continue
        for pose in poses:
            row = run_jaxba(path, args.linear_solver, args.repeats, args.eta, pose)
            row["pose"] = pose
            if pose == "se3":
                name = stem(path) + " (se3)"
            ref_cost, ref_s = CERES_REFERENCE.get(stem(path), (float("nan"), float("nan")))
            row.update(problem=name, ceres_reference_cost=ref_cost, ceres_reference_s=ref_s)
            line = (f"| {name} | {row['cameras']} | {row['points']} | {row['observations']} | {row['solver']} | "
                    f"{row['initial_cost']:.6g} | {row['final_cost']:.8g} | {ref_cost:.8g} | "
                    f"{row['final_cost'] / ref_cost:.5f} | {row['iterations']} | {row['linear_iterations']} | "
                    f"{row['termination']} | {row['compile_s']:.2f} | {row['warm_s']:.3f} | {ref_s:.2f} |")
            if "scipy" in args.peers:
                peer = run_scipy(path)
                row["scipy"] = peer
                line += f" {peer['final_cost']:.8g} | {peer['seconds']:.2f} | {peer['seconds'] / row['warm_s']:.1f} |"
            print(line, flush=True)
            rows.append(row)
    if args.pose == "both":
        print()
        print("| problem | final cost angle-axis | final cost SE(3) | relative difference |")
        print("|---|---|---|---|")
        for aa, se3 in zip(rows[::2], rows[1::2]):
            diff = abs(se3["final_cost"] - aa["final_cost"]) / aa["final_cost"]
            print(f"| {aa['problem']} | {aa['final_cost']:.8g} | {se3['final_cost']:.8g} | {diff:.2e} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
