"""Robust losses ρ(s) of the squared residual norm ``s = ‖r‖²``, and Ceres' corrector that puts
them inside the normal equations.

Each loss returns ``(ρ, ρ', ρ'')`` at ``s``; the cost of an observation is ``½·w·ρ(s)``. The
definitions and the `scale` convention (``a``: the residual norm where the loss departs from
least squares) are Ceres'. `robustify` rescales the residual and its Jacobian blocks (the Triggs
correction, clamped as Ceres does: when ``ρ'' ≤ 0`` only the ``√ρ'`` scaling is applied), so that
``J̃ᵀr̃ = w·ρ'·Jᵀr`` is the exact gradient of the robust cost.
"""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractLoss(eqx.Module):
    @abc.abstractmethod
    def __call__(self, s: Float[Array, "..."]):
        """``(ρ(s), ρ'(s), ρ''(s))``."""
        raise NotImplementedError


class TrivialLoss(AbstractLoss):
    """Plain least squares: ``ρ(s) = s``."""

    def __call__(self, s):
        return s, jnp.ones_like(s), jnp.zeros_like(s)


class _ScaledLoss(AbstractLoss):
    scale: Float[Array, ""]

    def __init__(self, scale=1.0):
        self.scale = jnp.asarray(scale)


class HuberLoss(_ScaledLoss):
    """``ρ(s) = s`` for ``s ≤ a²``, else ``2a√s - a²``."""

    def __call__(self, s):
        a = self.scale
        outlier = s > a * a
        root = jnp.sqrt(jnp.where(outlier, s, 1.0))
        rho = jnp.where(outlier, 2 * a * root - a * a, s)
        d1 = jnp.where(outlier, a / root, 1.0)
        d2 = jnp.where(outlier, -d1 / (2 * jnp.where(outlier, s, 1.0)), 0.0)
        return rho, d1, d2


class SoftL1Loss(_ScaledLoss):
    """``ρ(s) = 2a²(√(1 + s/a²) - 1)``."""

    def __call__(self, s):
        b = self.scale**2
        t = jnp.sqrt(1 + s / b)
        return 2 * b * (t - 1), 1 / t, -1 / (2 * b * t**3)


class CauchyLoss(_ScaledLoss):
    """``ρ(s) = a² log(1 + s/a²)``."""

    def __call__(self, s):
        b = self.scale**2
        t = 1 + s / b
        return b * jnp.log(t), 1 / t, -1 / (b * t * t)


class ArctanLoss(_ScaledLoss):
    """``ρ(s) = a·atan(s/a)``."""

    def __call__(self, s):
        a = self.scale
        inv = 1 / (1 + (s / a) ** 2)
        return a * jnp.arctan(s / a), inv, -2 * s / (a * a) * inv * inv


class TukeyLoss(_ScaledLoss):
    """``ρ(s) = a²/3·(1 - (1 - s/a²)³)`` for ``s ≤ a²``, else ``a²/3`` (outliers are ignored)."""

    def __call__(self, s):
        b = self.scale**2
        inlier = s <= b
        t = jnp.where(inlier, 1 - s / b, 0.0)
        return b / 3 * (1 - t**3), t * t, jnp.where(inlier, -2 * t / b, 0.0)


def _safe_sqrt(x):
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def robustify(loss: AbstractLoss, weights, r, *jacobians):
    """Ceres' corrector: the residuals and Jacobian blocks whose Gauss-Newton model is that of
    ``½·w·ρ(‖r‖²)``, and each observation's robust cost ``½·w·ρ``.

    Returns ``(r_corrected, *jacobians_corrected, per_observation_cost)``; a ``None`` Jacobian
    stays ``None``.
    """
    s = jnp.sum(r * r, axis=-1)
    rho, d1, d2 = loss(s)
    # Square roots are taken only of positive values (zeros are masked before the root), so
    # that reverse mode through an unrolled solve never meets sqrt'(0) = inf times zero.
    sqrt_d1 = _safe_sqrt(d1)
    correct = (s > 0) & (d2 > 0)
    safe_s = jnp.where(correct, s, 1.0)
    D = jnp.where(correct, 1 + 2 * safe_s * d2 / jnp.where(correct, d1, 1.0), 1.0)
    alpha = jnp.where(correct, 1 - jnp.sqrt(D), 0.0)
    residual_scale = sqrt_d1 / (1 - alpha)
    alpha_over_s = alpha / safe_s
    sqrt_w = jnp.ones_like(s) if weights is None else _safe_sqrt(weights)

    def correct_block(J):
        if J is None:
            return None
        rJ = jnp.sum(r[:, :, None] * J, axis=1)  # rᵀJ, (n, d)
        return (sqrt_w * sqrt_d1)[:, None, None] * (J - alpha_over_s[:, None, None] * r[:, :, None] * rJ[:, None, :])

    w = jnp.ones_like(s) if weights is None else weights
    return (
        (sqrt_w * residual_scale)[:, None] * r,
        *(correct_block(J) for J in jacobians),
        0.5 * w * rho,
    )
