"""Human-readable progress and reports of a solve: the per-iteration table and Ceres-style
summary that the command line prints, for Python users too."""

import sys
import time
from typing import Optional, TextIO

import jax

from ._solve import IterationInfo, Monitor, Solution, result_name

HEADER = (f"{'iter':>4} {'cost':>14} {'cost_change':>11} {'|gradient|':>10} {'|step|':>10} "
          f"{'tr_ratio':>9} {'tr_radius':>9} {'ls_iter':>7} {'time_s':>8}")


def iteration_line(info: IterationInfo, elapsed: Optional[float] = None) -> str:
    """One row of the progress table (Ceres' columns) for one problem's `IterationInfo`;
    `elapsed` seconds in the last column, blank when None."""
    time_column = f"{elapsed:8.3f}" if elapsed is not None else " " * 8
    return (f"{int(info.iteration):4d} {float(info.cost):14.6e} {float(info.cost_change):11.3e} "
            f"{float(info.gradient_max_norm):10.3e} {float(info.step_norm):10.3e} "
            f"{float(info.relative_decrease):9.2e} {float(info.radius):9.2e} "
            f"{int(info.linear_iterations):7d} {time_column}")


class ProgressPrinter(Monitor):
    """Prints the progress table while a solve runs, the start first as iteration 0, as Ceres'
    `minimizer_progress_to_stdout` does::

        solver = jaxba.LevenbergMarquardt(callback=jaxba.ProgressPrinter())

    `stream`: where to print (standard output by default). The time column counts from the
    start row. The printer is a static setting of the solver: keep one and reuse it, since a
    new printer compiles a new solver. Under `jax.vmap` the problems' rows interleave (each
    problem's start row comes with a header of its own, and the times count from the last
    start), and a problem that has stopped prints no more rows. Solves whose executables must hold no host callback (JAX's
    persistent compilation cache keeps none) can print the same table afterwards with
    `print_history`.
    """

    hears_start = True

    def __init__(self, stream: Optional[TextIO] = None):
        self.stream = stream
        self._start = None

    def _print(self, text: str) -> None:
        print(text, file=self.stream if self.stream is not None else sys.stdout, flush=True)

    def __call__(self, info: IterationInfo) -> None:
        now = time.perf_counter()
        if int(info.iteration) == 0:
            self._start = now
            self._print(HEADER)
        self._print(iteration_line(info, None if self._start is None else now - self._start))


def print_history(solution: Solution, stream: Optional[TextIO] = None) -> None:
    """The progress table of a finished solve (one problem), from its history, without times."""
    out = stream if stream is not None else sys.stdout
    print(HEADER, file=out)
    history = solution.stats.history
    for i in range(int(solution.stats.iterations) + 1):
        print(iteration_line(jax.tree_util.tree_map(lambda column: column[i], history)), file=out)


def full_report(solution: Solution) -> str:
    """A text report of a finished solve (one problem), laid out like Ceres'
    `Solver::Summary::FullReport`: sizes, linear solver, costs, iterations, termination."""
    value = solution.value
    iterations = int(solution.stats.iterations)
    accepted = int(solution.stats.accepted_iterations)
    initial, final = float(solution.initial_cost), float(solution.final_cost)
    linear_solver = solution.stats.linear_solver
    rows = [
        ("Solver Summary (jaxba)", ""),
        ("", ""),
        ("Cameras", value.cameras.shape[0]),
        ("Points", value.points.shape[0]),
        *[(f"Group {name}", group_rows.shape[0]) for name, group_rows in sorted((value.groups or {}).items())],
        ("Linear solver", type(linear_solver).__name__ if linear_solver is not None else "?"),
        ("Precision", str(value.points.dtype)),
        ("", ""),
        ("Initial cost", f"{initial:.6e}"),
        ("Final cost", f"{final:.6e}"),
        ("Change", f"{initial - final:.6e}"),
        ("", ""),
        ("Iterations", iterations),
        ("Accepted iterations", accepted),
        ("Rejected iterations", iterations - accepted),
        ("Linear solver iterations", int(solution.stats.linear_iterations)),
        ("", ""),
        ("Termination", f"{result_name(solution.result).upper()} ({solution.message})"),
    ]
    return "\n".join(f"{label:<30}{text}".rstrip() for label, text in rows)
