"""The BLAS thread limit of a solve: in force while it runs, undone afterwards, in the library
and in the command line (OpenBLAS's busy-waiting threads slowed DenseSchur solves up to 8x)."""

import dataclasses

import pytest

import jaxba
from jaxba._blas import blas_thread_counts
from helpers import perturbed, synthetic_problem


def _scipy_openblas(counts):
    # jax's CPU LAPACK kernels (DenseSchur's Cholesky) run on the OpenBLAS that SciPy ships.
    return [path for path in counts if "scipy.libs" in path]


def test_solve_runs_with_one_blas_thread_and_restores_the_counts():
    problem, truth = synthetic_problem(seed=3, num_cameras=3, num_points=12)
    seen = []
    solver = jaxba.LevenbergMarquardt(linear_solver=jaxba.DenseSchur(), max_iterations=2,
                                      callback=lambda info: seen.append(blas_thread_counts()))
    with jaxba.limit_blas_threads(2):
        before = blas_thread_counts()
        assert set(before.values()) == {2}
        jaxba.solve(problem, perturbed(truth, seed=4), solver)
        assert blas_thread_counts() == before  # the user's setting is back
        seen_default = list(seen)
        seen.clear()
        jaxba.solve(problem, perturbed(truth, seed=4), dataclasses.replace(solver), blas_threads=None)
    assert seen_default and _scipy_openblas(seen_default[0])
    # Read from inside the running solve (the callback runs on the host during the loop).
    assert all(set(counts.values()) == {1} for counts in seen_default), seen_default
    assert all(set(counts.values()) == {2} for counts in seen), seen  # blas_threads=None


def test_limit_rejects_a_bad_count():
    with pytest.raises(ValueError, match="positive integer"):
        with jaxba.limit_blas_threads(0):
            pass
