import bz2
import gzip
import os

import jax
import numpy as np
import pytest

import jaxba
from jaxba import bal
from conftest import SHIPPED_BAL
from helpers import moved_bal, synthetic_bal, write_bal_text

GOOD = """2 3 4
0 0 1.5 -2.5
1 0 3.0 4.0
0 1 -1e2 2e-1
1 2 0.5 0.25
""" + "\n".join(str(0.1 * i) for i in range(18)) + "\n" + "\n".join(str(1.0 + i) for i in range(9)) + "\n"


def _write(tmp_path, text, name="p.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_reads_plain_bz2_and_gz_identically(tmp_path):
    plain = _write(tmp_path, GOOD)
    (tmp_path / "p.bz2").write_bytes(bz2.compress(GOOD.encode()))
    (tmp_path / "p.gz").write_bytes(gzip.compress(GOOD.encode()))
    # Compression is detected from content, so a misleading suffix does not matter.
    (tmp_path / "gz_named.txt").write_bytes(gzip.compress(GOOD.encode()))
    ref = bal.read(plain)
    assert (ref.num_cameras, ref.num_points, ref.num_observations) == (2, 3, 4)
    np.testing.assert_array_equal(ref.camera_index, [0, 1, 0, 1])
    np.testing.assert_array_equal(ref.observations[2], [-100.0, 0.2])
    np.testing.assert_allclose(ref.cameras[1], 0.1 * np.arange(9, 18))
    for name in ("p.bz2", "p.gz", "gz_named.txt"):
        other = bal.read(tmp_path / name)
        np.testing.assert_array_equal(other.cameras, ref.cameras)
        np.testing.assert_array_equal(other.observations, ref.observations)


@pytest.mark.parametrize("block", [1, 7, 1 << 20])
def test_line_endings_and_blocks_do_not_change_what_is_read(tmp_path, monkeypatch, block):
    """The file is parsed in blocks: a line, or a CRLF, cut between two blocks reads as one, and
    CRLF, CR-only and a missing final newline read as the plain file."""
    import jaxba._files

    monkeypatch.setattr(jaxba._files, "_BLOCK", block)
    ref = bal.read(_write(tmp_path, GOOD))
    for name, text in (("crlf", GOOD.replace("\n", "\r\n")), ("cr", GOOD.replace("\n", "\r")),
                       ("unterminated", GOOD.rstrip("\n"))):
        path = tmp_path / name
        path.write_bytes(text.encode())
        data = bal.read(path)
        for field in ("camera_index", "point_index", "observations", "cameras", "points"):
            np.testing.assert_array_equal(getattr(data, field), getattr(ref, field))
    path = tmp_path / "bad_crlf"
    path.write_bytes(_replace_line(GOOD, 7, "zz").replace("\n", "\r\n").encode())
    with pytest.raises(ValueError, match=r":8: expected a number, got 'zz'"):
        bal.read(path)


def _lines(text):
    return text.splitlines()


def _replace_line(text, index, new):
    lines = _lines(text)
    lines[index] = new
    return "\n".join(lines) + "\n"


MALFORMED = [
    ("too few tokens on an observation", lambda t: _replace_line(t, 2, "1 0 3.0"), r":3: expected 4 values for observation 1"),
    ("too many tokens on an observation", lambda t: _replace_line(t, 2, "1 0 3.0 4.0 5.0"), r":3: expected 4 values"),
    ("non-numeric coordinate", lambda t: _replace_line(t, 3, "0 1 abc 0.2"), r":4: observation 2 has a non-numeric"),
    ("non-integer index", lambda t: _replace_line(t, 3, "0.5 1 1 0.2"), r":4: camera and point indices must be integers"),
    ("negative camera index", lambda t: _replace_line(t, 1, "-1 0 1.5 -2.5"), r":2: camera index -1 is outside 0..1"),
    ("point index out of range", lambda t: _replace_line(t, 4, "1 3 0.5 0.25"), r":5: point index 3 is outside 0..2"),
    ("non-finite observation", lambda t: _replace_line(t, 1, "0 0 nan 1"), r":2: observation 0 is not finite"),
    ("non-numeric parameter", lambda t: _replace_line(t, 7, "zz"), r":8: expected a number, got 'zz'"),
    ("non-finite parameter", lambda t: _replace_line(t, 5, "inf"), r":6: camera 0 has a non-finite value"),
    ("non-finite point", lambda t: _replace_line(t, 26, "-inf"), r":27: point 1 has a non-finite value"),
    ("truncated parameters", lambda t: "\n".join(_lines(t)[:-3]) + "\n", r"ends after 24 of the 27 camera and point values"),
    ("truncated observations", lambda t: "\n".join(_lines(t)[:3]) + "\n", r"ends after 2 of 4 observations"),
    ("extra values", lambda t: t + "7.0\n", r":33: unexpected value '7.0' after the last point"),
    ("zero cameras", lambda t: _replace_line(t, 0, "0 3 4"), r":1: num_cameras must be positive"),
    ("zero points", lambda t: _replace_line(t, 0, "2 0 4"), r":1: num_points must be positive"),
    ("zero observations", lambda t: _replace_line(t, 0, "2 3 0"), r":1: num_observations must be positive"),
    ("bad header", lambda t: _replace_line(t, 0, "2 3"), r":1: expected a header of 3 integers"),
    ("non-integer header", lambda t: _replace_line(t, 0, "2 x 4"), r":1: num_points must be an integer"),
    ("empty file", lambda t: "\n\n", r"the file is empty"),
    ("unused point", lambda t: _replace_line(t, 4, "1 1 0.5 0.25"), r"point 2 is used by no observation"),
    ("unused camera", lambda t: _replace_line(_replace_line(t, 2, "0 0 3.0 4.0"), 4, "0 2 0.5 0.25"),
     r"camera 1 is used by no observation"),
]


@pytest.mark.parametrize("name,mutate,message", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_input_names_file_line_and_problem(tmp_path, name, mutate, message):
    path = _write(tmp_path, mutate(GOOD))
    before = path.read_bytes()
    with pytest.raises(ValueError, match=message) as info:
        bal.read(path)
    assert str(path) in str(info.value)
    assert path.read_bytes() == before  # the input is never touched


@pytest.mark.parametrize("name,mutate,message", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_load_sharded_checks_the_file_as_read_does(tmp_path, name, mutate, message):
    """Every process reads the whole file in both passes and checks every line: the same error,
    wherever in the file the damage is, for every process's part."""
    path = _write(tmp_path, mutate(GOOD))
    with pytest.raises(ValueError, match=message) as info:
        bal.load_sharded(path)
    assert str(path) in str(info.value)


def test_load_sharded_is_the_shard_of_the_loaded_problem():
    """One process holding every shard: exactly ``jaxba.shard(jaxba.bal.load(path))``, leaf by
    leaf, and the initial points laid out by shards."""
    problem, params = bal.load(SHIPPED_BAL)
    whole = jaxba.shard(problem, params=params)
    sharded, laid_out = bal.load_sharded(SHIPPED_BAL)
    leaves, treedef = jax.tree_util.tree_flatten(sharded)
    whole_leaves, whole_treedef = jax.tree_util.tree_flatten(whole)
    assert treedef == whole_treedef
    for leaf, whole_leaf in zip(leaves, whole_leaves):
        assert leaf.dtype == whole_leaf.dtype
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(whole_leaf))
    np.testing.assert_array_equal(laid_out.cameras, params.cameras)
    np.testing.assert_array_equal(laid_out.points, whole.shard_points(params.points))
    index, rows = sharded.addressable_points(laid_out.points)
    np.testing.assert_array_equal(index, np.arange(problem.num_points))
    np.testing.assert_array_equal(rows, params.points)


def test_load_sharded_refuses_a_pipe_and_a_missing_file(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="reads the file twice, so it takes a regular file"):
        bal.load_sharded(fifo)
    with pytest.raises(FileNotFoundError, match="no such BAL file"):
        bal.load_sharded(tmp_path / "nope.txt")


def test_missing_file_says_so(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such BAL file"):
        bal.read(tmp_path / "nope.txt")


def test_corrupt_compressed_file(tmp_path):
    path = tmp_path / "bad.bz2"
    path.write_bytes(b"BZh9" + b"\x00" * 40)
    with pytest.raises(ValueError, match="cannot be read"):
        bal.read(path)


def test_corrupt_gzip_body_is_a_clear_error(tmp_path):
    """A .gz whose header is intact but whose deflate stream is damaged raises zlib.error
    inside gzip, which is no OSError; it must still come out as the file's ValueError."""
    import gzip

    raw = gzip.compress(b"1 1 1\n0 0 1.0 2.0\n" + b"0.1\n" * 12)
    path = tmp_path / "bad.txt.gz"
    path.write_bytes(raw[:12] + bytes(b ^ 0x5A for b in raw[12:30]) + raw[30:])
    with pytest.raises(ValueError, match=r"bad\.txt\.gz: cannot be read as a \(possibly compressed\) text file"):
        bal.read(path)


def test_write_read_roundtrip_and_no_overwrite(tmp_path):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed=4, num_cameras=3, num_points=5)
    source = write_bal_text(tmp_path / "in.txt", cam_idx, pt_idx, obs, cameras, points)
    problem, params = bal.load(source)
    out = bal.save(tmp_path / "out.txt", problem, params)
    again = bal.read(out)
    np.testing.assert_array_equal(again.cameras, cameras)
    np.testing.assert_array_equal(again.points, points)
    np.testing.assert_array_equal(again.observations, obs)
    with pytest.raises(FileExistsError):
        bal.save(out, problem, params)
    with pytest.raises(FileExistsError):
        bal.save(source, problem, params)
    assert not list(tmp_path.glob("*.partial"))


def test_normalize_keeps_the_cost_and_scales_the_points(tmp_path):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed=5, num_cameras=3, num_points=20, pixel_noise=0.5)
    data = bal.BALData(cam_idx, pt_idx, obs, cameras, points)
    normalized = bal.normalize(data)
    np.testing.assert_allclose(np.median(normalized.points, axis=0), 0, atol=1e-9)
    mad = np.median(np.abs(normalized.points - np.median(normalized.points, axis=0)).sum(axis=1))
    np.testing.assert_allclose(mad, 100.0, rtol=1e-9)
    cost = lambda d: float(jaxba.cost(*bal.to_problem(d)))
    np.testing.assert_allclose(cost(normalized), cost(data), rtol=1e-9)
    back = bal.denormalize(normalized, data)
    np.testing.assert_allclose(back.points, data.points, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(back.cameras, data.cameras, rtol=1e-12, atol=1e-12)
    assert 0 < bal.offset_ratio(data) < 100 < bal.offset_ratio(moved_bal(data, [1e5, 0, 0]))


def test_perturb_is_seeded_and_moves_what_it_is_asked_to():
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed=6, num_cameras=3, num_points=10)
    data = bal.BALData(cam_idx, pt_idx, obs, cameras, points)
    a = bal.perturb(data, seed=3, rotation_sigma=0.01, translation_sigma=0.1, point_sigma=0.2)
    b = bal.perturb(data, seed=3, rotation_sigma=0.01, translation_sigma=0.1, point_sigma=0.2)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.cameras, b.cameras)
    assert 0.1 < np.std(a.points - points) < 0.3
    only_points = bal.perturb(data, seed=3, point_sigma=0.2)
    np.testing.assert_allclose(only_points.cameras, cameras, atol=1e-12)
    with pytest.raises(ValueError, match="point_sigma"):
        bal.perturb(data, seed=0, point_sigma=-1.0)


