"""Solvers of the reduced system ``S x = b`` (the points eliminated), as objects with behaviour.

A solver sees the reduced system only through its interface (`_schur.ReducedSystem`): ``b``
and ``x`` are tuples with one ``(rows, d)`` array per reduced block (cameras, then parameter
groups), ``S_times(x)``, ``diagonal_blocks()`` (one ``d×d`` block per row of every reduced block),
``block_jacobi()`` (PCG's preconditioner, ``r ↦ P⁻¹ r``) and ``matrix()`` (the explicit ``S``, in `ReducedBlock.offset` order). A new solver (a sparse factorisation, a
multi-device PCG) is one more final subclass of `AbstractReducedSolver`; nothing else changes.
"""

import abc
from typing import ClassVar, Optional

import equinox as eqx
import jax
import jax.numpy as jnp

from ._static import require_python_numbers

FLOAT64_ETA = 0.1
FLOAT32_ETA = 0.01


class AbstractReducedSolver(eqx.Module):
    """Solves the reduced camera system of one damped Gauss-Newton step.

    `needs_camera_pairs`: whether the problem must carry the camera-pair lists
    (`Problem.build(..., camera_pairs=True)`).
    """

    needs_camera_pairs: ClassVar[bool] = False

    @abc.abstractmethod
    def solve(self, system) -> tuple:
        """``(x, linear_iterations)``, `x` shaped like ``system.b``."""


def _tree_dot(a, b):
    return sum(jnp.sum(x * y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _axpy(alpha, x, y):
    return jax.tree_util.tree_map(lambda u, v: alpha * u + v, x, y)


class SchurPCG(AbstractReducedSolver):
    """Preconditioned conjugate gradients on the reduced camera system, never forming ``S``.

    The preconditioner is block Jacobi: the inverses of the diagonal ``d×d`` blocks of ``S``, one
    per camera and per parameter-group row (`ReducedSystem.diagonal_blocks`), a camera joined
    with its own rows of groups that give each image a row of its own (`_schur.BlockJacobi`).
    The iteration stops, as Ceres' does inside Levenberg-Marquardt, when the quadratic model
    ``Q(x) = ½xᵀSx - bᵀx`` stalls: ``i·(Q_i - Q_{i-1})/Q_i < eta`` (Nash and Sofer's forcing
    test), or after `max_iterations`.

    `eta` defaults to ``None``: 0.1 (Ceres' default) for float64 systems and 0.01 (the value of
    Ceres' BAL example) for float32 ones. In float64, 0.01 costs about twice the PCG iterations
    for the same final cost on Ladybug-49; in float32, 0.1 stopped problem-73 0.33 % above the
    float64 cost, 0.01 within 0.001 % (docs/solvers.md, float32).
    """

    eta: Optional[float] = eqx.field(static=True, default=None)
    max_iterations: int = eqx.field(static=True, default=500)
    min_iterations: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        require_python_numbers(self, {"max_iterations": int, "min_iterations": int}, ("eta",))
        if self.eta is not None and not 0 < self.eta <= 1:
            raise ValueError(f"SchurPCG.eta (the forcing tolerance) must lie in (0, 1], got {self.eta}.")

    def forcing_tolerance(self, dtype) -> float:
        """`eta`, or its default for systems of `dtype`."""
        if self.eta is not None:
            return self.eta
        return FLOAT32_ETA if jnp.dtype(dtype) == jnp.float32 else FLOAT64_ETA

    def solve(self, system) -> tuple:
        eta = self.forcing_tolerance(system.b[0].dtype)
        precondition = system.block_jacobi()
        b = system.b
        dot = _tree_dot
        x0 = jax.tree_util.tree_map(jnp.zeros_like, b)
        z0 = precondition(b)
        # state: x, r, p, rz, Q, iteration, done
        init = (x0, b, z0, dot(b, z0), jnp.zeros((), b[0].dtype), jnp.asarray(0, jnp.int32), dot(b, b) == 0)

        def cond(state):
            *_, i, done = state
            return (~done) & (i < self.max_iterations)

        def body(state):
            x, r, p, rz, Q_prev, i, _ = state
            Sp = system.S_times(p)
            pSp = dot(p, Sp)
            curvature_ok = pSp > 0
            alpha = jnp.where(curvature_ok, rz / jnp.where(curvature_ok, pSp, 1.0), 0.0)
            x = _axpy(alpha, p, x)
            r = _axpy(-alpha, Sp, r)
            i = i + 1
            Q = -0.5 * (dot(b, x) + dot(r, x))
            zeta = i * (Q - Q_prev) / jnp.where(Q == 0, 1.0, Q)
            converged = (zeta < eta) & (i >= self.min_iterations)
            z = precondition(r)
            rz_new = dot(r, z)
            beta = rz_new / jnp.where(rz == 0, 1.0, rz)
            p = _axpy(beta, p, z)
            done = converged | ~curvature_ok | (rz_new <= 0)
            return x, r, p, rz_new, Q, i, done

        x, *_, iterations, _ = jax.lax.while_loop(cond, body, init)
        return x, iterations


class DenseSchur(AbstractReducedSolver):
    """Forms the reduced camera matrix ``S`` explicitly and solves it by Cholesky.

    Needs the camera-pair lists of `Problem.build(..., camera_pairs=True)`. Exact, and the
    fastest choice while ``num_cameras × dc`` is small (up to a few thousand).
    """

    needs_camera_pairs: ClassVar[bool] = True

    def solve(self, system) -> tuple:
        S = system.matrix()
        b = jnp.concatenate([b_block.reshape(-1) for b_block in system.b])
        # The Cholesky factorisation lineax's Cholesky runs, called directly: inside shard_map
        # (a sharded solve, a batch over devices) lineax refuses the vector, whose structure
        # carries the manual mesh while the operator's does not. A failed factorisation (S not
        # positive definite) is NaN, which the trust-region loop treats as a failed step.
        x = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S), b)
        parts, start = [], 0
        for b_block in system.b:
            parts.append(x[start:start + b_block.size].reshape(b_block.shape))
            start += b_block.size
        return tuple(parts), jnp.asarray(1, jnp.int32)


