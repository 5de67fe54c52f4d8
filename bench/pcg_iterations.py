"""PCG iterations per Levenberg-Marquardt step: jaxba's SchurPCG against Ceres' ITERATIVE_SCHUR,
in the same run, on shared BAL problems and COLMAP models.

    python bench/pcg_iterations.py                       # problem-49, problem-16, coke, mouse
    python bench/pcg_iterations.py mouse-myhan1023 --iterations 20 --json out.json
    python bench/pcg_iterations.py coke-scene2mesh --cluster 16   # + the cluster experiment

Every solve takes the same number of Levenberg-Marquardt steps (``--iterations``, 10; every
tolerance zero, so that no stopping rule ends one early) from the input, with the forcing
tolerance eta = 0.1 of both libraries (Nash and Sofer's test on the quadratic model, the same
in both) and at most 500 PCG iterations per step. The rows list the PCG iterations of every
step, their total, the final cost and the seconds of the whole solve (jaxba's warm, compiled
once before).

- BAL: `bench/peers/build/ceres_bal` (``bash bench/peers/build.sh``) with SCHUR_JACOBI, the
  BAL example's setting; both libraries parameterise the cameras alike (angle-axis), so the
  systems, and the iteration counts, agree step by step.
- COLMAP: pycolmap's bundle adjuster (COLMAP's default refinement: focal length and extra
  parameters refined, principal point held) with ITERATIVE_SCHUR and SCHUR_JACOBI,
  CLUSTER_JACOBI and CLUSTER_TRIDIAGONAL (visibility-based, canonical views); its per-step
  linear iterations are read from Ceres' per-iteration log. COLMAP perturbs poses in its own
  tangent (quaternion manifold) and jaxba in angle-axis coordinates, so the damping, the
  trust-region radii and the systems differ from the first step on: compare totals and trends,
  not single steps. jaxba runs twice: its preconditioner (each camera joined with its own
  intrinsics row where every image has its camera, `_schur.BlockJacobi`) and the plain
  per-row blocks (``schur-jacobi``, Ceres' SCHUR_JACOBI).
- ``--cluster K``: an experiment, not a library feature: a cluster-Jacobi preconditioner defined
  here (the diagonal ``6K×6K`` blocks of ``S`` over cameras ``[iK, (i+1)K)`` in input order,
  formed from the camera-pair blocks of the dense path, on top of jaxba's blocks for the rest),
  on problems that carry camera-pair lists.

Ceres runs with 2 threads; jaxba with BLAS limited to 1 thread (as `jaxba solve` does).
"""

import argparse
import dataclasses
import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
CERES = ROOT / "bench" / "peers" / "build" / "ceres_bal"
DEFAULT = ["problem-49-7776-pre", "problem-16-22106-pre", "coke-scene2mesh", "mouse-myhan1023"]
MAX_PCG = 500
ETA = 0.1
THREADS = 2


def bal_path(name):
    path = SHARED / "bal" / f"{name}.txt.bz2"
    return path if path.exists() else SHARED / "bal" / f"{name}.txt"


def is_colmap(name):
    return (SHARED / "colmap" / name).is_dir()


def jaxba_rows(name, iterations, clusters):
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba

    if is_colmap(name):
        rec = jaxba.colmap.read(SHARED / "colmap" / name)
        problem, params, _ = jaxba.colmap.to_problem(rec, refine_principal_point=False,
                                                      camera_pairs=bool(clusters))
    else:
        problem, params = jaxba.bal.load(bal_path(name), camera_pairs=bool(clusters))
    variants = [("jaxba", "SchurPCG", problem, jaxba.SchurPCG(eta=ETA, max_iterations=MAX_PCG))]
    if problem.camera_owned_groups:
        plain = dataclasses.replace(problem, camera_owned_groups=())
        variants.append(("jaxba", "SchurPCG, schur-jacobi", plain, jaxba.SchurPCG(eta=ETA, max_iterations=MAX_PCG)))
    for size in clusters:
        variants.append(("jaxba", f"SchurPCG, cluster-jacobi {size} (experiment)", problem,
                         cluster_jacobi_pcg(size)))
    rows = []
    for library, solver_name, p, linear_solver in variants:
        solver = jaxba.LevenbergMarquardt(max_iterations=iterations, function_tolerance=0.0, gradient_tolerance=0.0,
                                          parameter_tolerance=0.0, linear_solver=linear_solver)
        solve = jax.jit(lambda p, x: jaxba.solve(p, x, solver))
        jax.block_until_ready(solve(p, params))
        t0 = time.perf_counter()
        sol = jax.block_until_ready(solve(p, params))
        seconds = time.perf_counter() - t0
        steps = int(sol.iterations)
        history = sol.stats.history
        rows.append(dict(library=library, solver=solver_name, final_cost=float(sol.final_cost), seconds=seconds,
                         pcg=[int(n) for n in history.linear_iterations[1:steps + 1]],
                         accepted=[bool(a) for a in history.accepted[1:steps + 1]]))
    return rows


