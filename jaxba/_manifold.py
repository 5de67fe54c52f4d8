"""How a parameter row is updated by a tangent step: plain addition, or retraction on SE(3)."""

import abc

import equinox as eqx
from jaxtyping import Array, Float

from ._geometry import se3_retract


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

    def tangent_dim(self, ambient_dim: int) -> int:
        if ambient_dim < 7:
            raise ValueError(
                f"SE3Prefix needs at least 7 stored numbers per row (quaternion + translation), "
                f"got {ambient_dim}."
            )
        return ambient_dim - 1
