"""XLA's full optimization against most of it off (what `jax_disable_most_optimizations` sets:
LLVM at -O0), on synthetic problems from 6 cameras up and the shipped Ladybug problem, in one
process.

    python bench/optimization_level.py [--repeats 7] [--no-fusion-emitters]

The test suite compiles with most optimizations off (tests/conftest.py) because its problems are
small and their compilations dominate it. For each problem this lowers a solve of 20 forced
iterations once, compiles it both ways (with `jaxba.compiler_options()`, and with the suite's
`--xla_cpu_use_fusion_emitters=false` under `--no-fusion-emitters`) and alternates the two:
compile seconds, the median solve seconds and the final costs. Where the compile seconds saved
exceed the solve seconds lost, a program that runs once is faster off.
"""

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jaxba  # noqa: E402
from _timing import alternate  # noqa: E402

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "problem-49-7776-pre.txt.bz2"
# The debug options jax sets for jax_disable_most_optimizations (jax/_src/compiler.py).
MOST_OFF = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def problems():
    for cameras, points in ((6, 60), (20, 500)):
        scene = jaxba.synthetic.pinhole_scene(seed=1, num_cameras=cameras, num_points=points, pixel_noise=0.5)
        problem, truth = jaxba.synthetic.pinhole_problem(scene, fixed={"cameras": [0]})
        yield f"synthetic, {cameras} cameras, {problem.num_observations} observations", problem, jaxba.synthetic.perturb(truth)
    problem, params = jaxba.bal.load(SHIPPED)
    yield SHIPPED.name, problem, params


def measure(problem, params, extra: dict, repeats: int) -> dict:
    solver = jaxba.LevenbergMarquardt(max_iterations=20, function_tolerance=0.0, gradient_tolerance=0.0,
                                      parameter_tolerance=0.0)
    lowered = jax.jit(jaxba.solve, static_argnames=("solver", "throw")).lower(problem, params, solver=solver, throw=False)
    compiled, compile_s = {}, {}
    for name, options in (("full", {}), ("most off", MOST_OFF)):
        start = time.perf_counter()
        compiled[name] = lowered.compile({**jaxba.compiler_options(), **extra, **options})
        compile_s[name] = time.perf_counter() - start
    costs = {name: float(c(problem, params).final_cost) for name, c in compiled.items()}
    solves = {name: lambda c=c: c(problem, params).value for name, c in compiled.items()}
    return dict(compile=compile_s, cost=costs, solve=alternate(solves, repeats))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--no-fusion-emitters", action="store_true",
                        help="compile both ways with --xla_cpu_use_fusion_emitters=false, as the test suite does")
    args = parser.parse_args()
    extra = {"xla_cpu_use_fusion_emitters": False} if args.no_fusion_emitters else {}
    print(f"{jax.default_backend()}, {os.cpu_count()} cores; extra options {extra}\n")
    print("| problem | compile s, full | most off | 20 iterations s, full | most off | "
          "saved - lost s | final cost, full | most off |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, problem, params in problems():
        r = measure(problem, params, extra, args.repeats)
        c, s, k = r["compile"], r["solve"], r["cost"]
        net = (c["full"] - c["most off"]) - (s["most off"] - s["full"])
        print(f"| {name} | {c['full']:.2f} | {c['most off']:.2f} | {s['full']:.3f} | {s['most off']:.3f} | "
              f"{net:+.2f} | {k['full']:.10g} | {k['most off']:.10g} |", flush=True)


if __name__ == "__main__":
    main()
