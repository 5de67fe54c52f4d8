"""Every structured operator of the engine against a dense oracle built independently of it:
``J·x``, ``Jᵀ·y``, ``H·x``, ``S·x``, the exact-Hessian blocks and the Triggs curvature term.

The oracles come from `jax.jacfwd`/`jax.hessian` of the flattened residuals and cost, never from
jaxba's blocks. Every library call is jitted (eager calls are the slow part of a suite).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from jaxba._implicit import exact_hessian_blocks, normal_matvec
from jaxba._loss import AbstractLoss
from jaxba._schur import ReducedSystem
from jaxba._structure import FixedMasks, Tangent, structure_of
from helpers import flat_tangent, perturb_pinhole, pinhole_problem, synthetic_pinhole

FREE = FixedMasks((None, None), None)


@pytest.fixture(scope="module")
def scene():
    """A pinhole scene with shared intrinsics (a parameter group), away from its optimum."""
    problem, exact = pinhole_problem(synthetic_pinhole(seed=4, num_cameras=4, num_points=14, num_intrinsics=2, radial=True))
    params = perturb_pinhole(exact, seed=2)
    structure = structure_of(problem, params)
    return problem, params, structure


def _flat(params):
    return jnp.concatenate([params.cameras.ravel(), params.points.ravel(), params.groups["intrinsics"].ravel()])


def _unflat(params, x):
    nc, npt = params.cameras.size, params.points.size
    return jaxba.BAParams(x[:nc].reshape(params.cameras.shape), x[nc:nc + npt].reshape(params.points.shape),
                          {"intrinsics": x[nc + npt:].reshape(params.groups["intrinsics"].shape)})


def _split(params, x):
    """A flat vector (cameras, points, groups) as a `Tangent` (Euclidean: tangent = stored)."""
    v = _unflat(params, x)
    return Tangent((v.cameras, v.groups["intrinsics"]), v.points)


def _dense_jacobian(problem, params):
    f = lambda x: jaxba.residuals(problem, _unflat(params, x)).ravel()
    return np.asarray(jax.jit(jax.jacfwd(f))(_flat(params)))


_linearize = eqx.filter_jit(jaxba.linearize)


def test_jacobian_products_equal_the_dense_jacobian(scene):
    problem, params, structure = scene
    J = _dense_jacobian(problem, params)
    lin = _linearize(problem, params)
    rng = np.random.default_rng(0)
    x, y = rng.standard_normal(J.shape[1]), rng.standard_normal(J.shape[0])
    Jx = eqx.filter_jit(lambda J, x: J.mv(x))(lin.jacobian, _split(params, jnp.asarray(x)))
    np.testing.assert_allclose(np.asarray(Jx).ravel(), J @ x, rtol=1e-9, atol=1e-9 * np.abs(J @ x).max())
    JTy = eqx.filter_jit(lambda J, y: J.rmv(y))(lin.jacobian, jnp.asarray(y).reshape(lin.residuals.shape))
    expected = J.T @ y
    got = flat_tangent(JTy)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_normal_matvec_equals_dense_gauss_newton_product(scene):
    problem, params, structure = scene
    J = _dense_jacobian(problem, params)
    lin = _linearize(problem, params)
    x = np.random.default_rng(1).standard_normal(J.shape[1])
    Hx = eqx.filter_jit(normal_matvec)(lin.normal, _split(params, jnp.asarray(x)), FREE)
    expected = J.T @ (J @ x)
    got = flat_tangent(Hx)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_reduced_operator_equals_the_dense_schur_complement(scene):
    problem, params, structure = scene
    J = _dense_jacobian(problem, params)
    lin = _linearize(problem, params)
    nc, npt = params.cameras.size, params.points.size
    D = np.abs(np.diag(J.T @ J)) + 1.0
    lam = 0.3
    Hd = J.T @ J + lam * np.diag(D)
    reduced = np.r_[0:nc, nc + npt:J.shape[1]]
    points = np.r_[nc:nc + npt]
    S = Hd[np.ix_(reduced, reduced)] - Hd[np.ix_(reduced, points)] @ np.linalg.solve(
        Hd[np.ix_(points, points)], Hd[np.ix_(points, reduced)])
    diagonal = _split(params, jnp.asarray(D))

    @eqx.filter_jit
    def products(lin, x_cam, x_grp):
        system = ReducedSystem.build(structure, problem.camera_pairs, lin.normal, lin.gradient,
                                     diagonal, lam, FREE)
        return system.S_times((x_cam, x_grp)), system.matrix()

    x = np.random.default_rng(2).standard_normal(reduced.size)
    x_grp = jnp.asarray(x[nc:]).reshape(params.groups["intrinsics"].shape)
    Sx, S_explicit = products(lin, jnp.asarray(x[:nc]).reshape(params.cameras.shape), x_grp)
    got = np.concatenate([np.asarray(Sx[0]).ravel(), np.asarray(Sx[1]).ravel()])
    np.testing.assert_allclose(got, S @ x, rtol=1e-8, atol=1e-9 * np.abs(S @ x).max())
    np.testing.assert_allclose(np.asarray(S_explicit), S, rtol=1e-8, atol=1e-9 * np.abs(S).max())


def test_exact_hessian_blocks_equal_the_hessian_of_the_cost(scene):
    problem, params, structure = scene
    robust = eqx.tree_at(lambda p: p.loss, problem, jaxba.CauchyLoss(2.0))
    expected = np.asarray(jax.jit(jax.hessian(lambda x: jaxba.cost(robust, _unflat(params, x))))(_flat(params)))

    @eqx.filter_jit
    def dense_from_blocks(problem, params):
        normal = exact_hessian_blocks(problem, structure, params, FREE)
        columns = jnp.eye(expected.shape[0], dtype=params.points.dtype)
        as_flat = lambda t: jnp.concatenate([t.reduced[0].ravel(), t.points.ravel(), t.reduced[1].ravel()])
        return jax.vmap(lambda e: as_flat(normal_matvec(normal, _split(params, e), FREE)))(columns)

    got = np.asarray(dense_from_blocks(robust, params))
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-9 * np.abs(expected).max())


class _StiffeningLoss(AbstractLoss):
    """``ρ(s) = s + c·s²``: a loss with ``ρ'' > 0``, the case where Ceres' corrector adds the
    Triggs curvature term (none of the standard losses has positive curvature)."""

    c: float = 0.01

    def __call__(self, s):
        return s + self.c * s * s, 1 + 2 * self.c * s, 2 * self.c * jnp.ones_like(s)


def test_corrected_normal_matrix_has_the_triggs_curvature_term(scene):
    problem, params, structure = scene
    loss = _StiffeningLoss()
    weights = np.random.default_rng(3).uniform(0.5, 2.0, problem.num_observations)
    robust = eqx.tree_at(lambda p: (p.loss, p.weights), problem, (loss, jnp.asarray(weights)),
                         is_leaf=lambda x: x is None)
    J = _dense_jacobian(problem, params)  # of the plain residuals
    r = np.asarray(jax.jit(jaxba.residuals)(problem, params))
    m = r.shape[1]
    s = (r * r).sum(axis=1)
    d1, d2 = 1 + 2 * loss.c * s, 2 * loss.c
    H = np.zeros((J.shape[1], J.shape[1]))
    for k in range(r.shape[0]):
        Jk = J[k * m:(k + 1) * m]
        rJ = r[k] @ Jk
        H += weights[k] * (d1[k] * Jk.T @ Jk + 2 * d2 * np.outer(rJ, rJ))
    lin = _linearize(robust, params)
    x = np.random.default_rng(4).standard_normal(J.shape[1])
    Hx = eqx.filter_jit(normal_matvec)(lin.normal, _split(params, jnp.asarray(x)), FREE)
    got = flat_tangent(Hx)
    np.testing.assert_allclose(got, H @ x, rtol=1e-8, atol=1e-9 * np.abs(H @ x).max())
    # Its gradient is that of the robust cost ½·Σ w·ρ(‖r‖²): J̃ᵀr̃ = Σ w·ρ'·Jᵀr.
    g = flat_tangent(lin.gradient)
    expected_g = sum(weights[k] * d1[k] * J[k * m:(k + 1) * m].T @ r[k] for k in range(r.shape[0]))
    np.testing.assert_allclose(g, expected_g, rtol=1e-9, atol=1e-9 * np.abs(expected_g).max())
