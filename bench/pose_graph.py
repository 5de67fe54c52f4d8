"""jaxba against GTSAM on the shared g2o pose graphs, in the same run.

    python bench/pose_graph.py                      # the files REFERENCE.md calls dependable
    python bench/pose_graph.py intel.g2o CSAIL.g2o  # some of them
    python bench/pose_graph.py --json out.json

For each file: jaxba (`jaxba.g2o.to_problem`, the automatic linear solver, tolerances 1e-12,
at most 100 iterations; compile timed apart from a warm solve) and GTSAM 4.3's default
Levenberg-Marquardt (a prior of σ 1e-6 on the first pose, as in REFERENCE.md; the wall time of
`optimize()`), both from the file's values, in one process, one after the other. Costs are both
GTSAM's convention (½·Σ rᵀΩr). The converged reference (GTSAM's LM at tolerance 1e-12) comes
from ../shared/data/g2o/reference.json. GTSAM is optional (`pip install gtsam`); without it only
jaxba runs.
"""

import argparse
import bz2
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jaxba  # noqa: E402

G2O = Path(__file__).resolve().parents[2] / "shared" / "data" / "g2o"
DEPENDABLE = ["tinyGrid3D.g2o", "smallGrid3D.g2o", "sphere2500.g2o.bz2", "intel.g2o", "CSAIL.g2o",
              "input_M3500_g2o.g2o", "manhattan.g2o", "kitti_00.g2o"]


def run_jaxba(path, max_iterations):
    graph = jaxba.g2o.read(path)
    problem, params = jaxba.g2o.to_problem(graph)
    solver = jaxba.LevenbergMarquardt(function_tolerance=1e-12, parameter_tolerance=1e-12,
                                      max_iterations=max_iterations)
    t0 = time.perf_counter()
    compiled = jax.jit(jaxba.solve, static_argnames=("solver", "throw")).lower(
        problem, params, solver=solver, throw=False).compile()
    compile_s = time.perf_counter() - t0
    with jaxba.limit_blas_threads():
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(problem, params))
        solve_s = time.perf_counter() - t0
    return dict(kind=graph.kind, vertices=graph.num_vertices, edges=graph.num_edges,
                linear_solver=type(sol.stats.linear_solver).__name__, initial=float(sol.initial_cost),
                final=float(sol.final_cost), iterations=int(sol.iterations), result=sol.result_name,
                compile_s=compile_s, solve_s=solve_s)


def run_gtsam(path, is3d):
    try:
        import gtsam
    except ImportError:
        return None
    text_path = path
    if path.suffix == ".bz2":  # readG2o reads plain text only
        handle, name = tempfile.mkstemp(suffix=".g2o")
        with os.fdopen(handle, "wb") as f:
            f.write(bz2.decompress(path.read_bytes()))
        text_path = Path(name)
    try:
        graph, initial = gtsam.readG2o(str(text_path), is3d)
    finally:
        if text_path != path:
            text_path.unlink()
    first = min(initial.keys())
    if is3d:
        graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
    t0 = time.perf_counter()
    result = optimizer.optimize()
    seconds = time.perf_counter() - t0
    return dict(initial=graph.error(initial), final=graph.error(result), iterations=optimizer.iterations(),
                solve_s=seconds)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", default=DEPENDABLE)
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args(argv)
    if not G2O.is_dir():
        print(f"the shared g2o data ({G2O}) is not here", file=sys.stderr)
        return 1
    reference = json.loads((G2O / "reference.json").read_text())
    rows = []
    print("| file | kind | poses | edges | jaxba solver | initial (jaxba / GTSAM) | jaxba final | its | "
          "compile s | solve s | GTSAM LM final | its | s | converged reference | jaxba rel. to reference |")
    print("|---|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.files:
        path = G2O / name
        ours = run_jaxba(path, args.max_iterations)
        theirs = run_gtsam(path, ours["kind"] == "se3")
        key = name.removesuffix(".bz2").removesuffix(".g2o")
        tight = reference.get(key, {}).get("LM_tight_from_file", {}).get("final_error")
        rows.append(dict(file=name, jaxba=ours, gtsam=theirs, reference=tight))
        g = theirs or {}
        fmt = lambda x, spec: "–" if x is None else format(x, spec)
        print(f"| {name} | {ours['kind']} | {ours['vertices']} | {ours['edges']} | {ours['linear_solver']} | "
              f"{ours['initial']:.10g} / {fmt(g.get('initial'), '.10g')} | {ours['final']:.12g} | "
              f"{ours['iterations']} ({ours['result']}) | {ours['compile_s']:.2f} | {ours['solve_s']:.2f} | "
              f"{fmt(g.get('final'), '.12g')} | {fmt(g.get('iterations'), 'd')} | {fmt(g.get('solve_s'), '.3f')} | "
              f"{fmt(tight, '.12g')} | {fmt(None if tight is None else ours['final'] / tight - 1, '.1e')} |",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
