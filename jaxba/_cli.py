"""The command line: ``jaxba solve FILE`` (also ``python -m jaxba solve FILE``)."""

import argparse
import contextlib
import json
import math
import os
import sys
import time
from pathlib import Path

from ._files import transaction
from ._memory import return_freed_host_memory
from ._report import HEADER, iteration_line
from ._solve import Monitor, result_name


class _Monitor(Monitor):
    """Prints one line per iteration, the start first as iteration 0 (as Ceres does), and
    times the phases of each iteration."""

    hears_start = True

    def __init__(self, stream, start_time, quiet=False, verbose=False):
        self.stream = stream
        self.start_time = start_time
        self.quiet = quiet
        self.verbose = verbose  # two more columns: this iteration's linear solve and evaluation
        self.reset(start_time)

    def reset(self, start_time):
        self.start_time = start_time
        self.linear_solve_seconds = self.evaluation_seconds = 0.0
        self._last = None
        self._iteration_phases = (0.0, 0.0)

    def iteration_started(self):
        self._last = time.perf_counter()

    def linear_solve_finished(self):
        now = time.perf_counter()
        if self._last is not None:
            self.linear_solve_seconds += now - self._last
            self._iteration_phases = (now - self._last, 0.0)
        self._last = now

    def __call__(self, info):
        now = time.perf_counter()
        if self._last is not None:
            self.evaluation_seconds += now - self._last
            self._iteration_phases = (self._iteration_phases[0], now - self._last)
        self._last = None
        if not self.quiet:
            line = iteration_line(info, now - self.start_time)
            if self.verbose:
                line += " {:8.3f} {:8.3f}".format(*self._iteration_phases)
            print(line, file=self.stream, flush=True)
        self._iteration_phases = (0.0, 0.0)


