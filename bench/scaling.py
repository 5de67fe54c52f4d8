"""Scaling study on seeded synthetic BAL-like problems: jaxba against Ceres as the size grows.

    python bench/scaling.py                          # default ladder, CPU, float64
    python bench/scaling.py --observations 1e5 1e6   # chosen sizes (observations, approximately)
    python bench/scaling.py --float32 --no-ceres     # e.g. on a GPU

Problems come from `jaxba.synthetic.bal_scene` (a ring of Snavely cameras, each point seen by
4-10 consecutive cameras, 0.5 px noise, perturbed start). Every solver runs in its own
subprocess, one at a time, so that its peak resident memory (``ru_maxrss`` of the child) is its
own; on a GPU jaxba's peak device memory is reported too. Ceres is the program in
`bench/peers/` (build it with ``bash bench/peers/build.sh``); it is skipped, saying so, when the
binary is missing. Times are warm for jaxba (compiled first, the compile time reported apart)
and Ceres' own total time. Ratios in one run are what to compare.
"""


import os

# One OpenBLAS thread: see jaxba/_blas.py (busy-waiting BLAS threads on shared cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CERES = ROOT / "bench" / "peers" / "build" / "ceres_bal"


def sizes_for(observations: float):
    """Cameras and points giving about `observations` observations (7 views per point)."""
    n_points = int(observations / 7)
    n_cameras = int(min(max(10, (observations / 1000) ** 0.75), 5000))
    return n_cameras, n_points


def worker(args):
    """Run one jaxba solve and print a JSON line (called in a subprocess)."""
    import time

    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    import jaxba
    from peers import traced_run
    from _timing import compiled_solve

    data, _ = jaxba.synthetic.bal_scene(args.seed, args.cameras, args.points)
    if args.write_bal:
        jaxba.bal.write(args.write_bal, data)
    linear_solver = {"auto": None, "dense": jaxba.DenseSchur(), "pcg": jaxba.SchurPCG()}[args.linear_solver]
    problem, params = jaxba.bal.to_problem(
        data, camera_pairs={"auto": "auto", "dense": True, "pcg": False}[args.linear_solver])
    solver = jaxba.LevenbergMarquardt(max_iterations=args.max_iterations, linear_solver=linear_solver)
    from jaxba._memory import return_freed_host_memory

    return_freed_host_memory()  # as jaxba.solve and the CLI do before a large solve
    t0 = time.perf_counter()
    compiled = compiled_solve(problem, params, solver)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(problem, params))
    t0 = time.perf_counter()
    solution = jax.block_until_ready(compiled(problem, params))
    warm_s = time.perf_counter() - t0
    stats = jax.devices()[0].memory_stats() or {}
    trace, trace_total_s = traced_run(jax, jaxba, problem, params, solver) if args.trace else (None, None)
    print(json.dumps(dict(
        observations=problem.num_observations, cameras=problem.num_cameras, points=problem.num_points,
        linear_solver=type(solution.linear_solver).__name__,
        dtype="float32" if args.float32 else "float64", platform=jax.devices()[0].platform,
        initial_cost=float(solution.initial_cost), final_cost=float(solution.final_cost),
        iterations=int(solution.iterations), compile_s=compile_s, warm_s=warm_s,
        device_peak_bytes=stats.get("peak_bytes_in_use"), trace=trace, trace_total_s=trace_total_s,
    )))


def measured(cmd):
    """Run `cmd` in a child and return (stdout, peak RSS of that child in MiB)."""
    probe = ("import json, resource, subprocess, sys; "
             "r = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
             "sys.stderr.write(r.stderr); "
             "print(json.dumps({'rc': r.returncode, 'out': r.stdout, "
             "'rss_mib': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))")
    result = subprocess.run([sys.executable, "-c", probe, *cmd], capture_output=True, text=True, check=True)
    report = json.loads(result.stdout.strip().splitlines()[-1])
    if report["rc"] != 0:
        raise RuntimeError(f"{cmd[0]} failed ({report['rc']}): {result.stderr[-2000:]}")
    return report["out"], report["rss_mib"]


