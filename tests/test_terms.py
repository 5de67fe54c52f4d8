"""Camera-only residual terms (priors, relative constraints) through the same engine: every
operator against a dense oracle of the stacked residuals, the exact Hessian against
`jax.hessian` of the cost, solves with PCG and dense Cholesky, the gradient through the solve
against finite differences, vmap, padding, and the errors that name a bad row.

The oracles come from `jax.jacfwd`/`jax.hessian` of the flattened residuals and cost, never from
jaxba's blocks. Every library call is jitted."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba._implicit import exact_hessian_blocks, normal_matvec
from jaxba._schur import ReducedSystem
from jaxba._structure import FixedMasks, Tangent, structure_of
from helpers import flat_tangent, perturbed, synthetic_bal

FREE = FixedMasks((None,), None)
GPS_CAMERAS = np.array([0, 2, 4])
GPS_SIGMA = np.array([0.05, 0.1, 0.2])
BASELINES = np.array([[0, 1], [1, 3], [4, 2]])


def baseline(camera_a, camera_b, length):
    """The distance between two camera centres minus a measured length: a relative term."""
    d = jaxba.camera_centre(camera_a) - jaxba.camera_centre(camera_b)
    return jnp.sqrt(jnp.sum(d * d))[None] - length


def _scene(seed=3, baseline_loss=None, gps_centres=None):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed, num_cameras=5, num_points=24, pixel_noise=0.5)
    truth = jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points))
    centres = np.asarray(jax.vmap(jaxba.camera_centre)(truth.cameras))
    rng = np.random.default_rng(seed)
    if gps_centres is None:
        gps_centres = centres[GPS_CAMERAS] + GPS_SIGMA[:, None] * rng.standard_normal((3, 3))
    gps = jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), GPS_CAMERAS, gps_centres,
                                 weights=1.0 / GPS_SIGMA**2, name="gps")
    lengths = np.linalg.norm(centres[BASELINES[:, 0]] - centres[BASELINES[:, 1]], axis=1)
    lengths = lengths + 0.01 * rng.standard_normal(lengths.shape)
    relative = jaxba.CameraTerm.build(baseline, BASELINES, lengths[:, None], loss=baseline_loss, name="baseline")
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, camera_pairs=True,
                                  terms=[gps, relative])
    return problem, truth, perturbed(truth, seed=seed + 1)


@pytest.fixture(scope="module")
def scene():
    problem, truth, start = _scene()
    return problem, start, structure_of(problem, start)


def _flat(params):
    return jnp.concatenate([params.cameras.ravel(), params.points.ravel()])


def _unflat(params, x):
    nc = params.cameras.size
    return jaxba.BAParams(x[:nc].reshape(params.cameras.shape), x[nc:].reshape(params.points.shape))


def _stacked_residuals(problem, params):
    """Every residual of the problem, whitened by the square root of its weight, as one vector:
    the reprojections, then each term's rows (plain least squares, so ``cost = ½‖f‖²``)."""
    parts = [jaxba.residuals(problem, params).ravel()]
    for term in problem.terms:
        r = term.residuals(params.cameras)
        w = jnp.ones(r.shape[0]) if term.weights is None else term.weights
        parts.append((jnp.sqrt(w)[:, None] * r).ravel())
    return jnp.concatenate(parts)


def _dense_jacobian(problem, params):
    return np.asarray(jax.jit(jax.jacfwd(lambda x: _stacked_residuals(problem, _unflat(params, x))))(_flat(params)))


_linearize = eqx.filter_jit(jaxba.linearize)


