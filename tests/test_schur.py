import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba._problem import build_camera_pairs
from jaxba._schur import ReducedSystem, _inverse_3x3, reduced_camera_matrix, schur_solve
from jaxba._structure import no_fixed
from jaxba import _blocks as blocks
from helpers import flat_tangent, linearize, perturbed, synthetic_problem


@pytest.fixture(scope="module")
def setup():
    problem, exact = synthetic_problem(seed=1, num_cameras=5, num_points=30, obs_fraction=0.6)
    params = perturbed(exact)  # away from the solution, so that the gradient is not zero
    lin = linearize(problem, params)
    diagonal = jax.tree_util.tree_map(lambda d: jnp.clip(d, 1e-6, 1e32), lin.normal.diagonal())
    H = np.asarray(jaxba.normal_matrix_bcoo(problem, lin).todense())
    g = flat_tangent(lin.gradient)
    D = flat_tangent(diagonal)
    return problem, lin, diagonal, H, g, D


def damped_step(problem, lin, diagonal, lam, solver):
    return schur_solve(problem.structure, problem.camera_pairs, lin.normal, lin.gradient, diagonal,
                       lam, solver)


step_dense = jax.jit(lambda problem, lin, diagonal, lam: damped_step(problem, lin, diagonal, lam, jaxba.DenseSchur()))
step_pcg = jax.jit(lambda problem, lin, diagonal, lam: damped_step(
    problem, lin, diagonal, lam, jaxba.SchurPCG(eta=1e-14, max_iterations=200)))


@pytest.mark.parametrize("lam", [1e-4, 1e-2, 1.0])
@pytest.mark.parametrize("which", ["dense", "pcg"])
def test_schur_step_equals_dense_solve(setup, lam, which):
    problem, lin, diagonal, H, g, D = setup
    expected = np.linalg.solve(H + lam * np.diag(D), -g)
    assert np.abs(expected).max() > 1e-3
    step = (step_dense if which == "dense" else step_pcg)(problem, lin, diagonal, lam)
    got = flat_tangent(step.delta)
    # The gauge directions are damped only by λ·D, so at λ = 1e-4 S has condition ~1e8 and PCG in
    # floating point stops ~1e-6 short of Cholesky; compare the whole vector, relatively.
    tolerance = 1e-10 if which == "dense" else 1e-5
    assert np.linalg.norm(got - expected) <= tolerance * np.linalg.norm(expected)


@pytest.mark.parametrize("factors", [False, True], ids=["pair-gathers", "factors"])
def test_reduced_camera_matrix_equals_dense_schur_complement(setup, factors, monkeypatch):
    """Whichever order the pair lists are in (by block, or by observation as on CPU), and the
    two orders give the same matrix to the bit; with the pair products gathered from the
    Jacobian or formed from per-observation factors (long tracks; forced here)."""
    from jaxba import _problem, _schur
    problem, lin, diagonal, H, g, D = setup
    monkeypatch.setattr(_problem, "FACTOR_MIN_PAIRS_PER_OBSERVATION", 0.0 if factors else np.inf)
    lam = 1e-2
    Hd = H + lam * np.diag(D)
    n = problem.num_cameras * 9
    S_expected = Hd[:n, :n] - Hd[:n, n:] @ np.linalg.solve(Hd[n:, n:], Hd[n:, :n])

    @jax.jit
    def explicit(pairs, lin):
        system = ReducedSystem.build(problem.structure, pairs, lin.normal, lin.gradient,
                                     diagonal, lam, no_fixed(problem.structure))
        assert _schur._by_factors(system) == factors
        return reduced_camera_matrix(system, system.diagonal_blocks()[0])

    matrices = []
    for sorted_by_block in (True, False):
        pairs = build_camera_pairs(problem.camera_index, problem.point_index, problem.num_cameras,
                                   problem.num_points, sorted_by_block=sorted_by_block)
        assert pairs.sorted_by_block == sorted_by_block
        a, b, block = (np.asarray(x) for x in (pairs.observation_a, pairs.observation_b, pairs.block_index))
        ordered = block if sorted_by_block else a
        assert np.all(np.diff(ordered) >= 0) and np.all(a < b)
        matrices.append(explicit(pairs, lin))
        np.testing.assert_allclose(matrices[-1], S_expected, rtol=1e-7, atol=1e-9 * np.abs(S_expected).max())
    np.testing.assert_array_equal(matrices[0], matrices[1])


