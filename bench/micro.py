"""Micro-benchmark of the batched small-matrix products on the hot path (see jaxba/_blocks.py).

    python bench/micro.py

Compares, for the block shapes of BAL (W: 9×3 per observation, Ladybug-49 sizes), einsum,
broadcast-multiply-sum and the unrolled form jaxba uses, and segment_sum over cameras and points.
Ratios are what matter; absolute times depend on the machine.
"""

import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np

from jaxba import _blocks as blocks


def timeit(f, *args, repeats=20):
    jax.block_until_ready(f(*args))
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = f(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeats * 1e3


def main(n_obs=31843, n_pairs=214329, n_cam=49, n_pt=7776):
    rng = np.random.default_rng(0)
    W = jnp.asarray(rng.standard_normal((n_obs, 9, 3)))
    x = jnp.asarray(rng.standard_normal((n_obs, 9)))
    A = jnp.asarray(rng.standard_normal((n_pairs, 9, 3)))
    B = jnp.asarray(rng.standard_normal((n_pairs, 9, 3)))
    cases = {
        "Wᵀx (n,9,3)": (
            lambda W, x: jnp.einsum("nab,na->nb", W, x),
            lambda W, x: jnp.sum(W * x[:, :, None], axis=1),
            jax.jit(blocks.rmatvec), (W, x)),
        "A Bᵀ (pairs,9,3)": (
            lambda A, B: jnp.einsum("pik,pjk->pij", A, B),
            lambda A, B: jnp.sum(A[:, :, None, :] * B[:, None, :, :], axis=-1),
            jax.jit(blocks.matmul_bt), (A, B)),
    }
    print("| product | einsum ms | broadcast-sum ms | unrolled ms | einsum/unrolled |")
    print("|---|---|---|---|---|")
    for name, (einsum, bcast, unrolled, args) in cases.items():
        te, tb, tu = timeit(jax.jit(einsum), *args), timeit(jax.jit(bcast), *args), timeit(unrolled, *args)
        print(f"| {name} | {te:.2f} | {tb:.2f} | {tu:.2f} | {te / tu:.1f} |")
    cam = jnp.asarray(rng.integers(0, n_cam, n_obs))
    pt = jnp.asarray(np.sort(rng.integers(0, n_pt, n_obs)))
    print()
    print(f"segment_sum over cameras (n,9): {timeit(jax.jit(lambda v: jax.ops.segment_sum(v, cam, n_cam)), x):.2f} ms")
    print(f"segment_sum over points, sorted (n,3): "
          f"{timeit(jax.jit(lambda v: jax.ops.segment_sum(v, pt, n_pt, indices_are_sorted=True)), x[:, :3]):.2f} ms")


if __name__ == "__main__":
    main()
