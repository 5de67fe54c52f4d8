"""`jaxba.covariance` against dense oracles: the inverse of ``JᵀJ`` over the free coordinates
(a fixed gauge) and its pseudo-inverse (a free gauge), on small problems with cameras only,
with SE(3) cameras and a robust loss, to 1e-8 relative, and with parameter groups to the
accuracy the problem's conditioning allows."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from helpers import linearize, synthetic_problem


def dense_normal_matrix(problem, params):
    """``JᵀJ`` in tangent coordinates, columns as `jaxba.jacobian_bcoo` orders them: cameras,
    points, then the groups (fixed coordinates are zero columns)."""
    J = np.asarray(jaxba.jacobian_bcoo(problem, linearize(problem, params)).todense(), np.float64)
    return J.T @ J


def camera_gauge_oracle(problem, params, gauge_dimension):
    """The covariance under the constraint ``(diag(S)·N_c)ᵀ δ_c = 0`` (``N_c`` the reduced part
    of the null space of ``JᵀJ``, ``S`` its dense Schur complement onto the reduced columns): the
    top-left block of the inverse of the bordered matrix ``[[H, C], [Cᵀ, 0]]``, Jacobi-scaled,
    over the non-zero columns."""
    H_all = dense_normal_matrix(problem, params)
    n_cam_cols = problem.num_cameras * jaxba.structure_of(problem, params).blocks[0].dim
    is_point = np.zeros(H_all.shape[0], bool)
    is_point[n_cam_cols:n_cam_cols + 3 * problem.num_points] = True
    free = np.flatnonzero(np.abs(H_all).sum(axis=0) > 0)
    H, is_point = H_all[np.ix_(free, free)], is_point[free]
    n = H.shape[0]
    points, reduced = np.flatnonzero(is_point), np.flatnonzero(~is_point)
    S = H[np.ix_(reduced, reduced)] - H[np.ix_(reduced, points)] @ np.linalg.solve(
        H[np.ix_(points, points)], H[np.ix_(points, reduced)])
    D = 1.0 / np.sqrt(np.diag(H))
    _, vectors = np.linalg.eigh(D[:, None] * H * D[None, :])
    null = D[:, None] * vectors[:, :gauge_dimension]
    C = np.zeros((n, gauge_dimension))
    C[reduced] = np.diag(S)[:, None] * null[reduced]
    C = D[:, None] * C
    C /= np.linalg.norm(C, axis=0)
    K = np.block([[D[:, None] * H * D[None, :], C], [C.T, np.zeros((gauge_dimension, gauge_dimension))]])
    out = np.zeros_like(H_all)
    out[np.ix_(free, free)] = D[:, None] * np.linalg.inv(K)[:n, :n] * D[None, :]
    return out


def oracle(problem, params, gauge_dimension):
    """The dense covariance over the non-zero columns: the inverse, or with a null space of
    `gauge_dimension` the pseudo-inverse ``(H + Q Qᵀ)⁻¹ - Q Qᵀ`` (``Q`` an orthonormal basis
    of the null space, from the Jacobi-scaled eigenvectors). The inverse is taken in Jacobi-scaled
    coordinates: the focal-length columns make ``JᵀJ`` too ill-conditioned for a plain
    eigen-decomposition, which is off by 1e-6 to 1e-2 here."""
    H = dense_normal_matrix(problem, params)
    free = np.flatnonzero(np.abs(H).sum(axis=0) > 0)
    H_free = H[np.ix_(free, free)]
    D = 1.0 / np.sqrt(np.diag(H_free))
    _, vectors = np.linalg.eigh(D[:, None] * H_free * D[None, :])
    Q = np.linalg.qr(D[:, None] * vectors[:, :gauge_dimension])[0] if gauge_dimension else np.zeros((free.size, 0))
    regular = D[:, None] * (H_free + Q @ Q.T) * D[None, :]
    C = np.zeros_like(H)
    C[np.ix_(free, free)] = D[:, None] * np.linalg.inv(regular) * D[None, :] - Q @ Q.T
    return C


def split(problem, params, C):
    """The oracle's camera, point and group blocks."""
    structure = jaxba.structure_of(problem, params)
    d = structure.blocks[0].dim
    n_cam, n_pt = problem.num_cameras, problem.num_points
    cams = np.stack([C[i * d:(i + 1) * d, i * d:(i + 1) * d] for i in range(n_cam)])
    start = n_cam * d
    pts = np.stack([C[start + 3 * j:start + 3 * j + 3, start + 3 * j:start + 3 * j + 3] for j in range(n_pt)])
    start += 3 * n_pt
    groups = {}
    for block in structure.blocks[1:]:
        e = block.dim
        groups[block.name] = np.stack([C[start + r * e:start + (r + 1) * e, start + r * e:start + (r + 1) * e]
                                       for r in range(block.rows)])
        start += block.size
    return cams, pts, groups


