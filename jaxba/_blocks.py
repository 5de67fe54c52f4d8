"""Products of batches of small matrices, one per observation (or point, or camera).

XLA:CPU lowers ``einsum`` over batches of tiny matrices (contractions of length 2, 3 or 9) to a
loop of tiny dot products; unrolling the contraction into a sum of broadcast products lets it
fuse and vectorise instead. Measured on jaxlib 0.10 (bench/micro.py): 2-3× faster than
``einsum`` and than a broadcast-multiply followed by ``jnp.sum`` over the short axis.
"""

import math
from typing import Optional

import jax
import jax.numpy as jnp


def matvec(A, x):
    """``A x`` per batch element: ``(n, a, b), (n, b) -> (n, a)``."""
    return sum(A[:, :, j] * x[:, j, None] for j in range(A.shape[2]))


def rmatvec(A, x):
    """``Aᵀ x`` per batch element: ``(n, a, b), (n, a) -> (n, b)``."""
    return sum(A[:, i, :] * x[:, i, None] for i in range(A.shape[1]))


def matmul(A, B):
    """``A B`` per batch element: ``(n, a, k), (n, k, b) -> (n, a, b)``."""
    return sum(A[:, :, k, None] * B[:, None, k, :] for k in range(A.shape[2]))


def matmul_bt(A, B):
    """``A Bᵀ`` per batch element: ``(n, a, k), (n, b, k) -> (n, a, b)``."""
    return sum(A[:, :, k, None] * B[:, None, :, k] for k in range(A.shape[2]))


def matmul_at(A, B):
    """``Aᵀ B`` per batch element: ``(n, k, a), (n, k, b) -> (n, a, b)``."""
    return sum(A[:, k, :, None] * B[:, k, None, :] for k in range(A.shape[1]))


# Items per chunk of `chunked_segment_sum` on accelerators: 65536 9×9 blocks are 42 MB in float64.
CHUNK_SIZE = 1 << 16
# Bytes of blocks per chunk on CPU, where a chunk's blocks are written and then read back by
# the scatter-add: while they fit in the L2 cache (1 MiB per core here) that costs little,
# beyond it the sum runs at memory speed. The camera-pair blocks of coke-scene2mesh (422,256
# 6×6 products) took 12 ms in chunks of 2048 against 30 ms in chunks of 65536.
CPU_CHUNK_BYTES = 1 << 20
# The fewest items per chunk on any backend (`default_chunk_size`).
MIN_CHUNK_SIZE = 256
# Observations per chunk where a padded problem's residuals and Jacobian are evaluated in
# chunks on CPU, so that those of padding alone are skipped (`Problem.padding_start`). On
# problem-49 chunks of 2048 made the Jacobian 70 % slower than one evaluation of all of them,
# 4096 25 % and 8192 as fast; the padded solves of bench/incremental.py took as long with 4096
# as with 8192, so the larger, which costs a problem with little padding nothing, is taken.
PADDED_CHUNK = 8192


def padded_chunk_size():
    """`PADDED_CHUNK` on CPU; ``None`` (one evaluation of all observations) on GPU and TPU, whose
    kernels want few large chunks: there a padded problem's Jacobian is computed whole."""
    return PADDED_CHUNK if jax.default_backend() == "cpu" else None


