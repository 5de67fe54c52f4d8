"""One process of a two-process sharded solve on localhost (tests/test_shard.py starts two):
each process has 2 emulated CPU devices, `jax.distributed` joins them into one mesh of 4, and
CPU collectives (gloo) carry the psums between the processes. Prints one JSON line: the
sharded solve's result, that of the same solve where each process read only its part of the file
(`jaxba.bal.load_sharded`), and (process 0) the unsharded solve's in the same process."""

import json
import os
import sys

process_id, port, path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                 "--xla_force_host_platform_device_count=2"]))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=2, process_id=process_id)

import numpy as np  # noqa: E402

import jaxba  # noqa: E402

problem, params = jaxba.bal.load(path)
solver = jaxba.LevenbergMarquardt(max_iterations=4, linear_solver=jaxba.SchurPCG())
assert len(jax.devices()) == 4 and len(jax.local_devices()) == 2
sharded = jaxba.shard(problem, jax.sharding.Mesh(np.asarray(jax.devices()), ("points",)))
solution = jaxba.solve(sharded, params, solver)
row = dict(process=process_id, cost=float(solution.final_cost), iterations=int(solution.iterations),
           pcg=int(solution.stats.linear_iterations), points=np.asarray(solution.value.points)[::997].tolist())
# Each process reading only its part of the file: the same solve, its points laid out by shards.
# What the process read is seen where load_sharded makes its part's problem from it.
read = []
to_problem = jaxba.bal._to_problem
jaxba.bal._to_problem = lambda data, *args, **kwargs: read.append(data) or to_problem(data, *args, **kwargs)
part, part_params = jaxba.bal.load_sharded(path, jax.sharding.Mesh(np.asarray(jax.devices()), ("points",)))
jaxba.bal._to_problem = to_problem
partial = jaxba.solve(part, part_params, solver)
index, rows = part.addressable_points(partial.value.points)
sample = np.isin(index, np.arange(0, problem.num_points, 997))
row["partial"] = dict(cost=float(partial.final_cost), iterations=int(partial.iterations),
                      pcg=int(partial.stats.linear_iterations), held=int(index.shape[0]),
                      read=dict(observations=read[0].num_observations, points=read[0].num_points,
                                cameras=read[0].num_cameras),
                      mine=sum(part.observation_counts[k] for k in range(4) if part.mesh.devices.flat[k].process_index
                               == jax.process_index()),
                      points={int(i): r.tolist() for i, r in zip(index[sample], rows[sample])})
if process_id == 0:
    single = jaxba.solve(problem, params, solver)
    row["single"] = dict(cost=float(single.final_cost), iterations=int(single.iterations),
                         pcg=int(single.stats.linear_iterations), points=np.asarray(single.value.points)[::997].tolist())
print(json.dumps(row), flush=True)
jax.distributed.shutdown()
