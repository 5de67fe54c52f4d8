import json
import os
import subprocess
import sys

import numpy as np
import pytest

import jax

import jaxba
from jaxba import bal, ply
from jaxba._cli import main
from conftest import ROOT, SHIPPED_BAL
from helpers import moved_bal, synthetic_bal, write_bal_text


@pytest.fixture(scope="module")
def small_file(tmp_path_factory):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed=9, num_cameras=4, num_points=25, pixel_noise=0.3)
    rng = np.random.default_rng(0)
    points = points + 0.05 * rng.standard_normal(points.shape)
    return write_bal_text(tmp_path_factory.mktemp("cli") / "small.txt", cam_idx, pt_idx, obs, cameras, points)


def test_json_summary_and_output_files(small_file, tmp_path, capsys):
    before = small_file.read_bytes()
    out_dir = tmp_path / "out"
    import jax

    cache_before = jax.config.jax_compilation_cache_dir
    assert main(["solve", "--compilation-cache", str(tmp_path / "cache"), str(small_file), "--json",
                 "--output", str(out_dir)]) == 0
    assert jax.config.jax_compilation_cache_dir == cache_before  # main leaves JAX's settings as it found them
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    for key in ("cameras", "points", "observations", "initial_cost", "final_cost", "iterations",
                "termination", "compile_seconds", "solve_seconds"):
        assert key in summary
    assert (summary["cameras"], summary["points"]) == (4, 25)
    assert summary["final_cost"] < summary["initial_cost"]
    assert "iter" in captured.err and "cost" in captured.err  # progress went to stderr
    refined = bal.read(summary["output_bal"])
    np.testing.assert_allclose(ply.read_points(summary["output_ply"]), refined.points, rtol=1e-9)
    assert small_file.read_bytes() == before
    assert set(summary["blas_threads"].values()) == {1}
    # A second run into the same directory refuses to overwrite the earlier results.
    assert main(["solve", "--no-compilation-cache", str(small_file), "--json", "--output", str(out_dir)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_options_of_a_ba_user_reach_the_solve_and_the_json(small_file, capsys):
    """Loss, SE(3) poses, seeded perturbation and the three tolerances reach the solve; the JSON
    has the device, the history from iteration 0 and the reprojection errors in pixels."""
    assert main(["solve", "--no-compilation-cache", str(small_file), "--json", "--max-iterations", "6",
                 "--loss", "cauchy:2", "--pose", "se3", "--perturb-points", "0.05", "--seed", "1",
                 "--gradient-tolerance", "1e-12", "--parameter-tolerance", "1e-9",
                 "--function-tolerance", "1e-9", "--eta", "0.5"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    # --eta is PCG's, and this small problem is solved by DenseSchur: said, not dropped silently.
    assert "note: --eta is PCG's forcing tolerance; this solve uses DenseSchur" in captured.err
    assert "--seed seeds" not in captured.err
    assert (summary["loss"], summary["pose"], summary["device"]) == ("cauchy:2", "se3", "cpu")
    assert summary["perturbation"] == {"rotation": 0.0, "translation": 0.0, "points": 0.05, "seed": 1}
    assert summary["cost_convention"] == "0.5*sum(rho(|residual|^2))"
    assert summary["parameters"] == 10 * 4 + 3 * 25  # quaternion cameras: the pose reached the problem
    # The initial cost is that of the file perturbed with seed 1, under the Cauchy loss, in SE(3).
    problem, params = bal.to_problem(bal.perturb(bal.read(small_file), 1, point_sigma=0.05), pose="se3",
                                     loss=jaxba.CauchyLoss(2.0))
    np.testing.assert_allclose(summary["initial_cost"], float(jax.jit(jaxba.cost)(problem, params)), rtol=1e-12)
    history = summary["history"]
    assert [row["iteration"] for row in history] == list(range(summary["iterations"] + 1))
    assert history[0]["cost"] == summary["initial_cost"] and history[0]["step_norm"] == 0.0
    assert history[-1]["cost"] == summary["final_cost"]
    before, after = summary["initial_reprojection_error_px"], summary["final_reprojection_error_px"]
    assert after["median"] < before["median"] and after["mean"] < before["mean"]
    # The progress table starts with the start, as Ceres' does.
    rows = [line.split() for line in captured.err.splitlines() if line.split()[:1] in (["0"], ["1"])]
    assert [row[0] for row in rows[:2]] == ["0", "1"] and float(rows[0][1]) == pytest.approx(summary["initial_cost"], rel=1e-6)


@pytest.mark.parametrize("flag,termination", [("--gradient-tolerance", "GRADIENT_TOLERANCE"),
                                               ("--parameter-tolerance", "PARAMETER_TOLERANCE")])
def test_gradient_and_parameter_tolerances_reach_the_solve(small_file, capsys, flag, termination):
    assert main(["solve", "--no-compilation-cache", str(small_file), "--json", "--quiet",
                 "--max-iterations", "3", flag, "1e30", "--seed", "3"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["termination"] == termination
    assert "note: --seed seeds the --perturb-* noise; without a --perturb-* option it does nothing." in captured.err


def test_time_limit_and_verbose_reach_the_solve(small_file, tmp_path, capsys):
    """--time-limit 0 stops after the start with TIME_LIMIT (no iteration), compiled outside the
    cache, with live rows; --verbose prints every setting, the reduced system and the BLAS
    threads, and the per-iteration phase columns."""
    cache = tmp_path / "cache"
    assert main(["solve", "--compilation-cache", str(cache), str(small_file), "--json", "--verbose",
                 "--time-limit", "0"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert (summary["termination"], summary["iterations"], summary["time_limit_seconds"]) == ("TIME_LIMIT", 0, 0.0)
    assert summary["final_cost"] == summary["initial_cost"] and not summary["converged"]
    for text in ("LevenbergMarquardt: max_iterations=50, function_tolerance=1e-06", "time_limit=0.0",
                 "reduced system: 36 unknowns (4 cameras x 9); points eliminated: 25 x 3",
                 "(not cached: --time-limit)", "lin_s", "BLAS threads during the solve: 1"):
        assert text in captured.err, captured.err
    assert summary["linear_solve_seconds"] is not None  # live monitor: phases timed
    assert not cache.exists() or not any(cache.iterdir())


@pytest.mark.parametrize("argv,message", [
    (["--loss", "l2"], "unknown loss 'l2'"),
    (["--loss", "huber:-1"], "must be a positive number"),
    (["--perturb-points", "-0.1"], "must be a number >= 0"),
    (["--time-limit", "-1"], "must be a number >= 0"),
    (["--quiet", "--verbose"], "not allowed with argument"),
])
def test_bad_option_values_are_refused_by_name(small_file, capsys, argv, message):
    with pytest.raises(SystemExit) as exit:
        main(["solve", str(small_file), *argv])
    assert exit.value.code == 2 and message in capsys.readouterr().err


def test_bal_only_options_are_refused_for_colmap_models(tmp_path, capsys):
    model = tmp_path / "model"
    model.mkdir()
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        (model / name).write_text("")
    assert main(["solve", str(model), "--pose", "se3", "--perturb-points", "1"]) == 2
    err = capsys.readouterr().err
    assert "--pose se3, --perturb-points: BAL files only" in err and "Traceback" not in err


def test_normalize_solves_a_far_scene_and_writes_it_back_in_its_own_frame(small_file, tmp_path, capsys):
    near = bal.read(small_file)
    offset = np.array([1e6, -5e5, 2.5e5])  # georeferenced-like coordinates, identical pixels
    far_file = tmp_path / "far.txt"
    bal.write(far_file, moved_bal(near, offset))
    before = far_file.read_bytes()

    def run(path, out, *extra):
        assert main(["solve", "--no-compilation-cache", str(path), "--json", "--quiet",
                     "--output", str(tmp_path / out), *extra]) == 0
        captured = capsys.readouterr()
        return json.loads(captured.out), captured.err

    _, err = run(far_file, "plain")
    assert "--normalize" in err  # the far scene is pointed out
    summary, err = run(far_file, "far", "--normalize")
    assert "--normalize" not in err and summary["normalized"]
    far = bal.read(summary["output_bal"])
    # Written back in the input's frame: the cost of the written file is the reported one.
    np.testing.assert_allclose(float(jaxba.cost(*bal.to_problem(far))), summary["final_cost"], rtol=1e-6)
    near_summary, _ = run(small_file, "near", "--normalize")
    refined_near = bal.read(near_summary["output_bal"])
    np.testing.assert_allclose(summary["final_cost"], near_summary["final_cost"], rtol=1e-8)
    np.testing.assert_allclose(far.points - offset, refined_near.points, atol=1e-6)
    np.testing.assert_allclose(far.cameras[:, 6:], refined_near.cameras[:, 6:], rtol=1e-8)
    assert far_file.read_bytes() == before


def test_progress_lines_and_summary(small_file, capsys):
    assert main(["solve", "--no-compilation-cache", str(small_file), "--linear-solver", "dense", "--max-iterations", "5"]) == 0
    out = capsys.readouterr().out
    lines = [l for l in out.splitlines() if l.strip()[:1].isdigit()]
    assert len(lines) >= 1
    for word in ("Initial cost", "Final cost", "Termination", "Compilation", "Linear solves",
                 "DenseSchur", "0.5*sum(residual^2)"):
        assert word in out


def test_output_never_overwrites_the_input(small_file, tmp_path, capsys):
    target = tmp_path / "small-refined.txt"
    target.write_text("mine")
    assert main(["solve", "--no-compilation-cache", str(small_file), "--output", str(tmp_path)]) == 2
    assert target.read_text() == "mine"


def test_bad_file_gives_a_clear_error_and_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 1 1\n0 0 1.0\n")
    assert main(["solve", "--no-compilation-cache", str(bad)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:2: expected 4 values" in err and "Traceback" not in err
    assert main(["solve", "--no-compilation-cache", str(tmp_path / "missing.txt")]) == 2
    assert "no such BAL file" in capsys.readouterr().err


def test_module_entry_point_in_float32(small_file, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    env.pop("OPENBLAS_NUM_THREADS", None)
    env.pop("JAXBA_COMPILATION_CACHE", None)
    run = subprocess.run([sys.executable, "-m", "jaxba", "solve", str(small_file), "--float32", "--json",
                          "--quiet"], capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["dtype"] == "float32"
    assert summary["linear_solver"] == "SchurPCG"  # the float32 Cholesky of S loses definiteness
    # The persistent compilation cache is on by default, in the user's cache directory.
    cache = tmp_path / "xdg" / "jaxba" / "xla"
    assert summary["compilation_cache"] == str(cache)
    assert len(list((cache / "jaxba-executables").iterdir())) == 1, sorted(cache.rglob("*"))
    assert "compiling the solver (cache" in run.stderr and " s\n" in run.stderr
    # A fresh process with nothing exported: every BLAS, the OpenBLAS behind jax's LAPACK among
    # them, runs on the one thread jaxba chose (setting OPENBLAS_NUM_THREADS after numpy had
    # loaded it did nothing).
    assert any("scipy.libs" in path for path in summary["blas_threads"]), summary["blas_threads"]
    assert set(summary["blas_threads"].values()) == {1}, summary["blas_threads"]
    assert summary["final_cost"] < 1e-2 * summary["initial_cost"]
    bad = subprocess.run([sys.executable, "-m", "jaxba", "solve", "/nonexistent.txt"],
                         capture_output=True, text=True, env=env, timeout=600)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_compilation_cache_is_written_and_reused(small_file, tmp_path):
    """Two processes with --compilation-cache: the first writes the solver into the cache, the
    second (same sizes) loads it without compiling or tracing (jaxba's own key, stable across
    processes; the LAPACK kernels of its Cholesky prepared without a lowering), gets the same
    result and adds no new solver entry; iteration lines come from the history. Subprocesses,
    because the cache is global JAX configuration."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "jaxba", "solve", str(small_file), "--max-iterations", "5",
           "--compilation-cache", str(cache)]
    first = subprocess.run(cmd + ["--json"], capture_output=True, text=True, env=env, timeout=600)
    assert first.returncode == 0, first.stderr
    # jaxba keeps the solver itself (jaxba/_executables.py), JAX's cache the small programs.
    executables = sorted((cache / "jaxba-executables").iterdir())
    assert len(executables) == 1, executables
    assert not [p for p in cache.iterdir() if p.name.startswith("jit_solve")]
    second = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert second.returncode == 0, second.stderr
    assert sorted((cache / "jaxba-executables").iterdir()) == executables
    assert "(loaded: compiled by an earlier run)" in second.stdout, second.stdout
    summary = json.loads(first.stdout)
    assert summary["compilation_cache"] == str(cache) and summary["linear_solve_seconds"] is None
    assert summary["solver_loaded_from_cache"] is False
    assert f"{summary['final_cost']:.6e}" in second.stdout
    lines = [l for l in second.stdout.splitlines() if l.strip().split(" ")[0] in {"1", "2"}]
    assert len(lines) == 2, second.stdout


@pytest.mark.slow
@pytest.mark.optimized
def test_cli_on_the_shipped_problem(tmp_path, capsys):
    assert main(["solve", "--no-compilation-cache", "--size-class", str(SHIPPED_BAL), "--json", "--quiet",
                 "--output", str(tmp_path)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["final_cost"] <= 13357.0
    assert summary["observations"] == 31843
    # Solved padded to its size class, written at its own sizes.
    assert summary["size_class"]["num_cameras"] > 49 and summary["size_class"]["num_observations"] > 31843
    from jaxba import bal

    written = bal.read(summary["output_bal"])
    assert (written.num_cameras, written.num_points, written.num_observations) == (49, 7776, 31843)


COLMAP_MOUSE = ROOT.parent / "shared" / "data" / "colmap" / "mouse-myhan1023"


def test_cli_solves_a_colmap_model_and_writes_model_points_and_cameras(tmp_path, capsys):
    if not COLMAP_MOUSE.is_dir():
        pytest.skip(f"{COLMAP_MOUSE} is absent (the shared COLMAP data is not part of a clone)")
    from jaxba import colmap

    out_dir = tmp_path / "out"
    assert main(["solve", "--no-compilation-cache", str(COLMAP_MOUSE), "--max-iterations", "2", "--json",
                 "--fix-principal-point", "--output", str(out_dir)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["observations"] == 25656 and summary["final_cost"] < summary["initial_cost"]
    refined = colmap.read(summary["output_model"])
    original = colmap.read(COLMAP_MOUSE)
    # Per image: every image once, by id, its observations adding up, and the observation-weighted
    # means equal to the overall ones.
    per_image = summary["per_image_reprojection_error_px"]
    assert [row["image_id"] for row in per_image] == sorted(original.images)
    assert [row["name"] for row in per_image] == [original.images[i].name for i in sorted(original.images)]
    counts = np.array([row["observations"] for row in per_image])
    assert counts.sum() == summary["observations"]
    for when in ("initial", "final"):
        weighted = np.dot(counts, [row[f"{when}_mean"] for row in per_image]) / counts.sum()
        assert weighted == pytest.approx(summary[f"{when}_reprojection_error_px"]["mean"], rel=1e-12)
    assert refined.num_observations == original.num_observations
    # --fix-principal-point (COLMAP's refine_principal_point = false): cx, cy kept, f refined.
    kinds = colmap.intrinsics_coordinates(original.cameras[1].model)
    for camera_id, camera in original.cameras.items():
        new = refined.cameras[camera_id].params
        np.testing.assert_array_equal(new[list(kinds["principal_point"])], camera.params[list(kinds["principal_point"])])
        assert not np.array_equal(new[list(kinds["focal_length"])], camera.params[list(kinds["focal_length"])])
    header = open(summary["output_ply"]).read(400)
    assert "element vertex 4443" in header and "property uchar red" in header
    centres = ply.read_points(summary["output_cameras_ply"])
    np.testing.assert_allclose(centres, colmap.camera_centers(refined), atol=1e-9)
    # A second run into the same directory refuses rather than overwrite.
    assert main(["solve", "--no-compilation-cache", str(COLMAP_MOUSE), "--max-iterations", "1", "--output", str(out_dir)]) == 2
    assert "already exists" in capsys.readouterr().err


def test_ply_cameras_and_coloured_points_round_trip(tmp_path):
    points = np.random.default_rng(0).normal(size=(5, 3))
    colours = np.arange(15).reshape(5, 3)
    ply.write_points(tmp_path / "p.ply", points, colours)
    np.testing.assert_allclose(ply.read_points(tmp_path / "p.ply"), points, rtol=1e-9)
    ply.write_cameras(tmp_path / "c.ply", points[:2])
    assert "255 64 0" in (tmp_path / "c.ply").read_text()
    with pytest.raises(ValueError, match="shape"):
        ply.write_cameras(tmp_path / "d.ply", points[:, :2])
    with pytest.raises(FileExistsError):
        ply.write_cameras(tmp_path / "c.ply", points[:2])


def test_a_colmap_sparse_folder_is_descended_into_and_names_the_outputs(tmp_path, capsys):
    """``jaxba solve sparse/`` solves the one model below it (sparse/0), with a note, and names
    the outputs sparse-0-*; with two models below it, it asks for one."""
    if not COLMAP_MOUSE.is_dir():
        pytest.skip(f"{COLMAP_MOUSE} is absent (the shared COLMAP data is not part of a clone)")
    from jaxba import colmap

    sparse = tmp_path / "sparse"
    colmap.write_binary(sparse / "0", colmap.read(COLMAP_MOUSE))
    out_dir = tmp_path / "out"
    assert main(["solve", "--no-compilation-cache", str(sparse), "--max-iterations", "1", "--json", "--quiet",
                 "--output", str(out_dir)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert f"solving the one below it, {sparse / '0'}" in captured.err
    assert summary["file"] == str(sparse / "0") and (summary["images"], summary["cameras"]) == (56, 56)
    assert sorted(p.name for p in out_dir.iterdir()) == ["sparse-0-cameras.ply", "sparse-0-points.ply", "sparse-0-refined"]
    (sparse / "1").mkdir()
    (sparse / "1" / "cameras.bin").write_bytes((sparse / "0" / "cameras.bin").read_bytes())
    assert main(["solve", str(sparse)]) == 2
    assert "holds 2 COLMAP models (0, 1); give one of them" in capsys.readouterr().err


def test_cli_solves_a_g2o_pose_graph_and_writes_it(tmp_path, capsys):
    """jaxba solve FILE.g2o: poses and edges counted, GTSAM's cost convention, no reprojection
    errors, the refined graph written as g2o (the input untouched) and the positions as PLY."""
    text = "".join(f"VERTEX_SE2 {k} {x} {y} {t}\n" for k, (x, y, t) in
                   enumerate([(0, 0, 0), (1.1, 0.1, 1.5), (0.9, 1.2, 3.0), (-0.1, 0.9, -1.6)]))
    text += "".join(f"EDGE_SE2 {i} {(i + 1) % 4} 1 0 1.5707963 100 0 0 100 0 400\n" for i in range(4))
    path = tmp_path / "square.g2o"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["solve", "--no-compilation-cache", str(path), "--json", "--output", str(out)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert (summary["pose_graph"], summary["vertices"], summary["edges"], summary["residuals"]) == ("SE2", 4, 4, 12)
    assert summary["cost_convention"] == "0.5*sum(r^T Omega r)" and summary["initial_reprojection_error_px"] is None
    assert summary["converged"] and summary["final_cost"] < 1e-10 < summary["initial_cost"]
    assert "SE2 pose graph of 4 poses and 4 edges" in captured.err
    refined = jaxba.g2o.read(summary["output_g2o"])
    np.testing.assert_allclose(refined.poses[1], [1, 0, np.pi / 2], atol=1e-6)
    assert path.read_text() == text
    assert ply.read_points(summary["output_cameras_ply"]).shape == (4, 3)
    for flag in (["--loss", "huber"], ["--perturb-points", "1"]):
        assert main(["solve", "--no-compilation-cache", str(path), *flag]) == 2
        assert "not for g2o pose graphs" in capsys.readouterr().err
    # The measurements are exact, so the chordal initialisation is the solution already.
    # Padded to its size class (5 poses, 5 edges); what is written is the 4 poses.
    out = tmp_path / "out-chordal"
    assert main(["solve", "--no-compilation-cache", str(path), "--json", "--init", "chordal", "--size-class",
                 "--output", str(out)]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["init"] == "chordal" and summary["initial_cost"] < 1e-10
    assert summary["size_class"] == {"num_observations": 0, "num_cameras": 5, "group_rows": {},
                                     "term_rows": {"between": 5}}
    assert "4 edges, from the chordal initialisation" in captured.err
    assert jaxba.g2o.read(summary["output_g2o"]).num_vertices == 4
    assert ply.read_points(summary["output_cameras_ply"]).shape == (4, 3)
    assert main(["solve", str(tmp_path / "problem.txt"), "--init", "chordal"]) == 2
    assert "--init chordal: g2o pose graphs only" in capsys.readouterr().err
    assert main(["solve", str(path), "--fix-extra-params"]) == 2
    assert "--fix-extra-params: not for g2o pose graphs" in capsys.readouterr().err