def test_shipped_problem_loads():
    problem, params = bal.load(SHIPPED_BAL)
    assert (problem.num_cameras, problem.num_points, problem.num_observations) == (49, 7776, 31843)
    np.testing.assert_allclose(float(jaxba.cost(problem, params)), 850912.46, rtol=1e-7)


def test_problem_build_validates_indices():
    obs = np.zeros((3, 2))
    with pytest.raises(ValueError, match="observation 1 names camera 5"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 5, 1], [0, 0, 1], obs, num_cameras=2)
    with pytest.raises(ValueError, match="observation 2 names point -1"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 1, 1], [0, 0, -1], obs)
    with pytest.raises(ValueError, match="must hold integers"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0.0, 1.0, 1.0], [0, 0, 1], obs)
    with pytest.raises(ValueError, match="one entry per observation"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 1], [0, 0, 1], obs)
    with pytest.raises(ValueError, match="camera 1 is used by no observation"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 2, 2], [0, 0, 1], obs)
    with pytest.raises(ValueError, match="observation 0 is not finite"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), [0, 1, 1], [0, 0, 1], np.full((3, 2), np.nan))


def test_problem_build_sorts_by_point_and_remembers_the_order():
    cam, pt = np.array([1, 0, 1, 0]), np.array([1, 0, 0, 1])
    obs = np.arange(8.0).reshape(4, 2)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), cam, pt, obs)
    np.testing.assert_array_equal(problem.point_index, [0, 0, 1, 1])
    np.testing.assert_array_equal(problem.observations, obs[np.asarray(problem.observation_order)])
    np.testing.assert_array_equal(problem.camera_index, cam[np.asarray(problem.observation_order)])


