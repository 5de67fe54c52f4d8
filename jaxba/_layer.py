"""Bundle adjustment as a layer of a model: an Equinox module whose forward pass is a solve."""

from typing import Optional

import equinox as eqx

from ._host import device_array
from ._implicit import ImplicitAdjoint, UnrolledAdjoint
from ._problem import BAParams, Problem
from ._solve import LevenbergMarquardt, Solution, solve


class BundleAdjustment(eqx.Module):
    """``layer(problem, params, weights=..., observations=...) -> Solution``.

    The layer has no parameters of its own: what is learnt is upstream of it (a network that
    predicts per-observation confidence `weights`, or corrected `observations`, or the values of
    fixed parameters in `params`), and gradients reach it through the solution by the implicit
    function theorem (`ImplicitAdjoint`, the default). `weights` and `observations` are given in
    the order the observations were passed to `Problem.build` (the problem keeps them sorted by
    point; the layer permutes them). Works as it is inside Flax modules too: call it from a
    ``flax.nnx.Module`` or ``flax.linen`` ``__call__``.
    """

    solver: LevenbergMarquardt = eqx.field(static=True, default_factory=LevenbergMarquardt)
    adjoint: ImplicitAdjoint | UnrolledAdjoint = eqx.field(static=True, default_factory=ImplicitAdjoint)

    def __call__(self, problem: Problem, params: BAParams, *, weights=None, observations=None) -> Solution:
        order = problem.observation_order
        if weights is not None:
            weights = device_array(weights)
            if weights.shape != (problem.num_observations,):
                raise ValueError(
                    f"weights must have one entry per observation, shape ({problem.num_observations},), "
                    f"got {weights.shape}."
                )
            problem = eqx.tree_at(lambda p: p.weights, problem, weights[order], is_leaf=lambda x: x is None)
        if observations is not None:
            shape = problem.observations.shape
            observations = device_array(observations)
            if observations.shape != shape:
                raise ValueError(f"observations must have shape {shape}, got {observations.shape}.")
            problem = eqx.tree_at(lambda p: p.observations, problem, observations[order])
        return solve(problem, params, self.solver, self.adjoint)
