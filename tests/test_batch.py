"""Batches: vmap over problems of equal shapes equals a loop, and padding changes nothing."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from helpers import perturbed, synthetic_bal

SOLVER = jaxba.LevenbergMarquardt(max_iterations=15, linear_solver=jaxba.DenseSchur())


def small_problem(seed, num_cameras, num_points, fixed_cameras=(0,)):
    ci, pi, obs, cams, pts = synthetic_bal(seed, num_cameras=num_cameras, num_points=num_points, obs_fraction=0.7, pixel_noise=0.3)
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), ci, pi, obs, camera_pairs=True,
                                  fixed={"cameras": list(fixed_cameras)})
    truth = jaxba.BAParams(jnp.asarray(cams), jnp.asarray(pts))
    return problem, perturbed(truth, seed=seed + 100)


solve_one = eqx.filter_jit(lambda p, x: jaxba.solve(p, x, SOLVER))
solve_batch = eqx.filter_jit(eqx.filter_vmap(lambda p, x: jaxba.solve(p, x, SOLVER)))


def test_padded_solve_equals_unpadded():
    problem, init = small_problem(0, 4, 24)
    padded, padded_init = jaxba.pad(problem, init, num_observations=problem.num_observations + 7,
                                    num_cameras=6, num_points=30,
                                    num_pairs=problem.camera_pairs.observation_a.shape[0] + 5,
                                    num_pair_blocks=problem.camera_pairs.num_blocks + 2)
    plain = solve_one(problem, init)
    grown = solve_one(padded, padded_init)
    np.testing.assert_allclose(grown.final_cost, plain.final_cost, rtol=1e-12)
    mine = jaxba.unpad(grown.params, init)
    np.testing.assert_allclose(mine.points, plain.params.points, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(mine.cameras, plain.params.cameras, rtol=1e-9, atol=1e-10)
    # Padded rows are fixed copies and stay as they were.
    np.testing.assert_array_equal(grown.params.points[24:], padded_init.points[24:])


def test_vmap_over_problems_of_different_sizes_equals_a_loop():
    # Different sizes, and different numbers of fixed cameras: padding turns them into masks.
    items = [small_problem(seed, num_cameras, num_points, fixed) for seed, num_cameras, num_points, fixed in
             [(1, 3, 20, (0,)), (2, 4, 26, (0, 1)), (3, 4, 18, (0,))]]
    problems, inits = jaxba.stack([p for p, _ in items], [x for _, x in items])
    batched = solve_batch(problems, inits)
    for i, (problem, init) in enumerate(items):
        single = solve_one(problem, init)
        mine = jaxba.unpad(jax.tree_util.tree_map(lambda x: x[i], batched.params), init)
        np.testing.assert_allclose(mine.points, single.params.points, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(mine.cameras, single.params.cameras, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(batched.final_cost[i], single.final_cost, rtol=1e-10)
        assert int(batched.iterations[i]) == int(single.iterations)


def test_pad_refuses_to_shrink():
    problem, init = small_problem(0, 3, 8)
    with pytest.raises(ValueError, match="cannot pad"):
        jaxba.pad(problem, init, num_observations=problem.num_observations - 1)
