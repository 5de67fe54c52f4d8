"""Compile time of `jaxba.solve` per BAL problem and dtype: tracing and lowering, then XLA.

    python bench/compile.py                      # the shipped problem and ../shared/data/bal
    python bench/compile.py data/problem-49-7776-pre.txt.bz2 --repeats 4 --json out.json

Each problem and dtype is measured in a fresh process (x64 is a process setting), with the
automatic linear solver and the persistent compilation cache off, as `jaxba solve` compiles:
``jax.jit(jaxba.solve, ...).lower(...).compile(jaxba.compiler_options())``, repeated after ``jax.clear_caches()``; the
minimum of the repeats is reported, since compile times on a shared machine vary by 10-30 %.
To compare two commits, run this file from a `git worktree` of each, alternating.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "bal"


def measure(path: str, float32: bool, repeats: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", not float32)
    jax.config.update("jax_compilation_cache_dir", None)
    import jaxba

    problem, params = jaxba.bal.load(path, dtype="float32" if float32 else "float64")
    lowers, compiles = [], []
    for _ in range(repeats):
        jax.clear_caches()
        t0 = time.perf_counter()
        lowered = jax.jit(jaxba.solve, static_argnames=("solver", "throw")).lower(
            problem, params, solver=jaxba.LevenbergMarquardt(), throw=False)
        t1 = time.perf_counter()
        lowered.compile(jaxba.compiler_options())
        lowers.append(t1 - t0)
        compiles.append(time.perf_counter() - t1)
    solver = problem.structure.automatic_linear_solver(params.points.dtype)
    return dict(problem=Path(path).name, dtype="float32" if float32 else "float64",
                solver=type(solver).__name__, lower_s=min(lowers), compile_s=min(compiles),
                total_s=min(a + b for a, b in zip(lowers, compiles)), repeats=repeats)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problems", nargs="*", help="BAL files (default: the shipped one and ../shared/data/bal's .bz2 files)")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--dtype", choices=["float64", "float32", "both"], default="both")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        path, float32, repeats = args.child
        print(json.dumps(measure(path, float32 == "1", int(repeats))))
        return 0
    problems = args.problems or [str(ROOT / "data" / "problem-49-7776-pre.txt.bz2")] + sorted(
        str(p) for p in SHARED.glob("*.bz2"))
    if not args.problems and not SHARED.is_dir():
        print(f"{SHARED} not found: measuring the shipped problem only.", file=sys.stderr)
    dtypes = {"float64": [False], "float32": [True], "both": [False, True]}[args.dtype]
    rows = []
    print("| problem | dtype | solver | trace + lower s | XLA compile s | total s |")
    print("|---|---|---|---|---|---|")
    for path in problems:
        for float32 in dtypes:
            run = subprocess.run([sys.executable, __file__, "--child", path, "1" if float32 else "0", str(args.repeats)],
                                 capture_output=True, text=True, cwd=ROOT)
            if run.returncode != 0:
                print(f"{path}: failed\n{run.stderr[-2000:]}", file=sys.stderr)
                continue
            row = json.loads(run.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"| {row['problem']} | {row['dtype']} | {row['solver']} | {row['lower_s']:.2f} | "
                  f"{row['compile_s']:.2f} | {row['total_s']:.2f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
