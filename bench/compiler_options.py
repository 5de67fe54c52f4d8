"""`jaxba.compiler_options()` against XLA's defaults: one solve compiled both ways, in one process.

    python bench/compiler_options.py                 # shared BAL problems, the shipped one, coke
    python bench/compiler_options.py PROBLEM ... [--repeats 15]

`jaxba.solve` called with concrete arrays compiles with `jaxba.compiler_options()` (on CPU: no
reductions offloaded to YNNPACK). For each problem this lowers a solve of 10 forced iterations
once, compiles it with and without the options, and alternates the two: compile seconds, final
costs, and the median solve seconds. A ratio below 1 means the options are faster.
"""

import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxba  # noqa: E402
from _timing import alternate, load_problem, problems_and_repeats  # noqa: E402

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"
DEFAULTS = [SHARED / "bal" / "problem-16-22106-pre.txt.bz2", SHARED / "bal" / "problem-21-11315-pre.txt.bz2",
            HERE.parent / "data" / "problem-49-7776-pre.txt.bz2", SHARED / "colmap" / "coke-scene2mesh"]


def measure(path: Path, repeats: int) -> dict:
    problem, params = load_problem(path)
    solver = jaxba.LevenbergMarquardt(max_iterations=10, function_tolerance=0.0, gradient_tolerance=0.0,
                                      parameter_tolerance=0.0)
    lowered = jax.jit(jaxba.solve, static_argnames=("solver", "throw")).lower(problem, params, solver=solver, throw=False)
    compiled, compile_s = {}, {}
    for name, options in (("default", {}), ("jaxba", jaxba.compiler_options())):
        start = time.perf_counter()
        compiled[name] = lowered.compile(options)
        compile_s[name] = time.perf_counter() - start
    costs = {name: float(c(problem, params).final_cost) for name, c in compiled.items()}
    solves = {name: lambda c=c: c(problem, params).value for name, c in compiled.items()}
    return dict(problem=path.name, compile=compile_s, cost=costs, solve=alternate(solves, repeats))


def main():
    paths, repeats = problems_and_repeats(__doc__, DEFAULTS, "compiler_options.py")
    print(f"{jax.default_backend()}, {os.cpu_count()} cores; jaxba.compiler_options() = {jaxba.compiler_options()}\n")
    print("| problem | compile s, default | with the options | 10 iterations s, default | with the options | ratio | "
          "final cost, default | with the options |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for path in paths:
        r = measure(path, repeats)
        c, s, k = r["compile"], r["solve"], r["cost"]
        print(f"| {r['problem']} | {c['default']:.2f} | {c['jaxba']:.2f} | {s['default']:.3f} | {s['jaxba']:.3f} | "
              f"{s['jaxba'] / s['default']:.2f} | {k['default']:.10g} | {k['jaxba']:.10g} |", flush=True)


if __name__ == "__main__":
    main()