def _parser():
    from . import __version__

    parser = argparse.ArgumentParser(prog="jaxba", description="Bundle adjustment in JAX.")
    parser.add_argument("--version", action="version", version=f"jaxba {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("solve", help="refine a BAL problem, a COLMAP model or a g2o pose graph by "
                                     "Levenberg-Marquardt")
    p.add_argument("file", help="a BAL file (plain, .bz2 or .gz), a COLMAP model directory "
                                "(cameras/images/points3D, and rigs/frames since COLMAP 3.12, .bin or "
                                ".txt), or a g2o pose graph "
                                "(.g2o, .g2o.bz2, .g2o.gz: SE(3) or SE(2) poses and edges)")
    p.add_argument("--linear-solver", choices=["auto", "pcg", "dense", "sparse"], default="auto",
                   help="Schur-complement PCG, dense Cholesky of the reduced camera matrix, its "
                        "sparse factorisation (SuperLU; pose graphs and BAL files only, whose only "
                        "reduced unknowns are the cameras), or chosen by size (default: sparse for a "
                        "g2o pose graph, else dense up to 5000 reduced unknowns in float64, else PCG)")
    p.add_argument("--max-iterations", type=int, default=50, metavar="N",
                   help="Levenberg-Marquardt iterations, accepted and rejected together, as Ceres "
                        "counts them (default 50)")
    p.add_argument("--function-tolerance", type=_tolerance, default=1e-6, metavar="X",
                   help="stop when a step changes the cost by at most X times the cost (default 1e-6)")
    p.add_argument("--gradient-tolerance", type=_tolerance, default=1e-10, metavar="X",
                   help="stop when the largest gradient entry is at most X (default 1e-10)")
    p.add_argument("--parameter-tolerance", type=_tolerance, default=1e-8, metavar="X",
                   help="stop when the step is at most X times the free parameters' norm "
                        "(default 1e-8)")
    p.add_argument("--loss", type=_loss, default=None, metavar="NAME[:SCALE]",
                   help="robust loss on each observation's squared pixel error: "
                        + ", ".join(_LOSSES) + " (SCALE in pixels, squared pixels for arctan as in Ceres; default 1; Ceres' "
                        "bundle_adjuster --robustify is huber:1); default: plain least squares")
    p.add_argument("--pose", choices=["angle-axis", "se3"], default="angle-axis",
                   help="BAL: keep the cameras' angle-axis rotations and update them by addition, "
                        "as Ceres' BAL example does, or store quaternions and retract on SE(3) "
                        "(default angle-axis)")
    for name, what in (("rotation", "each camera's angle-axis rotation, in radians"),
                       ("translation", "each camera centre"), ("points", "each point")):
        p.add_argument(f"--perturb-{name}", type=_non_negative, default=0.0, metavar="SIGMA",
                       help=f"BAL: add Gaussian noise of standard deviation SIGMA to {what} "
                            f"before the solve, as Ceres' bundle_adjuster does (default 0)")
    p.add_argument("--seed", type=_non_negative_int, default=0,
                   help="seed of the --perturb-* noise (default 0; used only with a --perturb-* option)")
    p.add_argument("--eta", type=_forcing_tolerance, default=None,
                   help="PCG forcing tolerance, in (0, 1] (default 0.1 in float64, 0.01 in float32; used "
                        "only where PCG solves: --linear-solver pcg, or auto on a large or float32 problem)")
    p.add_argument("--float32", action="store_true", help="solve in float32 instead of float64")
    p.add_argument("--json", action="store_true",
                   help="print one JSON summary on standard output (progress goes to stderr)")
    p.add_argument("--output", metavar="DIR",
                   help="write the refined problem (BAL file, COLMAP model in the input's format, "
                        "or g2o file), its points (PLY, with colours from COLMAP; none for g2o) and its "
                        "camera centres or poses (PLY) into DIR; nothing is overwritten")
    p.add_argument("--init", choices=["file", "chordal"], default="file",
                   help="g2o: start from the file's poses, or from the chordal initialisation "
                        "(rotations estimated globally, then translations; jaxba.g2o."
                        "chordal_initialization), which avoids the local minima and slow "
                        "convergence of some graphs from their odometry (default file)")
    p.add_argument("--fix-intrinsics", action="store_true",
                   help="COLMAP: hold the intrinsics fixed (they are refined by default)")
    for kind, what in (("focal-length", "the focal lengths (f, or fx and fy)"),
                       ("principal-point", "the principal points (cx, cy)"),
                       ("extra-params", "the extra (distortion) parameters (k1, k2, p1, p2, ...: every model's own)")):
        p.add_argument(f"--fix-{kind}", action="store_true",
                       help=f"COLMAP: hold {what} of every camera, as COLMAP's "
                            f"BundleAdjustmentOptions.refine_{kind.replace('-', '_')} = false does "
                            "(COLMAP's own default holds the principal point)")
    p.add_argument("--fix-sensor-from-rig", action="store_true",
                   help="COLMAP 3.12+ rigs: hold every camera's pose in its rig (a calibrated rig), as "
                        "COLMAP's BundleAdjustmentOptions.refine_sensor_from_rig = false does; by default "
                        "they are refined, shared by the rig's frames")
    p.add_argument("--normalize", action="store_true",
                   help="BAL: solve the scene moved and scaled as Ceres' BALProblem::Normalize does "
                        "(median point at the origin, points' median absolute deviation 100) and map "
                        "the result back; for large (e.g. georeferenced) coordinates, where the plain "
                        "solve stalls")
    p.add_argument("--time-limit", type=_non_negative, default=None, metavar="SECONDS",
                   help="stop once SECONDS of solving have passed (compilation not counted), after "
                        "the iteration under way, with termination TIME_LIMIT (Ceres' "
                        "--max_solver_time_in_seconds); the clock is read through a host callback, "
                        "so this solver is compiled afresh, not kept in the compilation cache "
                        "(default: no limit)")
    talk = p.add_mutually_exclusive_group()
    talk.add_argument("--quiet", action="store_true", help="no per-iteration lines")
    talk.add_argument("--verbose", action="store_true",
                      help="also print the solver's settings and the reduced system's size before "
                           "the solve, each iteration's linear-solve and evaluation seconds "
                           "(lin_s, eval_s; when the lines are live), and the BLAS threads")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--compilation-cache", metavar="DIR", default=_default_cache_dir(),
                       help="keep compiled solvers in DIR (JAX's persistent compilation cache), so "
                            "that a later run on a problem of the same sizes loads its solver "
                            "instead of compiling it; default $JAXBA_COMPILATION_CACHE, else "
                            "$XDG_CACHE_HOME/jaxba/xla (~/.cache/jaxba/xla). The solve then runs "
                            "without host callbacks (JAX does not keep executables that have "
                            "them): the iteration lines are printed after it, without times")
    cache.add_argument("--no-compilation-cache", dest="compilation_cache", action="store_const",
                       const=None, help="compile afresh and keep nothing; the iteration lines are "
                                        "then printed live, with times and phase timings")
    p.add_argument("--size-class", action="store_true",
                   help="pad the problem to its size class first (every size rounded up by at "
                        "most 50%%, exactly: padded rows are fixed and padded observations weigh "
                        "nothing), so that problems of one class share one compiled solver in the "
                        "cache; for a pipeline that solves many problems of similar sizes (a single "
                        "solve is slower: problem-49 took 1.6-2.0 s padded against 1.2 s)")
    p.add_argument("--blas-threads", type=_positive_int, default=_default_blas_threads(),
                   help="threads of the BLAS behind jax's CPU LAPACK (the DenseSchur "
                        "factorisation) during the solve; default $OPENBLAS_NUM_THREADS if set, "
                        "else 1 (OpenBLAS threads busy-wait and slow the solve on shared cores)")
    return parser