def test_linearization_with_terms_equals_the_dense_oracle(scene):
    """Cost, gradient, J (exported), JᵀJ (exported and as H·x) and the model decrease of a
    step, with a one-camera prior and a two-camera term, against the stacked residuals."""
    problem, params, structure = scene
    J = _dense_jacobian(problem, params)
    f = np.asarray(jax.jit(_stacked_residuals)(problem, params))
    lin = _linearize(problem, params)
    np.testing.assert_allclose(float(lin.cost), 0.5 * f @ f, rtol=1e-12)
    np.testing.assert_allclose(float(jax.jit(jaxba.cost)(problem, params)), 0.5 * f @ f, rtol=1e-12)
    np.testing.assert_allclose(flat_tangent(lin.gradient), J.T @ f, rtol=1e-9, atol=1e-9 * np.abs(J.T @ f).max())

    # The exports build their indices on the host, so they run outside jit.
    J_export = np.asarray(jaxba.jacobian_bcoo(problem, lin).todense())
    H_export = np.asarray(jaxba.normal_matrix_bcoo(problem, lin).todense())
    np.testing.assert_allclose(J_export, J, rtol=1e-9, atol=1e-9 * np.abs(J).max())
    np.testing.assert_allclose(H_export, J.T @ J, rtol=1e-9, atol=1e-9 * np.abs(J.T @ J).max())

    x = np.random.default_rng(1).standard_normal(J.shape[1])
    step = Tangent((jnp.asarray(x[:params.cameras.size]).reshape(params.cameras.shape),),
                   jnp.asarray(x[params.cameras.size:]).reshape(params.points.shape))
    Hx, decrease = eqx.filter_jit(lambda l, s: (normal_matvec(l.normal, s, FREE), l.model_decrease(s)))(lin, step)
    np.testing.assert_allclose(flat_tangent(Hx), J.T @ (J @ x), rtol=1e-9, atol=1e-9 * np.abs(J.T @ J @ x).max())
    Jx = J @ x
    np.testing.assert_allclose(float(decrease), -f @ Jx - 0.5 * Jx @ Jx, rtol=1e-9)


def test_reduced_system_with_terms_equals_the_dense_schur_complement(scene):
    """``S·x`` (PCG's operator), the explicit ``S`` (DenseSchur's) and the block-Jacobi blocks,
    where the two-camera term adds blocks off the diagonal of ``S`` besides those of the shared
    points."""
    problem, params, structure = scene
    J = _dense_jacobian(problem, params)
    nc = params.cameras.size
    D = np.abs(np.diag(J.T @ J)) + 1.0
    lam = 0.3
    Hd = J.T @ J + lam * np.diag(D)
    S = Hd[:nc, :nc] - Hd[:nc, nc:] @ np.linalg.solve(Hd[nc:, nc:], Hd[nc:, :nc])
    diagonal = Tangent((jnp.asarray(D[:nc]).reshape(params.cameras.shape),), jnp.asarray(D[nc:]).reshape(-1, 3))

    @eqx.filter_jit
    def products(lin, x):
        system = ReducedSystem.build(structure, problem.camera_pairs, lin.normal, lin.gradient, diagonal, lam, FREE)
        return system.S_times((x,)), system.matrix(), system.diagonal_blocks(), system.sparse_entries()

    x = np.random.default_rng(2).standard_normal(nc)
    Sx, S_explicit, blocks, (values, rows, cols) = products(_linearize(problem, params),
                                                           jnp.asarray(x).reshape(params.cameras.shape))
    np.testing.assert_allclose(np.asarray(Sx[0]).ravel(), S @ x, rtol=1e-8, atol=1e-9 * np.abs(S @ x).max())
    np.testing.assert_allclose(np.asarray(S_explicit), S, rtol=1e-8, atol=1e-9 * np.abs(S).max())
    S_sparse = np.zeros_like(S)  # SparseSchur's coordinate entries, duplicates summed
    np.add.at(S_sparse, (np.asarray(rows), np.asarray(cols)), np.asarray(values))
    np.testing.assert_allclose(S_sparse, S, rtol=1e-8, atol=1e-9 * np.abs(S).max())
    dc = params.cameras.shape[1]
    for i in range(params.cameras.shape[0]):  # each camera sees a point once: S's own blocks
        np.testing.assert_allclose(np.asarray(blocks[0][i]), S[i * dc:(i + 1) * dc, i * dc:(i + 1) * dc], rtol=1e-8,
                                   atol=1e-9 * np.abs(S).max())
    # The terms' rows do put blocks off the diagonal (cameras 1 and 3 by the baseline term).
    term_rows = J[problem.observations.size:, :nc]
    assert np.abs((term_rows.T @ term_rows)[dc:2 * dc, 3 * dc:4 * dc]).max() > 0


def test_exact_hessian_with_a_robust_term_equals_the_hessian_of_the_cost():
    problem, truth, params = _scene(baseline_loss=jaxba.CauchyLoss(0.01))
    structure = structure_of(problem, params)
    expected = np.asarray(jax.jit(jax.hessian(lambda x: jaxba.cost(problem, _unflat(params, x))))(_flat(params)))

    @eqx.filter_jit
    def dense_from_blocks(problem, params):
        normal = exact_hessian_blocks(problem, structure, params, FREE)
        columns = jnp.eye(expected.shape[0], dtype=params.points.dtype)
        nc = params.cameras.size
        as_tangent = lambda e: Tangent((e[:nc].reshape(params.cameras.shape),), e[nc:].reshape(-1, 3))
        return jax.vmap(lambda e: jnp.concatenate([t.ravel() for t in jax.tree_util.tree_leaves(
            normal_matvec(normal, as_tangent(e), FREE))]))(columns)

    got = np.asarray(dense_from_blocks(problem, params))
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-9 * np.abs(expected).max())
    # The corrected gradient of the robust term is the gradient of its cost.
    lin = _linearize(problem, params)
    grad = np.asarray(jax.jit(jax.grad(lambda x: jaxba.cost(problem, _unflat(params, x))))(_flat(params)))
    np.testing.assert_allclose(flat_tangent(lin.gradient), grad, rtol=1e-9, atol=1e-9 * np.abs(grad).max())