class SparseSchur(AbstractReducedSolver):
    """Forms the reduced camera matrix ``S`` as a sparse matrix (only its nonzero camera blocks)
    and factorises it on the host with SciPy's SuperLU, through `jax.pure_callback`.

    For reduced systems too large for `DenseSchur` whose sparsity `SchurPCG`'s block-Jacobi
    preconditioner handles poorly: pose graphs, whose long chains of poses PCG converges on
    slowly. SciPy is already a dependency, its SuperLU is a well-kept sparse direct solver with
    a fill-reducing ordering, and the callback lets the solve run inside `jax.jit` (under
    `jax.vmap` one problem at a time). Needs the camera-pair lists, and no parameter groups.
    The factorisation runs on the CPU whatever the device, and the step is not differentiated
    through (the implicit adjoint only solves with it).
    """

    needs_camera_pairs: ClassVar[bool] = True

    def solve(self, system) -> tuple:
        values, rows, cols = system.sparse_entries()
        b = system.b[0]
        x = jax.pure_callback(_sparse_solve, jax.ShapeDtypeStruct(b.shape, b.dtype), values, rows, cols, b,
                              vmap_method="sequential")
        return (x,), jnp.asarray(1, jnp.int32)


# SparseSchur's orderings by pattern, the least recently used dropped first; a vmapped batch of
# pose graphs calls the solve once per graph per iteration, so this bounds the batch that keeps
# its orderings.
_ORDERINGS: dict = {}
_MAX_ORDERINGS = 64


def _sparse_solve(values, rows, cols, b):
    """``S⁻¹ b`` on the host, `S` given by summed coordinate entries of its camera blocks (`b` is
    ``(cameras, camera dof)``); NaN when it is singular."""
    import numpy as np
    import scipy.sparse
    import scipy.sparse.linalg

    # Factorised in float64 whatever the problem's dtype: a float32 reduced matrix loses
    # definiteness (docs/solvers.md, float32).
    values, b = np.asarray(values, dtype=np.float64), np.asarray(b)
    rows, cols = np.asarray(rows), np.asarray(cols)
    n = b.size
    block = b.shape[-1] if b.ndim == 2 else 1
    # S is symmetric positive definite: pivots taken on the diagonal (symmetric mode) keep the
    # factors' fill that of a Cholesky factorisation of the ordered matrix (partial pivoting broke
    # the ordering: manhattan.g2o took 26.5 s instead of 2.7 s, sphere2500 265 s instead of 3.6 s).
    symmetric = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    # The fill-reducing ordering is found on the pattern of the camera blocks, a matrix block² times
    # smaller than S, once per pattern (every iteration of a solve has the same one), and S is
    # factorised in that order: the same fill as SuperLU's ordering of S itself, whose cost was
    # 45% of the factorisation (torus3D: 1.5 s of 2.8 s).
    key = (n, block, rows.size, rows[::997].tobytes(), cols[::997].tobytes())
    entry = _ORDERINGS.pop(key, None)  # a key shared by two patterns costs speed, never accuracy
    if entry is None:
        cameras = n // block
        pattern = scipy.sparse.csc_matrix((np.ones(rows.size), (rows // block, cols // block)),
                                          shape=(cameras, cameras))
        pattern.sum_duplicates()
        pattern.data[:] = 1.0
        pattern = (pattern + cameras * scipy.sparse.identity(cameras, format="csc")).tocsc()  # no pivoting
        order = np.argsort(scipy.sparse.linalg.splu(pattern, permc_spec="MMD_AT_PLUS_A", **symmetric).perm_c)
        permutation = (order[:, None] * block + np.arange(block)).reshape(-1)
        inverse = np.empty_like(permutation)
        inverse[permutation] = np.arange(n)
        entry = permutation, inverse
        while len(_ORDERINGS) >= _MAX_ORDERINGS:
            _ORDERINGS.pop(next(iter(_ORDERINGS)), None)
    _ORDERINGS[key] = entry  # last in the dict: least recently used first out
    permutation, inverse = entry
    # Entry (r, c) of S is entry (inverse[r], inverse[c]) of P·S·Pᵀ.
    matrix = scipy.sparse.csc_matrix((values, (inverse[rows], inverse[cols])), shape=(n, n))
    try:
        x = np.empty(n)
        x[permutation] = scipy.sparse.linalg.splu(matrix, permc_spec="NATURAL", **symmetric).solve(
            b.reshape(-1).astype(np.float64)[permutation])
    except RuntimeError:  # "Factor is exactly singular"
        x = np.full(n, np.nan)
    return x.reshape(b.shape).astype(b.dtype)
