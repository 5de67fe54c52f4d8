"""jaxba against pycolmap's bundle adjustment (COLMAP's, on Ceres) on the shared COLMAP models, in
the same run.

    python bench/colmap_peers.py                   # coke-scene2mesh and mouse-myhan1023
    python bench/colmap_peers.py --refine-principal-point --json out.json

Both solve the same problem: every image and point free, no gauge fixed, COLMAP's default
refinement (focal length and extra parameters refined, principal point held; ``
--refine-principal-point`` refines it in both), plain least squares, at most 100 iterations
(COLMAP's default). Each solve runs in a subprocess of its own, one after the other, so that its
peak memory (``ru_maxrss``) is its own; jaxba's compilation is timed apart from a warm solve.
The libraries alternate for ``--rounds`` rounds (3), and each one's best forced solve counts (the
other columns are the first round's): this
machine's speed moves by up to 2× for seconds at a time, which a single run of each could put
on either side (mouse-myhan1023's forced jaxba solve took 0.19 s and 0.40 s in two runs).
The final cost of both is recomputed by one function, `jaxba.cost` of jaxba's problem at the
refined model (pycolmap's written as text and read back), ``½·Σ‖r‖²`` in pixels². pycolmap is
optional (``pip install pycolmap``; only this script uses it); without it only jaxba runs.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COLMAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "colmap"
MODELS = ["coke-scene2mesh", "mouse-myhan1023"]
MAX_ITERATIONS = 100
# Iterations of the second, forced solve of each library (every tolerance zero), whose time per
# iteration does not depend on where each library's own stopping rules end the first one: jaxba
# stops mouse-myhan1023 after one iteration, whose time is mostly the start's linearisation.
FORCED_ITERATIONS = 10
FORCED_REPEATS = 3  # the forced solve's time is the best of this many, each from the model as read


def common_cost(model_dir, refined_dir, refine_principal_point):
    """``½·Σ‖r‖²`` of the refined model, by jaxba's residual on the original's problem."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba

    original = jaxba.colmap.read(model_dir)
    problem, _, index = jaxba.colmap.to_problem(original, refine_principal_point=refine_principal_point)
    refined = jaxba.colmap.read(refined_dir)
    _, params, refined_index = jaxba.colmap.to_problem(refined)
    assert (refined_index.image_ids == index.image_ids).all() and (refined_index.point_ids == index.point_ids).all()
    return float(jax.jit(jaxba.cost)(problem, params))


def run_jaxba(model_dir, refine_principal_point, out_dir):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba
    from _timing import compile_and_solve

    rec = jaxba.colmap.read(model_dir)
    problem, params, index = jaxba.colmap.to_problem(rec, refine_principal_point=refine_principal_point)
    solver = jaxba.LevenbergMarquardt(max_iterations=MAX_ITERATIONS)
    sol, compile_s, seconds = compile_and_solve(problem, params, solver)
    jaxba.colmap.write_text(out_dir, jaxba.colmap.from_params(rec, index, sol.value))
    forced = jaxba.LevenbergMarquardt(max_iterations=FORCED_ITERATIONS, function_tolerance=0.0,
                                      gradient_tolerance=0.0, parameter_tolerance=0.0)
    forced_sol, _, forced_seconds = compile_and_solve(problem, params, forced, repeats=FORCED_REPEATS)
    return dict(linear_solver=type(sol.stats.linear_solver).__name__, iterations=int(sol.iterations),
                initial_cost=float(sol.initial_cost), reported_final_cost=float(sol.final_cost),
                result=sol.result_name, compile_s=compile_s, seconds=seconds,
                forced_iterations=int(forced_sol.iterations), forced_seconds=forced_seconds)


def run_pycolmap(model_dir, refine_principal_point, out_dir):
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = refine_principal_point
    options.ceres.solver_options.max_num_iterations = MAX_ITERATIONS
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
    t0 = time.perf_counter()
    summary = adjuster.solve()
    seconds = time.perf_counter() - t0
    os.makedirs(out_dir, exist_ok=True)
    rec.write_text(str(out_dir))
    ceres = summary.ceres_summary
    solver_options = options.ceres.solver_options
    solver_options.max_num_iterations = FORCED_ITERATIONS
    solver_options.function_tolerance = solver_options.gradient_tolerance = solver_options.parameter_tolerance = 0.0
    forced_seconds = float("inf")
    for _ in range(FORCED_REPEATS):
        # Each forced solve starts again from the model as read.
        rec = pycolmap.Reconstruction(str(model_dir))
        adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
        t0 = time.perf_counter()
        forced = adjuster.solve().ceres_summary
        forced_seconds = min(forced_seconds, time.perf_counter() - t0)
    return dict(version=pycolmap.__version__, linear_solver=str(ceres.linear_solver_type_used),
                iterations=int(ceres.num_successful_steps + ceres.num_unsuccessful_steps),
                initial_cost=float(ceres.initial_cost), reported_final_cost=float(ceres.final_cost),
                result=str(ceres.termination_type), compile_s=0.0, seconds=seconds,
                forced_iterations=int(forced.num_successful_steps + forced.num_unsuccessful_steps),
                forced_seconds=forced_seconds)


