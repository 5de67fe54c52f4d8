"""The executables jaxba keeps on disk (jaxba/_executables.py): found again by kind, equal to a
solve compiled afresh, never handed to a program they were not compiled for."""

import contextlib
import os
import pickle
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba import _executables
from jaxba._solve import _solve_impl
from helpers import perturbed, synthetic_problem

SOLVER = jaxba.LevenbergMarquardt(max_iterations=5)


@contextlib.contextmanager
def cache_in(directory):
    """JAX's persistent cache (and so jaxba's) in `directory`, with nothing held in memory: as
    a new process would start."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(directory))
    _executables._memory.clear()
    try:
        yield directory / _executables.FOLDER
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        _executables._memory.clear()


@pytest.fixture(scope="module")
def scene():
    problem, truth = synthetic_problem(seed=3, num_cameras=3, num_points=12)
    return problem, perturbed(truth, seed=4)


def _assert_same_solution(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_solve_is_stored_loaded_and_equal_to_one_compiled_afresh(scene, tmp_path):
    problem, start = scene
    plain = jaxba.solve(problem, start, SOLVER)  # the cache off: jaxba's usual compiled solve
    with cache_in(tmp_path) as folder:
        before = dict(_executables.counts)
        first = jaxba.solve(problem, start, SOLVER)
        assert _executables.counts["compiled"] == before["compiled"] + 1
        assert len(list(folder.glob("*.pkl"))) == 1
        # Compiled by jaxba, not loaded from JAX's cache (whose executables, serialised again,
        # do not run in another process), which keeps no copy.
        assert not [p for p in tmp_path.iterdir() if p.name.startswith("jit_solve")]
        _executables._memory.clear()  # a later process
        loaded = jaxba.solve(problem, start, SOLVER)
        assert _executables.counts["disk"] == before["disk"] + 1
        again = jaxba.solve(problem, start, SOLVER)
        assert _executables.counts["memory"] == before["memory"] + 1
        # Another problem of the same kind (other values) runs the same executable.
        other_start = perturbed(start, seed=5)
        other = jaxba.solve(problem, other_start, SOLVER)
        assert _executables.counts["compiled"] == before["compiled"] + 1
        # Called with arguments of another kind, a compiled solve refuses them.
        run = _executables.cached(_solve_impl, (problem, start, SOLVER, None, False), {})
        with pytest.raises(ValueError, match="another kind"):
            run(problem, start, jaxba.LevenbergMarquardt(max_iterations=6), None, False)
    for solution in (first, loaded, again):
        _assert_same_solution(solution, plain)
    _assert_same_solution(other, jaxba.solve(problem, other_start, SOLVER))


def test_a_damaged_file_is_reported_and_replaced(scene, tmp_path):
    problem, start = scene
    with cache_in(tmp_path) as folder:
        reference = jaxba.solve(problem, start, SOLVER)
        (path,) = folder.glob("*.pkl")
        path.write_bytes(b"not an executable")
        _executables._memory.clear()
        _executables._warned.clear()
        with pytest.warns(RuntimeWarning, match="could not be loaded"):
            repaired = jaxba.solve(problem, start, SOLVER)
        _assert_same_solution(repaired, reference)
        # A payload damaged inside an intact file never reaches XLA's deserialiser.
        stored = pickle.loads(path.read_bytes())
        payload = bytearray(stored["payload"])
        payload[len(payload) // 2] ^= 0xFF
        path.write_bytes(pickle.dumps(stored | {"payload": bytes(payload)}))
        _executables._memory.clear()
        _executables._warned.clear()
        with pytest.warns(RuntimeWarning, match="checksum"):
            _assert_same_solution(jaxba.solve(problem, start, SOLVER), reference)
        _executables._memory.clear()
        disk = _executables.counts["disk"]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            jaxba.solve(problem, start, SOLVER)
        assert _executables.counts["disk"] == disk + 1


def _key(problem, params, solver=SOLVER):
    return _executables._key(_solve_impl, (problem, params, solver, None, False), {})


def test_the_key_follows_the_program_not_the_values(scene, monkeypatch):
    problem, start = scene
    key = _key(problem, start)
    with monkeypatch.context() as patch:  # a constant read while tracing, as tests set them
        patch.setattr("jaxba._blocks.CPU_CHUNK_BYTES", 1 << 16)
        assert _key(problem, start) != key
    assert _key(problem, perturbed(start, seed=7)) == key
    assert _key(problem, start, jaxba.LevenbergMarquardt(max_iterations=6)) != key
    assert _key(problem, jax.tree_util.tree_map(lambda x: x.astype(jnp.float32), start)) != key
    smaller, smaller_start = synthetic_problem(seed=3, num_cameras=3, num_points=11)
    assert _key(smaller, smaller_start) != key
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", not before)
    try:
        assert _key(problem, start) != key
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


def test_values_held_in_the_program_count_by_value():
    def tokens(x, static):
        out = []
        _executables._describe(x, out, static)
        return out

    a, b = np.arange(3.0), np.arange(3.0) + 1
    assert tokens(a, False) == tokens(b, False)  # traced: shape and dtype
    assert tokens(a, True) != tokens(b, True)  # in a static field: by value
    assert tokens(np.float64(1.0), True) != tokens(np.float64(2.0), True)
    with pytest.raises(_executables._Unkeyable):
        tokens(jnp.ones(2), True)


def test_what_has_no_stable_description_is_not_keyed(scene, tmp_path):
    problem, start = scene

    def local_residual(camera, point, observation):  # defined here: its name says nothing
        return observation

    # A wrapper (jax.vmap, jax.jit, a decorator) carries the name of what it wraps.
    from jaxba._geometry import so3_to_matrix

    _executables._describe(so3_to_matrix, [])
    for value in (local_residual, lambda x: x, jax.tree_util.Partial(local_residual), object(),
                  jax.vmap(so3_to_matrix), jax.jit(so3_to_matrix), np.array([object()])):
        with pytest.raises(_executables._Unkeyable):
            _executables._describe(value, [])
    with pytest.raises(_executables._Unkeyable):  # under a trace
        jax.make_jaxpr(lambda x: _executables._describe(x, []))(1.0)
    assert _executables.cached(_solve_impl, (problem, start, SOLVER, None, False), {}) is None  # cache off
    with cache_in(tmp_path):
        unkeyable = (problem, start, jaxba.LevenbergMarquardt(callback=lambda *a: None), None, False)
        assert _executables.cached(_solve_impl, unkeyable, {}) is None
        assert _executables.directory() is not None
        with jax.debug_nans(True):  # debugging runs the solve as asked, not a stored program
            assert _executables.directory() is None


def test_only_self_contained_programs_are_stored():
    x = jnp.ones(3)

    def with_callback(x):
        jax.debug.callback(lambda v: None, x)
        return 2 * x

    assert not _executables._storable(jax.jit(with_callback).trace(x).lower())
    assert _executables._storable(jax.jit(lambda a: jnp.linalg.cholesky(a)).trace(jnp.eye(3)).lower())


def test_the_least_recently_used_files_go_beyond_jax_s_size_limit(tmp_path):
    for age, name in enumerate(["newest", "middle", "oldest"]):
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(b"x" * 100)
        os.utime(path, (1e9 - age, 1e9 - age))
    _executables._evict(tmp_path, -1)  # JAX's default: no limit
    assert len(list(tmp_path.glob("*.pkl"))) == 3
    _executables._evict(tmp_path, 250)
    assert sorted(p.stem for p in tmp_path.glob("*.pkl")) == ["middle", "newest"]
    _executables._evict(tmp_path, 0)  # the newest stays: it was just stored
    assert [p.stem for p in tmp_path.glob("*.pkl")] == ["newest"]
