"""A batch of problems split over the devices of a mesh along the batch axis (`solve_batch`).

Each device solves its slice of the batch with the vmapped solve, whose loop runs until the
slice's own problems have stopped: a device whose problems converge early does not wait for
the others' iterations, only for the end of the program.
"""

from typing import Optional

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ._batch import without_padding_start
from ._host import device_array
from ._problem import BAParams, Problem
from ._shard import one_axis_mesh
from ._solve import LevenbergMarquardt, Solution, _solve

BATCH_AXIS = "batch"


def solve_batch(problems: Problem, params: BAParams, solver: Optional[LevenbergMarquardt] = None, *,
                mesh: Optional[Mesh] = None) -> Solution:
    """Solve a stacked batch of problems (`jaxba.stack`, or problems stacked leaf by leaf), each
    device of `mesh` (default: every device, ``jax.devices()``) taking an equal slice of it.

    Returns the `Solution` of the batch, as ``eqx.filter_vmap(jaxba.solve)(problems, params,
    solver, throw=False)`` does on one device: one entry per problem, each equal to its own
    solve. A batch that does not divide among the devices is padded with copies of its last
    problem, which are dropped from the result. Read `Solution.failed` for problems whose solve
    failed (nothing is raised for them). Not differentiable (use the single-device vmap).
    """
    if not isinstance(problems, Problem):
        raise TypeError(f"solve_batch takes stacked jaxba.Problems, got {type(problems).__name__}.")
    mesh = one_axis_mesh(mesh, BATCH_AXIS)
    batch = problems.camera_index.shape[0] if problems.camera_index.ndim == 2 else None
    if batch is None:
        raise ValueError("solve_batch takes a batch: problems stacked along a leading axis (jaxba.stack), got one "
                         f"problem (camera_index of shape {problems.camera_index.shape}).")
    # A batch of padding starts (problems padded, then stacked leaf by leaf) would turn the
    # solver's skip of padded chunks into a select over whole accumulators; the padded rows have
    # weight zero either way.
    return _solve_batch(without_padding_start(problems), params, solver, mesh, batch)


@eqx.filter_jit
def _solve_batch(problems, params, solver, mesh, batch):
    padded = -(-batch // mesh.size) * mesh.size
    take = device_array(np.minimum(np.arange(padded), batch - 1))
    arrays, static = eqx.partition((problems, params), eqx.is_array)
    arrays = jax.tree_util.tree_map(lambda x: jax.lax.stop_gradient(x[take]), arrays)

    def per_device(arrays):
        problems, params = eqx.combine(arrays, static)
        return eqx.filter_vmap(lambda p, x: _solve(p, x, solver, None, False))(problems, params)

    spec = PartitionSpec(BATCH_AXIS)
    solution = jax.shard_map(per_device, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)(arrays)
    return jax.tree_util.tree_map(lambda x: x[:batch], solution)
