"""Gradients of the filter's training loss against central finite differences (and no
recompile for new values), and one optax step that lowers the loss from a badly tuned touch
noise (small sizes to keep CI fast)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtcm_jax import filter as F
from vtcm_jax.filter import learn as L
from vtcm_jax.pipelines import synthetic as S

N, STEPS = 4, 10
OPTS = F.FilterOptions(n_sigma=16)


@pytest.fixture(scope="module")
def data():
    model, obs, truth = S.make_interactions(jax.random.PRNGKey(0), N, steps=STEPS, n_points=128)
    prior = S.priors(truth.poses[:, 0], jnp.full(N, 0.5), jnp.full(N, 0.0625))
    keys = jax.random.split(jax.random.PRNGKey(3), N)
    return prior, obs, model, truth.mass, keys


def test_gradients_match_finite_differences(data):
    t0 = L.to_tunables(F.default_params(sigma_touch=1.5))
    f = lambda t: L.loss_fn(t, *data, options=OPTS)
    _, g = L.loss_and_grad(t0, *data, options=OPTS)
    eps = 1e-2
    for name in ("log_sigma_touch", "log_sigma_vision"):
        x = getattr(t0, name)
        fd = (f(t0._replace(**{name: x + eps})) - f(t0._replace(**{name: x - eps}))) / (2 * eps)
        np.testing.assert_allclose(getattr(g, name), fd, rtol=0.05, atol=1e-4)
    for j in range(3):
        q = t0.log_q
        fd = (f(t0._replace(log_q=q.at[j].add(eps))) - f(t0._replace(log_q=q.at[j].add(-eps)))) / (
            2 * eps
        )
        np.testing.assert_allclose(g.log_q[j], fd, rtol=0.1, atol=2e-4)
    assert abs(float(g.log_sigma_touch)) > 1e-3  # the touch noise matters for the mass
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(g))
    # new values of the same shapes reuse both compiled programs (the entry points' test)
    prior, obs, model, gt, keys = data
    n0 = L.loss_fn._cache_size(), L.loss_and_grad._cache_size()
    t1 = jax.tree.map(lambda a: a + 0.1, t0)
    for fn in (L.loss_fn, L.loss_and_grad):
        jax.block_until_ready(fn(t1, prior, obs, model, gt * 1.1, keys[::-1], options=OPTS))
    assert (L.loss_fn._cache_size(), L.loss_and_grad._cache_size()) == n0


def test_adam_steps_reduce_the_loss(data):
    t0 = L.to_tunables(F.default_params(sigma_touch=3.0))
    prior, obs, model, gt, keys = data
    L.loss_and_grad(t0, *data, options=OPTS)  # a direct call's program (compiled above)
    n0 = L.loss_and_grad._cache_size()
    t, losses = L.fit(
        t0,
        prior,
        obs,
        model,
        gt,
        key=jax.random.PRNGKey(1),
        steps=4,
        learning_rate=0.2,
        options=OPTS,
    )
    assert L.loss_and_grad._cache_size() == n0  # the training loop runs that same program
    assert float(jnp.exp(t.log_sigma_touch)) < 3.0
    before = L.loss_fn(t0, *data, options=OPTS)
    after = L.loss_fn(t, *data, options=OPTS)
    assert after < before
