"""jaxba against GTSAM on the shared g2o pose graphs, in the same run.

    python bench/pose_graph.py                      # the files REFERENCE.md calls dependable
    python bench/pose_graph.py --others             # the other six (local minima, failures)
    python bench/pose_graph.py --init chordal       # both from the chordal initialisation
    python bench/pose_graph.py intel.g2o CSAIL.g2o  # some of them
    python bench/pose_graph.py --json out.json

For each file: jaxba (`jaxba.g2o.to_problem`, `jaxba.pose_graph_solver` with the automatic
linear solver, tolerances 1e-12, at most `--max-iterations`; compile timed apart from a warm solve) and GTSAM 4.3's default
Levenberg-Marquardt (a prior of σ 1e-6 on the first pose, as in REFERENCE.md; the wall time of
`optimize()`), from the same start, in one process, one after the other. The start is the file's
values, or with `--init chordal` each library's own chordal initialisation (jaxba's
`g2o.chordal_initialization`, GTSAM's `InitializePose3.initialize` on 3-D files and `lago` on
2-D ones, where it accepts the noise models), whose time is counted in "init s". Costs are both
GTSAM's convention (½·Σ rᵀΩr). "its to 1e-6" is the iterations jaxba took to come within 1e-6
(relative) of the reference, to set beside GTSAM's count, which stops at a relative decrease of
1e-5. The converged reference (GTSAM's LM at tolerance 1e-12, from
the same start where REFERENCE.md has one, else from the file's values, marked "file") comes
from ../shared/data/g2o/reference.json. `cubicle-blockdiag` is cubicle.g2o.bz2 with the
translation-rotation blocks of its information matrices dropped, REFERENCE.md's reference for
that file, which is indefinite as written (jaxba refuses it; the row says so). GTSAM is optional
(`pip install gtsam`); without it only jaxba runs.
"""

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import jaxba  # noqa: E402
from _timing import compile_and_solve  # noqa: E402

G2O = Path(__file__).resolve().parents[2] / "shared" / "data" / "g2o"
DEPENDABLE = ["tinyGrid3D.g2o", "smallGrid3D.g2o", "sphere2500.g2o.bz2", "intel.g2o", "CSAIL.g2o",
              "input_M3500_g2o.g2o", "manhattan.g2o", "kitti_00.g2o", "cubicle-blockdiag"]
OTHERS = ["torus3D.g2o.bz2", "sphere_bignoise_vertex3.g2o.bz2", "cubicle.g2o.bz2", "input_INTEL_g2o.g2o",
          "MIT.g2o", "ais2klinik.g2o.bz2"]


def load(name):
    """The graph of a file name, or of the ``cubicle-blockdiag`` variant."""
    if name == "cubicle-blockdiag":
        graph = jaxba.g2o.read(G2O / "cubicle.g2o.bz2")
        information = graph.information.copy()
        information[:, :3, 3:] = 0.0
        information[:, 3:, :3] = 0.0
        return dataclasses.replace(graph, information=information)
    return jaxba.g2o.read(G2O / name)


def run_jaxba(graph, start, init_s, max_iterations, target):
    try:
        problem, params = jaxba.g2o.to_problem(start)
    except ValueError as error:
        return dict(kind=graph.kind, vertices=graph.num_vertices, edges=graph.num_edges, refused=str(error).split(": ", 1)[-1])
    solver = jaxba.pose_graph_solver(function_tolerance=1e-12, parameter_tolerance=1e-12,
                                     max_iterations=max_iterations)
    sol, compile_s, solve_s = compile_and_solve(problem, params, solver)
    # The iterations jaxba needed to come within 1e-6 of the reference: GTSAM's default LM stops at
    # a relative decrease of 1e-5, jaxba's tolerance here is 1e-12, so its total is not comparable.
    costs = np.asarray(sol.stats.history.cost)[:int(sol.iterations) + 1]
    close = np.flatnonzero(costs <= target * (1 + 1e-6)) if target is not None else []
    return dict(kind=graph.kind, vertices=graph.num_vertices, edges=graph.num_edges,
                iterations_to_reference=int(close[0]) if len(close) else None,
                linear_solver=type(sol.stats.linear_solver).__name__, initial=float(sol.initial_cost),
                final=float(sol.final_cost), iterations=int(sol.iterations), result=sol.result_name,
                init_s=init_s, compile_s=compile_s, solve_s=solve_s)