def test_padding_keeps_observation_order_for_pair_factors_and_the_matrix(setup, monkeypatch):
    """`jaxba.pad` takes the pair order from the padded counts: observation order where the
    products come from factors, whatever the block count; the padded problem's reduced camera
    matrix, formed from factors, equals the unpadded one's."""
    from jaxba import _problem, _schur
    problem, lin, diagonal, H, g, D = setup
    monkeypatch.setattr(_problem, "FACTOR_MIN_PAIRS_PER_OBSERVATION", 0.0)
    monkeypatch.setattr(_problem, "POINT_ORDER_MAX_BLOCKS", 0)   # block order but for the factors
    params = perturbed(synthetic_problem(seed=1, num_cameras=5, num_points=30, obs_fraction=0.6)[1])
    pairs = problem.camera_pairs
    padded, padded_params = jaxba.pad(problem, params, num_observations=problem.num_observations + 3,
                                      num_pairs=pairs.observation_a.shape[0] + 5, num_pair_blocks=pairs.num_blocks + 2)
    assert not padded.camera_pairs.sorted_by_block

    def explicit(problem, params):
        lin = jaxba.linearize(problem, params)
        system = ReducedSystem.build(problem.structure, problem.camera_pairs, lin.normal, lin.gradient,
                                     lin.normal.diagonal(), 1e-2, no_fixed(problem.structure))
        assert _schur._by_factors(system)
        return reduced_camera_matrix(system, system.diagonal_blocks()[0])

    S, S_padded = (jax.jit(lambda p, x: explicit(p, x))(p, x) for p, x in ((problem, params), (padded, padded_params)))
    np.testing.assert_allclose(S_padded, S, rtol=1e-12, atol=1e-12 * np.abs(S).max())


def test_pair_factors_of_stored_blocks_equal_the_pair_gathers(setup, monkeypatch):
    """A normal matrix whose camera-point blocks W are stored (the exact Hessian of the implicit
    adjoint) forms the same reduced camera matrix from per-observation factors as from
    per-pair gathers."""
    from jaxba import _problem, _schur
    from jaxba._jacobian import NormalBlocks
    problem, lin, diagonal, H, g, D = setup
    normal = lin.normal
    stored = NormalBlocks((normal.own_diagonal_blocks(0),), normal.V, normal.incidence,
                          W=(normal.camera_point_blocks(0),), cross={})

    def explicit(normal):
        system = ReducedSystem.build(problem.structure, problem.camera_pairs, normal, lin.gradient,
                                     diagonal, 1e-2, no_fixed(problem.structure))
        return _schur._by_factors(system), reduced_camera_matrix(system, system.diagonal_blocks()[0])

    matrices = []
    for threshold in (np.inf, 0.0):
        monkeypatch.setattr(_problem, "FACTOR_MIN_PAIRS_PER_OBSERVATION", threshold)
        # A new function for jit per threshold, so that no trace of the other is reused.
        by_factors, S = jax.jit(lambda normal: explicit(normal))(stored)
        assert bool(by_factors) == (threshold == 0.0)
        matrices.append(S)
    np.testing.assert_allclose(matrices[1], matrices[0], rtol=1e-12, atol=1e-12 * np.abs(matrices[0]).max())


def test_truncated_pcg_approaches_cholesky_as_eta_shrinks(setup):
    """The forcing tolerance trades model decrease for iterations: the quadratic model's decrease
    reaches the exact step's as eta shrinks (2-norm errors are dominated by the gauge)."""
    problem, lin, diagonal, H, g, D = setup
    lam = 1e-2
    A = H + lam * np.diag(D)
    model_decrease = lambda d: -g @ d - 0.5 * d @ A @ d
    as_vector = lambda s: flat_tangent(s.delta)
    best = model_decrease(as_vector(step_dense(problem, lin, diagonal, lam)))
    ratios, iterations = [], []
    for eta in (1e-1, 1e-3, 1e-10):
        step = jax.jit(lambda lin: damped_step(problem, lin, diagonal, lam,
                                               jaxba.SchurPCG(eta=eta, max_iterations=500)))(lin)
        ratios.append(model_decrease(as_vector(step)) / best)
        iterations.append(int(step.linear_iterations))
    assert 0.5 < ratios[0] <= ratios[1] <= ratios[2] + 1e-12, (ratios, iterations)
    assert abs(ratios[2] - 1) < 1e-8, (ratios, iterations)
    assert iterations[0] < iterations[1] < iterations[2], (ratios, iterations)