def to_target_columns(row):
    """Seconds to reach Ceres' best final cost + 0.1 % (jaxba: from its traced run; Ceres: from
    its iteration summaries), their ratio, and the ratio of peak memory."""
    peers = [row[k] for k in ("ceres_sparse_schur", "ceres_iterative_schur") if k in row]
    if not peers or not row.get("trace"):
        return " | | | |"
    from peers import TARGET_TOLERANCE, time_to_reach

    target = min(p["final_cost"] for p in peers) * (1 + TARGET_TOLERANCE)
    ceres_times = [t for t in (time_to_reach(p.get("trace"), target) for p in peers) if t is not None]
    jaxba_t = time_to_reach(row["trace"], target)
    row["target_cost"], row["jaxba_time_to_target_s"] = target, jaxba_t
    row["ceres_time_to_target_s"] = min(ceres_times) if ceres_times else None
    cells = [jaxba_t, row["ceres_time_to_target_s"]]
    text = " ".join("not reached |" if t is None else f"{t:.3f} |" for t in cells)
    ratio = "" if None in cells else f"{cells[0] / cells[1]:.2f}"
    memory = ""
    if "ceres_sparse_schur" in row:
        memory = f"{row['peak_rss_mib'] / row['ceres_sparse_schur']['peak_rss_mib']:.2f}"
    return f" {text} {ratio} | {memory} |"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--observations", type=float, nargs="*", default=[1e4, 1e5, 3e5, 1e6])
    parser.add_argument("--max-iterations", type=int, default=20)
    parser.add_argument("--float32", action="store_true")
    parser.add_argument("--linear-solver", choices=("auto", "dense", "pcg"), default="auto",
                        help="jaxba's linear solver (auto: DenseSchur up to 5000 reduced unknowns, else SchurPCG)")
    parser.add_argument("--no-ceres", action="store_true")
    parser.add_argument("--ceres-solvers", default="sparse_schur,iterative_schur",
                        help="the Ceres linear solvers to run (ITERATIVE_SCHUR took 5.4 min at 4M observations)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--no-trace", dest="trace", action="store_false",
                        help="skip jaxba's traced run (cost per iteration against time, for the time to Ceres' cost)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cameras", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--points", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--write-bal", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args)

    ceres = CERES.exists() and not args.no_ceres
    if not ceres and not args.no_ceres:
        print(f"note: {CERES} not built (bash bench/peers/build.sh): no Ceres column", file=sys.stderr)
    print(f"synthetic BAL-like problems, seed {args.seed}, max {args.max_iterations} LM iterations, "
          f"{'float32' if args.float32 else 'float64'}; Ceres: SPARSE_SCHUR and ITERATIVE_SCHUR+SCHUR_JACOBI, 2 threads")
    print()
    print("| observations | cameras | points | jaxba solver | jaxba final cost | iters | compile s | warm s | s/iter | "
          "peak RSS MiB | device peak MiB | ceres sparse s | s/iter | cost | peak RSS MiB | ceres iterative s | "
          "s/iter | cost | ceres best / jaxba warm | jaxba s to target | ceres best s to target | "
          "jaxba / ceres to target | jaxba / ceres sparse peak RSS |")
    print("|" + "---|" * 23)
    rows = []
    for target in args.observations:
        n_cameras, n_points = sizes_for(target)
        with tempfile.TemporaryDirectory() as tmp:
            bal_path = Path(tmp) / "problem.txt"
            cmd = [sys.executable, __file__, "--worker", "--cameras", str(n_cameras), "--points", str(n_points),
                   "--max-iterations", str(args.max_iterations), "--seed", str(args.seed)]
            if not args.trace:
                cmd.append("--no-trace")
            cmd += ["--linear-solver", args.linear_solver]
            if args.float32:
                cmd.append("--float32")
            if ceres:
                cmd += ["--write-bal", str(bal_path)]
            out, rss = measured(cmd)
            row = json.loads(out.strip().splitlines()[-1])
            row["peak_rss_mib"] = rss
            for solver in args.ceres_solvers.split(",") if ceres else ():
                out, rss = measured([str(CERES), str(bal_path), "--linear-solver", solver, "--threads", "2",
                                     "--max-iterations", str(args.max_iterations)])
                peer = json.loads(out.strip().splitlines()[-1])
                # The program's own VmHWM where it reports one (the child's ru_maxrss starts at
                # the forking probe's high-water mark).
                own = peer.get("peak_rss_kib", -1)
                peer["peak_rss_mib"] = own / 1024 if own and own > 0 else rss
                row[f"ceres_{solver}"] = peer
        rows.append(row)
        it = max(row["iterations"], 1)
        device = row["device_peak_bytes"]
        line = (f"| {row['observations']} | {row['cameras']} | {row['points']} | {row['linear_solver']} | "
                f"{row['final_cost']:.8g} | {row['iterations']} | {row['compile_s']:.2f} | {row['warm_s']:.3f} | "
                f"{row['warm_s'] / it:.4f} | {row['peak_rss_mib']:.0f} | "
                f"{'' if device is None else round(device / 2**20)} |")
        best = None
        for solver in ("sparse_schur", "iterative_schur"):
            peer = row.get(f"ceres_{solver}")
            if peer is None:
                line += " | | |" + (" |" if solver == "sparse_schur" else "")
                continue
            n = max(peer["iterations"], 1)
            line += f" {peer['solve_seconds']:.3f} | {peer['solve_seconds'] / n:.4f} | {peer['final_cost']:.8g} |"
            if solver == "sparse_schur":
                line += f" {peer['peak_rss_mib']:.0f} |"
            best = peer["solve_seconds"] if best is None else min(best, peer["solve_seconds"])
        ratio = "" if best is None else f"{best / row['warm_s']:.2f}"
        line += f" {ratio} |" + to_target_columns(row)
        print(line, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
