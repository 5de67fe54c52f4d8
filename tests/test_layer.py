"""BA as a layer: train a confidence network through the solve (Equinox), and the same layer
inside a Flax module."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxba
from helpers import perturb_pinhole, pinhole_problem, synthetic_pinhole


@pytest.fixture(scope="module")
def scene_with_outliers():
    scene = synthetic_pinhole(seed=11, num_cameras=5, num_points=30, num_intrinsics=1, pixel_noise=0.5,
                              outlier_fraction=0.15)
    n = len(scene["camera_index"])
    problem, truth = pinhole_problem(scene, fixed={"cameras": [0, 1], "intrinsics": True},
                                     weights=np.ones(n))
    init = perturb_pinhole(truth, seed=2, intrinsics_sigma=(0.0,) * 4)
    init = jaxba.BAParams(init.cameras.at[:2].set(truth.cameras[:2]), init.points, init.groups)
    # A per-observation cue of being an outlier (a descriptor distance, say): informative, noisy.
    rng = np.random.default_rng(0)
    feature = jnp.asarray(scene["outlier"] + 0.4 * rng.standard_normal(n))[:, None]
    return problem, truth, init, feature, scene["outlier"]


LAYER = jaxba.BundleAdjustment(jaxba.LevenbergMarquardt(max_iterations=20, linear_solver=jaxba.DenseSchur()))


def point_error(problem, truth, init, weights):
    solution = LAYER(problem, init, weights=weights)
    return jnp.mean(jnp.sum((solution.params.points - truth.points) ** 2, axis=1))


class Confidence(eqx.Module):
    mlp: eqx.nn.MLP

    def __call__(self, feature):
        return jax.nn.sigmoid(jax.vmap(self.mlp)(feature)[:, 0])


def test_training_confidence_weights_through_ba(scene_with_outliers):
    problem, truth, init, feature, outlier = scene_with_outliers
    model = Confidence(eqx.nn.MLP(1, 1, 8, 1, key=jax.random.PRNGKey(0)))

    @eqx.filter_jit
    def step(model, moments, t):
        loss, grads = eqx.filter_value_and_grad(
            lambda m: point_error(problem, truth, init, m(feature)))(model)
        # Adam, written out (optax is not a dependency).
        m1, m2 = moments
        g = eqx.filter(grads, eqx.is_inexact_array)
        m1 = jax.tree_util.tree_map(lambda a, b: 0.9 * a + 0.1 * b, m1, g)
        m2 = jax.tree_util.tree_map(lambda a, b: 0.999 * a + 0.001 * b * b, m2, g)
        update = jax.tree_util.tree_map(
            lambda a, b: -0.1 * (a / (1 - 0.9**t)) / (jnp.sqrt(b / (1 - 0.999**t)) + 1e-8), m1, m2)
        return eqx.apply_updates(model, update), (m1, m2), loss

    params = eqx.filter(model, eqx.is_inexact_array)
    moments = (jax.tree_util.tree_map(jnp.zeros_like, params),) * 2
    losses = []
    for t in range(1, 31):
        model, moments, loss = step(model, moments, jnp.asarray(t, jnp.float64))
        losses.append(float(loss))
    final = float(point_error(problem, truth, init, model(feature)))
    uniform = float(point_error(problem, truth, init, jnp.ones(feature.shape[0])))
    weights = np.asarray(model(feature))
    message = (f"outer loss {losses[0]:.3e} -> {final:.3e} ({losses[0] / final:.1f}x; uniform weights "
               f"{uniform:.3e}); mean weight of outliers {weights[outlier].mean():.2f}, of inliers "
               f"{weights[~outlier].mean():.2f}")
    print(message)
    assert final <= losses[0] / 3, message
    assert weights[outlier].mean() < 0.5 * weights[~outlier].mean(), message


def test_layer_inside_a_flax_module(scene_with_outliers):
    nnx = pytest.importorskip("flax.nnx", reason="flax is not installed (pip install -e '.[test]')")
    problem, truth, init, feature, outlier = scene_with_outliers

    class Model(nnx.Module):
        def __init__(self, rngs):
            self.linear = nnx.Linear(1, 1, rngs=rngs)
            self.ba = LAYER

        def __call__(self, feature):
            weights = jax.nn.sigmoid(self.linear(feature)[:, 0])
            return self.ba(problem, init, weights=weights).params

    model = Model(nnx.Rngs(0))
    loss_of = lambda m: jnp.mean(jnp.sum((m(feature).points - truth.points) ** 2, axis=1))
    before = float(loss_of(model))
    grads = nnx.grad(loss_of)(model)
    assert np.isfinite(np.asarray(grads.linear.kernel[...])).all()
    # One small step downhill lowers the outer loss: the gradient through BA is a descent direction.
    g = grads.linear.kernel[...], grads.linear.bias[...]
    scale = 1e-2 / float(jnp.sqrt(jnp.sum(g[0] ** 2) + jnp.sum(g[1] ** 2)))
    model.linear.kernel[...] = model.linear.kernel[...] - scale * g[0]
    model.linear.bias[...] = model.linear.bias[...] - scale * g[1]
    assert float(loss_of(model)) < before
