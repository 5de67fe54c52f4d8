"""Products of batches of small matrices, one per observation (or point, or camera).

XLA:CPU lowers ``einsum`` over batches of tiny matrices (contractions of length 2, 3 or 9) to a
loop of tiny dot products; unrolling the contraction into a sum of broadcast products lets it
fuse and vectorise instead. Measured on jaxlib 0.10 (bench/micro.py): 2-3× faster than
``einsum`` and than a broadcast-multiply followed by ``jnp.sum`` over the short axis.
"""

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
