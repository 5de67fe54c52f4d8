"""A seeded synthetic BAL-style scene, and dense oracles for the block-sparse operations."""

import contextlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxba

# Jitted library calls shared by the tests: an eager linearize of a 4-camera problem took 6 s
# against 1 s jitted (op-by-op dispatch), and eager calls dominated the suite.
linearize = eqx.filter_jit(jaxba.linearize)
cost_gradient = eqx.filter_jit(jax.grad(jaxba.cost, argnums=1))


@contextlib.contextmanager
def fully_optimized():
    """Compile with XLA's full optimization inside: the suite turns most of it off (conftest.py),
    which a real problem's solve pays for with 10x its run time."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)


def flat_tangent(tangent):
    """A `Tangent` as one vector, in the column order of `jaxba.jacobian_bcoo`: cameras,
    points, then the parameter groups."""
    parts = [tangent.reduced[0], tangent.points, *tangent.reduced[1:]]
    return np.concatenate([np.asarray(part).ravel() for part in parts])


def tangent_from_flat(structure, x):
    """The inverse of `flat_tangent` for the shapes of `structure`."""
    from jaxba._structure import Tangent

    x = jnp.asarray(x)
    cameras, *groups = structure.blocks
    num_points = structure.num_points * 3
    reduced, start = [x[:cameras.size].reshape(cameras.rows, cameras.dim)], cameras.size + num_points
    for block in groups:
        reduced.append(x[start:start + block.size].reshape(block.rows, block.dim))
        start += block.size
    return Tangent(tuple(reduced), x[cameras.size:cameras.size + num_points].reshape(-1, 3))


# Compiled once per shape: op by op, a vmapped projection of a new size compiled each of its
# operations apart (1.6 s against 0.3 s).
_project = jax.jit(jax.vmap(jaxba.snavely_project))
_rotate = jax.jit(jax.vmap(jaxba.angle_axis_rotate, in_axes=(0, None)))


def synthetic_bal(seed=0, num_cameras=5, num_points=40, obs_fraction=1.0, pixel_noise=0.0):
    """Cameras on an arc looking down -z at points near the origin (Snavely model).

    Returns ``(camera_index, point_index, observations, cameras, points)`` as numpy arrays with
    observations sorted by point; every point is seen by at least two cameras.
    """
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1.0, 1.0, (num_points, 3))
    cameras = np.zeros((num_cameras, 9))
    for i in range(num_cameras):
        angle_axis = rng.normal(0.0, 0.05, 3)
        center = np.array([0.5 * (i - num_cameras / 2), rng.normal(0, 0.2), 6.0])
        R = np.asarray(jaxba.angle_axis_to_matrix(jnp.asarray(angle_axis)))
        cameras[i, :3] = angle_axis
        cameras[i, 3:6] = -R @ center
        cameras[i, 6] = 400.0 + 20.0 * rng.standard_normal()
        cameras[i, 7] = 1e-2 * rng.standard_normal()
        cameras[i, 8] = 1e-3 * rng.standard_normal()
    cam_idx, pt_idx = jaxba.synthetic.random_views(rng, num_cameras, num_points, obs_fraction)
    obs = np.asarray(_project(cameras[cam_idx], points[pt_idx]))
    obs = obs + pixel_noise * rng.standard_normal(obs.shape)
    return cam_idx, pt_idx, obs, cameras, points


def synthetic_problem(seed=0, camera_pairs=True, **kwargs):
    cam_idx, pt_idx, obs, cameras, points = synthetic_bal(seed, **kwargs)
    problem = jaxba.Problem.build(
        jaxba.SnavelyReprojection(), cam_idx, pt_idx, obs, camera_pairs=camera_pairs
    )
    return problem, jaxba.BAParams(jnp.asarray(cameras), jnp.asarray(points))


def perturbed(params, seed=1, camera_sigma=(1e-2, 1e-2, 1e-2, 5e-2, 5e-2, 5e-2, 1.0, 0, 0),
              point_sigma=5e-2):
    rng = np.random.default_rng(seed)
    cams = np.asarray(params.cameras) + np.asarray(camera_sigma) * rng.standard_normal(params.cameras.shape)
    pts = np.asarray(params.points) + point_sigma * rng.standard_normal(params.points.shape)
    return jaxba.BAParams(jnp.asarray(cams), jnp.asarray(pts))


def flat(params):
    return jnp.concatenate([params.cameras.reshape(-1), params.points.reshape(-1)])


def unflat(problem, params, x):
    nc = params.cameras.size
    return jaxba.BAParams(x[:nc].reshape(params.cameras.shape), x[nc:].reshape(params.points.shape))


@eqx.filter_jit
def dense_jacobian(problem, params):
    """The full Jacobian by jacfwd of the stacked residual (Euclidean parameters only)."""
    f = lambda x: jaxba.residuals(problem, unflat(problem, params, x)).reshape(-1)
    return jax.jacfwd(f)(flat(params))


def moved_bal(data, offset):
    """BAL data with the world moved by `offset`: points and camera centres shifted, so every
    pixel is unchanged (``t' = t - R offset``)."""
    offset = np.asarray(offset, dtype=np.float64)
    cameras = data.cameras.copy()
    cameras[:, 3:6] -= np.asarray(_rotate(cameras[:, :3], offset))
    return jaxba.bal.BALData(data.camera_index, data.point_index, data.observations, cameras,
                             data.points + offset)


def write_bal_text(path, cam_idx, pt_idx, obs, cameras, points):
    with open(path, "w") as f:
        f.write(f"{cameras.shape[0]} {points.shape[0]} {obs.shape[0]}\n")
        for c, p, (x, y) in zip(cam_idx, pt_idx, obs):
            f.write(f"{int(c)} {int(p)} {float(x)!r} {float(y)!r}\n")
        for v in np.concatenate([cameras.reshape(-1), points.reshape(-1)]):
            f.write(f"{float(v)!r}\n")
    return path


def similarity_align(source, target):
    """Umeyama: the scale·rotation·source + translation closest to target; returns the aligned
    source. Bundle adjustment is determined only up to such a transform (the 7-DoF gauge)."""
    source, target = np.asarray(source), np.asarray(target)
    mu_s, mu_t = source.mean(0), target.mean(0)
    s, t = source - mu_s, target - mu_t
    U, sigma, Vt = np.linalg.svd(t.T @ s / len(s))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1.0, 1.0, d])
    R = U @ D @ Vt
    scale = np.trace(np.diag(sigma) @ D) / (s * s).sum(1).mean()
    return scale * s @ R.T + mu_t


