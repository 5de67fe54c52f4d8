"""Parameter groups (shared intrinsics), fixed parameters and per-observation data, against
dense oracles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba._structure import Tangent, fixed_masks, structure_of
from jaxba._schur import schur_solve
from jaxba._solve import _marquardt_diagonal
from helpers import flat_tangent, linearize, perturb_pinhole, pinhole_problem, synthetic_pinhole


@pytest.fixture(scope="module")
def scene():
    return synthetic_pinhole(seed=3, num_cameras=5, num_points=24, num_intrinsics=2, radial=True)


def flat_params(params):
    return jnp.concatenate([params.cameras.ravel(), params.points.ravel(),
                            params.groups["intrinsics"].ravel()])


def unflat_params(params, x):
    nc, npt = params.cameras.size, params.points.size
    return jaxba.BAParams(x[:nc].reshape(params.cameras.shape),
                          x[nc:nc + npt].reshape(params.points.shape),
                          {"intrinsics": x[nc + npt:].reshape(params.groups["intrinsics"].shape)})


def dense_from_blocks(problem, lin, params):
    """The Jacobian assembled from jaxba's blocks, columns ordered cameras, points, groups."""
    J_cam, J_grp = lin.jacobian.reduced
    J_pt = lin.jacobian.points
    n_obs, m, dc = J_cam.shape
    dg = J_grp.shape[-1]
    nc, npt = params.cameras.size, params.points.size
    J = np.zeros((n_obs * m, nc + npt + params.groups["intrinsics"].size))
    ci, pi, gi = map(np.asarray, (problem.camera_index, problem.point_index, problem.group_index["intrinsics"]))
    for k in range(n_obs):
        rows = slice(k * m, (k + 1) * m)
        J[rows, ci[k] * dc:(ci[k] + 1) * dc] += np.asarray(J_cam[k])
        J[rows, nc + pi[k] * 3:nc + pi[k] * 3 + 3] += np.asarray(J_pt[k])
        J[rows, nc + npt + gi[k] * dg:nc + npt + (gi[k] + 1) * dg] += np.asarray(J_grp[k])
    return J


def test_group_jacobian_matches_dense_jacfwd(scene):
    problem, exact = pinhole_problem(scene)
    params = perturb_pinhole(exact)
    lin = linearize(problem, params)
    f = lambda x: jaxba.residuals(problem, unflat_params(params, x)).ravel()
    expected = np.asarray(jax.jit(jax.jacfwd(f))(flat_params(params)))
    np.testing.assert_allclose(dense_from_blocks(problem, lin, params), expected, rtol=1e-9, atol=1e-9)
    r = np.asarray(lin.residuals).ravel()
    np.testing.assert_allclose(flat_tangent(lin.gradient), expected.T @ r, rtol=1e-9, atol=1e-6)
    # The sparse exports hold the group columns too, after the points.
    np.testing.assert_allclose(np.asarray(jaxba.jacobian_bcoo(problem, lin).todense()), expected,
                               rtol=1e-9, atol=1e-9)
    H = expected.T @ expected
    np.testing.assert_allclose(np.asarray(jaxba.normal_matrix_bcoo(problem, lin).todense()), H,
                               rtol=1e-9, atol=1e-9 * np.abs(H).max())


FIXED_CASES = {
    "free": None,
    "camera0": {"cameras": [0]},
    "focal": {"intrinsics": jaxba.Fix(coordinates=(0, 1))},
    "mixed": {"cameras": jaxba.Fix(rows=[1], coordinates=(3, 4, 5)), "points": [0, 5],
              "intrinsics": jaxba.Fix(rows=[1])},
}


@pytest.mark.parametrize("which", ["dense", "pcg"])
@pytest.mark.parametrize("case", sorted(FIXED_CASES))
def test_step_with_groups_and_fixed_equals_dense_solve(scene, case, which):
    check_step_equals_dense_solve(scene, case, which)


def test_pcg_step_with_camera_owned_intrinsics_equals_dense_solve():
    """One intrinsics row per image: PCG preconditioned by each camera's block joined with its
    row's (`_schur.BlockJacobi`) reaches the same step."""
    scene = synthetic_pinhole(seed=4, num_cameras=5, num_points=24, num_intrinsics=5, radial=True)
    check_step_equals_dense_solve(scene, "mixed", "pcg", owned=True)