def run_gtsam(graph, init, jaxba_start):
    try:
        import gtsam
    except ImportError:
        return None
    is3d = graph.kind == "se3"
    handle, name = tempfile.mkstemp(suffix=".g2o")  # readG2o reads plain text only
    os.close(handle)
    try:
        jaxba.g2o.write(name, graph, overwrite=True)
        factors, initial = gtsam.readG2o(name, is3d)
    finally:
        os.unlink(name)
    first = min(initial.keys())
    if is3d:
        factors.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        factors.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    init_s, start = 0.0, "file"
    if init == "chordal":
        t0 = time.perf_counter()
        try:
            initial = gtsam.InitializePose3.initialize(factors) if is3d else gtsam.lago.initialize(factors)
            init_s, start = time.perf_counter() - t0, "own chordal" if is3d else "lago"
        except Exception as error:  # lago takes diagonal noise models only; cubicle's Ω is indefinite
            if jaxba_start is None:
                return dict(failed=f"{'InitializePose3' if is3d else 'lago'}: {str(error).splitlines()[0][:50]}")
            # From jaxba's chordal poses instead: the same start for both.
            initial = gtsam.Values()
            for key, pose in enumerate(jaxba_start.poses):
                if is3d:
                    initial.insert(key, gtsam.Pose3(gtsam.Rot3.Quaternion(*pose[:4]), gtsam.Point3(*pose[4:7])))
                else:
                    initial.insert(key, gtsam.Pose2(*pose))
            start = "jaxba's chordal"
    optimizer = gtsam.LevenbergMarquardtOptimizer(factors, initial, gtsam.LevenbergMarquardtParams())
    t0 = time.perf_counter()
    result = optimizer.optimize()
    seconds = time.perf_counter() - t0
    return dict(start=start, initial=factors.error(initial), final=factors.error(result),
                iterations=optimizer.iterations(), init_s=init_s, solve_s=seconds)


def reference_of(reference, name, init):
    """GTSAM's converged cost from the same start, else from the file's values (marked)."""
    entry = reference.get(name.removesuffix(".bz2").removesuffix(".g2o"), {})
    if init == "chordal" and "LM_tight_from_chordal" in entry:
        return entry["LM_tight_from_chordal"]["final_error"], "chordal"
    if "LM_tight_from_file" in entry:
        return entry["LM_tight_from_file"]["final_error"], "file"
    return None, ""


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*")
    parser.add_argument("--others", action="store_true", help="the files REFERENCE.md does not call dependable")
    parser.add_argument("--init", choices=("file", "chordal"), default="file")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args(argv)
    if not G2O.is_dir():
        print(f"the shared g2o data ({G2O}) is not here", file=sys.stderr)
        return 1
    files = args.files or (OTHERS if args.others else DEPENDABLE)
    reference = json.loads((G2O / "reference.json").read_text())
    rows = []
    fmt = lambda x, spec: "–" if x is None else format(x, spec)
    print(f"start: {args.init}")
    print("| file | kind | poses | edges | jaxba initial | jaxba final | its | its to 1e-6 | init s | compile s | "
          "solve s | GTSAM start | GTSAM initial | GTSAM LM final | its | init s | s | converged reference (start) | "
          "jaxba rel. to reference |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in files:
        graph = load(name)
        tight, tight_start = reference_of(reference, name, args.init)
        t0 = time.perf_counter()
        try:
            start = jaxba.g2o.chordal_initialization(graph) if args.init == "chordal" else graph
            ours = run_jaxba(graph, start, time.perf_counter() - t0, args.max_iterations, tight)
        except ValueError as error:  # cubicle's indefinite information matrices
            ours = dict(kind=graph.kind, vertices=graph.num_vertices, edges=graph.num_edges,
                        refused=str(error).split(": ", 1)[-1])
        theirs = run_gtsam(graph, args.init, start if "refused" not in ours else None) or {}
        rows.append(dict(file=name, init=args.init, jaxba=ours, gtsam=theirs, reference=tight,
                         reference_start=tight_start))
        head = f"| {name} | {ours['kind']} | {ours['vertices']} | {ours['edges']} | "
        if "refused" in ours:
            mine = f"refused: {ours['refused'][:60]} | | | | | | | "
        else:
            mine = (f"{ours['initial']:.10g} | {ours['final']:.12g} | {ours['iterations']} ({ours['result']}) | "
                    f"{fmt(ours['iterations_to_reference'], 'd')} | "
                    f"{ours['init_s']:.2f} | {ours['compile_s']:.2f} | {ours['solve_s']:.2f} | ")
        if "failed" in theirs:
            gtsam_part = f"{theirs['failed']} | | | | | | "
        else:
            gtsam_part = (f"{theirs.get('start', '–')} | {fmt(theirs.get('initial'), '.10g')} | {fmt(theirs.get('final'), '.12g')} | "
                          f"{fmt(theirs.get('iterations'), 'd')} | {fmt(theirs.get('init_s'), '.2f')} | "
                          f"{fmt(theirs.get('solve_s'), '.3f')} | ")
        relative = None if tight is None or "final" not in ours else ours["final"] / tight - 1
        print(head + mine + gtsam_part + f"{fmt(tight, '.12g')} ({tight_start}) | {fmt(relative, '.1e')} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
