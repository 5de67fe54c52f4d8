"""Batch speed-up: one vmapped solve of 64 small problems against a Python loop of solves.

    python bench/batch.py [--batch 64] [--cameras 5] [--points 40] [--pad]

The problems are seeded synthetic BAL-style scenes of equal shapes (with ``--pad``: of
different sizes, padded to one shape by `jaxba.stack`). Both sides are compiled first and
timed warm; the ratio is what matters (the machine is shared).
"""


import os

# One OpenBLAS thread: see jaxba/_blas.py (busy-waiting BLAS threads on shared cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import jaxba
from helpers import perturbed, synthetic_bal


def scene(seed, n_cam, n_pt, pad):
    if pad:
        n_pt = n_pt - seed % 7
    ci, pi, obs, cams, pts = synthetic_bal(seed, num_cameras=n_cam, num_points=n_pt, obs_fraction=0.7,
                                           pixel_noise=0.5)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), ci, pi, obs, camera_pairs=True,
                                  fixed={"cameras": [0]})
    return problem, perturbed(jaxba.BAParams(jnp.asarray(cams), jnp.asarray(pts)), seed=seed + 1000)


def best_of(f, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--cameras", type=int, default=5)
    parser.add_argument("--points", type=int, default=40)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--pad", action="store_true", help="problems of different sizes, padded")
    args = parser.parse_args()
    solver = jaxba.LevenbergMarquardt(max_iterations=args.iterations, linear_solver=jaxba.DenseSchur())
    items = [scene(seed, args.cameras, args.points, args.pad) for seed in range(args.batch)]
    problems, inits = jaxba.stack([p for p, _ in items], [x for _, x in items])
    # The loop solves the same padded problems one at a time, so that it too compiles once
    # (unpadded, every pair count is a new shape and a new compilation).
    loop_items = [jax.tree_util.tree_map(lambda a: a[i], (problems, inits)) for i in range(args.batch)]
    one = eqx.filter_jit(lambda p, x: jaxba.solve(p, x, solver))
    many = eqx.filter_jit(eqx.filter_vmap(lambda p, x: jaxba.solve(p, x, solver)))

    t0 = time.perf_counter()
    jax.block_until_ready(many(problems, inits))
    compile_vmap = time.perf_counter() - t0
    t0 = time.perf_counter()
    for p, x in loop_items:
        jax.block_until_ready(one(p, x))
    first_loop = time.perf_counter() - t0

    t_vmap = best_of(lambda: many(problems, inits))
    t_loop = best_of(lambda: [one(p, x) for p, x in loop_items])
    out = many(problems, inits)
    costs = [float(one(p, x).final_cost) for p, x in loop_items]
    worst = max(abs(float(out.final_cost[i]) - c) / c for i, c in enumerate(costs))
    n_obs = sum(p.num_observations for p, _ in items)
    print(f"{args.batch} problems ({args.cameras} cameras, ~{args.points} points, {n_obs} observations in all"
          f"{', padded to one shape' if args.pad else ''}), {args.iterations} LM iterations max, "
          f"DenseSchur, float64, {jax.devices()[0].platform}")
    print(f"| | first call s (compile + run) | warm s | per problem ms |")
    print(f"|---|---|---|---|")
    print(f"| vmap (one solve) | {compile_vmap:.2f} | {t_vmap:.3f} | {1e3 * t_vmap / args.batch:.2f} |")
    print(f"| Python loop | {first_loop:.2f} | {t_loop:.3f} | {1e3 * t_loop / args.batch:.2f} |")
    print(f"speed-up of vmap over the loop (warm): {t_loop / t_vmap:.1f}x; "
          f"largest relative final-cost difference {worst:.1e}")


if __name__ == "__main__":
    main()
