"""Memory per observation, up to the largest BAL problem's size on one machine.

    python bench/memory.py                                    # 1M, 8M and Final-13682's sizes
    python bench/memory.py --sizes 1e6 8e6 --compare          # low_memory on and off
    python bench/memory.py --sizes final --iterations 10

Each size is a seeded `jaxba.synthetic.bal_scene` problem (the ring of Snavely cameras of
`bench/scaling.py`, whose sizes it takes for ``1e6``-style arguments; ``final`` is Final-13682's
13,682 cameras and 4,456,117 points, each seen 4-9 times: 28,985,000 observations against the
real one's 28,987,644). Each is solved with `SchurPCG` (or `--linear-solver dense`) for exactly `--iterations` LM iterations
(every tolerance zero) in its own subprocess, so that the peak resident memory (``ru_maxrss``)
is that solve's: Python, the JAX runtime, generating and building the problem, compiling and
solving. Also reported: XLA's temporaries of the compiled solve (``memory_analysis``), bytes per
observation of both, the high-water mark after each phase, seconds per iteration (from a host
callback per iteration) and the cost before and after.
"""

import os

# One OpenBLAS thread: see jaxba/_blas.py (busy-waiting BLAS threads on shared cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import argparse
import json
import subprocess
import sys
from pathlib import Path

FINAL_13682 = dict(cameras=13682, points=4456117, max_views=9)


def worker(args):
    import resource
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba
    from jaxba._memory import return_freed_host_memory
    from _timing import compiled_solve

    peak_mib = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    phases = {}
    t0 = time.perf_counter()
    data, _ = jaxba.synthetic.bal_scene(args.seed, args.cameras, args.points, max_views=args.max_views)
    phases["generated"] = (time.perf_counter() - t0, peak_mib())
    t0 = time.perf_counter()
    problem, params = jaxba.bal.to_problem(data, camera_pairs=args.linear_solver == "dense")
    del data
    return_freed_host_memory()
    phases["built"] = (time.perf_counter() - t0, peak_mib())
    iteration_ends = []

    class Progress(jaxba.Monitor):
        hears_start = True  # the start's linearisation ends the first interval

        def __call__(self, info):
            iteration_ends.append(time.perf_counter())
            print(f"  iteration {int(info.iteration)}: cost {float(info.cost):.6e} at "
                  f"{iteration_ends[-1] - start[0]:.1f} s", file=sys.stderr, flush=True)

    monitor = Progress()
    solver = jaxba.LevenbergMarquardt(
        max_iterations=args.iterations, function_tolerance=0.0,
        linear_solver=jaxba.DenseSchur() if args.linear_solver == "dense" else jaxba.SchurPCG(),
        gradient_tolerance=0.0, parameter_tolerance=0.0, callback=monitor,
        low_memory={"auto": None, "on": True, "off": False}[args.low_memory])
    t0 = time.perf_counter()
    compiled = compiled_solve(problem, params, solver)
    phases["compiled"] = (time.perf_counter() - t0, peak_mib())
    analysis = compiled.memory_analysis()
    start = [time.perf_counter()]
    solution = jax.block_until_ready(compiled(problem, params))
    solve_s = time.perf_counter() - start[0]
    phases["solved"] = (solve_s, peak_mib())
    n = problem.num_observations
    # Seconds per iteration between the ends of the start's linearisation and the last one.
    ends = iteration_ends
    per_iteration = (ends[-1] - ends[0]) / (len(ends) - 1) if len(ends) > 1 else None
    costs = [float(c) for c in solution.history.cost[:int(solution.iterations) + 1]]
    print(json.dumps(dict(
        observations=n, cameras=problem.num_cameras, points=problem.num_points,
        low_memory=args.low_memory, iterations=int(solution.iterations),
        accepted=int(solution.stats.accepted_iterations),
        linear_iterations=[int(x) for x in solution.history.linear_iterations[1:int(solution.iterations) + 1]],
        initial_cost=costs[0], final_cost=costs[-1], cost_decreasing=all(b <= a for a, b in zip(costs, costs[1:])),
        solve_s=solve_s, s_per_iteration=per_iteration,
        temp_bytes=analysis.temp_size_in_bytes, argument_bytes=analysis.argument_size_in_bytes,
        phases={k: dict(seconds=s, peak_mib=m) for k, (s, m) in phases.items()},
        peak_mib=peak_mib(),
    )))


def sizes(text):
    if text == "final":
        return FINAL_13682
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from scaling import sizes_for

    cameras, points = sizes_for(float(text))
    return dict(cameras=cameras, points=points, max_views=10)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="*", default=["1e6", "8e6", "final"],
                        help="observations (1e6, ...; the cameras and points of bench/scaling.py) or 'final'")
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--compare", action="store_true",
                        help="also solve with low_memory=False (not for 'final': it does not fit)")
    parser.add_argument("--linear-solver", choices=("pcg", "dense"), default="pcg",
                        help="SchurPCG (default; the only one at Final-13682's 123k reduced unknowns) or DenseSchur")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cameras", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--points", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--max-views", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--low-memory", default="auto", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args)
    rows = []
    print("| observations | cameras | points | low_memory | iterations (accepted) | cost: start → end, decreasing | "
          "s / iteration | XLA temporaries B/obs | peak RSS GiB | peak B/obs | after generating, building, compiling GiB |")
    print("|---:|---:|---:|---|---|---|---:|---:|---:|---:|---|")
    for text in args.sizes:
        size = sizes(text)
        modes = ["auto"] + (["on", "off"] if args.compare and text != "final" else [])
        for mode in dict.fromkeys("on" if m == "auto" and args.compare else m for m in modes):
            cmd = [sys.executable, __file__, "--worker", "--cameras", str(size["cameras"]),
                   "--points", str(size["points"]), "--max-views", str(size["max_views"]),
                   "--iterations", str(args.iterations), "--seed", str(args.seed), "--low-memory", mode,
                   "--linear-solver", args.linear_solver]
            result = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
            if result.returncode != 0:
                print(f"| {text} | {size['cameras']} | {size['points']} | {mode} | failed (exit {result.returncode}) |||||||",
                      flush=True)
                continue
            row = json.loads(result.stdout.strip().splitlines()[-1])
            rows.append(row)
            n = row["observations"]
            phases = ", ".join(f"{row['phases'][k]['peak_mib'] / 1024:.1f}" for k in ("generated", "built", "compiled"))
            print(f"| {n:,} | {row['cameras']:,} | {row['points']:,} | {mode} | {row['iterations']} "
                  f"({row['accepted']}) | {row['initial_cost']:.4e} → {row['final_cost']:.4e}, "
                  f"{'yes' if row['cost_decreasing'] else 'no'} | {row['s_per_iteration']:.2f} | "
                  f"{row['temp_bytes'] / n:.0f} | {row['peak_mib'] / 1024:.2f} | "
                  f"{row['peak_mib'] * 2 ** 20 / n:.0f} | {phases} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