def test_block_products_match_einsum():
    rng = np.random.default_rng(0)
    A, B = jnp.asarray(rng.standard_normal((6, 4, 3))), jnp.asarray(rng.standard_normal((6, 5, 3)))
    C = jnp.asarray(rng.standard_normal((6, 3, 5)))
    x4, x3 = jnp.asarray(rng.standard_normal((6, 4))), jnp.asarray(rng.standard_normal((6, 3)))
    np.testing.assert_allclose(blocks.matvec(A, x3), jnp.einsum("nab,nb->na", A, x3), rtol=1e-13)
    np.testing.assert_allclose(blocks.rmatvec(A, x4), jnp.einsum("nab,na->nb", A, x4), rtol=1e-13)
    np.testing.assert_allclose(blocks.matmul(A, C), jnp.einsum("nak,nkb->nab", A, C), rtol=1e-13)
    np.testing.assert_allclose(blocks.matmul_bt(A, B), jnp.einsum("nak,nbk->nab", A, B), rtol=1e-13)
    np.testing.assert_allclose(blocks.matmul_at(A, A), jnp.einsum("nka,nkb->nab", A, A), rtol=1e-13)
    M = jnp.asarray(rng.standard_normal((10, 3, 3))) + 3 * jnp.eye(3)
    np.testing.assert_allclose(_inverse_3x3(M), np.linalg.inv(np.asarray(M)), rtol=1e-10)


@pytest.mark.parametrize("sorted_ids", [False, True])
def test_chunked_segment_sum_equals_segment_sum(sorted_ids):
    """Against the one-shot segment_sum: a length that is not a multiple of the chunk (the
    padded tail must go nowhere), under jit, and its gradient."""
    rng = np.random.default_rng(3)
    values = jnp.asarray(rng.standard_normal((50, 2, 3)))
    ids = rng.integers(0, 6, 50)
    ids = jnp.asarray(np.sort(ids) if sorted_ids else ids, jnp.int32)

    def chunked(values):
        return blocks.chunked_segment_sum(lambda k: values[k] ** 2, ids, 6, sorted_ids, chunk_size=7)

    expected = jax.ops.segment_sum(values**2, ids, num_segments=6)
    np.testing.assert_allclose(jax.jit(chunked)(values), expected, rtol=1e-13)
    weights = jnp.asarray(rng.standard_normal((6, 2, 3)))
    grad = jax.grad(lambda v: jnp.sum(weights * chunked(v)))(values)
    np.testing.assert_allclose(grad, 2 * values * weights[ids], rtol=1e-13)


def test_schur_step_in_small_chunks_equals_dense_solve(setup, monkeypatch):
    """The chunked sums of linearize and of the reduced camera matrix (on CPU from 1 MiB of
    blocks on, on GPUs from 65536 items), here forced by a chunk of 7 items, give the same step
    as the dense solve."""
    problem, lin, diagonal, H, g, D = setup
    monkeypatch.setattr(blocks, "default_chunk_size", lambda item_shape, dtype: 7)
    # The problem's ~90 observations are below the size from which sums are chunked at all.
    monkeypatch.setattr(blocks, "MIN_CHUNK_SIZE", 4)
    lam = 1e-2
    expected = np.linalg.solve(H + lam * np.diag(D), -g)
    params = perturbed(synthetic_problem(seed=1, num_cameras=5, num_points=30, obs_fraction=0.6)[1])

    # A new function for jit, so that no trace made with the default chunk size is reused.
    def chunked(problem, params):
        lin = linearize(problem, params)
        return lin, lin.normal.reduced_diagonal_blocks(0)

    lin_chunked, camera_blocks = jax.jit(chunked)(problem, params)
    dc = camera_blocks.shape[-1]
    oracle = np.stack([H[i * dc:(i + 1) * dc, i * dc:(i + 1) * dc] for i in range(camera_blocks.shape[0])])
    np.testing.assert_allclose(camera_blocks, oracle, rtol=1e-12, atol=1e-12 * np.abs(oracle).max())
    np.testing.assert_allclose(lin_chunked.normal.V, lin.normal.V, rtol=1e-12)
    assert problem.camera_pairs.observation_a.shape[0] > 7 and problem.num_observations > 7
    step = jax.jit(lambda lin: damped_step(problem, lin, diagonal, lam, jaxba.DenseSchur()))(lin_chunked)
    got = flat_tangent(step.delta)
    assert np.linalg.norm(got - expected) <= 1e-10 * np.linalg.norm(expected)