def assert_close(got, expected, rtol=1e-8):
    np.testing.assert_allclose(np.asarray(got), expected, rtol=rtol, atol=rtol * np.abs(expected).max())


def check_against_oracle(problem, params, expected_gauge, rtol=1e-8):
    cov = jaxba.covariance(problem, params, points="all", gauge_condition="minimum-norm")
    assert cov.gauge_dimension == expected_gauge
    cams, pts, groups = split(problem, params, oracle(problem, params, expected_gauge))
    assert_close(cov.cameras, cams, rtol)
    assert_close(cov.points, pts, rtol)
    assert sorted(cov.groups) == sorted(groups)
    for name in groups:
        assert_close(cov.groups[name], groups[name], rtol)
    return cov


# The pseudo-inverse is only as well determined as the gap between the gauge's eigenvalues and
# the next: its null space is known to about eps/gap, and a rotation of it by that much moves
# the point blocks (small beside the focal lengths') by about 1e-11/gap relative to their
# size, in this computation and in the dense oracle's alike. With the BAL intrinsics held the
# gap is ~1e-2 and both agree to 1e-10; with a focal length free per camera it is ~1e-6.


def intrinsics_held(problem):
    return jaxba.Problem.build(problem.residual, problem.camera_index, problem.point_index, problem.observations,
                               fixed={"cameras": jaxba.Fix(coordinates=(6, 7, 8))}, camera_pairs=True)


@pytest.fixture(scope="module")
def bal_problem():
    problem, params = synthetic_problem(seed=3, num_cameras=4, num_points=25, pixel_noise=0.3)
    return intrinsics_held(problem), params


def test_free_gauge_is_the_pseudo_inverse_of_a_similarity(bal_problem):
    problem, params = bal_problem
    cov = check_against_oracle(problem, params, 7)
    spectrum = np.asarray(cov.spectrum)
    assert spectrum[6] < 1e-12 * spectrum[-1] < spectrum[7]  # the gauge stands apart
    # The same with the dimension given, and a smaller one refused by name.
    np.testing.assert_array_equal(np.asarray(jaxba.covariance(problem, params, gauge=7,
                                                              gauge_condition="minimum-norm").cameras),
                                  np.asarray(cov.cameras))
    with pytest.raises(ValueError, match="gauge=6 leaves 1 eigenvalue"):
        jaxba.covariance(problem, params, gauge=6)


def test_the_camera_gauge_holds_the_cameras_orthogonal_to_the_gauge_in_the_scaled_metric(bal_problem):
    problem, params = bal_problem
    cov = jaxba.covariance(problem, params, points="all")
    assert cov.gauge_dimension == 7
    cams, pts, _ = split(problem, params, camera_gauge_oracle(problem, params, 7))
    assert_close(cov.cameras, cams)
    assert_close(cov.points, pts)


def test_gauge_invariant_quantities_agree_in_every_gauge():
    """The focal lengths and distortions do not move with a similarity of the world, so their
    covariance is the same in the camera gauge, the minimum-norm one and with seven coordinates
    held (camera 0's pose and one coordinate of point 0): to the problem's conditioning."""
    problem, params = synthetic_problem(seed=3, num_cameras=5, num_points=40, pixel_noise=0.3)
    held = jaxba.Problem.build(problem.residual, problem.camera_index, problem.point_index, problem.observations,
                               fixed={"cameras": jaxba.Fix(rows=jnp.array([0]), coordinates=(0, 1, 2, 3, 4, 5)),
                                      "points": jaxba.Fix(rows=jnp.array([0]), coordinates=(2,))},
                               camera_pairs=True)
    intrinsics = [np.asarray(c.cameras)[:, 6:, 6:] for c in (
        jaxba.covariance(problem, params), jaxba.covariance(problem, params, gauge_condition="minimum-norm"),
        jaxba.covariance(held, params))]
    for other in intrinsics[1:]:
        np.testing.assert_allclose(other, intrinsics[0], rtol=1e-6, atol=1e-6 * np.abs(intrinsics[0]).max())


def test_fixed_gauge_is_the_inverse_over_the_free_coordinates():
    problem, params = synthetic_problem(seed=3, num_cameras=4, num_points=25, pixel_noise=0.3)
    problem = jaxba.Problem.build(problem.residual, problem.camera_index, problem.point_index,
                                  problem.observations, fixed={"cameras": [0], "points": [0]}, camera_pairs=True)
    cov = check_against_oracle(problem, params, 0)
    assert np.all(np.asarray(cov.cameras[0]) == 0) and np.all(np.asarray(cov.points[0]) == 0)


def test_se3_cameras_and_a_robust_loss():
    data, _ = jaxba.synthetic.bal_scene(seed=1, num_cameras=6, num_points=40)
    problem, params = jaxba.bal.to_problem(data, pose="se3", camera_pairs=True, loss=jaxba.HuberLoss(0.5),
                                           fixed={"cameras": jaxba.Fix(coordinates=(6, 7, 8))})
    assert isinstance(problem.camera_manifold, jaxba.SE3Prefix)
    check_against_oracle(problem, params, 7)