def check_step_equals_dense_solve(scene, case, which, owned=False):
    problem, exact = pinhole_problem(scene, fixed=FIXED_CASES[case])
    assert bool(problem.camera_owned_groups) == owned
    params = perturb_pinhole(exact)
    lin = linearize(problem, params)
    structure = structure_of(problem, params)
    masks = fixed_masks(structure, problem.fixed, params.points.dtype)
    diagonal = _marquardt_diagonal(lin, jaxba.LevenbergMarquardt())
    J = dense_from_blocks(problem, lin, params)
    r = np.asarray(lin.residuals).ravel()
    as_tangent = lambda mask, like: jnp.zeros_like(like) if mask is None else mask
    fixed = flat_tangent(Tangent(
        tuple(as_tangent(m, d) for m, d in zip(masks.reduced, diagonal.reduced)),
        as_tangent(masks.points, diagonal.points))) > 0
    if case != "free":
        assert fixed.any() and np.all(J[:, fixed] == 0)  # fixed columns are removed
    free = ~fixed
    H, g = J.T @ J, J.T @ r
    D = flat_tangent(diagonal)
    lam = 1e-2
    expected = np.zeros_like(g)
    expected[free] = np.linalg.solve((H + lam * np.diag(D))[np.ix_(free, free)], -g[free])
    solver = jaxba.DenseSchur() if which == "dense" else jaxba.SchurPCG(eta=1e-14, max_iterations=500)
    step = jax.jit(lambda lin: schur_solve(structure, problem.camera_pairs, lin.normal, lin.gradient,
                                           diagonal, lam, solver, masks))(lin)
    got = flat_tangent(step.delta)
    assert np.all(got[fixed] == 0)
    # PCG stops ~1e-6 short of Cholesky in the nearly-free gauge directions (see test_schur).
    tolerance = 1e-9 if which == "dense" else 1e-5
    assert np.linalg.norm(got - expected) <= tolerance * np.linalg.norm(expected)


@pytest.mark.parametrize("which", ["dense", "pcg"])
def test_solve_with_shared_intrinsics_reaches_zero_cost(scene, which):
    problem, exact = pinhole_problem(scene, fixed={"cameras": [0]})
    init = perturb_pinhole(exact)
    solver = jaxba.LevenbergMarquardt(
        linear_solver=jaxba.DenseSchur() if which == "dense" else jaxba.SchurPCG(eta=1e-3),
        max_iterations=100, function_tolerance=1e-14, parameter_tolerance=1e-14)
    sol = jaxba.solve(problem, init, solver)
    assert sol.initial_cost > 1e3
    assert float(sol.final_cost) < 1e-10, (which, float(sol.final_cost), sol.message)
    np.testing.assert_array_equal(sol.params.cameras[0], init.cameras[0])


def test_motion_only_and_structure_only_leave_fixed_groups_untouched(scene):
    problem, exact = pinhole_problem(scene, fixed={"points": True})
    init = perturb_pinhole(exact, point_sigma=0.0)
    sol = jaxba.solve(problem, init, jaxba.LevenbergMarquardt(max_iterations=30))
    np.testing.assert_array_equal(sol.params.points, init.points)
    assert float(sol.final_cost) < 1e-10 * float(sol.initial_cost)

    problem, exact = pinhole_problem(scene, fixed={"cameras": True, "intrinsics": True})
    init = jaxba.BAParams(exact.cameras, perturb_pinhole(exact).points, exact.groups)
    sol = jaxba.solve(problem, init, jaxba.LevenbergMarquardt(
        max_iterations=30, function_tolerance=1e-14, parameter_tolerance=1e-14))
    np.testing.assert_array_equal(sol.params.cameras, init.cameras)
    np.testing.assert_array_equal(sol.params.groups["intrinsics"], init.groups["intrinsics"])
    np.testing.assert_allclose(sol.params.points, exact.points, atol=1e-8)


