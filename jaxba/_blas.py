"""How many threads the BLAS libraries behind jax's CPU LAPACK kernels may use during a solve.

jax's CPU Cholesky and triangular solves (the `DenseSchur` factorisation) call the LAPACK that
SciPy ships, on SciPy's OpenBLAS. OpenBLAS threads busy-wait between calls, so on cores that
XLA's own threads (or any other process) also need, they steal the time the rest of the solve
wants: on 2 shared cores the README's Ladybug solve took 15.5 s instead of 1.9 s. One thread
costs nothing at the sizes `DenseSchur` takes (up to 5000 unknowns).

The environment variable ``OPENBLAS_NUM_THREADS`` only works if it is set before OpenBLAS is
loaded, which ``import numpy`` (and so ``import jaxba``) already does; the limit is therefore
set at run time through threadpoolctl, for the duration of a solve, and the previous counts are
restored afterwards, so a user's own numpy code keeps its threads.
"""

import contextlib
from typing import Iterator, Optional


def _load_jax_lapack() -> None:
    # jaxlib resolves its CPU LAPACK kernels from SciPy's cython_lapack the first time one runs;
    # importing it here loads that OpenBLAS now, so that the limit below reaches it.
    import scipy.linalg.cython_lapack  # noqa: F401


@contextlib.contextmanager
def limit_blas_threads(num_threads: Optional[int] = 1) -> Iterator[None]:
    """Within the block, every loaded BLAS library (including the OpenBLAS that jax's CPU
    LAPACK kernels use) runs on at most `num_threads` threads; the previous counts come back
    on exit. ``None`` leaves the counts as they are.

    `jaxba.solve` does this by itself when it is called with concrete arrays; wrap your own
    call of a `jax.jit`-compiled solve in it when you compile the solve yourself::

        with jaxba.limit_blas_threads():
            solution = jax.block_until_ready(compiled_solve(problem, params))

    (block inside the ``with``: jax dispatches asynchronously.)
    """
    if num_threads is None:
        yield
        return
    if not isinstance(num_threads, int) or isinstance(num_threads, bool) or num_threads < 1:
        raise ValueError(f"the number of BLAS threads must be a positive integer or None, got {num_threads!r}.")
    import threadpoolctl

    _load_jax_lapack()
    # One thread controls OpenBLAS's process-wide count: threadpoolctl ignores limits set from
    # any other thread while that one lives, so solves run from several Python threads get the
    # controlling thread's limit (nesting within one thread restores correctly).
    with threadpoolctl.threadpool_limits(limits=num_threads, user_api="blas"):
        yield


def blas_thread_counts() -> dict:
    """``{library path: number of threads}`` for every loaded BLAS library, now."""
    import threadpoolctl

    _load_jax_lapack()
    return {info["filepath"]: info["num_threads"]
            for info in threadpoolctl.threadpool_info() if info["user_api"] == "blas"}