@contextlib.contextmanager
def _jax_config_restored():
    """JAX's global settings as the caller had them, after `main` (which sets x64 and the
    compilation cache for its solve): called in-process, it must not leave them changed."""
    import jax

    names = ("jax_enable_x64", "jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    saved = {name: getattr(jax.config, name) for name in names}
    try:
        yield
    finally:
        for name, value in saved.items():
            jax.config.update(name, value)


def _default_cache_dir():
    explicit = os.environ.get("JAXBA_COMPILATION_CACHE")
    if explicit:
        return explicit
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxba", "xla")


_LOSSES = ("huber", "soft-l1", "cauchy", "arctan", "tukey")


def _loss(text):
    """``NAME[:SCALE]`` as ``(name, scale)``, checked; the loss object is made after jax's
    precision is set."""
    name, _, scale = text.partition(":")
    if name not in _LOSSES:
        raise argparse.ArgumentTypeError(f"unknown loss {name!r}; choose one of {', '.join(_LOSSES)}")
    try:
        value = float(scale) if scale else 1.0
    except ValueError:
        raise argparse.ArgumentTypeError(f"the scale in {text!r} is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"the scale in {text!r} must be a positive number")
    return name, value


def _loss_object(spec):
    import jaxba

    if spec is None:
        return None
    name, scale = spec
    kinds = {"huber": jaxba.HuberLoss, "soft-l1": jaxba.SoftL1Loss, "cauchy": jaxba.CauchyLoss,
             "arctan": jaxba.ArctanLoss, "tukey": jaxba.TukeyLoss}
    return kinds[name](scale)


# argparse names a type's function in its own message ("invalid _positive_int value"), so
# each type raises ArgumentTypeError itself, which argparse prints after the option's name.
def _number(text, kind=float):
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _non_negative(text):
    value = _number(text)
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text}")
    return value


def _tolerance(text):
    value = _number(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 turns the test off), got {text}")
    return value


def _forcing_tolerance(text):
    value = _number(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1], got {text}")
    return value


def _positive_int(text):
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _non_negative_int(text):
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _default_blas_threads():
    value = os.environ.get("OPENBLAS_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) >= 1 else 1


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        with _jax_config_restored():
            return _solve(args)
    except (ValueError, TypeError, OSError) as e:
        # Bad input, an unwritable --output, an unreadable file: one line, no traceback.
        print(f"jaxba: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxba: interrupted.", file=sys.stderr)
        return 130
    except Exception as e:  # an internal error: one line, the traceback on request
        if os.environ.get("JAXBA_DEBUG"):
            raise
        print(f"jaxba: internal error: {type(e).__name__}: {e} (set JAXBA_DEBUG=1 for the "
              f"traceback)", file=sys.stderr)
        return 1


def _output_paths(args):
    if args.output is None:
        return None
    out_dir = Path(args.output)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--output {out_dir}: exists and is not a directory.")
    if out_dir.is_symlink() and not out_dir.exists():
        raise ValueError(f"--output {out_dir}: is a symbolic link to nothing ({os.readlink(out_dir)}); "
                         f"give a directory, or a name that does not exist yet.")
    source = Path(args.file).resolve()
    stem = source.name
    for suffix in (".bz2", ".gz", ".txt", ".g2o"):
        stem = stem.removesuffix(suffix)
    if source.is_dir() and stem.isdigit():
        stem = f"{source.parent.name}-{stem}"  # COLMAP's sparse/0: sparse-0-refined, not 0-refined
    pose_graph = _is_g2o(source)
    refined = out_dir / (f"{stem}-refined" if source.is_dir() else
                         f"{stem}-refined.g2o" if pose_graph else f"{stem}-refined.txt")
    # A pose graph has no points: its poses' positions go to the cameras' PLY.
    ply_path = None if pose_graph else out_dir / f"{stem}-points.ply"
    cameras_path = out_dir / (f"{stem}-poses.ply" if pose_graph else f"{stem}-cameras.ply")
    for path in (p for p in (refined, ply_path, cameras_path) if p is not None):
        if path.resolve() == source:
            raise ValueError(f"--output would overwrite the input {source}.")
        if os.path.lexists(path):
            raise FileExistsError(f"{path}: already exists; choose another --output directory.")
    # Checked before the solve, so that a long solve is never lost to an unwritable destination.
    existing = out_dir
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--output {out_dir}: cannot be created or written ({existing} is not a "
                         f"writable directory).")
    return out_dir, refined, ply_path, cameras_path


def _is_g2o(path) -> bool:
    name = Path(path).name.lower()
    return any(name.endswith(suffix) for suffix in (".g2o", ".g2o.bz2", ".g2o.gz"))


def _perturbation(args):
    """The --perturb-* sigmas and --seed as a dict, or None when no noise is asked for."""
    sigmas = {"rotation": args.perturb_rotation, "translation": args.perturb_translation,
              "points": args.perturb_points}
    return {**sigmas, "seed": args.seed} if any(sigmas.values()) else None


def _model_directory(file):
    """`file`, or for a directory that holds no COLMAP model but exactly one folder that does
    (COLMAP's ``sparse/`` above ``sparse/0``), that folder, with a note."""
    from .colmap._io import holds_model_files

    path = Path(file)
    if not path.is_dir() or holds_model_files(path):
        return file
    models = sorted(p for p in path.iterdir() if p.is_dir() and holds_model_files(p))
    if len(models) == 1:
        print(f"note: {path} holds no model; solving the one below it, {models[0]}.", file=sys.stderr, flush=True)
        return str(models[0])
    if models:
        raise ValueError(f"{path}: holds {len(models)} COLMAP models ({', '.join(p.name for p in models)}); "
                         f"give one of them.")
    return file


# bal.offset_ratio above which the command line suggests --normalize: the shared BAL problems
# lie at 1.3-1.8, and problem-49 moved 1e4 away (ratio 5.7e3) already stalled.
_FAR_FROM_THE_ORIGIN = 100.0


def _load(args):
    """``(problem, params, counts, write)`` for a BAL file or a COLMAP model directory;
    ``write(outputs, params)`` writes the refined result and returns what it wrote."""
    import numpy as np

    from jaxba import bal, colmap, ply
    from jaxba.colmap._io import model_format

    pairs = {"auto": "auto", "dense": True, "sparse": True, "pcg": False}[args.linear_solver]
    dtype = np.float32 if args.float32 else np.float64
    path = Path(args.file)
    if _is_g2o(path) and not path.is_dir():
        return _load_g2o(args, path, dtype)
    if args.init != "file":
        raise ValueError(f"--init {args.init}: g2o pose graphs only.")
    if path.is_dir():
        bal_only = [flag for flag, given in (
            ("--normalize", args.normalize), ("--pose se3", args.pose != "angle-axis"),
            ("--perturb-rotation", args.perturb_rotation), ("--perturb-translation", args.perturb_translation),
            ("--perturb-points", args.perturb_points)) if given]
        if bal_only:
            raise ValueError(f"{', '.join(bal_only)}: BAL files only; a COLMAP model's images are "
                             f"SE(3) poses already (recentre or perturb the model before solving it).")
        if args.linear_solver == "sparse":
            raise ValueError("--linear-solver sparse: solves problems whose only reduced unknowns are the cameras "
                             "(BAL files, pose graphs); a COLMAP model's intrinsics are reduced unknowns too, fixed "
                             "or not. Use --linear-solver dense or pcg.")
        binary = model_format(path) == "binary"
        rec = colmap.read(path, format="binary" if binary else "text")
        problem, params, index = colmap.to_problem(
            rec, refine_intrinsics=not args.fix_intrinsics, refine_focal_length=not args.fix_focal_length,
            refine_principal_point=not args.fix_principal_point, refine_extra_params=not args.fix_extra_params,
            refine_sensor_from_rig=not args.fix_sensor_from_rig, camera_pairs=pairs, dtype=dtype,
            loss=_loss_object(args.loss))
        used_cameras = {image.camera_id for image in rec.images.values()}
        counts = dict(images=len(rec.images), cameras=len(used_cameras), points=len(rec.points3D),
                      observations=rec.num_observations, residuals=2 * rec.num_observations)
        if index.frame_ids is not None:  # a rig problem: its camera rows are frames
            counts.update(frames=int(index.frame_ids.size), rigs=len(set(index.sensors[:, 0].tolist())))
        # Popped by _solve, for the per-image reprojection errors: each observation's image.
        counts["_image_of_observation"] = (index.observations[:, 0].copy(),
                                           {i: rec.images[i].name for i in rec.images})

        def write(outputs, solution_params):
            out_dir, model_dir, ply_path, cameras_path = outputs
            result = colmap.from_params(rec, index, solution_params)
            (colmap.write_binary if binary else colmap.write_text)(model_dir, result)
            colours = np.stack([rec.points3D[int(i)].rgb for i in index.point_ids])
            ply.write_points(ply_path, np.asarray(solution_params.points), colours)
            ply.write_cameras(cameras_path, colmap.camera_centers(result))
            return {"output_model": str(model_dir), "output_ply": str(ply_path),
                    "output_cameras_ply": str(cameras_path)}

        return problem, params, counts, write

    colmap_only = [flag for flag, given in _colmap_flags(args) if given]
    if colmap_only:
        raise ValueError(f"{', '.join(colmap_only)}: COLMAP models only (BAL cameras hold f, k1, k2 in the "
                         f"camera rows, and BAL has no rigs).")
    data = bal.read(path)
    ratio = bal.offset_ratio(data)
    if not args.normalize and ratio > _FAR_FROM_THE_ORIGIN:
        print(f"note: the scene's median point lies {ratio:.3g} times the points' spread from the "
              "origin; Levenberg-Marquardt converges poorly in such coordinates (problem-49 moved "
              "1e4 away stopped 1.3% above its optimum): --normalize solves it recentred.",
              file=sys.stderr, flush=True)
    solved = bal.normalize(data) if args.normalize else data
    if _perturbation(args):
        # After normalising, as Ceres' bundle_adjuster does, so that the sigmas are in its units.
        solved = bal.perturb(solved, args.seed, rotation_sigma=args.perturb_rotation,
                             translation_sigma=args.perturb_translation, point_sigma=args.perturb_points)
    problem, params = bal.to_problem(solved, pose=args.pose.replace("-", "_"), camera_pairs=pairs,
                                     dtype=dtype, loss=_loss_object(args.loss))
    counts = dict(cameras=data.num_cameras, points=data.num_points, observations=data.num_observations)

    def write(outputs, solution_params):
        out_dir, bal_path, ply_path, cameras_path = outputs
        result = bal.from_params(problem, solution_params)
        if args.normalize:
            result = bal.denormalize(result, data)
        bal.write(bal_path, result)
        ply.write_points(ply_path, result.points)
        ply.write_cameras(cameras_path, bal.camera_centers(result.cameras))
        return {"output_bal": str(bal_path), "output_ply": str(ply_path),
                "output_cameras_ply": str(cameras_path)}

    return problem, params, counts, write


def _colmap_flags(args):
    """``(flag, given)`` of the options for COLMAP models only (they hold intrinsics or rig
    sensor poses), for refusing them elsewhere."""
    return (("--fix-intrinsics", args.fix_intrinsics), ("--fix-focal-length", args.fix_focal_length),
            ("--fix-principal-point", args.fix_principal_point), ("--fix-extra-params", args.fix_extra_params),
            ("--fix-sensor-from-rig", args.fix_sensor_from_rig))


def _load_g2o(args, path, dtype):
    """`_load` for a g2o pose graph: the poses are the problem's cameras, its edges one term."""
    import numpy as np

    from jaxba import g2o, ply

    not_here = [flag for flag, given in (
        ("--normalize", args.normalize), ("--pose se3", args.pose != "angle-axis"),
        ("--perturb-rotation", args.perturb_rotation), ("--perturb-translation", args.perturb_translation),
        ("--perturb-points", args.perturb_points), *_colmap_flags(args),
        ("--loss", args.loss is not None)) if given]
    if not_here:
        raise ValueError(f"{', '.join(not_here)}: not for g2o pose graphs.")
    graph = g2o.read(path)
    start = g2o.chordal_initialization(graph) if args.init == "chordal" else graph
    problem, params = g2o.to_problem(start, dtype=dtype)
    d = 6 if graph.kind == "se3" else 3
    counts = dict(vertices=graph.num_vertices, edges=graph.num_edges, pose_graph=graph.kind.upper(),
                  residuals=graph.num_edges * d, init=args.init)

    def write(outputs, solution_params):
        out_dir, g2o_path, _, poses_path = outputs
        poses = np.asarray(solution_params.cameras, dtype=np.float64)
        g2o.write(g2o_path, graph, poses)
        positions = poses[:, 4:7] if graph.kind == "se3" else np.c_[poses[:, :2], np.zeros(len(poses))]
        ply.write_cameras(poses_path, positions)
        return {"output_g2o": str(g2o_path), "output_cameras_ply": str(poses_path)}

    return problem, params, counts, write


def _solve(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    # A time limit reads the host clock through a callback, and JAX's persistent cache keeps no
    # executable that has one: such a solve is compiled afresh, with live progress.
    cache = args.compilation_cache if args.time_limit is None else None
    if cache:
        jax.config.update("jax_compilation_cache_dir", str(Path(cache).expanduser()))
        # JAX skips caching compilations under a second by default; ours take 2-5 s, the
        # lowering that still runs on a hit about 0.5 s.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import jax.numpy as jnp
    import numpy as np

    import jaxba
    from jaxba._blas import blas_thread_counts
    from jaxba._solve import compiled_solve

    if args.max_iterations < 0:
        raise ValueError(f"--max-iterations must be >= 0, got {args.max_iterations}.")
    args.file = _model_directory(args.file)
    outputs = _output_paths(args)
    log = sys.stderr if args.json else sys.stdout

    t0 = time.perf_counter()
    problem, params, counts, write = _load(args)
    image_of_observation = counts.pop("_image_of_observation", None)
    load_seconds = time.perf_counter() - t0
    pcg = jaxba.SchurPCG(eta=args.eta)  # eta None: the default for the solve's dtype
    linear_solver = {"auto": None, "dense": jaxba.DenseSchur(), "sparse": jaxba.SparseSchur(),
                     "pcg": pcg}[args.linear_solver]
    jaxba.check(problem, params)  # bad input named here, not as a runtime error of XLA
    capacity = jaxba.capacity_of(problem) if args.size_class else None
    user_problem, user_params = problem, params
    residual_count = counts.pop("residuals") if "residuals" in counts else int(problem.observations.size)
    if capacity is not None:
        problem, params = jaxba.pad(problem, params, **capacity)
    structure = problem.structure  # the loaders record the dimensions
    if linear_solver is None and isinstance(structure.automatic_linear_solver(params.points.dtype), jaxba.SchurPCG):
        linear_solver = pcg
    monitor = _Monitor(log, time.perf_counter(), quiet=args.quiet, verbose=args.verbose)
    # A pose graph starts near Gauss-Newton (jaxba.pose_graph_solver), bundle adjustment as Ceres does.
    make_solver = jaxba.pose_graph_solver if "vertices" in counts else jaxba.LevenbergMarquardt
    solver = make_solver(linear_solver=linear_solver, max_iterations=args.max_iterations,
                         function_tolerance=args.function_tolerance,
                         gradient_tolerance=args.gradient_tolerance,
                         parameter_tolerance=args.parameter_tolerance, time_limit=args.time_limit,
                         callback=None if cache else monitor)
    chosen = type(structure.resolve_linear_solver(linear_solver, params.points.dtype)).__name__
    # Options that this solve does not use are said to be unused, not dropped without a word.
    if args.eta is not None and chosen != "SchurPCG":
        print(f"note: --eta is PCG's forcing tolerance; this solve uses {chosen}, which does not use it.",
              file=sys.stderr, flush=True)
    if args.seed != 0 and _perturbation(args) is None:
        print("note: --seed seeds the --perturb-* noise; without a --perturb-* option it does nothing.",
              file=sys.stderr, flush=True)
    dtype = "float32" if args.float32 else "float64"
    device = jax.devices()[0]
    device_name = device.platform if device.device_kind.lower() == device.platform else (
        f"{device.platform} ({device.device_kind})")
    convention = ("0.5*sum(r^T Omega r)" if "vertices" in counts else
                  "0.5*sum(residual^2)" if args.loss is None else "0.5*sum(rho(|residual|^2))")
    reporter = "GTSAM's graph.error" if "vertices" in counts else "Ceres"
    print(f"jaxba {jaxba.__version__}: {args.file}: {_count_words(counts)}; {chosen}, {dtype}, "
          f"on {device_name}. Costs are {convention}, as {reporter} reports them.", file=log, flush=True)

    resolved = structure.resolve_linear_solver(linear_solver, params.points.dtype)
    if args.verbose:
        for line in _settings_lines(solver, resolved, structure, problem, params.points.dtype):
            print(line, file=log, flush=True)

    return_freed_host_memory()  # the parser's and Problem.build's temporaries
    not_cached = " (not cached: --time-limit)" if args.compilation_cache and not cache else ""
    print("compiling the solver" + (f" (cache {cache})" if cache else not_cached)
          + " ...", end="", file=log, flush=True)
    t0 = time.perf_counter()
    # Without throw (a failed solve is explained below): eqx.error_if's host callback would keep
    # the executable out of the caches. With the cache on, a solver compiled by an earlier run
    # is loaded without tracing the solve (jaxba/_executables.py).
    compiled = compiled_solve(problem, params, solver)
    compile_seconds = time.perf_counter() - t0
    loaded = " (loaded: compiled by an earlier run)" if compiled.origin == "disk" else ""
    print(f" {compile_seconds:.2f} s{loaded}", file=log, flush=True)
    # The compiled function runs outside jaxba.solve's own BLAS limit (see jaxba/_blas.py).
    with jaxba.limit_blas_threads(args.blas_threads):
        blas_threads = blas_thread_counts()
        if args.verbose:
            print("BLAS threads during the solve: " + ", ".join(
                f"{count} ({Path(library).name})" for library, count in blas_threads.items()),
                  file=log, flush=True)
        if not args.quiet and not cache:
            # The rows follow live, from the monitor.
            print(HEADER + (f" {'lin_s':>8} {'eval_s':>8}" if args.verbose else ""), file=log, flush=True)
        monitor.reset(time.perf_counter())
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(problem, params))
        solve_seconds = time.perf_counter() - t0

    if bool(sol.failed):
        jaxba.check(problem, params, residuals_too=True)  # names the first bad observation
        raise ValueError(sol.message)
    refined = jaxba.unpad(sol.value, user_params)
    # Pixels, whatever the loss: the length of each observation's residual, on the problem as
    # loaded (not padded).
    pixel_errors = jax.jit(lambda p, x: jnp.sqrt(jnp.sum(jaxba.residuals(p, x) ** 2, axis=-1)))

    # A pose graph has no reprojections.
    has_pixels = user_problem.num_observations > 0
    initial_errors = np.asarray(pixel_errors(user_problem, user_params), np.float64) if has_pixels else None
    final_errors = np.asarray(pixel_errors(user_problem, refined), np.float64) if has_pixels else None

    def reprojection(errors):
        return None if errors is None else {"mean": float(errors.mean()), "median": float(np.median(errors))}
    iterations = int(sol.stats.iterations)
    if cache and not args.quiet:
        # No callbacks in a cached executable: the table comes from the history, after the solve.
        jaxba.print_history(sol, log)
    accepted = int(sol.stats.accepted_iterations)
    linear_iterations = int(sol.stats.linear_iterations)
    summary = {
        "file": str(args.file),
        **counts,
        "parameters": int(sum(x.size for x in jax.tree_util.tree_leaves(user_params))),
        "residuals": residual_count,
        "size_class": capacity,
        "normalized": args.normalize,
        "linear_solver": type(sol.stats.linear_solver).__name__,
        "dtype": dtype,
        "device": device_name,
        "loss": None if args.loss is None else f"{args.loss[0]}:{args.loss[1]:g}",
        "pose": None if Path(args.file).is_dir() or "pose_graph" in counts else args.pose,
        "perturbation": _perturbation(args),
        "initial_cost": float(sol.initial_cost),
        "final_cost": float(sol.final_cost),
        "iterations": iterations,
        "accepted_iterations": accepted,
        "rejected_iterations": iterations - accepted,
        "linear_solver_iterations": linear_iterations,
        "time_limit_seconds": args.time_limit,
        "termination": result_name(sol.result).upper(),
        "termination_message": sol.message,
        "converged": bool(sol.converged),
        "initial_reprojection_error_px": reprojection(initial_errors),
        "final_reprojection_error_px": reprojection(final_errors),
        **({} if image_of_observation is None else {"per_image_reprojection_error_px": _per_image(
            *image_of_observation, initial_errors, final_errors)}),
        "load_seconds": load_seconds,
        "compile_seconds": compile_seconds,
        "solve_seconds": solve_seconds,
        "linear_solve_seconds": None if cache else monitor.linear_solve_seconds,
        "evaluation_seconds": None if cache else monitor.evaluation_seconds,
        "compilation_cache": cache,
        "solver_loaded_from_cache": compiled.origin == "disk",
        "blas_threads": blas_threads,
        "cost_convention": convention,
        "cost_as_reported_by": reporter,
        "history": _history_rows(sol.stats.history, iterations),
    }
    if outputs is not None:
        # All of --output or none of it: a failure of the last file removes the first ones, and
        # the folders this run made, so that the same --output can be given again.
        made = [d for d in (outputs[0], outputs[1]) if not os.path.lexists(d)]
        try:
            with transaction():
                outputs[0].mkdir(parents=True, exist_ok=True)
                summary.update(write(outputs, refined))
        except BaseException:
            for directory in reversed(made):
                with contextlib.suppress(OSError):
                    directory.rmdir()  # only if empty
            raise

    if args.json:
        # Strict JSON: a non-finite number (a diverged cost) is null, never NaN or Infinity.
        print(json.dumps(_finite_or_none(summary), allow_nan=False))
    else:
        _print_summary(summary)
    return 0


def _per_image(image_ids, names, initial_errors, final_errors):
    """A COLMAP model's reprojection errors (pixels) per image, by image id: the number of
    observations and the mean and median before and after the solve."""
    import numpy as np

    order = np.argsort(image_ids, kind="stable")
    ids, starts = np.unique(image_ids[order], return_index=True)
    rows = []
    for image_id, before, after in zip(ids.tolist(), np.split(initial_errors[order], starts[1:]),
                                       np.split(final_errors[order], starts[1:])):
        rows.append({"image_id": image_id, "name": names[image_id], "observations": int(before.size),
                     "initial_mean": float(before.mean()), "initial_median": float(np.median(before)),
                     "final_mean": float(after.mean()), "final_median": float(np.median(after))})
    return rows


def _settings_lines(solver, linear_solver, structure, problem, dtype):
    """What --verbose prints before the solve: every setting of the solve as it will run
    (defaults included, the forcing tolerance resolved for the dtype) and the reduced system's
    size."""
    import dataclasses

    def fields(module, skip=()):
        return ", ".join(f"{f.name}={getattr(module, f.name)!r}" for f in dataclasses.fields(module)
                         if f.name not in skip)

    linear = fields(linear_solver)
    if hasattr(linear_solver, "forcing_tolerance"):
        linear = linear.replace("eta=None", f"eta=None (so {linear_solver.forcing_tolerance(dtype):g})")
    blocks = " + ".join(f"{block.rows} {block.name} x {block.dim}" for block in structure.blocks)
    pairs = problem.camera_pairs
    pair_count = ("none" if pairs is None else
                  f"{pairs.observation_a.size} observation pairs in {pairs.num_blocks} camera blocks")
    return [
        f"  LevenbergMarquardt: {fields(solver, skip=('linear_solver', 'callback'))}",
        f"  {type(linear_solver).__name__}: {linear or 'no settings'}",
        f"  reduced system: {structure.reduced_size} unknowns ({blocks}); points eliminated: "
        f"{structure.num_points} x {structure.point_dim}; pair lists: {pair_count}",
    ]


def _finite_or_none(value):
    """`value` with every non-finite float (at any depth) replaced by None."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _history_rows(history, iterations):
    """The `IterationInfo` history as one dict per iteration, the start (0) first: every field
    but `result` (the last row's is the solve's termination)."""
    import dataclasses

    import numpy as np

    columns = {field.name: np.asarray(getattr(history, field.name))[:iterations + 1]
               for field in dataclasses.fields(history) if field.name != "result"}
    return [{name: column[i].item() for name, column in columns.items()} for i in range(iterations + 1)]


def _count_words(counts):
    """The sizes as the input's format names them: COLMAP models have images (the problem's
    camera rows) and cameras (intrinsics); BAL files have cameras."""
    if "vertices" in counts:
        start = ", from the chordal initialisation" if counts.get("init") == "chordal" else ""
        return f"{counts['pose_graph']} pose graph of {counts['vertices']} poses and {counts['edges']} edges{start}"
    if "images" in counts:
        rigs = f" in {counts['frames']} frames of {counts['rigs']} rigs" if "frames" in counts else ""
        return (f"{counts['images']} images{rigs}, {counts['cameras']} cameras, {counts['points']} points, "
                f"{counts['observations']} observations")
    return f"{counts['cameras']} cameras, {counts['points']} points, {counts['observations']} observations"


def _print_summary(s):
    phases = s["linear_solve_seconds"] is not None
    other = s["solve_seconds"] - (s["linear_solve_seconds"] + s["evaluation_seconds"] if phases else 0.0)
    rows = [
        ("", ""),
        ("Solver Summary (jaxba)", ""),
        ("", ""),
        *([("Pose graph", s["pose_graph"]), ("Poses", s["vertices"]), ("Edges", s["edges"])]
          if "vertices" in s else [
            *([("Images", s["images"])] if "images" in s else []),
            *([("Frames", s["frames"]), ("Rigs", s["rigs"])] if "frames" in s else []),
            ("Cameras", s["cameras"]),
            ("Points", s["points"]),
            ("Observations", s["observations"])]),
        ("Parameters", s["parameters"]),
        ("Residuals", s["residuals"]),
        ("Linear solver", s["linear_solver"]),
        ("Precision", s["dtype"]),
        ("Device", s["device"]),
        ("Loss", s["loss"] or "none (least squares)"),
        *([("Pose", s["pose"])] if s["pose"] else []),
        ("", ""),
        ("Initial cost", f"{s['initial_cost']:.6e}"),
        ("Final cost", f"{s['final_cost']:.6e}"),
        ("Change", f"{s['initial_cost'] - s['final_cost']:.6e}"),
        *([("Reprojection error (px)", "mean {mean:.4g}, median {median:.4g} (initial)".format(
            **s["initial_reprojection_error_px"])),
           ("", "mean {mean:.4g}, median {median:.4g} (final)".format(**s["final_reprojection_error_px"]))]
          if s["initial_reprojection_error_px"] is not None else []),
        *([("Worst image (final mean px)", "{name} (image {image_id}): {final_mean:.4g} over "
                                           "{observations} observations (--json: every image)".format(
            **max(s["per_image_reprojection_error_px"], key=lambda row: row["final_mean"])))]
          if s.get("per_image_reprojection_error_px") else []),
        ("", ""),
        ("Iterations", s["iterations"]),
        *([("Time limit (s)", f"{s['time_limit_seconds']:g}")] if s["time_limit_seconds"] is not None else []),
        ("Accepted iterations", s["accepted_iterations"]),
        ("Rejected iterations", s["rejected_iterations"]),
        ("Linear solver iterations", s["linear_solver_iterations"]),
        ("", ""),
        ("Time (seconds)", ""),
        ("  Loading", f"{s['load_seconds']:.3f}"),
        ("  Compilation", f"{s['compile_seconds']:.3f}"
         + (f" (cache: {s['compilation_cache']})" if s["compilation_cache"] else "")),
        *([("  Linear solves", f"{s['linear_solve_seconds']:.3f}"),
           ("  Evaluation + linearisation", f"{s['evaluation_seconds']:.3f}"),
           ("  Other", f"{max(other, 0.0):.3f}")] if phases else []),
        ("  Solve total", f"{s['solve_seconds']:.3f}"),
        ("", ""),
        ("Termination", f"{s['termination']} ({s['termination_message']})"),
        ("Costs are", f"{s['cost_convention']}, as {s['cost_as_reported_by']} reports them"),
    ]
    for name, value in rows:
        print(f"{name:<30}{value}" if name or value else "")
    for key in ("output_bal", "output_model", "output_g2o", "output_ply", "output_cameras_ply"):
        if key in s:
            print(f"{'Wrote':<30}{s[key]}")