def test_per_observation_data_reaches_the_residual(scene):
    """A per-observation standard deviation in a dict of observations is the same problem as
    weights 1/σ²."""
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.5, 2.0, len(scene["camera_index"]))
    base = jaxba.PinholeIntrinsicsReprojection(radial=True)
    residual = lambda c, p, o, intrinsics: base(c, p, o["pixel"], intrinsics=intrinsics) / o["sigma"]
    group = {"intrinsics": jaxba.ParameterGroup(scene["camera_intrinsics"], per="camera")}
    args = (scene["camera_index"], scene["point_index"])
    with_data = jaxba.Problem.build(residual, *args, {"pixel": scene["observations"], "sigma": sigma}, groups=group,
                                     camera_pairs=False)
    weighted = jaxba.Problem.build(base, *args, scene["observations"], groups=group, weights=1 / sigma**2,
                                    camera_pairs=False)
    _, exact = pinhole_problem(scene)
    params = perturb_pinhole(exact)
    np.testing.assert_allclose(jaxba.cost(with_data, params), jaxba.cost(weighted, params), rtol=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    (dict(groups={"intrinsics": jaxba.ParameterGroup(np.array([0, 1]), per="camera")}), "one integer per camera"),
    (dict(groups={"intrinsics": jaxba.ParameterGroup(np.array([0, 2, 0, 2, 0]), per="camera")}), "row of group 'intrinsics' 1 is used by no"),
    (dict(groups={"intrinsics": jaxba.ParameterGroup(np.array([0, -1, 0, 1, 0]), per="camera")}), "is negative"),
    (dict(fixed={"lens": [0]}), "not 'cameras', 'points' or a parameter group"),
    (dict(fixed={"cameras": [7]}), "row 7, outside 0..4"),
    (dict(fixed={"points": np.ones(3, bool)}), "row mask must have shape"),
])
def test_bad_groups_and_fixed_are_rejected(scene, kwargs, message):
    args = dict(groups={"intrinsics": jaxba.ParameterGroup(scene["camera_intrinsics"], per="camera")})
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        jaxba.Problem.build(jaxba.PinholeIntrinsicsReprojection(radial=True), scene["camera_index"],
                            scene["point_index"], scene["observations"], **args)


def test_missing_group_in_params_is_reported(scene):
    problem, exact = pinhole_problem(scene)
    with pytest.raises(ValueError, match="params.groups has"):
        jaxba.solve(problem, jaxba.BAParams(exact.cameras, exact.points))


@pytest.mark.parametrize("factors", [False, True], ids=["pair-gathers", "factors"])
def test_per_camera_group_pairs_formed_with_the_cameras_equal_the_generic_path(factors, monkeypatch):
    """A group with a row per camera (one intrinsics row per image, as in most COLMAP models)
    has its pair products formed in one pass with the cameras' (`_schur._with_cameras`),
    gathered from the Jacobian or from per-observation factors (long tracks; forced here); the
    reduced matrix equals the one formed group block by group block. (The scene of the dense
    oracle tests above, two rows for five cameras, takes the same path.)"""
    import dataclasses

    from jaxba import _problem, _schur
    from jaxba._schur import ReducedSystem, _with_cameras, reduced_matrix
    monkeypatch.setattr(_problem, "FACTOR_MIN_PAIRS_PER_OBSERVATION", 0.0 if factors else np.inf)

    scene = synthetic_pinhole(seed=4, num_cameras=5, num_points=24, num_intrinsics=5, radial=True)
    problem, exact = pinhole_problem(scene, fixed={"cameras": [0], "intrinsics": jaxba.Fix(rows=[2], coordinates=(1,))})
    assert problem.per_camera_groups == ("intrinsics",)
    params = perturb_pinhole(exact)
    generic = dataclasses.replace(problem, per_camera_groups=())

    def matrix(problem):
        structure = structure_of(problem, params)
        masks = fixed_masks(structure, problem.fixed, params.points.dtype)
        lin = linearize(problem, params)
        diagonal = _marquardt_diagonal(lin, jaxba.LevenbergMarquardt())
        system = ReducedSystem.build(structure, problem.camera_pairs, lin.normal, lin.gradient, diagonal, 1e-2, masks)
        assert _schur._by_factors(system) == factors
        return len(_with_cameras(system)), reduced_matrix(system)

    (stacked, S), (none, S_generic) = jax.jit(lambda p, q: (matrix(p), matrix(q)))(problem, generic)
    assert stacked == 1 and none == 0
    np.testing.assert_allclose(S, S_generic, rtol=1e-12, atol=1e-12 * np.abs(S_generic).max())
    assert np.abs(S - S.T).max() <= 1e-12 * np.abs(S).max()