def default_chunk_size(item_shape, dtype) -> int:
    """`chunked_segment_sum`'s items per chunk for blocks of `item_shape`: `CHUNK_SIZE` on GPU and
    TPU (few large kernels), on CPU the largest power of two (at least `MIN_CHUNK_SIZE`) whose
    blocks fit in `CPU_CHUNK_BYTES`. Chosen at trace time from `jax.default_backend()`."""
    if jax.default_backend() != "cpu":
        return CHUNK_SIZE
    item_bytes = max(1, math.prod(item_shape)) * jnp.dtype(dtype).itemsize
    return max(MIN_CHUNK_SIZE, 1 << max(0, (CPU_CHUNK_BYTES // item_bytes).bit_length() - 1))


def chunked_segment_sum(block_of, segment_ids, num_segments, indices_are_sorted=False,
                        chunk_size=None, padding_start=None):
    """``Σ_k block_of(k)`` into ``out[segment_ids[k]]`` for ``k < len(segment_ids)``, computing
    `block_of` on `chunk_size` indices at a time (inside a loop of static length).

    `padding_start` (a traced scalar, or ``None``): the items from there on are padding whose
    blocks are zero (`jaxba.pad`), and chunks that hold padding alone are skipped at run time.

    A sum over millions of per-item ``9×9`` blocks (the camera-pair products of the reduced camera
    matrix, ``W V⁻¹ Wᵀ`` per observation) would otherwise materialise every block at once:
    4.6 GB of temporaries on a 1M-observation problem. `block_of` maps an ``(m,)`` array of item
    indices to ``(m, ...)`` blocks. `chunk_size` defaults to `default_chunk_size` of the blocks.
    """
    n = segment_ids.shape[0]
    item = None
    # Up to MIN_CHUNK_SIZE items are one chunk whatever their shape, which then need not be
    # traced on its own (a second trace of `block_of`: a tenth of a small solve's tracing).
    if chunk_size is None and n > MIN_CHUNK_SIZE:
        # The blocks' shape from no items: one item would be out of range in an empty problem
        # (the observations of a pose graph).
        item = jax.eval_shape(block_of, jax.ShapeDtypeStruct((0,), jnp.int32))
        chunk_size = default_chunk_size(item.shape[1:], item.dtype)
    if n <= (chunk_size or MIN_CHUNK_SIZE):
        return jax.ops.segment_sum(
            block_of(jnp.arange(n)), segment_ids, num_segments=num_segments,
            indices_are_sorted=indices_are_sorted,
        )
    n_chunks = -(-n // chunk_size)
    # Equal chunks of at most chunk_size items, so that at most n_chunks - 1 are padding.
    chunk_size = -(-n // n_chunks)
    # Indices past the end are clamped onto the last item and sent to a spare segment that is
    # dropped at the end, so every chunk has the same shape.
    padded_ids = jnp.concatenate(
        [segment_ids, jnp.full((n_chunks * chunk_size - n,), num_segments, segment_ids.dtype)]
    )
    if item is None:
        item = jax.eval_shape(block_of, jax.ShapeDtypeStruct((0,), jnp.int32))

    def add_chunk(start, total):
        items = jnp.minimum(start + jnp.arange(chunk_size, dtype=jnp.int32), n - 1)
        ids = jax.lax.dynamic_slice_in_dim(padded_ids, start, chunk_size)
        return total.at[ids].add(block_of(items), indices_are_sorted=indices_are_sorted)

    def body(chunk, total):
        return _unless_padding(chunk * chunk_size, padding_start, add_chunk, total)

    total = jnp.zeros((num_segments + 1, *item.shape[1:]), item.dtype)
    return jax.lax.fori_loop(0, n_chunks, body, total)[:num_segments]


def _unless_padding(start, padding_start, add_chunk, carry):
    """``add_chunk(start, carry)``, or `carry` unchanged where the chunk at `start` holds padding
    alone (never without a `padding_start`). A `cond` rather than a loop of traced length, so that reverse mode (an unrolled
    adjoint, ``jax.grad`` of a padded cost) still differentiates through it. Under `vmap` with a
    batch of padding starts it computes both branches and selects between whole carries, which
    is why batches drop their starts (`_batch.without_padding_start`)."""
    if padding_start is None:
        return add_chunk(start, carry)
    return jax.lax.cond(start < padding_start, lambda c: add_chunk(start, c), lambda c: c, carry)


def map_observations(f, n: int, chunk_size: Optional[int] = None, padding_start=None):
    """``f(None)`` (all `n` items at once), or `chunked_map` of `f` where `chunk_size` asks for
    chunks or a `padding_start` does (`padded_chunk_size`: chunks whose padding is skipped). `f`
    maps item indices, or ``None`` for all of them, to per-item rows."""
    if chunk_size is None and padding_start is not None:
        chunk_size = padded_chunk_size()
    if chunk_size is None or n <= chunk_size:
        return f(None)
    return chunked_map(f, n, chunk_size, padding_start)


def chunked_map(f, n: int, chunk_size: int, padding_start=None):
    """``f(jnp.arange(n))`` computed `chunk_size` items at a time (inside a loop of static
    length), for an `f` that maps an ``(m,)`` array of item indices to a pytree of ``(m, ...)``
    arrays, each item's rows depending on that item alone. With `padding_start` (see
    `chunked_segment_sum`), chunks of padding alone are skipped and their rows left zero.

    Only the outputs are held whole; `f`'s temporaries (those of a residual's Jacobian: about
    500 bytes per BAL observation) are one chunk's. The last chunk ends at item ``n - 1`` and
    overlaps the one before it, which it overwrites with the same values, so that every chunk has
    the same shape and nothing is padded.
    """
    if n <= chunk_size:
        return f(jnp.arange(n, dtype=jnp.int32))
    shapes = jax.eval_shape(f, jax.ShapeDtypeStruct((chunk_size,), jnp.int32))
    out = jax.tree_util.tree_map(lambda s: jnp.zeros((n,) + s.shape[1:], s.dtype), shapes)

    def write_chunk(start, out):
        part = f(start + jnp.arange(chunk_size, dtype=jnp.int32))
        return jax.tree_util.tree_map(
            lambda whole, rows: jax.lax.dynamic_update_slice_in_dim(whole, rows, start, 0), out, part)

    def body(chunk, out):
        start = jnp.minimum(chunk * chunk_size, n - chunk_size)
        return _unless_padding(start, padding_start, write_chunk, out)

    return jax.lax.fori_loop(0, -(-n // chunk_size), body, out)