def test_parameter_groups_to_the_problems_conditioning():
    scene = jaxba.synthetic.pinhole_scene(seed=2, num_cameras=6, num_points=60, num_intrinsics=1, pixel_noise=0.5)
    problem, params = jaxba.synthetic.pinhole_problem(scene, fixed={"cameras": [0]})
    cov = jaxba.covariance(problem, params)
    spectrum = np.asarray(cov.spectrum)
    gap = spectrum[cov.gauge_dimension] / spectrum[-1]
    assert cov.gauge_dimension == 1 and 1e-7 < gap < 1e-4  # the scale; the focal length is weak
    check_against_oracle(problem, params, 1, rtol=1e-10 / gap)


def test_chosen_points_and_bad_arguments(bal_problem):
    problem, params = bal_problem
    every = jaxba.covariance(problem, params, points="all")
    some = jaxba.covariance(problem, params, points=np.array([3, 0, 17]))
    np.testing.assert_allclose(np.asarray(some.points), np.asarray(every.points)[[3, 0, 17]], rtol=1e-12, atol=0)
    np.testing.assert_array_equal(np.asarray(some.point_rows), [3, 0, 17])
    assert jaxba.covariance(problem, params).points.shape == (0, 3, 3)
    with pytest.raises(ValueError, match="point row 25 is out of range 0..24"):
        jaxba.covariance(problem, params, points=[25])
    with pytest.raises(ValueError, match="gauge must be 'auto' or a number"):
        jaxba.covariance(problem, params, gauge="free")
    with pytest.raises(ValueError, match="gauge_condition must be one of"):
        jaxba.covariance(problem, params, gauge_condition="free")
    # Positive semi-definite blocks, and the reduced matrix holds the camera blocks.
    assert (np.linalg.eigvalsh(np.asarray(every.cameras)) > -1e-12).all()
    d = 9
    assert np.all(np.asarray(every.cameras)[:, 6:, :] == 0)  # the held intrinsics
    np.testing.assert_array_equal(np.asarray(every.reduced)[d:2 * d, d:2 * d], np.asarray(every.cameras[1]))


def test_selected_blocks_by_conjugate_gradients_equal_the_dense_ones():
    """`selected_covariance` (matrix-free CG solves, for reduced systems too large to form)
    against `covariance` on a fixed gauge, cameras and points in any order; a free gauge is
    refused by name."""
    problem, params = synthetic_problem(seed=3, num_cameras=4, num_points=25, pixel_noise=0.3)
    held = jaxba.Problem.build(problem.residual, problem.camera_index, problem.point_index, problem.observations,
                               fixed={"cameras": [0], "points": [0]}, camera_pairs=True)
    dense = jaxba.covariance(held, params, points="all")
    assert dense.gauge_dimension == 0
    selected = jaxba.selected_covariance(held, params, cameras=[2, 0, 3], points=[5, 0, 24])
    assert_close(selected.cameras, np.asarray(dense.cameras)[[2, 0, 3]])
    assert_close(selected.points, np.asarray(dense.points)[[5, 0, 24]])
    assert np.all(np.asarray(selected.cameras[1]) == 0) and np.all(np.asarray(selected.points[1]) == 0)
    assert 0 < int(selected.iterations) < 200 and bool(selected.converged) and float(selected.residual) <= 1e-8
    with pytest.raises(ValueError, match="the gauge is probably free"):
        jaxba.selected_covariance(problem, params, cameras=[1], max_iterations=100)
    with pytest.raises(ValueError, match="camera row 4 is out of range 0..3"):
        jaxba.selected_covariance(held, params, cameras=[4])
    with pytest.raises(ValueError, match="needs camera rows or point rows"):
        jaxba.selected_covariance(held, params)


def test_selected_blocks_with_parameter_groups():
    scene = jaxba.synthetic.pinhole_scene(seed=2, num_cameras=6, num_points=60, num_intrinsics=1, pixel_noise=0.5)
    problem, params = jaxba.synthetic.pinhole_problem(
        scene, fixed={"cameras": [0], "points": jaxba.Fix(rows=jnp.array([0]), coordinates=(2,))})
    dense = jaxba.covariance(problem, params, points=[1, 7])
    assert dense.gauge_dimension == 0
    spectrum = np.asarray(dense.spectrum)
    selected = jaxba.selected_covariance(problem, params, cameras=[5, 1], points=[1, 7], rtol=1e-12)
    rtol = max(1e-8, 1e-12 * spectrum[-1] / spectrum[0])
    assert_close(selected.cameras, np.asarray(dense.cameras)[[5, 1]], rtol)
    assert_close(selected.points, np.asarray(dense.points), rtol)