def child(library, model, refine_principal_point, out_dir):
    run = run_jaxba if library == "jaxba" else run_pycolmap
    row = run(COLMAP / model, refine_principal_point, out_dir)
    row["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(row))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", default=MODELS)
    parser.add_argument("--refine-principal-point", action="store_true")
    parser.add_argument("--rounds", type=int, default=3,
                        help="runs of each library per model, alternating; each library's best forced "
                             "solve counts (default 3: this machine's speed moves by 2x for seconds at a time)")
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--child", nargs=3, metavar=("LIBRARY", "MODEL", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        return child(*args.child[:2], args.refine_principal_point, args.child[2])
    if not COLMAP.is_dir():
        print(f"the shared COLMAP data ({COLMAP}) is not here", file=sys.stderr)
        return 1
    try:
        import pycolmap  # noqa: F401 (installed or not)
        libraries = ["pycolmap", "jaxba"]
    except ImportError:
        libraries = ["jaxba"]
    rows = []
    print(f"refine principal point: {args.refine_principal_point}; at most {MAX_ITERATIONS} iterations")
    print("| model | library | linear solver | iterations | initial cost | final cost (common) | solve s | s / iteration "
          f"| s / iteration, {FORCED_ITERATIONS} forced (best of {FORCED_REPEATS} per round, {max(1, args.rounds)} rounds) "
          "| compile s | peak RSS MiB |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    notes = []
    for model in args.models:
        best = {}
        for _ in range(max(1, args.rounds)):
            for library in libraries:
                with tempfile.TemporaryDirectory() as tmp:
                    out = Path(tmp) / "refined"
                    flags = ["--refine-principal-point"] if args.refine_principal_point else []
                    done = subprocess.run([sys.executable, __file__, "--child", library, model, str(out), *flags],
                                          capture_output=True, text=True, check=True,
                                          env=os.environ | {"OPENBLAS_NUM_THREADS": "1"})
                    row = json.loads(done.stdout.strip().splitlines()[-1])
                    if library not in best:  # the first round's row is kept, and so its cost
                        row["final_cost"] = common_cost(COLMAP / model, out, args.refine_principal_point)
                per_iteration = row["forced_seconds"] / max(row["forced_iterations"], 1)
                if library not in best:
                    best[library] = dict(row, model=model, library=library, forced_per_iteration_rounds=[])
                kept = best[library]
                kept["forced_per_iteration_rounds"].append(per_iteration)
                # The first round's own solve stands (pycolmap's iteration count varies from run
                # to run); the forced solve counts at its best, with that round's figures.
                if per_iteration <= min(kept["forced_per_iteration_rounds"]):
                    kept.update(forced_per_iteration=per_iteration, forced_seconds=row["forced_seconds"],
                                forced_iterations=row["forced_iterations"])
        for library in libraries:
            row = best[library]
            rows.append(row)
            print(f"| {model} | {library} | {row['linear_solver']} | {row['iterations']} ({row['result']}) | "
                  f"{row['initial_cost']:.8g} | {row['final_cost']:.10g} | {row['seconds']:.2f} | "
                  f"{row['seconds'] / max(row['iterations'], 1):.3f} | "
                  f"{row['forced_per_iteration']:.3f} | {row['compile_s']:.2f} | "
                  f"{row['peak_rss_mib']:.0f} |", flush=True)
            notes.append(f"{model}, {library}: forced s / iteration in each round "
                         + ", ".join(f"{t:.3f}" for t in row["forced_per_iteration_rounds"]))
        if len(best) == 2:
            ratio = best["jaxba"]["forced_per_iteration"] / best["pycolmap"]["forced_per_iteration"]
            notes.append(f"{model}: jaxba / pycolmap, forced s / iteration (each library's best): {ratio:.2f}")
    print()
    for note in notes:
        print(f"- {note}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
