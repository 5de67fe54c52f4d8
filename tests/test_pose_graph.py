"""Pose graphs through the bundle-adjustment engine: SE(2) geometry, between residuals against a
NumPy oracle, exact synthetic graphs solved to zero cost, the g2o reader's records and errors, the
writer, and (with the shared data) GTSAM's converged costs on real g2o files."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from conftest import ROOT

G2O = ROOT.parent / "shared" / "data" / "g2o"
SOLVER = jaxba.pose_graph_solver(function_tolerance=1e-12, parameter_tolerance=1e-12, max_iterations=100)
_solve = jax.jit(jaxba.solve, static_argnames="solver")


def test_se2_exp_and_log_are_inverse_and_match_the_closed_form():
    rng = np.random.default_rng(0)
    xi = jnp.asarray(np.c_[rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    T = jax.vmap(jaxba.se2_exp)(xi)
    np.testing.assert_allclose(np.asarray(jax.vmap(jaxba.se2_log)(T)), np.asarray(xi), rtol=1e-10, atol=1e-12)
    # exp of (v, ω): t = V(ω)·v with V = [[sin ω, -(1 - cos ω)], [1 - cos ω, sin ω]] / ω.
    v, w = np.asarray(xi[:, :2]), np.asarray(xi[:, 2])
    t = np.c_[np.sin(w) * v[:, 0] - (1 - np.cos(w)) * v[:, 1], (1 - np.cos(w)) * v[:, 0] + np.sin(w) * v[:, 1]] / w[:, None]
    np.testing.assert_allclose(np.asarray(T[:, :2]), t, rtol=1e-10)
    a, b = T[0], T[1]
    np.testing.assert_allclose(np.asarray(jaxba.se2_compose(jaxba.se2_inverse(a), jaxba.se2_compose(a, b))),
                               np.asarray(b), atol=1e-12)
    # The angle of the log is wrapped into (-π, π].
    np.testing.assert_allclose(np.asarray(jaxba.se2_log(jnp.asarray([0.0, 0.0, 2 * np.pi + 0.5]))), [0, 0, 0.5], atol=1e-12)
    # Finite values and gradients at the zero rotation (the small-angle branch).
    zero = jnp.zeros(3)
    assert np.isfinite(np.asarray(jax.jacfwd(jaxba.se2_exp)(zero))).all()
    assert np.isfinite(np.asarray(jax.jacfwd(jaxba.se2_log)(jaxba.se2_exp(zero)))).all()


def _chain(kind, n=8, seed=0, noise=0.0):
    """A loop of `n` poses with odometry edges and two loop closures; the measurements are the
    true relative poses (plus `noise` in the tangent), and the start is the truth perturbed."""
    rng = np.random.default_rng(seed)
    d = 6 if kind == "se3" else 3
    exp, log = (jaxba.se3_exp, jaxba.se3_log) if kind == "se3" else (jaxba.se2_exp, jaxba.se2_log)
    compose, inverse = (jaxba.se3_compose, jaxba.se3_inverse) if kind == "se3" else (jaxba.se2_compose, jaxba.se2_inverse)
    truth = [exp(jnp.zeros(d))]
    for k in range(1, n):
        truth.append(compose(truth[-1], exp(jnp.asarray(rng.normal(0, 0.3, d)))))
    edges = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (2, n - 2)]
    measurements = [compose(exp(jnp.asarray(noise * rng.normal(size=d))), compose(inverse(truth[i]), truth[j]))
                    for i, j in edges]
    A = rng.normal(size=(len(edges), d, d))
    information = np.einsum("kij,klj->kil", A, A) + d * np.eye(d)
    start = np.stack([np.asarray(compose(T, exp(jnp.asarray(rng.normal(0, 0.1, d))))) for T in truth])
    start[0] = np.asarray(truth[0])
    return np.stack([np.asarray(T) for T in truth]), np.array(edges), np.stack([np.asarray(z) for z in measurements]), information, start


@pytest.mark.parametrize("kind", ["se3", "se2"])
def test_between_residual_and_an_exact_graph_solved_to_zero_cost(kind):
    """The cost is ½·Σ rᵀΩr with r = Log(Z⁻¹·T_i⁻¹·T_j) (a NumPy oracle of the whitening), and a
    graph whose measurements are exact is solved back to the truth (pose 0 fixed), by dense
    Cholesky, SuperLU and PCG alike."""
    truth, edges, measurements, information, start = _chain(kind)
    problem, params = jaxba.pose_graph_problem(start, edges, measurements, information)
    log, compose, inverse = ((jaxba.se3_log, jaxba.se3_compose, jaxba.se3_inverse) if kind == "se3"
                             else (jaxba.se2_log, jaxba.se2_compose, jaxba.se2_inverse))
    r = [np.asarray(log(compose(inverse(jnp.asarray(z)), compose(inverse(jnp.asarray(start[i])), jnp.asarray(start[j])))))
         for (i, j), z in zip(edges, measurements)]
    expected = 0.5 * sum(rk @ omega @ rk for rk, omega in zip(r, information))
    np.testing.assert_allclose(float(jax.jit(jaxba.cost)(problem, params)), expected, rtol=1e-10)
    for linear_solver in (jaxba.SparseSchur(), jaxba.DenseSchur(), jaxba.SchurPCG(eta=1e-8)):
        sol = _solve(problem, params, solver=dataclasses.replace(SOLVER, linear_solver=linear_solver))
        assert sol.converged and float(sol.final_cost) < 1e-16, float(sol.final_cost)
        np.testing.assert_allclose(np.asarray(sol.value.cameras), truth, atol=1e-7)


def test_implicit_gradient_of_a_pose_graph_equals_finite_differences():
    """d(final pose)/d(measurement) through the implicit adjoint, against re-solves."""
    truth, edges, measurements, information, start = _chain("se2", noise=0.05, seed=3)

    problem, params = jaxba.pose_graph_problem(start, edges, measurements, information)

    def final_x(shift):
        z = jnp.asarray(measurements).at[1, 0].add(shift)
        moved = eqx.tree_at(lambda p: p.terms[0].data["measurement"], problem, z)
        return jaxba.solve(moved, params, SOLVER).value.cameras[4, 0]

    grad = float(jax.jit(jax.grad(final_x))(0.0))
    f = jax.jit(final_x)
    eps = 1e-6
    np.testing.assert_allclose(grad, float(f(eps) - f(-eps)) / (2 * eps), rtol=1e-5)


def test_pose_graphs_of_different_sizes_stack_into_one_batched_solve():
    """`jaxba.stack` pads a pose graph's poses (held fixed) and edges (weight zero), and one
    vmapped solve (SuperLU called once per graph) gives each graph its own solution; its size
    class pads no observations or points."""
    graphs = [_chain("se2", n=n, seed=n, noise=0.05) for n in (8, 6)]
    built = [jaxba.pose_graph_problem(start, edges, z, omega) for _, edges, z, omega, start in graphs]
    assert jaxba.capacity_of(built[0][0]) == dict(num_observations=0, num_cameras=8, group_rows={},
                                                  term_rows={"between": 12})
    problems, params = jaxba.stack([p for p, _ in built], [x for _, x in built])
    batched = eqx.filter_jit(eqx.filter_vmap(lambda p, x: jaxba.solve(p, x, SOLVER)))(problems, params)
    for k, (problem, x) in enumerate(built):
        single = _solve(problem, x, solver=SOLVER)
        mine = jaxba.unpad(jax.tree_util.tree_map(lambda a: a[k], batched.value), x)
        np.testing.assert_allclose(mine.cameras, single.value.cameras, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(float(batched.final_cost[k]), float(single.final_cost), rtol=1e-9)
    with pytest.raises(ValueError, match="pads only num_cameras, group_rows and term_rows"):
        jaxba.pad(*built[0], num_observations=3)


def test_sparse_solve_equals_the_dense_solve_whatever_ordering_it_reuses():
    """SparseSchur's host solve (coordinate entries with duplicates, a block ordering cached by
    pattern) against NumPy's dense solve; a cached ordering of another pattern (a forced key
    collision) changes nothing but speed."""
    from jaxba import _linear_solvers

    rng = np.random.default_rng(0)
    cameras, block = 7, 3
    pairs = [(k, k + 1) for k in range(cameras - 1)] + [(0, 5), (2, 6)]
    values, rows, cols = [], [], []
    dense = np.zeros((cameras * block, cameras * block))

    def add(a, b, m):
        r, c = np.meshgrid(a * block + np.arange(block), b * block + np.arange(block), indexing="ij")
        values.append(m.reshape(-1)), rows.append(r.reshape(-1)), cols.append(c.reshape(-1))
        dense[r, c] += m

    for a, b in pairs:
        m = rng.normal(size=(block, block))
        add(a, b, m), add(b, a, m.T)
    for a in range(cameras):
        add(a, a, (10 + a) * np.eye(block)), add(a, a, np.eye(block))  # duplicates, summed
    values, rows, cols = (np.concatenate(x) for x in (values, rows, cols))
    b = rng.normal(size=(cameras, block))
    expected = np.linalg.solve(dense, b.reshape(-1)).reshape(b.shape)
    _linear_solvers._ORDERINGS.clear()
    np.testing.assert_allclose(_linear_solvers._sparse_solve(values, rows, cols, b), expected, rtol=1e-12)
    assert len(_linear_solvers._ORDERINGS) == 1
    (key,) = _linear_solvers._ORDERINGS
    reversed_order = np.arange(cameras * block)[::-1].copy()
    _linear_solvers._ORDERINGS[key] = (reversed_order, reversed_order)  # an involution: its own inverse
    np.testing.assert_allclose(_linear_solvers._sparse_solve(values, rows, cols, b), expected, rtol=1e-12)


def test_pose_graph_solver_starts_near_gauss_newton():
    assert jaxba.pose_graph_solver().initial_radius == jaxba.POSE_GRAPH_INITIAL_RADIUS == 1e10
    solver = jaxba.pose_graph_solver(initial_radius=1e3, max_iterations=7)
    assert (solver.initial_radius, solver.max_iterations) == (1e3, 7)


def _rotations_translations(rows):
    """``(R, t)`` of SE(3) ``(qw, qx, qy, qz, t)`` or SE(2) ``(x, y, θ)`` rows, by SciPy/NumPy."""
    from scipy.spatial.transform import Rotation

    if rows.shape[1] == 3:
        c, s = np.cos(rows[:, 2]), np.sin(rows[:, 2])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2), rows[:, :2]
    return Rotation.from_quat(rows[:, [1, 2, 3, 0]]).as_matrix(), rows[:, 4:7]


def _dense_chordal(poses, edges, measurements, information):
    """The chordal relaxation by dense least squares, pose 0 held: the oracle of
    `jaxba.chordal_poses`. Rotations minimise Σ w‖R_j − R_i·R_Z‖²_F (w the mean diagonal of the
    rotation block of Ω), projected onto SO(d) by SVD; then translations minimise
    Σ ‖R_Zᵀ(R_iᵀ(t_j − t_i) − t_Z)‖² weighted by the translation block of Ω."""
    R, t = _rotations_translations(poses)
    Rz, tz = _rotations_translations(measurements)
    n, d = len(poses), R.shape[1]
    rot = slice(d, None)
    rows, rhs = [], []
    for (i, j), rz, omega in zip(edges, Rz, information):
        w = np.sqrt(np.mean(np.diag(omega[rot, rot])))
        for a in range(d):  # row a of R_j − R_i·R_Z, in the unknowns vec(R_1..R_{n-1}) row-major
            for c in range(d):
                row = np.zeros(n * d * d)
                row[j * d * d + a * d + c] += w
                for b in range(d):
                    row[i * d * d + a * d + b] -= w * rz[b, c]
                rows.append(row)
    A = np.array(rows)
    x0 = R[0].reshape(-1)
    sol = np.linalg.lstsq(A[:, d * d:], -A[:, :d * d] @ x0, rcond=None)[0]
    relaxed = np.concatenate([x0, sol]).reshape(n, d, d)
    U, _, Vt = np.linalg.svd(relaxed)
    U[:, :, -1] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    R_out = U @ Vt
    R_out[0] = R[0]
    rows, rhs = [], []
    for (i, j), z, rz, omega in zip(edges, tz, Rz, information):
        L = np.linalg.cholesky(omega[:d, :d]).T @ rz.T  # the error R_Zᵀ(R_iᵀ(t_j − t_i) − t_Z), whitened
        block = np.zeros((d, n * d))
        block[:, j * d:(j + 1) * d] += L @ R_out[i].T
        block[:, i * d:(i + 1) * d] -= L @ R_out[i].T
        rows.append(block)
        rhs.append(L @ z)
    A, b = np.concatenate(rows), np.concatenate(rhs)
    t_out = np.concatenate([t[0], np.linalg.lstsq(A[:, d:], b - A[:, :d] @ t[0], rcond=None)[0]]).reshape(n, d)
    return R_out, t_out


@pytest.mark.parametrize("kind", ["se3", "se2"])
def test_chordal_poses_equal_the_dense_least_squares_and_recover_an_exact_graph(kind):
    """On a noisy graph, `chordal_poses` (sparse, anchored solves) equals the dense oracle; on an
    exact graph it returns the truth whatever the start; pose 0 is kept as given, and a part of
    the graph with no fixed pose is anchored at its first pose."""
    truth, edges, measurements, information, start = _chain(kind, noise=0.1, seed=5)
    R, t = _rotations_translations(jaxba.chordal_poses(start, edges, measurements, information))
    R_dense, t_dense = _dense_chordal(start, edges, measurements, information)
    np.testing.assert_allclose(R, R_dense, atol=1e-10)
    np.testing.assert_allclose(t, t_dense, atol=1e-10)

    truth, edges, measurements, information, start = _chain(kind, seed=6)
    # Two more poses, joined only to each other: their own part, anchored at the first of them.
    extra = truth[[1, 3]]
    poses = np.concatenate([start, extra])
    n = len(start)
    all_edges = np.concatenate([edges, [[n, n + 1]]])
    z = np.asarray((jaxba.se3_compose if kind == "se3" else jaxba.se2_compose)(
        (jaxba.se3_inverse if kind == "se3" else jaxba.se2_inverse)(jnp.asarray(extra[0])), jnp.asarray(extra[1])))
    out = jaxba.chordal_poses(poses, all_edges, np.concatenate([measurements, z[None]]),
                              np.concatenate([information, information[:1]]))
    np.testing.assert_array_equal(out[0], start[0])
    np.testing.assert_array_equal(out[n], extra[0])
    R, t = _rotations_translations(out)
    R_true, t_true = _rotations_translations(np.concatenate([truth, extra]))
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)


def test_chordal_poses_refuse_bad_input():
    truth, edges, measurements, information, start = _chain("se2")
    with pytest.raises(ValueError, match="fixed must index the 8 poses"):
        jaxba.chordal_poses(start, edges, measurements, information, fixed=(8,))
    with pytest.raises(ValueError, match="edges must index the 8 poses"):
        jaxba.chordal_poses(start, edges + 1, measurements, information)
    bad = information.copy()
    bad[2] = np.diag([1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="edge 2: the information matrix is not positive definite"):
        jaxba.chordal_poses(start, edges, measurements, bad)


def _write(path, text):
    path.write_text(text)
    return path


SE3_EDGE_INFO = " ".join(["100 0 0 0 0 0", "100 0 0 0 0", "100 0 0 0", "25 0 0", "25 0", "25"])


def test_g2o_reader_records_and_round_trip(tmp_path):
    text = ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n\n"
            "VERTEX_SE3:QUAT 1   1 0 0 0 0 0 -2\n"   # w < 0 and not normalised: normalised
            "VERTEX_SE3:QUAT 2 0 1 2 0.2 0.4 0.4 0.8\n"   # x y z w in the file, stored w x y z
            f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {SE3_EDGE_INFO}\n"
            f"EDGE_SE3:QUAT 1 2 1 0 0 0.2 0.4 0.4 0.8 {SE3_EDGE_INFO}\n"
            "FIX 1 2\n")
    graph = jaxba.g2o.read(_write(tmp_path / "a.g2o", text))
    assert (graph.kind, graph.num_vertices, graph.num_edges, graph.fixed.tolist()) == ("se3", 3, 2, [1, 2])
    np.testing.assert_allclose(graph.poses[1], [-1, 0, 0, 0, 1, 0, 0])
    np.testing.assert_allclose(graph.poses[2], [0.8, 0.2, 0.4, 0.4, 0, 1, 2])
    np.testing.assert_allclose(graph.measurements[1], [0.8, 0.2, 0.4, 0.4, 1, 0, 0])
    assert graph.information[0][0, 0] == 100 and graph.information[0][5, 5] == 25
    out = jaxba.g2o.write(tmp_path / "b.g2o", graph)
    again = jaxba.g2o.read(out)
    for field in ("poses", "edges", "measurements", "information", "fixed"):
        np.testing.assert_allclose(getattr(again, field) * (np.sign(again.poses[:, :1]) if field == "poses" else 1),
                                   getattr(graph, field) * (np.sign(graph.poses[:, :1]) if field == "poses" else 1))
    with pytest.raises(FileExistsError):
        jaxba.g2o.write(out, graph)
    # Edges only (2-D): the initial poses chain the odometry from the identity.
    chained = jaxba.g2o.read(_write(tmp_path / "c.g2o", "EDGE_SE2 0 1 1 0 1.5707963267948966 1 0 0 1 0 1\n"
                                    "EDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n"))
    np.testing.assert_allclose(chained.poses, [[0, 0, 0], [1, 0, np.pi / 2], [1, 1, np.pi / 2]], atol=1e-12)


@pytest.mark.parametrize("text,message", [
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0\n", r"b.g2o:1: VERTEX_SE3:QUAT needs 8 values, got 7"),
    ("VERTEX_XYZ 0 1 2 3\n", r"b.g2o:1: unsupported record 'VERTEX_XYZ'"),
    ("VERTEX_SE2 0 0 0 x\n", r"b.g2o:1: VERTEX_SE2 holds a value that is not a number"),
    ("VERTEX_SE2 0 0 0 nan\n", r"b.g2o:1: VERTEX_SE2 holds a value that is not finite"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 0 0 0\n", r"b.g2o:2: vertex 0 was already declared at line 1"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n", r"b.g2o:2: .* not both in one file"),
    ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 3 1 0 0 1 0 0 1 0 1\n", r"b.g2o:2: the edge names vertex 3, which no VERTEX"),
    ("VERTEX_SE2 0 0 0 0\n", r"no edges"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nVERTEX_SE2 2 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n",
     r"b.g2o:3: vertex 2 is in no edge"),
    ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 7\n", r"b.g2o:2: FIX names vertex 7"),
    ("EDGE_SE2 0 1 1 0 0 1 2 0 1 0 1\n", r"b.g2o:1: the information matrix is not positive definite"),
    ("EDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n", r"b.g2o:1: the edge relates vertex 0 to itself"),
])
def test_g2o_reader_names_the_bad_line(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        jaxba.g2o.to_problem(jaxba.g2o.read(_write(tmp_path / "b.g2o", text)))


# Files that REFERENCE.md calls converged and dependable, small enough for the suite; the
# costs are GTSAM's converged LM errors (tolerance 1e-12) from reference.json.
DEPENDABLE = ["tinyGrid3D.g2o", "smallGrid3D.g2o", "intel.g2o", "CSAIL.g2o", "kitti_00.g2o"]


@pytest.mark.slow
@pytest.mark.parametrize("name", DEPENDABLE)
def test_g2o_files_reach_gtsams_converged_cost(name):
    if not (G2O / name).exists():
        pytest.skip(f"the shared g2o data ({G2O}) is not here")
    reference = json.loads((G2O / "reference.json").read_text())[name.removesuffix(".g2o")]
    expected = _converged_cost(reference)
    graph = jaxba.g2o.read(G2O / name)
    problem, params = jaxba.g2o.to_problem(graph)
    assert isinstance(problem.structure.automatic_linear_solver(params.cameras.dtype), jaxba.SparseSchur)
    sol = _solve(problem, params, solver=SOLVER)
    assert sol.converged, sol.result_name
    np.testing.assert_allclose(float(sol.final_cost), expected, rtol=1e-6)


@pytest.mark.slow
def test_chordal_start_reaches_gtsams_minimum_from_its_chordal_start():
    """sphere_bignoise_vertex3: from the file's values LM crawls (GTSAM: not converged after 500
    iterations at 3758130); from the chordal initialisation it converges to GTSAM's value from
    its own chordal start, 1494168.755."""
    name = "sphere_bignoise_vertex3.g2o.bz2"
    if not (G2O / name).exists():
        pytest.skip(f"the shared g2o data ({G2O}) is not here")
    reference = json.loads((G2O / "reference.json").read_text())["sphere_bignoise_vertex3"]
    graph = jaxba.g2o.chordal_initialization(jaxba.g2o.read(G2O / name))
    problem, params = jaxba.g2o.to_problem(graph)
    sol = _solve(problem, params, solver=SOLVER)
    assert sol.converged and int(sol.iterations) < 20, (sol.result_name, int(sol.iterations))
    np.testing.assert_allclose(float(sol.final_cost), reference["LM_tight_from_chordal"]["final_error"], rtol=1e-6)


def _converged_cost(reference):
    """GTSAM's converged LM error (tolerance 1e-12, from the file's values) of a reference.json
    entry."""
    return float(reference["LM_tight_from_file"]["final_error"])
