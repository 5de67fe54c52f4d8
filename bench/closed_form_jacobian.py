"""The closed-form Jacobians against ``jax.jacrev`` of the residual, in one process.

    python bench/closed_form_jacobian.py                 # shared BAL and COLMAP problems, shipped one
    python bench/closed_form_jacobian.py PROBLEM ... [--repeats 15]

`SnavelyReprojection.value_and_jacobians` gives the BAL residual and its two Jacobian blocks in
closed form, `ColmapReprojection.value_and_jacobians` the COLMAP residual's with respect to the
SE(3) tangent, the point and the intrinsics (the pose part in closed form, the projection by
reverse mode), and `jacobian_blocks` uses them instead of ``vmap(jacrev(residual))`` at the
retracted rows. For each problem (a BAL file or a COLMAP model directory with one camera model)
this compiles a solve of 10 iterations both ways (the reverse-mode one through a subclass of the
residual without the method) and alternates them: the linearization alone (median of 3 ×
repeats) and the solve (median of repeats). A ratio below 1 means the closed form is faster.

With `--mixed`, each COLMAP model is also measured as a reconstruction of two camera models
(`MixedColmapReprojection`): every other image gets a SIMPLE_RADIAL camera with its camera's
mean focal length, centre and first radial coefficient. Only the timing means something there;
those images' observations no longer fit their cameras.

With `--rigs`, each COLMAP model is also measured as a rig reconstruction
(`RigColmapReprojection`, the poses ``sensor_from_rig ∘ rig_from_world``): images 2i and 2i+1
are the two cameras of frame i, frame i starts at image 2i's pose, and the second sensor's pose
is image 1's relative to image 0 (the first sensor's is held at the identity). Again only the
timing means something.
"""

import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxba  # noqa: E402
import jaxba.colmap  # noqa: E402
from _timing import alternate, compiled_solve, load_problem, problems_and_repeats  # noqa: E402
from jaxba._colmap_cameras import colmap_model_params  # noqa: E402
from jaxba._geometry import se3_compose, se3_inverse  # noqa: E402
from jaxba._jacobian import _closed_form_applies, linearize  # noqa: E402

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data" / "bal"
COLMAP = HERE.parent.parent / "shared" / "data" / "colmap"
DEFAULTS = [SHARED / "problem-16-22106-pre.txt.bz2", SHARED / "problem-21-11315-pre.txt.bz2",
            HERE.parent / "data" / "problem-49-7776-pre.txt.bz2", COLMAP / "coke-scene2mesh",
            COLMAP / "mouse-myhan1023"]


class ReverseMode(jaxba.SnavelyReprojection):
    """The BAL residual without its closed-form Jacobian: linearized by ``jax.jacrev``."""

    value_and_jacobians = None


class ColmapReverseMode(jaxba.colmap.ColmapReprojection):
    """The COLMAP residual without its closed-form Jacobians: linearized by ``jax.jacrev``."""

    value_and_jacobians = None


class MixedReverseMode(jaxba.colmap.MixedColmapReprojection):
    """The residual of several COLMAP models without its closed-form Jacobians."""

    value_and_jacobians = None


class RigReverseMode(jaxba.colmap.RigColmapReprojection):
    """The rig residual without its closed-form Jacobians."""

    value_and_jacobians = None


def rigs(path: Path):
    """``(problem, params)`` of the COLMAP model at `path` as a rig reconstruction of frames of
    two images (see the module docstring)."""
    base, params = load_problem(path)
    image = np.asarray(base.camera_index)
    poses = np.asarray(params.cameras)
    second = np.asarray(se3_compose(poses[1], se3_inverse(poses[0])))
    groups = {"intrinsics": jaxba.ParameterGroup(base.group_index["intrinsics"]),
              "sensor_from_rig": jaxba.ParameterGroup(image % 2, manifold=jaxba.SE3Prefix())}
    rows = {"intrinsics": params.groups["intrinsics"],
            "sensor_from_rig": np.stack([np.r_[1.0, 0, 0, 0, 0, 0, 0], second])}
    rig_params = jaxba.BAParams(cameras=poses[0::2], points=params.points, groups=rows)
    # The intrinsics held as the model's own problem holds them (COLMAP's default: the
    # principal point), with its loss.
    held = {name: fix for name, fix in base.fixed.items() if name == "intrinsics"}
    problem = jaxba.Problem.build(
        jaxba.colmap.RigColmapReprojection(base.residual), image // 2, base.point_index, base.observations,
        num_cameras=rig_params.cameras.shape[0], num_points=base.num_points, params=rig_params, groups=groups,
        fixed={**held, "sensor_from_rig": [0]}, loss=base.loss)
    return problem, rig_params


