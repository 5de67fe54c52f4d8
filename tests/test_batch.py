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


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 8 observations, pairs or blocks, so that a small problem's padding fills
    several whole chunks, which the chunked loops then skip (`Problem.padding_start`)."""
    from jaxba import _blocks

    monkeypatch.setattr(_blocks, "PADDED_CHUNK", 8)
    monkeypatch.setattr(_blocks, "MIN_CHUNK_SIZE", 8)
    monkeypatch.setattr(_blocks, "CPU_CHUNK_BYTES", 1)
    monkeypatch.setattr(_blocks, "CHUNK_SIZE", 8)
    monkeypatch.setattr(_blocks, "padded_chunk_size", lambda: 8)


def test_chunks_of_padding_alone_are_skipped():
    from jaxba import _blocks

    rng = np.random.default_rng(0)
    n, start = 40, 16  # chunks of 8: items 16..39 are three whole chunks of padding
    values = rng.standard_normal((n, 2, 2))
    ids = rng.integers(0, 5, n)

    def block_of(k):
        # Padding that is evaluated shows up as NaN in the sums.
        return jnp.where((k < start)[:, None, None], jnp.asarray(values)[k], jnp.nan)

    @jax.jit
    def sums(padding_start):
        summed = _blocks.chunked_segment_sum(block_of, jnp.asarray(ids), 5, chunk_size=8, padding_start=padding_start)
        mapped = _blocks.chunked_map(block_of, n, 8, padding_start)
        return summed, mapped

    summed, mapped = sums(jnp.asarray(start, jnp.int32))
    want = np.zeros((5, 2, 2))
    np.add.at(want, ids[:start], values[:start])
    np.testing.assert_allclose(summed, want, rtol=1e-14)
    np.testing.assert_array_equal(mapped[:start], values[:start])
    np.testing.assert_array_equal(mapped[start:], 0.0)  # skipped rows stay zero
    # The start is traced: a later one computes more chunks with the same program.
    assert np.isnan(np.asarray(sums(jnp.asarray(start + 8, jnp.int32))[0])).any()
    # Reverse mode goes through the skip (a cond, not a loop of traced length).
    grad = jax.grad(lambda v: _blocks.chunked_segment_sum(
        lambda k: v[k], jnp.asarray(ids), 5, chunk_size=8, padding_start=jnp.asarray(start)).sum())(jnp.asarray(values))
    np.testing.assert_array_equal(grad, (np.arange(n) < start)[:, None, None] * np.ones((n, 2, 2)))


@pytest.mark.parametrize("linear_solver", [jaxba.DenseSchur(), jaxba.SchurPCG()], ids=["dense", "pcg"])
def test_padded_solve_skipping_padding_equals_unpadded(small_chunks, linear_solver):
    problem, init = _growing_scene(30)
    n_pairs = problem.camera_pairs.observation_a.shape[0]
    padded, padded_init = jaxba.pad(problem, init, num_observations=problem.num_observations + 37,
                                    num_cameras=7, num_points=45, num_pairs=n_pairs + 29,
                                    num_pair_blocks=problem.camera_pairs.num_blocks + 3)
    assert int(padded.padding_start) == problem.num_observations
    assert int(padded.camera_pairs.padding_start) == n_pairs
    # Padding an already padded problem keeps the first start.
    again, _ = jaxba.pad(padded, padded_init, num_observations=padded.num_observations + 9)
    assert int(again.padding_start) == problem.num_observations
    solver = jaxba.LevenbergMarquardt(max_iterations=30, linear_solver=linear_solver)
    solve = eqx.filter_jit(lambda p, x: jaxba.solve(p, x, solver))
    plain, grown = solve(problem, init), solve(padded, padded_init)
    np.testing.assert_allclose(grown.final_cost, plain.final_cost, rtol=1e-10)
    np.testing.assert_allclose(grown.initial_cost, plain.initial_cost, rtol=1e-12)
    mine = jaxba.unpad(grown.params, init)
    # PCG's inexact steps take rounding differences further than Cholesky's.
    rtol = 1e-8 if isinstance(linear_solver, jaxba.DenseSchur) else 1e-6
    for got, want in zip(jax.tree_util.tree_leaves(mine), jax.tree_util.tree_leaves(plain.params)):
        np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-9)
    cost = eqx.filter_jit(jax.value_and_grad(jaxba.cost, argnums=1))
    (c_padded, g_padded), (c_plain, g_plain) = cost(padded, padded_init), cost(problem, init)
    np.testing.assert_allclose(c_padded, c_plain, rtol=1e-12)
    np.testing.assert_allclose(g_padded.points[:30], g_plain.points, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(g_padded.points[30:], 0.0)


def test_a_padding_start_must_mark_padding():
    import dataclasses

    problem, init = small_problem(0, 3, 8)
    padded, padded_init = jaxba.pad(problem, init, num_observations=problem.num_observations + 4,
                                    num_pairs=problem.camera_pairs.observation_a.shape[0] + 2)
    jaxba.check(padded, padded_init)
    early = jnp.asarray(problem.num_observations - 1, jnp.int32)
    with pytest.raises(ValueError, match=rf"observation {problem.num_observations - 1} \(in the problem's order\) lies past"):
        jaxba.check(dataclasses.replace(padded, padding_start=early), padded_init)
    with pytest.raises(ValueError, match="outside 0.."):
        jaxba.check(dataclasses.replace(padded, padding_start=jnp.asarray(10_000, jnp.int32)), padded_init)
    pairs = dataclasses.replace(padded.camera_pairs, padding_start=jnp.asarray(0, jnp.int32))
    with pytest.raises(ValueError, match="camera pair 0 lies past problem.camera_pairs.padding_start"):
        jaxba.check(dataclasses.replace(padded, camera_pairs=pairs), padded_init)


def test_a_batch_of_padded_problems_skips_nothing():
    """Under vmap a batch of padding starts would turn the skip's cond into a select over the
    whole accumulators; the problems of a batch (and the shards of one) carry none."""
    problems, inits = zip(*(small_problem(seed, 3, n) for seed, n in ((0, 8), (1, 11))))
    stacked, _ = jaxba.stack(problems, inits)
    assert stacked.padding_start is None and stacked.camera_pairs.padding_start is None


def test_padding_orders_the_camera_pairs_by_the_padded_block_count(monkeypatch):
    """The pair lists' order (by block, or by observation on CPU for few blocks) is static, so
    `pad` takes it from the padded block count: problems on either side of the threshold stack
    into one batch, and padding keeps every pair."""
    from jaxba import _problem
    small, small_init = small_problem(0, 4, 24)
    large, large_init = small_problem(1, 6, 30)
    monkeypatch.setattr(_problem, "POINT_ORDER_MAX_BLOCKS", small.camera_pairs.num_blocks)
    rebuilt = [eqx.tree_at(lambda p: p.camera_pairs, p, _problem.build_camera_pairs(
        p.camera_index, p.point_index, p.num_cameras, p.num_points)) for p in (small, large)]
    assert [p.camera_pairs.sorted_by_block for p in rebuilt] == [jax.default_backend() != "cpu", True]
    stacked, _ = jaxba.stack(rebuilt, [small_init, large_init])
    assert stacked.camera_pairs.sorted_by_block and stacked.camera_pairs.block_index.shape[0] == 2

    def pair_set(pairs, n):
        rows = zip(*(np.asarray(x)[:n].tolist() for x in (pairs.observation_a, pairs.observation_b, pairs.block_index)))
        return sorted(rows)
    for p, x in zip(rebuilt, (small_init, large_init)):
        padded, _ = jaxba.pad(p, x, num_observations=p.num_observations + 1,
                              num_pairs=p.camera_pairs.observation_a.shape[0] + 3,
                              num_pair_blocks=large.camera_pairs.num_blocks + 1)
        pairs = padded.camera_pairs
        assert pairs.sorted_by_block and np.all(np.diff(np.asarray(pairs.block_index)) >= 0)
        n = p.camera_pairs.observation_a.shape[0]
        assert pair_set(pairs, n) == pair_set(p.camera_pairs, n)


def test_padded_rows_do_not_loosen_the_parameter_tolerance():
    # Padded rows are fixed copies of a real row. Counted in the step test's ||x||, they made a
    # padded solve call a step small that the plain solve did not; only free parameters count.
    problem, init = small_problem(0, 4, 24)
    padded, padded_init = jaxba.pad(problem, init, num_observations=problem.num_observations,
                                    num_cameras=40, num_points=400)
    solver = jaxba.LevenbergMarquardt(max_iterations=15, linear_solver=jaxba.DenseSchur(),
                                      function_tolerance=0.0, parameter_tolerance=1e-4)
    run = eqx.filter_jit(lambda p, x: jaxba.solve(p, x, solver))
    plain, grown = run(problem, init), run(padded, padded_init)
    assert plain.result_name == "parameter_tolerance"
    assert grown.result_name == plain.result_name
    assert int(grown.iterations) == int(plain.iterations)
    np.testing.assert_allclose(grown.final_cost, plain.final_cost, rtol=1e-12)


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


def test_size_classes_form_a_geometric_ladder():
    ladder = sorted({jaxba.size_class(n) for n in range(1, 5000)})
    assert ladder[:10] == [1, 2, 3, 5, 8, 12, 18, 27, 41, 62]
    assert all(b <= max(a + 1, np.ceil(1.5 * a)) for a, b in zip(ladder, ladder[1:]))
    assert all(jaxba.size_class(n) >= n for n in range(1, 5000))
    assert jaxba.size_class(7, growth=2.0) == 8
    assert sorted({jaxba.size_class(n, growth=1.25) for n in range(1, 20)}) == [1, 2, 3, 4, 5, 7, 9, 12, 15, 19]
    with pytest.raises(ValueError, match="growth must be > 1"):
        jaxba.size_class(3, growth=1.0)


def _growing_scene(num_points):
    """A pinhole problem with shared intrinsics, fixed cameras, fixed intrinsics coordinates
    and a robust loss: everything padding has to carry. Cameras 0 and 1 fix the gauge, so that
    the derivative of the points is defined (with the scale free the implicit solve's damping
    amplified rounding to 1e-8 of the gradient, and padded and plain agreed only by luck)."""
    from helpers import perturb_pinhole, pinhole_problem, synthetic_pinhole

    scene = dict(synthetic_pinhole(seed=5, num_cameras=5, num_points=40, num_intrinsics=2, radial=True,
                                   pixel_noise=0.3))
    keep = np.asarray(scene["point_index"]) < num_points  # the first points, as a growing problem
    for key in ("camera_index", "point_index", "observations"):
        scene[key] = np.asarray(scene[key])[keep]
    scene["points"] = np.asarray(scene["points"])[:num_points]
    problem, exact = pinhole_problem(scene, fixed={"cameras": [0, 1], "intrinsics": jaxba.Fix(coordinates=(2, 3))},
                                     loss=jaxba.CauchyLoss(2.0))
    return problem, perturb_pinhole(exact, seed=7)


GROWING_SOLVER = jaxba.LevenbergMarquardt(max_iterations=30)


def _compilations(function, at_least=0.1):
    """How many XLA compilations of at least `at_least` seconds (by default a solver, not an
    eager kernel) `function` caused."""
    seen = []

    def listen(event, seconds, **_):
        if event == "/jax/core/compile/backend_compile_duration" and seconds >= at_least:
            seen.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        result = function()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return result, len(seen)


def test_size_class_solve_equals_the_unpadded_solve_and_compiles_once_per_class():
    # Two sizes of the growing scene in one size class.
    sizes = [(n, jaxba.capacity_of(_growing_scene(n)[0])) for n in range(16, 30)]
    small, large = next((a, b) for (a, ca), (b, cb) in zip(sizes, sizes[1:]) if ca == cb)
    problem, init = _growing_scene(small)
    plain = jaxba.solve(problem, init, GROWING_SOLVER)
    padded, first = _compilations(lambda: jaxba.solve(problem, init, GROWING_SOLVER, capacity="size_class"))
    assert first >= 1  # the listener hears a solver being compiled, so the 0 below means something
    assert jaxba.capacity_of(problem)["num_observations"] > problem.num_observations
    np.testing.assert_allclose(padded.final_cost, plain.final_cost, rtol=1e-10)
    np.testing.assert_allclose(padded.initial_cost, plain.initial_cost, rtol=1e-12)
    for got, want in zip(jax.tree_util.tree_leaves(padded.value), jax.tree_util.tree_leaves(plain.value)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-9)
    # A larger problem of the same class reuses the compiled solver.
    bigger, bigger_init = _growing_scene(large)
    grown, compilations = _compilations(lambda: jaxba.solve(bigger, bigger_init, GROWING_SOLVER, capacity="size_class"))
    assert compilations == 0 and grown.value.points.shape == (large, 3)


def test_growing_capacity_keeps_its_sizes_until_outgrown_then_raises_every_count():
    capacity = jaxba.GrowingCapacity(headroom=1.25)  # this small scene never outgrows the default
    first = capacity.fit(_growing_scene(16)[0])
    assert capacity.changes == 1 and capacity.sizes == first
    problem = _growing_scene(17)[0]
    assert capacity.fit(problem) == first and capacity.changes == 1  # fits: same sizes, same solver
    counts = dict(num_observations=problem.num_observations + 1, num_cameras=problem.num_cameras,
                  num_points=problem.num_points, num_pairs=problem.camera_pairs.observation_a.shape[0])
    assert all(first[key] >= n for key, n in counts.items())
    grown = next(n for n in range(18, 41) if _growing_scene(n)[0].num_observations + 1 > first["num_observations"])
    bigger = _growing_scene(grown)[0]
    second = capacity.fit(bigger)
    assert capacity.changes == 2
    # Every count that grew moved up in the same change, none came down, and each lies on the ladder.
    room = capacity.headroom
    assert second["num_observations"] >= room ** 2 * (bigger.num_observations + 1) > first["num_observations"]
    assert second["num_points"] >= room ** 2 * bigger.num_points
    # Cameras widen the dense reduced matrix: they get the headroom alone.
    assert second["num_cameras"] == max(first["num_cameras"],
                                        jaxba.size_class(int(np.ceil(room * bigger.num_cameras)), 1.25))
    for key in ("num_observations", "num_cameras", "num_points", "num_pairs", "num_pair_blocks"):
        assert second[key] >= first[key] and jaxba.size_class(second[key], 1.25) == second[key]
    assert second["group_rows"]["intrinsics"] >= first["group_rows"]["intrinsics"]
    # Other parameter groups start afresh instead of failing.
    other, _ = small_problem(0, 3, 8)
    assert set(capacity.fit(other)["group_rows"]) == set(dict(other.group_rows))
    with pytest.raises(ValueError, match="growth must be"):
        jaxba.GrowingCapacity(growth=1.0)
    with pytest.raises(ValueError, match="headroom must be"):
        jaxba.GrowingCapacity(headroom=0.5)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the pairs lie in observation order on CPU alone")
def test_growing_capacity_keeps_the_pairs_in_observation_order_while_the_real_blocks_allow(monkeypatch):
    from jaxba import _problem

    problem, init = small_problem(0, 4, 24)
    n = problem.camera_pairs.num_blocks
    assert not problem.camera_pairs.sorted_by_block
    monkeypatch.setattr(_problem, "POINT_ORDER_MAX_BLOCKS", n + 1)
    sizes = jaxba.GrowingCapacity().fit(problem)
    assert sizes["num_pair_blocks"] == n + 1  # not 1.5² n: that would sort the pairs by block
    assert not jaxba.pad(problem, init, **sizes)[0].camera_pairs.sorted_by_block
    assert jaxba.capacity_of(problem)["num_pair_blocks"] == n + 1  # a size class alike
    monkeypatch.setattr(_problem, "POINT_ORDER_MAX_BLOCKS", n - 1)
    assert jaxba.GrowingCapacity().fit(problem)["num_pair_blocks"] >= 1.5 ** 2 * n  # sorted by block anyway


def test_growing_capacity_solve_equals_the_unpadded_solve_and_compiles_once_per_change():
    capacity = jaxba.GrowingCapacity()
    problem, init = _growing_scene(16)
    padded, first = _compilations(lambda: jaxba.solve(problem, init, GROWING_SOLVER, capacity=capacity))
    assert first >= 1 and capacity.changes == 1
    plain = jaxba.solve(problem, init, GROWING_SOLVER)
    np.testing.assert_allclose(padded.final_cost, plain.final_cost, rtol=1e-10)
    for got, want in zip(jax.tree_util.tree_leaves(padded.value), jax.tree_util.tree_leaves(plain.value)):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-9)
    # The next sizes of the growing scene fit: no compilation, not even of a small kernel to pad
    # the new sizes (jnp.asarray of a NumPy array would be one per shape).
    for n in (17, 18):
        bigger, bigger_init = _growing_scene(n)
        grown, compilations = _compilations(
            lambda: jaxba.solve(bigger, bigger_init, GROWING_SOLVER, capacity=capacity), at_least=0.0)
        assert compilations == 0 and capacity.changes == 1 and grown.value.points.shape == (n, 3)


def test_size_class_solve_has_the_unpadded_implicit_gradient(small_chunks):
    problem, init = _growing_scene(18)
    # 77 observations padded to 93: with chunks of 8, the last whole chunks are skipped.
    assert jaxba.capacity_of(problem)["num_observations"] >= 8 * (problem.num_observations // 8 + 2)

    def loss(observations, capacity):
        moved = eqx.tree_at(lambda p: p.observations, problem, observations)
        return jnp.sum(jaxba.solve(moved, init, GROWING_SOLVER, capacity=capacity).value.points ** 2)

    plain = eqx.filter_jit(jax.grad(lambda o: loss(o, None)))(problem.observations)
    padded = eqx.filter_jit(jax.grad(lambda o: loss(o, "size_class")))(problem.observations)
    assert np.abs(plain).max() > 0
    np.testing.assert_allclose(padded, plain, rtol=1e-6, atol=1e-9 * np.abs(plain).max())


def test_capacity_is_checked():
    problem, init = small_problem(0, 3, 8)
    with pytest.raises(ValueError, match="capacity must be"):
        jaxba.solve(problem, init, capacity="large")
    with pytest.raises(ValueError, match="cannot pad"):
        jaxba.solve(problem, init, capacity={"num_observations": 2})
