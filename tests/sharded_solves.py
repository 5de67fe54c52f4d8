"""Solves of small problems, unsharded and sharded over 4 emulated CPU devices, printed as one
JSON line each; run by tests/test_shard.py in a process of its own (the device count is fixed
when jax starts, and the rest of the suite runs on one device)."""

import dataclasses
import json
import os
import sys

os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                 "--xla_force_host_platform_device_count=4"]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jaxba  # noqa: E402


def cases():
    """(name, problem, start, solver): the linear solvers with groups (shared and one per image,
    whose preconditioner joins each camera with its row), fixed parameters, weights and a
    robust loss."""
    owned = jaxba.synthetic.pinhole_scene(seed=4, num_cameras=6, num_points=60, num_intrinsics=6, pixel_noise=0.5)
    shared = jaxba.synthetic.pinhole_scene(seed=3, num_cameras=6, num_points=60, num_intrinsics=2, radial=True, pixel_noise=0.5)
    fixed = {"cameras": [0], "points": [3, 17], "intrinsics": jaxba.Fix(rows=[1], coordinates=(0,))}
    rng = np.random.default_rng(0)
    for scene_name, scene in (("owned", owned), ("shared", shared)):
        weights = rng.uniform(0.5, 2.0, scene["camera_index"].shape[0])
        problem, truth = jaxba.synthetic.pinhole_problem(scene, fixed=fixed, loss=jaxba.HuberLoss(2.0),
                                                         weights=weights)
        # Near the optimum, with pixel noise (so that the optimal cost is not zero), and PCG with
        # a tight forcing tolerance: truncated PCG steps on these small ill-conditioned scenes
        # magnify the rounding differences of sums taken in another order, and at eta = 0.1 the
        # two trajectories part at the 1e-9 level within 15 iterations.
        start = jaxba.synthetic.perturb(truth, pose_sigma=(0.002,) * 3 + (0.01,) * 3, point_sigma=0.01,
                                        intrinsics_sigma=(2.0, 2.0, 0.5, 0.5, 0.002, 0.0002))
        for solver_name, linear_solver in (("pcg", jaxba.SchurPCG(eta=1e-8)), ("dense", jaxba.DenseSchur())):
            solver = jaxba.LevenbergMarquardt(max_iterations=30, linear_solver=linear_solver)
            yield f"{scene_name}-{solver_name}", problem, start, solver


def bal_cases(path):
    """The shipped Ladybug problem (49 cameras, 31,843 observations) with camera 0 held and a
    Huber loss, PCG at its default forcing tolerance."""
    data = jaxba.bal.read(path)
    problem, start = jaxba.bal.to_problem(data, fixed={"cameras": [0]}, loss=jaxba.HuberLoss(1.0))
    yield "bal-pcg", problem, start, jaxba.LevenbergMarquardt(max_iterations=10, linear_solver=jaxba.SchurPCG())


def batch_check():
    """Six problems of different sizes stacked, solved over 4 devices (padded to 8) and by the
    vmapped solve on one device."""
    import equinox as eqx

    items = []
    for seed in range(6):
        scene = jaxba.synthetic.pinhole_scene(seed=seed, num_cameras=4 + seed % 3, num_points=20 + 3 * seed,
                                              pixel_noise=0.5)
        problem, truth = jaxba.synthetic.pinhole_problem(scene, fixed={"cameras": [0], "intrinsics": True})
        items.append((problem, jaxba.synthetic.perturb(truth, seed=seed, intrinsics_sigma=(0.0,) * 4)))
    problems, params = jaxba.stack([p for p, _ in items], [x for _, x in items])
    solver = jaxba.LevenbergMarquardt(max_iterations=30)
    many = jaxba.solve_batch(problems, params, solver)
    one = eqx.filter_vmap(lambda p, x: jaxba.solve(p, x, solver, throw=False))(problems, params)
    print(json.dumps(dict(
        name="batch", shards=4, balance=1.0,
        single=np.asarray(one.final_cost).tolist(), sharded=np.asarray(many.final_cost).tolist(),
        single_iterations=np.asarray(one.iterations).tolist(), sharded_iterations=np.asarray(many.iterations).tolist(),
        points=float(np.abs(np.asarray(one.value.points) - np.asarray(many.value.points)).max()),
    )), flush=True)