def two_models(path: Path):
    """``(problem, params)`` of the COLMAP model at `path` with every other image's camera
    replaced by a SIMPLE_RADIAL one (see the module docstring)."""
    rec = jaxba.colmap.read(path)
    cameras, images = dict(rec.cameras), dict(rec.images)
    radial = {}
    for cid, camera in rec.cameras.items():
        value = dict(zip(colmap_model_params(camera.model), camera.params))
        f = value["f"] if "f" in value else (value["fx"] + value["fy"]) / 2
        k1 = value.get("k", value.get("k1", 0.0))
        new_id = max(rec.cameras) + 1 + len(radial)
        radial[cid] = new_id
        cameras[new_id] = jaxba.colmap.Camera(new_id, "SIMPLE_RADIAL", camera.width, camera.height,
                                              [f, value["cx"], value["cy"], k1])
    for k, (iid, image) in enumerate(sorted(rec.images.items())):
        if k % 2:
            images[iid] = dataclasses.replace(image, camera_id=radial[image.camera_id])
    mixed = dataclasses.replace(rec, cameras=cameras, images=images)
    problem, params, _ = jaxba.colmap.to_problem(mixed)
    return problem, params


def measure(path: Path, repeats: int, kind: str = "") -> dict:
    problem, params = {"two models": two_models, "rigs": rigs}.get(kind, load_problem)(path)
    if type(problem.residual) is jaxba.colmap.RigColmapReprojection:
        reverse = RigReverseMode(problem.residual.image_residual)
    elif type(problem.residual) is jaxba.SnavelyReprojection:
        reverse = ReverseMode()
    elif type(problem.residual) is jaxba.colmap.ColmapReprojection:
        reverse = ColmapReverseMode(problem.residual.model)
    elif type(problem.residual) is jaxba.colmap.MixedColmapReprojection:
        reverse = MixedReverseMode(problem.residual.models)
    else:
        raise SystemExit(f"closed_form_jacobian.py: {path.name} is neither a BAL problem nor a COLMAP model")
    # Otherwise both variants would be linearized by jax.jacrev, and the ratios read about 1.
    assert _closed_form_applies(problem, problem.structure), f"{path.name}: the closed form does not apply"
    solver = jaxba.LevenbergMarquardt(max_iterations=10, function_tolerance=0.0, gradient_tolerance=0.0,
                                      parameter_tolerance=0.0)
    options = jaxba.compiler_options()
    variants = {"reverse": dataclasses.replace(problem, residual=reverse), "closed": problem}
    linearizations, solves, compile_s, lins = {}, {}, {}, {}
    for name, p in variants.items():
        lin = jax.jit(linearize).lower(p, params).compile(options)
        start = time.perf_counter()
        solve = compiled_solve(p, params, solver)
        compile_s[name] = time.perf_counter() - start
        lins[name] = lin(p, params)
        # The whole linearization: of the gradient alone, XLA would drop the Jacobian blocks
        # that only the normal equations use.
        linearizations[name] = lambda lin=lin, p=p: lin(p, params)
        solves[name] = lambda solve=solve, p=p: solve(p, params).value
    # Equal to rounding: the closed form takes its rotation's coefficients per camera.
    np.testing.assert_allclose(lins["closed"].residuals, lins["reverse"].residuals, rtol=1e-13,
                               atol=1e-12 * float(np.max(np.abs(lins["reverse"].residuals))))
    for a, b in zip(jax.tree_util.tree_leaves(lins["closed"].jacobian), jax.tree_util.tree_leaves(lins["reverse"].jacobian)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(np.max(np.abs(b))))
    return dict(problem=path.name + (f", {kind}" if kind else ""), observations=problem.num_observations,
                compile=compile_s,
                linearize=alternate(linearizations, 3 * repeats), solve=alternate(solves, repeats))


def main():
    paths, repeats, switches = problems_and_repeats(
        __doc__, DEFAULTS, "closed_form_jacobian.py",
        switches={"--mixed": "also each COLMAP model as a reconstruction of two camera models",
                  "--rigs": "also each COLMAP model as a rig reconstruction (frames of two images)"})
    print(f"{jax.default_backend()}, {os.cpu_count()} cores\n")
    print("| problem | observations | linearize ms, jacrev | closed form | ratio | 10 iterations s, jacrev | "
          "closed form | ratio | compile s, jacrev | closed form |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    runs = [(path, "") for path in paths]
    for switch, kind in (("--mixed", "two models"), ("--rigs", "rigs")):
        runs += [(path, kind) for path in paths if switches[switch] and path.is_dir()]
    for path, kind in runs:
        r = measure(path, repeats, kind)
        lin, s, c = r["linearize"], r["solve"], r["compile"]
        print(f"| {r['problem']} | {r['observations']:,} | {lin['reverse'] * 1e3:.1f} | {lin['closed'] * 1e3:.1f} | "
              f"{lin['closed'] / lin['reverse']:.2f} | {s['reverse']:.3f} | {s['closed']:.3f} | "
              f"{s['closed'] / s['reverse']:.2f} | {c['reverse']:.2f} | {c['closed']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
