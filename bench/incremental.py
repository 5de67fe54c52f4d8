"""An incremental reconstruction: bundle adjustment called after every addition to a growing
problem, jaxba (empty compilation cache, then warm) against Ceres on the same sequence.

    python bench/incremental.py                       # problem-49 from ../shared/data/bal
    python bench/incremental.py problem-16-22106-pre --calls 30 --first-cameras 4
    python bench/incremental.py --capacity size_class # each size rounded to its class on its own
    python bench/incremental.py --capacity none       # jaxba without size classes

The sequence comes from a real BAL problem. Cameras enter in index order, starting with
`--first-cameras`. A point enters with the second camera that sees it, and a camera brings its
new points in step with its arrival. The number of cameras grows linearly over `--calls`
calls, so with fewer cameras than calls a camera's points arrive over several calls. Each call
solves the problem so far, to convergence or `--max-iterations` (20). It starts from the
previous call's refined values plus the file's initial values for the new rows. The first
camera is held fixed in every call (in jaxba and in Ceres; `--free-gauge` frees it): with a
free gauge the refined rows drift away from the file's frame, the new rows' initial values no
longer fit them, and the chain of solves ends far from the optimum.

Three runs, one after another:

1. **jaxba, empty cache**: a fresh process with an empty persistent compilation cache. It
   writes each call's starting problem as a BAL file, once.
2. **jaxba, warm cache**: a fresh process on the cache that run 1 filled.
3. **Ceres**: `bench/peers/build/ceres_bal` solves each of those files with the same settings,
   in its own process. It uses `SPARSE_SCHUR`, exact like jaxba's `DenseSchur` at these sizes.

jaxba's time for a call is its wall time: `bal.to_problem` (checks, sort, pair lists), the
padding (`--capacity growing`, the default: one `jaxba.GrowingCapacity` for the whole sequence;
`size_class`: every size rounded up to its class on its own) and the solve, compilation
included. Ceres' time is its `total_time_in_seconds`, which includes its preprocessing and
excludes reading the file. Compilations are XLA backend compilations of at least 0.5 s (the
solver takes 2-4 s; jaxba's small eager kernels take milliseconds).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
CERES = HERE / "peers" / "build" / "ceres_bal"
SHARED = HERE.parent.parent / "shared" / "data" / "bal"
SOLVER_COMPILE_SECONDS = 0.5


def resolve_problem(name: str) -> Path:
    for candidate in (Path(name), SHARED / name, SHARED / f"{name}.txt.bz2", HERE.parent / "data" / f"{name}.txt.bz2"):
        if candidate.is_file():
            return candidate
    sys.exit(f"incremental.py: no BAL problem {name!r} (looked in {SHARED} and data/)")


def sequence(camera_index, point_index, num_cameras, calls: int, first_cameras: int):
    """For each call, the observations it holds (indices into the file's observations).

    A point enters with its second camera (cameras in index order); camera c's entering points,
    in index order, arrive in proportion as the camera count grows from `first_cameras` to
    `num_cameras` over `calls` calls."""
    order = np.lexsort((camera_index, point_index))
    cams_sorted, pts_sorted = camera_index[order], point_index[order]
    starts = np.flatnonzero(np.r_[True, pts_sorted[1:] != pts_sorted[:-1]])
    counts = np.diff(np.r_[starts, pts_sorted.size])
    num_points = int(point_index.max()) + 1
    entry = np.full(num_points, num_cameras, dtype=np.int64)  # never, for one-view points
    two_views = counts >= 2
    entry[pts_sorted[starts[two_views]]] = cams_sorted[starts[two_views] + 1]
    members = [np.flatnonzero(entry == c) for c in range(num_cameras)]
    steps = np.linspace(first_cameras, num_cameras, calls)
    out = []
    for a in steps:
        whole = min(int(np.floor(a + 1e-9)), num_cameras)
        active = [members[c] for c in range(whole)]
        if whole < num_cameras:
            partial = members[whole]
            active.append(partial[: int(round((a - whole) * partial.size))])
        points = np.concatenate(active)
        newest = whole if whole < num_cameras and active[-1].size else whole - 1
        keep = np.isin(point_index, points) & (camera_index <= newest)
        out.append(np.flatnonzero(keep))
    return out


def worker(args) -> None:
    """One jaxba run of the whole sequence (in its own process)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    started = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", args.cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from jax import monitoring

    import jaxba
    from jaxba import bal

    import_seconds = time.perf_counter() - started
    compiles = []
    hits = []
    staging = {"/jax/core/compile/jaxpr_trace_duration": [], "/jax/core/compile/jaxpr_to_mlir_module_duration": []}

    def on_duration(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(seconds)
        elif event in staging:
            staging[event].append(seconds)

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(
        lambda event, **_: hits.append(1) if event == "/jax/compilation_cache/cache_hits" else None)

    data = bal.read(args.problem)
    stored = np.load(args.sequence)
    calls = [stored[f"call_{i:03d}"] for i in range(len(stored.files))]
    cameras, points = data.cameras.copy(), data.points.copy()  # current values, file rows
    solver = jaxba.LevenbergMarquardt(max_iterations=args.max_iterations)
    growing = jaxba.GrowingCapacity(**({} if args.growth is None else {"growth": args.growth}))
    rows = []
    for i, observations in enumerate(calls):
        cam_ids = np.unique(data.camera_index[observations])
        pt_ids = np.unique(data.point_index[observations])
        sub = bal.BALData(
            np.searchsorted(cam_ids, data.camera_index[observations]),
            np.searchsorted(pt_ids, data.point_index[observations]),
            data.observations[observations], cameras[cam_ids], points[pt_ids])
        if args.write_bal:
            bal.write(Path(args.write_bal) / f"call-{i:03d}.txt", sub, overwrite=True)
        n_compiles, n_hits = len(compiles), len(hits)
        n_staging = {event: len(seconds) for event, seconds in staging.items()}
        t = time.perf_counter()
        problem, params = bal.to_problem(sub, fixed={"cameras": [0]} if args.fix_first_camera else None)
        if args.capacity == "none":
            capacity = None
        elif args.capacity == "growing":
            capacity = growing
        else:
            capacity = "size_class" if args.growth is None else jaxba.capacity_of(problem, args.growth)
        solution = jaxba.solve(problem, params, solver, capacity=capacity)
        value = jax.block_until_ready(solution.value)
        seconds = time.perf_counter() - t
        cameras[cam_ids] = np.asarray(value.cameras)
        points[pt_ids] = np.asarray(value.points)
        new = compiles[n_compiles:]
        rows.append(dict(
            call=i, cameras=int(cam_ids.size), points=int(pt_ids.size), observations=int(observations.size),
            seconds=seconds, initial_cost=float(solution.initial_cost), final_cost=float(solution.final_cost),
            iterations=int(solution.stats.iterations), result=solution.result_name,
            linear_solver=type(solution.stats.linear_solver).__name__,
            compilations=sum(1 for s in new if s >= SOLVER_COMPILE_SECONDS),
            compile_seconds=sum(new),
            trace_seconds=sum(staging["/jax/core/compile/jaxpr_trace_duration"][n_staging["/jax/core/compile/jaxpr_trace_duration"]:]),
            lower_seconds=sum(staging["/jax/core/compile/jaxpr_to_mlir_module_duration"][n_staging["/jax/core/compile/jaxpr_to_mlir_module_duration"]:]),
            small_compilations=sum(1 for s in new if s < SOLVER_COMPILE_SECONDS),
            cache_hits=len(hits) - n_hits))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    json.dump({"import_seconds": import_seconds, "calls": rows}, open(args.out, "w"))


def run_ceres(files, args):
    rows = []
    for path in files:
        cmd = [str(CERES), str(path), "--linear-solver", "sparse_schur", "--max-iterations",
               str(args.max_iterations), "--threads", "2", *(["--fix-camera", "0"] if args.fix_first_camera else [])]
        t = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - t
        result = json.loads(done.stdout)
        rows.append(dict(seconds=result["solve_seconds"], wall_seconds=wall, final_cost=result["final_cost"],
                         initial_cost=result["initial_cost"], iterations=result["iterations"]))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("problem", nargs="?", default="problem-49-7776-pre")
    parser.add_argument("--calls", type=int, default=45)
    parser.add_argument("--first-cameras", type=float, default=5)
    parser.add_argument("--max-iterations", type=int, default=20)
    parser.add_argument("--capacity", default="growing", choices=["growing", "size_class", "none"],
                        help="jaxba.solve's capacity: one jaxba.GrowingCapacity for the sequence (default), "
                             "'size_class' or none")
    parser.add_argument("--growth", type=float, default=None,
                        help="ratio of the size-class ladder (default jaxba's: 1.25 for growing, 1.5 for size_class)")
    parser.add_argument("--free-gauge", dest="fix_first_camera", action="store_false",
                        help="do not hold the first camera fixed (by default it anchors the gauge, in "
                             "jaxba and Ceres alike, so that new rows' initial values stay in the frame "
                             "of the refined ones)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--sequence", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    parser.add_argument("--write-bal", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args)
    if args.calls < 2:
        parser.error("--calls must be at least 2")
    path = resolve_problem(args.problem)
    sys.path.insert(0, str(HERE.parent))
    from jaxba import bal

    data = bal.read(path)
    calls = sequence(data.camera_index, data.point_index, data.num_cameras, args.calls, args.first_cameras)
    with tempfile.TemporaryDirectory(prefix="jaxba-incremental-") as tmp:
        tmp = Path(tmp)
        np.savez(tmp / "sequence.npz", **{f"call_{i:03d}": c for i, c in enumerate(calls)})
        (tmp / "bal").mkdir()
        runs = {}
        for label, extra in (("jaxba_empty_cache", ["--write-bal", str(tmp / "bal")]), ("jaxba_warm_cache", [])):
            out = tmp / f"{label}.json"
            cmd = [sys.executable, __file__, str(path), "--worker", "--sequence", str(tmp / "sequence.npz"),
                   "--cache", str(tmp / "cache"), "--out", str(out), "--max-iterations", str(args.max_iterations),
                   "--capacity", args.capacity, *(["--growth", str(args.growth)] if args.growth else []), *extra,
                   *([] if args.fix_first_camera else ["--free-gauge"])]
            print(f"running {label} ...", file=sys.stderr, flush=True)
            t = time.perf_counter()
            subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(HERE.parent)})
            runs[label] = json.loads(out.read_text()) | {"process_seconds": time.perf_counter() - t}
        files = sorted((tmp / "bal").glob("call-*.txt"))
        if CERES.is_file():
            print("running Ceres ...", file=sys.stderr, flush=True)
            runs["ceres"] = {"calls": run_ceres(files, args)}
        else:
            print(f"skipped Ceres: {CERES} not built (bash bench/peers/build.sh)", file=sys.stderr)
    report(path, args, runs)


def report(path, args, runs) -> None:
    cold, warm = runs["jaxba_empty_cache"]["calls"], runs["jaxba_warm_cache"]["calls"]
    ceres = runs.get("ceres", {}).get("calls")
    print(f"\n{path.name}: {len(cold)} calls, max {args.max_iterations} iterations, capacity {args.capacity} "
          f"(growth {args.growth or 'jaxba default'})\n")
    header = "| call | cameras | points | observations | jaxba empty s | compiles | jaxba warm s | compiles | Ceres s | jaxba cost / Ceres cost - 1 |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    worst = 0.0
    for i, (c, w) in enumerate(zip(cold, warm)):
        ratio = ""
        if ceres:
            rel = c["final_cost"] / ceres[i]["final_cost"] - 1
            worst = max(worst, abs(rel))
            ratio = f"{rel:+.2e}"
        print(f"| {i} | {c['cameras']} | {c['points']} | {c['observations']} | {c['seconds']:.3f} | {c['compilations']} "
              f"| {w['seconds']:.3f} | {w['compilations']} | {ceres[i]['seconds'] if ceres else float('nan'):.3f} | {ratio} |")
    total = lambda rows, key="seconds": sum(r[key] for r in rows)
    print()
    print(f"jaxba, empty cache: {total(cold):.2f} s over the calls ({total(cold, 'compilations')} solver compilations, "
          f"{total(cold, 'compile_seconds'):.2f} s compiling), import {runs['jaxba_empty_cache']['import_seconds']:.2f} s")
    print(f"jaxba, warm cache:  {total(warm):.2f} s ({total(warm, 'compilations')} solver compilations, "
          f"{total(warm, 'cache_hits')} cache hits, {total(warm, 'trace_seconds'):.2f} s tracing, "
          f"{total(warm, 'lower_seconds'):.2f} s lowering to StableHLO)")
    rel = [c["final_cost"] / r["final_cost"] - 1 for c, r in zip(cold, ceres or [])]
    summary = {"problem": path.name, "calls": len(cold), "capacity": args.capacity, "growth": args.growth,
               "jaxba_empty_cache_seconds": total(cold), "jaxba_warm_cache_seconds": total(warm),
               "jaxba_empty_cache_compilations": total(cold, "compilations"),
               "jaxba_warm_cache_compilations": total(warm, "compilations")}
    if ceres:
        print(f"Ceres:              {total(ceres):.2f} s (its own times; {total(ceres, 'wall_seconds'):.2f} s with process start and file reading)")
        print(f"ratios to Ceres: empty cache {total(cold) / total(ceres):.2f}x, warm cache {total(warm) / total(ceres):.2f}x")
        print(f"final costs: {sum(abs(r) <= 1e-3 for r in rel)} of {len(rel)} calls within 0.1 % of Ceres'; "
              f"jaxba lower at {sum(r < -1e-3 for r in rel)}, higher at {sum(r > 1e-3 for r in rel)}; "
              f"{sum(c['result'] == 'max_iterations' for c in cold)} jaxba calls stopped at the iteration limit")
        summary |= {"ceres_seconds": total(ceres), "empty_cache_ratio": total(cold) / total(ceres),
                    "warm_cache_ratio": total(warm) / total(ceres), "largest_relative_cost_difference": worst,
                    "calls_within_0.1_percent": sum(abs(r) <= 1e-3 for r in rel)}
    if args.json:
        Path(args.json).write_text(json.dumps(summary | {"runs": runs}, indent=1))


if __name__ == "__main__":
    main()