def synthetic_pinhole(*args, **kwargs):
    return jaxba.synthetic.pinhole_scene(*args, **kwargs)


# The scene helpers of the library, under the names the tests use.
pinhole_problem = jaxba.synthetic.pinhole_problem
perturb_pinhole = jaxba.synthetic.perturb


def sharded_and_unsharded_gradients(problem, start, solver, sharded, adjoint=None):
    """The gradients of a functional of the solution and its final cost, with respect to the
    observations, the weights, the start (whose fixed values alone have one) and the data of the
    camera-only terms, by the unsharded and by the sharded solve (`tests/test_shard.py`); the
    sharded ones in the problem's order of observations. `problem` has weights."""
    rng = np.random.default_rng(7)
    w_cameras, w_points = rng.standard_normal(start.cameras.shape), rng.standard_normal(start.points.shape)
    functional = lambda s: jnp.sum(w_cameras * s.value.cameras) + jnp.sum(w_points * s.value.points) + s.final_cost

    # Indexed, not iterated: eqx.tree_at wraps an empty tuple of terms as a leaf.
    where = lambda p: (p.observations, p.weights, *(p.terms[i].data for i in range(len(problem.terms))))

    def unsharded(arrays, start):
        return functional(jaxba.solve(eqx.tree_at(where, problem, arrays), start, solver, adjoint))

    def of_sharded(arrays, start):
        s = eqx.tree_at(lambda s: where(s.local), sharded, arrays)
        return functional(jaxba.solve(s, start, solver, adjoint))

    one = jax.jit(jax.grad(unsharded, argnums=(0, 1)))(where(problem), start)
    (observations, weights, *data), start_bar = jax.jit(jax.grad(of_sharded, argnums=(0, 1)))(where(sharded.local), start)
    per_shard = sharded.local.num_observations // sharded.num_shards
    rows = np.concatenate([k * per_shard + np.arange(count) for k, count in enumerate(sharded.observation_counts)])
    return one, ((np.asarray(observations)[rows], np.asarray(weights)[rows], *data), start_bar)


def non_finite_names(namespace):
    """The names in an executed example's `namespace` that hold a floating-point array (in any
    pytree) with a NaN or infinity: an example's results are finite unless it says otherwise."""
    names = []
    for name, value in namespace.items():
        if name.startswith("_"):
            continue
        try:
            leaves = jax.tree_util.tree_leaves(value)
        except Exception:  # an object jax cannot flatten holds no results of interest
            continue
        floating = [np.asarray(leaf) for leaf in leaves if isinstance(leaf, (np.ndarray, jax.Array))
                    and np.issubdtype(leaf.dtype, np.floating)]
        if any(not np.all(np.isfinite(leaf)) for leaf in floating):
            names.append(name)
    return names