# Priors alone hold the gauge: the whole scene must turn, shift and scale onto them, a motion
# only the priors' weak curvature resists, so Marquardt's damping (scaled by the reprojections'
# large diagonal) keeps the steps along it short: these scenes take 30-80 iterations.
SOLVER = jaxba.LevenbergMarquardt(max_iterations=150, function_tolerance=1e-12)
_solve = jax.jit(jaxba.solve, static_argnames="solver")


def test_priors_hold_the_gauge_and_the_solve_converges(scene):
    """No camera is held fixed: the centre priors and baselines fix the gauge. PCG and dense
    Cholesky reach the same minimum, whose gradient vanishes; with camera 0 fixed too, it
    stays exactly where it was. (SuperLU, the third, solves it too.)"""
    problem, params, structure = scene
    costs = []
    gradient = jax.jit(jax.grad(lambda x: jaxba.cost(problem, _unflat(params, x))))  # compiled once
    for linear_solver in (jaxba.SchurPCG(eta=1e-4), jaxba.DenseSchur(), jaxba.SparseSchur()):
        sol = _solve(problem, params, solver=dataclasses.replace(SOLVER, linear_solver=linear_solver))
        assert sol.converged and float(sol.final_cost) < 0.1 * float(sol.initial_cost)
        grad = gradient(_flat(sol.value))
        assert float(jnp.max(jnp.abs(grad))) < 1e-4
        costs.append(float(sol.final_cost))
    np.testing.assert_allclose(costs[0], costs[1:], rtol=1e-8)
    held = eqx.tree_at(lambda p: p.fixed, problem, {"cameras": jaxba.Fix(rows=jnp.asarray([0], jnp.int32))})
    sol = _solve(held, params, solver=dataclasses.replace(SOLVER, linear_solver=jaxba.DenseSchur()))
    assert sol.converged
    np.testing.assert_array_equal(np.asarray(sol.value.cameras[0]), np.asarray(params.cameras[0]))


def test_gps_priors_place_the_cameras_within_their_noise():
    """The priors example: a scene with centre priors on every camera (a synthetic GPS of
    σ = 5 cm) and no camera fixed; the refined centres lie within 3σ of the truth per axis."""
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(11, num_cameras=6, num_points=40, pixel_noise=0.5)
    truth = jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points))
    centres = np.asarray(jax.vmap(jaxba.camera_centre)(truth.cameras))
    sigma = 0.05
    gps = centres + sigma * np.random.default_rng(5).standard_normal(centres.shape)
    prior = jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), np.arange(6), gps,
                                   weights=np.full(6, 1 / sigma**2), name="gps")
    problem = jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, terms=[prior], params=truth)
    sol = _solve(problem, perturbed(truth, seed=6), solver=SOLVER)
    assert sol.converged
    refined = np.asarray(jax.vmap(jaxba.camera_centre)(sol.value.cameras))
    assert np.abs(refined - centres).max() < 3 * sigma, np.abs(refined - centres).max()


def test_gradient_through_a_solve_with_terms_equals_finite_differences():
    """The implicit gradient of a loss of the solution with respect to the priors' data,
    against central differences of re-solved problems; and vmap over problems that differ in
    their priors equals a loop."""
    problem, truth, start = _scene(seed=8)

    def with_centres(problem, centres):
        return eqx.tree_at(lambda p: p.terms[0].data, problem, centres)

    def loss(centres):
        sol = jaxba.solve(with_centres(problem, centres), start, SOLVER)
        return jnp.sum(jax.vmap(jaxba.camera_centre)(sol.value.cameras)[:, 2])

    centres = problem.terms[0].data
    grad = jax.jit(jax.grad(loss))(centres)
    f = jax.jit(loss)
    eps = 1e-5
    for row, axis in ((0, 2), (1, 0)):
        e = jnp.zeros_like(centres).at[row, axis].set(eps)
        fd = (f(centres + e) - f(centres - e)) / (2 * eps)
        np.testing.assert_allclose(float(grad[row, axis]), float(fd), rtol=1e-4, atol=1e-6)

    batch = jnp.stack([centres, centres + 0.1])
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(loss))(batch)), [float(f(c)) for c in batch], rtol=1e-9)