def gradient_check():
    """The implicit gradient of the sharded solve (observations, weights, fixed values, the
    data of camera-only terms) against the unsharded one, on one problem with all of them:
    shared intrinsics with a fixed coordinate, fixed cameras and points, weights, a Huber loss,
    a prior and a relative term on the cameras (whose share every shard carries). (The adjoint's
    PCG is the forward solve's, which the solves below check sharded; with it the gradients
    agreed to 2e-10 as well.)"""
    from helpers import sharded_and_unsharded_gradients

    scene = jaxba.synthetic.pinhole_scene(seed=5, num_cameras=6, num_points=40, num_intrinsics=2, pixel_noise=0.5)
    weights = np.linspace(0.5, 2.0, scene["camera_index"].shape[0])
    fixed = {"cameras": [0], "points": [2, 9], "intrinsics": jaxba.Fix(rows=[1], coordinates=(0,))}
    problem, truth = jaxba.synthetic.pinhole_problem(scene, fixed=fixed, weights=weights, loss=jaxba.HuberLoss(2.0))
    centres = np.asarray(jax.vmap(jaxba.camera_centre)(truth.cameras))
    prior = jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [1, 3], centres[[1, 3]] + 0.05,
                                   weights=np.full(2, 100.0))
    rng = np.random.default_rng(3)
    baseline = lambda a, b, length: jnp.sqrt(jnp.sum((jaxba.camera_centre(a) - jaxba.camera_centre(b)) ** 2))[None] - length
    lengths = np.linalg.norm(centres[[0, 2]] - centres[[4, 5]], axis=1) + 0.01 * rng.standard_normal(2)
    relative = jaxba.CameraTerm.build(baseline, [[0, 4], [2, 5]], lengths[:, None])
    problem = dataclasses.replace(problem, terms=(prior, relative))
    start = jaxba.synthetic.perturb(truth)
    # Every tolerance zero: both solves take the same 25 steps.
    solver = jaxba.LevenbergMarquardt(max_iterations=25, linear_solver=jaxba.DenseSchur(), function_tolerance=0.0,
                                      gradient_tolerance=0.0, parameter_tolerance=0.0)
    sharded = jaxba.shard(problem, params=start)
    one, many = sharded_and_unsharded_gradients(problem, start, solver, sharded)
    pairs = list(zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many)))
    print(json.dumps(dict(
        name="gradient-dense", shards=sharded.num_shards,
        largest=[float(np.abs(np.asarray(a)).max()) for a, _ in pairs],
        difference=[float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in pairs],
    )), flush=True)


def main():
    assert len(jax.devices()) == 4, jax.devices()
    # The small problems compile with most of XLA's optimizations off, as the suite's own do
    # (tests/conftest.py); the Ladybug problem as users' solves do.
    small_programs = os.environ.get("JAXBA_TEST_XLA_DEFAULTS") != "1"
    jax.config.update("jax_disable_most_optimizations", small_programs)
    gradient_check()
    batch_check()
    for name, problem, start, solver in [*cases(), *bal_cases(sys.argv[1])]:
        jax.config.update("jax_disable_most_optimizations", small_programs and not name.startswith("bal"))
        sharded = jaxba.shard(problem, params=start)
        one = jaxba.solve(problem, start, solver)
        many = jaxba.solve(sharded, start, solver)
        fixed_points = np.asarray(many.value.points)[[3, 17]]
        print(json.dumps(dict(
            name=name, shards=sharded.num_shards, balance=sharded.balance,
            single=[float(one.initial_cost), float(one.final_cost), int(one.iterations), int(one.stats.linear_iterations)],
            sharded=[float(many.initial_cost), float(many.final_cost), int(many.iterations),
                     int(many.stats.linear_iterations)],
            cameras=float(np.abs(np.asarray(one.value.cameras) - np.asarray(many.value.cameras)).max()),
            points=float(np.abs(np.asarray(one.value.points) - np.asarray(many.value.points)).max()),
            fixed_points_kept=bool(np.array_equal(fixed_points, np.asarray(start.points)[[3, 17]])),
        )), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
