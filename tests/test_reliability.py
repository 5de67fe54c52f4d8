"""Misuse that used to poison the process or solve something else without a word: static
settings given traced values, residuals and observations of the wrong shape, a residual that is
not callable, inputs read from pipes, and the command line's one-line errors and strict JSON."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from conftest import ROOT
from helpers import synthetic_bal, write_bal_text


@pytest.mark.filterwarnings("ignore:A JAX array is being set as static")  # equinox's own warning
def test_a_traced_static_setting_is_refused_and_the_process_keeps_working():
    problem_args = synthetic_bal(seed=1, num_cameras=3, num_points=8)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), *problem_args[:3])
    params = jaxba.BAParams(jnp.asarray(problem_args[3]), jnp.asarray(problem_args[4]))
    with pytest.raises(TypeError, match="function_tolerance must be a Python float"):
        jax.jit(lambda tol: jaxba.solve(problem, params, jaxba.LevenbergMarquardt(function_tolerance=tol)))(1e-6)
    with pytest.raises(TypeError, match="max_iterations must be a Python int"):
        jaxba.LevenbergMarquardt(max_iterations=jnp.asarray(3))
    with pytest.raises(TypeError, match="eta must be a Python float"):
        jaxba.SchurPCG(eta=jnp.asarray(0.1))
    # The refusal left nothing behind: a correct solve in the same process still works.
    sol = jaxba.solve(problem, params, jaxba.LevenbergMarquardt(max_iterations=2))
    assert np.isfinite(float(sol.final_cost))


def test_wrong_widths_and_a_non_callable_residual_are_refused_at_build():
    camera_index, point_index, observations, cameras, points = synthetic_bal(seed=2, num_cameras=3, num_points=8)
    with pytest.raises(ValueError, match=r"expects observations of shape \(n, 2\), got \(\d+,\)"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), camera_index, point_index, observations[:, 0])
    with pytest.raises(ValueError, match="camera dimension 8 .* built for 9"):
        problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), camera_index, point_index, observations)
        jaxba.solve(problem, jaxba.BAParams(jnp.asarray(cameras[:, :8]), jnp.asarray(points)))
    with pytest.raises(TypeError, match="residual must be a function"):
        jaxba.Problem.build(None, camera_index, point_index, observations)

    def two_by_two(camera, point, observation):
        return jnp.outer(observation, observation)

    with pytest.raises(ValueError, match=r"one vector per observation \(shape \(r,\)\), got \(2, 2\)"):
        jaxba.Problem.build(two_by_two, camera_index, point_index, observations, camera_dim=9)

    with pytest.raises(ValueError, match="residual fails on one observation with a camera row of width 9"):
        jaxba.Problem.build(lambda c, p, o: c[:2] @ jnp.ones((3, 2)), camera_index, point_index,
                            observations, camera_dim=9)

    # The check remembers what passed (a residual and its widths), never what failed: a residual
    # that passed with one camera width is checked again with another, and a failure again.
    def first_nine(camera, point, observation):
        return camera[:9].reshape(3, 3) @ point - jnp.concatenate([observation, jnp.ones(1)])

    for _ in range(2):
        jaxba.Problem.build(first_nine, camera_index, point_index, observations, camera_dim=9)
        with pytest.raises(ValueError, match="residual fails on one observation with a camera row of width 6"):
            jaxba.Problem.build(first_nine, camera_index, point_index, observations, camera_dim=6)


def test_a_bal_file_is_read_from_a_pipe(tmp_path):
    text = (tmp_path / "small.txt")
    write_bal_text(text, *synthetic_bal(seed=3, num_cameras=3, num_points=6))
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    writer = subprocess.Popen(["sh", "-c", f"bzip2 -c {text} > {fifo}"])
    try:
        data = jaxba.bal.read(fifo)  # one read from one handle: no second open that would hang
    finally:
        writer.wait(timeout=60)
    assert data.num_cameras == 3 and data.num_points == 6


def test_cli_errors_are_one_line_and_its_json_is_strict(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    camera_index, point_index, observations, cameras, points = synthetic_bal(seed=4, num_cameras=3, num_points=6)
    # Point 0 exactly at the centre of the camera of its first observation: every input is
    # finite, but that residual divides by zero.
    k = int(np.flatnonzero(point_index == 0)[0])
    c = int(camera_index[k])
    R = np.asarray(jaxba.angle_axis_to_matrix(jnp.asarray(cameras[c, :3])))
    points = points.copy()
    points[0] = -R.T @ cameras[c, 3:6]
    bad = write_bal_text(tmp_path / "centre.txt", camera_index, point_index, observations, cameras, points)
    before = bad.read_bytes()
    run = subprocess.run([sys.executable, "-m", "jaxba", "solve", str(bad), "--json", "--output",
                          str(tmp_path / "out")], capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr, run.stderr
    assert f"residual of observation {k} (of the input; camera {c}, point 0) is not finite" in run.stderr, run.stderr
    assert not (tmp_path / "out").exists()  # nothing written for a failed start
    assert bad.read_bytes() == before
    from jaxba._cli import _finite_or_none

    assert json.dumps({k: _finite_or_none(v) for k, v in {"cost": float("nan"), "n": 3}.items()},
                      allow_nan=False) == '{"cost": null, "n": 3}'


def test_output_is_all_or_nothing_and_checked_before_the_solve(tmp_path, monkeypatch, capsys):
    from jaxba import _files
    from jaxba._cli import main

    small = write_bal_text(tmp_path / "small.txt", *synthetic_bal(seed=5, num_cameras=3, num_points=8))
    # An unwritable destination is refused before the solve starts (as root, a plain file in
    # the way is what makes a destination impossible).
    (tmp_path / "blocker").write_text("x")
    assert main(["solve", "--no-compilation-cache", str(small), "--max-iterations", "1", "--output", str(tmp_path / "blocker" / "out")]) == 2
    assert "cannot be created or written" in capsys.readouterr().err
    # The last of the three outputs fails while being written: none of them is left behind.
    real_write = _files._write
    calls = []

    def failing_write(fd, data, encoding):
        calls.append(1)
        if len(calls) == 3:
            os.close(fd)
            raise OSError(28, "No space left on device")
        return real_write(fd, data, encoding)

    monkeypatch.setattr(_files, "_write", failing_write)
    out = tmp_path / "out"
    assert main(["solve", "--no-compilation-cache", str(small), "--max-iterations", "1", "--output", str(out)]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert len(calls) == 3 and not out.exists()  # no file, and not the folder this run made


@pytest.mark.skipif(sys.platform == "win32", reason="RLIMIT_FSIZE is POSIX")
def test_a_file_size_limit_leaves_nothing_behind_and_names_the_file(tmp_path):
    """Writing past RLIMIT_FSIZE (a full disk behaves alike) raises an OSError that names the
    target, and leaves neither the target nor a temporary."""
    target = tmp_path / "out.txt"
    # The child sets its own limit: a preexec_fn would run Python in a fork of this
    # multithreaded (JAX) process.
    code = f"""
import resource
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
import numpy as np
from jaxba import bal
n = 400
data = bal.BALData(np.arange(n) % 2, np.arange(n) // 2, np.ones((n, 2)), np.ones((2, 9)), np.ones((n // 2, 3)))
try:
    bal.write({str(target)!r}, data)
except OSError as e:
    print("OSError:", e)
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("OSError: [Errno 27] ") and f"{target}: could not be written (File too large); nothing was written" in run.stdout, run.stdout
    assert list(tmp_path.iterdir()) == []