def cluster_jacobi_pcg(size):
    """SchurPCG whose camera blocks are the diagonal blocks of S over clusters of `size`
    consecutive cameras (the experiment of ``--cluster``; uses jaxba's internals)."""
    from typing import ClassVar

    import jax
    import jax.numpy as jnp
    import jaxba
    from jaxba._schur import _camera_pair_blocks

    from jaxba._schur import ReducedSystem

    class ClusterJacobiSystem(ReducedSystem):
        def block_jacobi(self):
            system = self
            # The groups' rows keep their own blocks (not joined with the cameras), so that the
            # preconditioner stays one symmetric block-diagonal matrix.
            group_inverses = [jnp.linalg.inv(D) for D in system.diagonal_blocks()[1:]]
            n_cam, dc = system.blocks[0].rows, system.blocks[0].dim
            n_clusters = -(-n_cam // size)
            padded = n_clusters * size
            pairs = system.camera_pairs
            row, col = pairs.block_row, pairs.block_col
            same = (row // size) == (col // size)
            X = jnp.zeros((n_clusters, size, size, dc, dc), system.b[0].dtype)
            X = X.at[row // size, row % size, col % size].add(jnp.where(same[:, None, None], _camera_pair_blocks(system), 0.0))
            S = -(X + jnp.transpose(X, (0, 2, 1, 4, 3)))
            diagonal = jnp.concatenate([system.diagonal_blocks()[0],
                                        jnp.broadcast_to(jnp.eye(dc, dtype=S.dtype), (padded - n_cam, dc, dc))])
            k = jnp.arange(padded)
            S = S.at[k // size, k % size, k % size].add(diagonal)
            factor = jnp.linalg.cholesky(jnp.transpose(S, (0, 1, 3, 2, 4)).reshape(n_clusters, size * dc, size * dc))

            def apply(r):
                z = [None] + [jnp.einsum("rij,rj->ri", P, r_b) for P, r_b in zip(group_inverses, r[1:])]
                r0 = jnp.concatenate([r[0], jnp.zeros((padded - n_cam, dc), r[0].dtype)]).reshape(n_clusters, -1)
                y = jax.vmap(lambda L, v: jax.scipy.linalg.cho_solve((L, True), v))(factor, r0)
                z[0] = y.reshape(padded, dc)[:n_cam]
                return tuple(z)
            return apply

    class ClusterJacobiPCG(jaxba.SchurPCG):
        needs_camera_pairs: ClassVar[bool] = True

        def solve(self, system):
            fields = {f.name: getattr(system, f.name) for f in dataclasses.fields(system)}
            return super().solve(ClusterJacobiSystem(**fields))

    return ClusterJacobiPCG(eta=ETA, max_iterations=MAX_PCG)


def ceres_bal_row(name, iterations):
    if not CERES.exists():
        print(f"skipped Ceres on {name}: {CERES} not built (bash bench/peers/build.sh)", file=sys.stderr)
        return []
    path = bal_path(name)
    with tempfile.TemporaryDirectory() as tmp:
        if path.suffix == ".bz2":
            import bz2

            text = Path(tmp) / path.stem
            text.write_bytes(bz2.decompress(path.read_bytes()))
            path = text
        done = subprocess.run([str(CERES), str(path), "--linear-solver", "iterative_schur", "--max-iterations",
                               str(iterations), "--function-tolerance", "0", "--gradient-tolerance", "0",
                               "--parameter-tolerance", "0", "--threads", str(THREADS), "--eta", str(ETA)],
                              capture_output=True, text=True, check=True)
    info = json.loads(done.stdout.strip().splitlines()[-1])
    trace = info["trace"][1:]
    return [dict(library=f"Ceres {info['ceres_version']}", solver=f"ITERATIVE_SCHUR, {info['preconditioner']}",
                 final_cost=info["final_cost"], seconds=info["solve_seconds"],
                 pcg=[step[3] for step in trace], accepted=[step[2] for step in trace])]


def pycolmap_row(name, iterations, preconditioner):
    """Runs in a child process: Ceres' per-iteration log goes to this process's stderr."""
    import pycolmap

    ceres = pycolmap._core.pyceres
    rec = pycolmap.Reconstruction(str(SHARED / "colmap" / name))
    options = pycolmap.BundleAdjustmentOptions()
    options.ceres.auto_select_solver_type = False
    solver_options = options.ceres.solver_options
    solver_options.max_num_iterations = iterations
    solver_options.function_tolerance = solver_options.gradient_tolerance = solver_options.parameter_tolerance = 0.0
    solver_options.linear_solver_type = ceres.LinearSolverType.ITERATIVE_SCHUR
    solver_options.preconditioner_type = getattr(ceres.PreconditionerType, preconditioner)
    solver_options.max_linear_solver_iterations = MAX_PCG
    solver_options.eta = ETA
    solver_options.num_threads = THREADS
    solver_options.logging_type = ceres.LoggingType.PER_MINIMIZER_ITERATION
    pycolmap.logging.verbose_level = 1
    pycolmap.logging.logtostderr = True
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)
    t0 = time.perf_counter()
    summary = adjuster.solve().ceres_summary
    seconds = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        rec.write_text(tmp)
        final_cost = common_cost(name, tmp)
    return dict(library=f"pycolmap {pycolmap.__version__}", solver=f"ITERATIVE_SCHUR, {summary.preconditioner_type_used.name}",
                final_cost=final_cost, reported_final_cost=float(summary.final_cost), seconds=seconds)


def common_cost(name, refined_dir):
    """``½·Σ‖r‖²`` of a refined COLMAP model by jaxba's residual (as `colmap_peers.py`)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxba

    _, params, _ = jaxba.colmap.to_problem(jaxba.colmap.read(refined_dir))
    problem, _, _ = jaxba.colmap.to_problem(jaxba.colmap.read(SHARED / "colmap" / name), refine_principal_point=False)
    return float(jax.jit(jaxba.cost)(problem, params))


# One line of Ceres' per-iteration log: iteration, cost, ..., the linear iterations in column 8.
LOG_LINE = re.compile(r"\]\s+(\d+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\d+)\s")


def pycolmap_rows(name, iterations):
    if importlib.util.find_spec("pycolmap") is None:
        print(f"skipped pycolmap on {name}: not installed (pip install pycolmap)", file=sys.stderr)
        return []
    rows = []
    for preconditioner in ("SCHUR_JACOBI", "CLUSTER_JACOBI", "CLUSTER_TRIDIAGONAL"):
        done = subprocess.run([sys.executable, __file__, name, "--iterations", str(iterations), "--child", preconditioner],
                              capture_output=True, text=True, check=True)
        row = json.loads(done.stdout.strip().splitlines()[-1])
        steps = [(int(m.group(1)), float(m.group(6)), int(m.group(8))) for m in map(LOG_LINE.search, done.stderr.splitlines())
                 if m and "callbacks" in m.string]
        row["pcg"] = [n for i, _, n in steps if i > 0]
        row["accepted"] = [ratio > 1e-3 for i, ratio, _ in steps if i > 0]  # Ceres' min_relative_decrease
        rows.append(row)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("problems", nargs="*", default=DEFAULT)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--cluster", type=int, action="append", default=[], metavar="K",
                        help="also the cluster-Jacobi experiment with clusters of K cameras (repeatable)")
    parser.add_argument("--json", metavar="PATH")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(pycolmap_row(args.problems[0], args.iterations, args.child)))
        return 0
    missing = [name for name in args.problems if not is_colmap(name) and not bal_path(name).exists()]
    if missing:
        print(f"not found in {SHARED}/bal or {SHARED}/colmap: {', '.join(missing)}", file=sys.stderr)
        return 1
    print(f"{args.iterations} Levenberg-Marquardt steps, eta {ETA}, at most {MAX_PCG} PCG iterations per step")
    print("| problem | library | solver | PCG iterations per step (rejected step *) | total | final cost | seconds |")
    print("|---|---|---|---|---:|---:|---:|")
    rows = []
    for name in args.problems:
        peers = pycolmap_rows(name, args.iterations) if is_colmap(name) else ceres_bal_row(name, args.iterations)
        for row in peers + jaxba_rows(name, args.iterations, args.cluster):
            row["problem"] = name
            rows.append(row)
            steps = " ".join(f"{n}{'' if ok else '*'}" for n, ok in zip(row["pcg"], row["accepted"]))
            print(f"| {name} | {row['library']} | {row['solver']} | {steps} | {sum(row['pcg'])} | "
                  f"{row['final_cost']:.10g} | {row['seconds']:.2f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
