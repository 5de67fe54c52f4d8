"""The order of the camera-pair lists: sorted by block against observation order, in one process.

    python bench/pair_order.py                      # shared BAL and COLMAP problems, shipped one
    python bench/pair_order.py PROBLEM ... [--repeats 15]

`DenseSchur` forms the reduced camera matrix from one product per pair of observations of a point
(`jaxba/_schur.py`), each gathering its two observations' Jacobian rows (or, from
`FACTOR_MIN_PAIRS_PER_OBSERVATION` pairs per observation on, their per-observation factors) and
adding into its camera block. `build_camera_pairs` leaves the pairs in observation order on CPU
for at most `POINT_ORDER_MAX_BLOCKS` blocks or from that many pairs per observation on, and sorts
them by block otherwise. For each problem this compiles
both orders and alternates them: the reduced matrix alone (median of 3 × repeats), and a solve of
10 forced iterations (median of repeats); both orders give the same matrix to the bit, so the
solves take the same steps. A ratio below 1 means observation order is faster.
"""

import os
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import jaxba  # noqa: E402
from _timing import alternate, load_problem, problems_and_repeats  # noqa: E402
from jaxba._jacobian import linearize  # noqa: E402
from jaxba._problem import FACTOR_MIN_PAIRS_PER_OBSERVATION, POINT_ORDER_MAX_BLOCKS, build_camera_pairs  # noqa: E402
from jaxba._schur import ReducedSystem  # noqa: E402
from jaxba._structure import fixed_masks, structure_of  # noqa: E402

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "data"
DEFAULTS = [SHARED / "bal" / "problem-16-22106-pre.txt.bz2", SHARED / "bal" / "problem-21-11315-pre.txt.bz2",
            HERE.parent / "data" / "problem-49-7776-pre.txt.bz2",
            SHARED / "colmap" / "coke-scene2mesh", SHARED / "colmap" / "mouse-myhan1023"]


def measure(path: Path, repeats: int) -> dict:
    problem, params = load_problem(path)
    structure = structure_of(problem, params)
    masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    lin = jax.jit(lambda p, x: linearize(p, x, structure, masks))(problem, params)
    solver = jaxba.LevenbergMarquardt(max_iterations=10, function_tolerance=0.0, gradient_tolerance=0.0,
                                      parameter_tolerance=0.0)

    def matrix(pairs, lin):
        system = ReducedSystem.build(structure, pairs, lin.normal, lin.gradient, lin.normal.diagonal(), 1e-3, masks)
        return system.matrix()

    forms, solves, matrices = {}, {}, {}
    for name, by_block in (("block", True), ("observation", False)):
        pairs = build_camera_pairs(problem.camera_index, problem.point_index, problem.num_cameras,
                                   problem.num_points, sorted_by_block=by_block)
        ordered = eqx.tree_at(lambda p: p.camera_pairs, problem, pairs)
        form = jax.jit(matrix).trace(pairs, lin).lower().compile()
        solve = jax.jit(lambda p, x: jaxba.solve(p, x, solver)).trace(ordered, params).lower().compile()
        matrices[name] = np.asarray(form(pairs, lin))
        forms[name] = lambda form=form, pairs=pairs: form(pairs, lin)
        solves[name] = lambda solve=solve, ordered=ordered: solve(ordered, params).value
    assert np.array_equal(matrices["block"], matrices["observation"]), "the two orders gave different matrices"
    form_s, solve_s = alternate(forms, 3 * repeats), alternate(solves, repeats)
    return dict(problem=path.name, pairs=int(problem.camera_pairs.observation_a.shape[0]),
                blocks=problem.camera_pairs.num_blocks, default="block" if problem.camera_pairs.sorted_by_block else "observation",
                form=form_s, solve=solve_s)


def main():
    paths, repeats = problems_and_repeats(__doc__, DEFAULTS, "pair_order.py")
    print(f"{jax.default_backend()}, {os.cpu_count()} cores; observation order by default on CPU up to "
          f"{POINT_ORDER_MAX_BLOCKS} blocks, and from {FACTOR_MIN_PAIRS_PER_OBSERVATION} pairs per "
          "observation on (long tracks, pair products from per-observation factors)\n")
    print("| problem | pairs | blocks | default order | matrix ms, block | observation | ratio | "
          "10-iteration solve s, block | observation | ratio |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for path in paths:
        r = measure(path, repeats)
        f, s = r["form"], r["solve"]
        print(f"| {r['problem']} | {r['pairs']:,} | {r['blocks']:,} | {r['default']} | {f['block'] * 1e3:.1f} | "
              f"{f['observation'] * 1e3:.1f} | {f['observation'] / f['block']:.2f} | {s['block']:.3f} | "
              f"{s['observation']:.3f} | {s['observation'] / s['block']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