def test_groups_owned_by_cameras_are_detected_and_survive_padding():
    """A group whose every row serves one camera alone (one intrinsics row per image, however
    `per` declares it) is camera-owned; rows shared by cameras are not; padding keeps both
    static properties of the groups."""
    owned_scene = synthetic_pinhole(seed=4, num_cameras=5, num_points=24, num_intrinsics=5)
    problem, exact = pinhole_problem(owned_scene)
    assert problem.camera_owned_groups == ("intrinsics",) == problem.per_camera_groups
    per_observation = jaxba.Problem.build(
        jaxba.synthetic.PinholeIntrinsicsReprojection(), owned_scene["camera_index"], owned_scene["point_index"],
        owned_scene["observations"],
        groups={"intrinsics": jaxba.ParameterGroup(owned_scene["camera_intrinsics"][owned_scene["camera_index"]])},
        camera_pairs=False)
    assert per_observation.camera_owned_groups == ("intrinsics",) and per_observation.per_camera_groups == ()
    shared, _ = pinhole_problem(synthetic_pinhole(seed=4, num_cameras=5, num_points=24, num_intrinsics=2))
    assert shared.camera_owned_groups == () and shared.per_camera_groups == ("intrinsics",)
    padded, _ = jaxba.pad(problem, exact, num_observations=problem.num_observations + 3, num_cameras=7,
                          group_rows={"intrinsics": 6})
    assert padded.camera_owned_groups == ("intrinsics",) == padded.per_camera_groups
    assert structure_of(padded, jaxba.BAParams(jnp.zeros((7, 6)), exact.points, {"intrinsics": jnp.zeros((6, 4))})
                        ).blocks[1].camera_owned


@pytest.mark.parametrize("owned", [True, False])
def test_block_jacobi_inverts_blocks_of_the_reduced_matrix(owned):
    """Against the explicit reduced matrix: each camera's block joined with its own intrinsics
    row's (camera-owned groups), or every row's block alone; with fixed coordinates, a padded
    camera without observations and a padded group row that no camera uses. (The block of a
    row shared by cameras leaves out the pair terms of its observations of one point, see
    `ReducedSystem.diagonal_blocks`, so only the cameras' are S's exactly there.)"""
    from jaxba._schur import ReducedSystem, reduced_matrix

    scene = synthetic_pinhole(seed=4, num_cameras=5, num_points=24, num_intrinsics=5 if owned else 2, radial=True)
    problem, exact = pinhole_problem(scene, fixed={"cameras": [0], "intrinsics": jaxba.Fix(rows=[1], coordinates=(1,))})
    params = perturb_pinhole(exact)
    rows = params.groups["intrinsics"].shape[0]
    problem, params = jaxba.pad(problem, params, num_observations=problem.num_observations + 2, num_cameras=6,
                                group_rows={"intrinsics": rows + 1})
    structure = structure_of(problem, params)
    assert structure.blocks[1].camera_owned == owned

    @jax.jit
    def preconditioned(problem, params, r):
        masks = fixed_masks(structure, problem.fixed, params.points.dtype)
        lin = jaxba.linearize(problem, params)
        diagonal = _marquardt_diagonal(lin, jaxba.LevenbergMarquardt())
        system = ReducedSystem.build(structure, problem.camera_pairs, lin.normal, lin.gradient, diagonal, 1e-2, masks)
        z = system.block_jacobi()(tuple(r[b.offset:b.offset + b.size].reshape(b.rows, b.dim)
                                        for b in structure.blocks))
        return reduced_matrix(system), jnp.concatenate([z_b.reshape(-1) for z_b in z])

    n = structure.reduced_size
    r = jnp.asarray(np.random.default_rng(0).standard_normal(n))
    assert n == 6 * 6 + (rows + 1) * 6
    S, z = map(np.asarray, preconditioned(problem, params, r))
    # The blocks of the oracle: a camera's coordinates, with its intrinsics row's when owned.
    cameras, intrinsics = structure.blocks
    camera_of_observation = np.asarray(problem.camera_index)
    row_of_observation = np.asarray(problem.group_index["intrinsics"])
    coordinates = lambda block, row: list(range(block.offset + row * block.dim, block.offset + (row + 1) * block.dim))
    groups = [coordinates(cameras, c) for c in range(cameras.rows)]
    owner = {row: None for row in range(intrinsics.rows)}
    if owned:
        for c, row in set(zip(camera_of_observation.tolist(), row_of_observation.tolist())):
            groups[c] += coordinates(intrinsics, row)
            owner[row] = c
    if owned:
        groups += [coordinates(intrinsics, row) for row, c in owner.items() if c is None]
        assert sorted(sum(groups, [])) == list(range(n))
    checked = sum(groups, [])
    expected = np.zeros(n)
    for g in groups:
        expected[g] = np.linalg.solve(S[np.ix_(g, g)], np.asarray(r)[g])
    np.testing.assert_allclose(z[checked], expected[checked], rtol=1e-9, atol=1e-12 * np.abs(expected).max())

