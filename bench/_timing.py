"""The timing the benchmarks share: compile `jaxba.solve` for one problem apart, then run it warm."""

import time

import jax

import jaxba


def compile_and_solve(problem, params, solver, repeats=1):
    """``(solution, compile_s, solve_s)``: `jaxba.solve` lowered and compiled for `problem` (timed
    apart), then `repeats` warm solves with jaxba's BLAS thread limit; `solve_s` is the fastest."""
    t0 = time.perf_counter()
    compiled = jax.jit(jaxba.solve, static_argnames=("solver", "throw")).lower(
        problem, params, solver=solver, throw=False).compile(jaxba.compiler_options())
    compile_s = time.perf_counter() - t0
    solve_s = float("inf")
    with jaxba.limit_blas_threads():
        for _ in range(repeats):
            t0 = time.perf_counter()
            solution = jax.block_until_ready(compiled(problem, params))
            solve_s = min(solve_s, time.perf_counter() - t0)
    return solution, compile_s, solve_s