def test_building_a_problem_compiles_nothing_and_keeps_no_view_of_the_callers_arrays():
    # jax 0.10 compiles one XLA program per new shape for jnp.asarray of a NumPy array: a growing
    # problem, a new size at every call, paid a dozen of them before each solve.
    data = bal.BALData(*synthetic_bal(seed=3, num_cameras=3, num_points=37))
    compiled = []

    def listen(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        problem, params = bal.to_problem(data)
        problem32, params32 = bal.to_problem(data, dtype=np.float32)  # a conversion on the way
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled == []
    assert params32.points.dtype == problem32.observations.dtype == np.float32
    # jax.device_put may alias a NumPy buffer and copy it later: a write just after the call
    # must not reach the device array.
    from jaxba._host import device_array

    host = np.arange(1000.0)
    on_device = device_array(host)
    host[:] = -1.0
    np.testing.assert_array_equal(on_device, np.arange(1000.0))


def test_precision_is_explicit_when_x64_is_off(tmp_path, monkeypatch):
    import jax
    import warnings

    from jaxba import _problem

    path = _write(tmp_path, GOOD)
    assert bal.load(path)[1].points.dtype == np.float64  # x64 on (conftest): float64
    monkeypatch.setattr(_problem, "_warned_float32", False)
    with jax.enable_x64(False):
        with pytest.warns(UserWarning, match="x64 mode is off.*float32"):
            problem, params = bal.load(path)
        assert params.points.dtype == np.float32 and problem.observations.dtype == np.float32
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            bal.load(path)  # said once per process, not at every load
            assert bal.load(path, dtype=np.float32)[1].cameras.dtype == np.float32
        with pytest.raises(ValueError, match="dtype=float64 needs JAX's x64 mode"):
            bal.load(path, dtype=np.float64)
    with pytest.raises(ValueError, match="float32 or float64"):
        bal.load(path, dtype=np.int32)
