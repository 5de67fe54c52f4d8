"""float32 against float64 on BAL problems: iterations, rejected and non-finite steps, final cost, time.

    python bench/float32.py                        # the 8 BAL files of ../shared/data/bal
    python bench/float32.py data/problem-49-7776-pre.txt.bz2 --json out.json

Each problem is solved with the default solver in float64 (the peer) and in float32, and with
`DenseSchur` in float32 (the factorisation that float32 does not choose), in one process with
x64 on and the parameters and observations cast to the dtype; `jaxba solve --float32` (x64
off) gives the same iterations and costs. Seconds are the second (warm) run of a jitted solve.
The table reports float32's cost against float64's, relative; where float64's final cost is
below 1 (the GTSAM fixtures, which have fewer residuals than unknowns and a zero minimum), it
reports float32's final cost as a fraction of the initial cost instead.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxba  # noqa: E402
from jaxba import bal  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "bal"
CONFIGS = (("float64", None), ("float32", None), ("float32", "dense"))


def run(data, dtype: str, linear_solver) -> dict:
    problem, params = bal.to_problem(data, dtype=np.dtype(dtype), camera_pairs=True)
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.DenseSchur() if linear_solver == "dense" else None)
    solve = jax.jit(lambda p, x: jaxba.solve(p, x, solver, throw=False))
    t0 = time.perf_counter()
    jax.block_until_ready(solve(problem, params))
    t1 = time.perf_counter()
    sol = jax.block_until_ready(solve(problem, params))
    t2 = time.perf_counter()
    n = int(sol.iterations)
    steps = np.asarray(sol.history.step_norm)[1:n + 1]
    return dict(dtype=dtype, linear_solver=type(sol.linear_solver).__name__, iterations=n,
                rejected=int(n - np.asarray(sol.history.accepted)[1:n + 1].sum()),
                non_finite_steps=int((~np.isfinite(steps)).sum()), result=sol.result_name,
                initial_cost=float(sol.initial_cost), final_cost=float(sol.final_cost),
                first_run_s=t1 - t0, solve_s=t2 - t1)


def _cost(c: float) -> str:
    return f"{c:.3f}" if c > 100 else f"{c:.3g}"


def table(results: dict) -> str:
    lines = ["| problem | float64 default: iterations, final cost, solve | float32 default: iterations (rejected), "
             "final cost, solve | float32 against float64 | float32 DenseSchur: iterations (rejected, non-finite), "
             "final cost |", "|---|---|---|---|---|"]
    for name, (f64, f32, dense) in results.items():
        if f64["final_cost"] >= 1:
            versus = f"{100 * (f32['final_cost'] - f64['final_cost']) / f64['final_cost']:+.4f} %"
        else:
            versus = f"{f32['final_cost'] / f32['initial_cost']:.1e} of the initial cost"
        lines.append(
            f"| {name} | {f64['iterations']}, {_cost(f64['final_cost'])}, {f64['solve_s']:.2f} s "
            f"| {f32['iterations']} ({f32['rejected']}), {_cost(f32['final_cost'])}, {f32['solve_s']:.2f} s "
            f"| {versus} | {dense['iterations']} ({dense['rejected']}, {dense['non_finite_steps']}), "
            f"{_cost(dense['final_cost'])} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problems", nargs="*", help="BAL files (default: every BAL file in ../shared/data/bal)")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args(argv)
    paths = args.problems or sorted(str(p) for p in SHARED.glob("*.txt*"))
    if not paths:
        parser.error(f"no BAL files given, and none in {SHARED}")
    results, rows = {}, []
    for path in paths:
        data = bal.read(path)
        name = Path(path).name.removesuffix(".bz2").removesuffix(".txt")
        results[name] = [run(data, dtype, linear_solver) for dtype, linear_solver in CONFIGS]
        for row in results[name]:
            rows.append(dict(problem=name, **row))
            print(json.dumps(rows[-1]), flush=True)
    print(table(results))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
