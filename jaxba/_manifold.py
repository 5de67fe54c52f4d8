"""How a parameter row is updated by a tangent step: plain addition, or retraction on SE(3)."""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._geometry import se2_retract, se3_retract


class AbstractManifold(eqx.Module):
    """The update rule of one parameter row: ``retract(x, delta)`` with ``delta`` in the tangent
    space, of dimension ``tangent_dim(ambient_dim)``. Jacobians are taken with respect to
    ``delta`` at zero, so the linear system lives in tangent coordinates."""

    @abc.abstractmethod
    def retract(self, x: Float[Array, " n"], delta: Float[Array, " m"]) -> Float[Array, " n"]:
        raise NotImplementedError

    @abc.abstractmethod
    def tangent_dim(self, ambient_dim: int) -> int:
        raise NotImplementedError

    def ambient_mask(self, tangent_mask: Float[Array, " m"], ambient_dim: int) -> Float[Array, " n"]:
        """Which stored numbers are fixed, given which tangent coordinates are: by default a
        stored number is fixed only when the whole row is (a partly fixed pose has no stored
        coordinate that is exactly held)."""
        if tangent_mask.shape[-1] == ambient_dim:
            return tangent_mask
        whole = jnp.all(tangent_mask > 0, axis=-1, keepdims=True)
        return jnp.broadcast_to(whole, tangent_mask.shape[:-1] + (ambient_dim,)).astype(tangent_mask.dtype)


class Euclidean(AbstractManifold):
    """Every coordinate is a plain vector-space coordinate: ``retract(x, delta) = x + delta``."""

    def retract(self, x, delta):
        return x + delta

    def tangent_dim(self, ambient_dim: int) -> int:
        return ambient_dim


class SE3Prefix(AbstractManifold):
    """The first 7 stored numbers are an SE(3) pose ``(qw, qx, qy, qz, tx, ty, tz)``, retracted
    by ``T ∘ exp(delta[:6])``; the remaining coordinates (intrinsics, say) are Euclidean."""

    def retract(self, x, delta):
        pose = se3_retract(x[:7], delta[:6])
        return x.at[:7].set(pose).at[7:].add(delta[6:])

    def ambient_mask(self, tangent_mask, ambient_dim):
        pose = jnp.all(tangent_mask[..., :6] > 0, axis=-1, keepdims=True)
        pose = jnp.broadcast_to(pose, tangent_mask.shape[:-1] + (7,)).astype(tangent_mask.dtype)
        return jnp.concatenate([pose, tangent_mask[..., 6:]], axis=-1)

    def tangent_dim(self, ambient_dim: int) -> int:
        if ambient_dim < 7:
            raise ValueError(
                f"SE3Prefix needs at least 7 stored numbers per row (quaternion + translation), "
                f"got {ambient_dim}."
            )
        return ambient_dim - 1


class SE2(AbstractManifold):
    """A planar pose stored as ``(x, y, θ)``, retracted by ``T ∘ exp(delta)`` with ``delta =
    (v_x, v_y, ω)`` (GTSAM's ``Pose2`` update); θ is not wrapped in storage."""

    def retract(self, x, delta):
        return se2_retract(x, delta)

    def tangent_dim(self, ambient_dim: int) -> int:
        if ambient_dim != 3:
            raise ValueError(f"SE2 stores a planar pose in 3 numbers (x, y, θ), got {ambient_dim}.")
        return 3