def test_padding_a_problem_with_terms_changes_nothing(scene):
    """Padded term rows copy the last row with weight zero: the padded problem's cost and
    gradient are the plain one's, and problems whose terms differ in rows stack into a batch."""
    problem, params, structure = scene
    sizes = jaxba.capacity_of(problem)
    assert set(sizes["term_rows"]) == {"gps", "baseline"}
    padded, padded_params = jaxba.pad(problem, params, **(sizes | {"term_rows": {"gps": 5, "baseline": 4}}))
    assert (padded.terms[0].num_rows, padded.terms[1].num_rows) == (5, 4)
    lin, padded_lin = (_linearize(p, x) for p, x in ((problem, params), (padded, padded_params)))
    np.testing.assert_allclose(float(padded_lin.cost), float(lin.cost), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(padded_lin.gradient.reduced[0][:problem.num_cameras]),
                               np.asarray(lin.gradient.reduced[0]), rtol=1e-10, atol=1e-10)
    # A batch of problems whose terms have different row counts (and no weights) stacks.
    fewer = eqx.tree_at(lambda p: p.terms[1], problem, jaxba.CameraTerm.build(
        baseline, BASELINES[:2], np.asarray(problem.terms[1].data[:2]), name="baseline"))
    problems, starts = jaxba.stack([problem, fewer], [params, params])
    costs = jax.jit(jax.vmap(jaxba.cost))(problems, starts)
    np.testing.assert_allclose(np.asarray(costs), [float(jax.jit(jaxba.cost)(p, params)) for p in (problem, fewer)],
                               rtol=1e-12)


def test_bad_terms_are_refused_naming_the_row():
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(3, num_cameras=5, num_points=24)
    build = lambda *terms: jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, terms=terms,
                                               num_cameras=5)
    centres = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"term 'gps': row 1 names camera 7, outside 0..4"):
        build(jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 7], centres, name="gps"))
    with pytest.raises(ValueError, match=r"camera 5 is used by no observation or term row"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, terms=[
            jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 7], centres, name="gps")])
    with pytest.raises(ValueError, match=r"row 0 relates camera 2 to itself"):
        jaxba.CameraTerm.build(baseline, [[2, 2]], np.ones((1, 1)))
    with pytest.raises(ValueError, match=r"weight of row 1 must be finite and >= 0"):
        jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 1], centres, weights=[1.0, -1.0])
    with pytest.raises(ValueError, match=r"data of row 0 is not finite"):
        jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 1], np.array([[np.nan, 0, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match=r"one entry per row \(2\)"):
        jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 1], np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"residual of term 'bad' fails on one row"):
        jaxba.Problem.build(jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, terms=[
            jaxba.CameraTerm.build(lambda c, d: c[:3] @ d, [0, 1], np.zeros((2, 4)), name="bad")])
    prior = jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 1], centres, name="gps")
    with pytest.raises(ValueError, match="distinct names"):
        build(prior, prior)
    with pytest.raises(TypeError, match="jaxba.CameraTerm"):
        build("gps")
    # Edited out of range after build: named by jaxba.check (which solve runs on concrete
    # inputs), and by a runtime error under jit.
    problem = build(prior)
    edited = eqx.tree_at(lambda p: p.terms[0].camera_index, problem, jnp.asarray([[0], [9]], jnp.int32))
    params = jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points))
    with pytest.raises(ValueError, match=r"term 'gps': row 1 names camera 9"):
        jaxba.check(edited, params)
    with pytest.raises(Exception, match=r"term 'gps' names a camera outside 0..4"):
        jax.block_until_ready(_solve(edited, params, solver=jaxba.LevenbergMarquardt(max_iterations=1)))
    with pytest.raises(ValueError, match=r"term 'gps' holds \['float32'\] data"):
        jaxba.solve(build(jaxba.CameraTerm.build(jaxba.CameraCentrePrior(), [0, 1], centres.astype(np.float32),
                                                 name="gps")), params)
    with pytest.raises(ValueError, match=r"term_rows names \['gpz'\]"):
        jaxba.pad(problem, params, num_observations=problem.num_observations, term_rows={"gpz": 4})
