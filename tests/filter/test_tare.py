"""Issue 13 (force sensing): a biased force sensor does not bias the mass once the zero-load
approach window is tared.

Eight light objects (0.25-0.4 kg, the analytic push of :mod:`vtcm_jax.pipelines.synthetic`),
their true forces read by the Robotiq FT 300-S model (:func:`vtcm_jax.sim.sensors.force_sensor`,
10 stream samples per 0.1 s step) after the documented approach (:func:`with_approach`), with
the sensor's random initial offset turned off (its drift, white noise, low-pass and quantisation
kept) and a fixed 0.2 N bias along the push force added in its place. Three runs share the
sensor noise and the filter's keys (common random numbers):

* unbiased: no bias, the readings used as they are (a perfectly zeroed sensor);
* tared: 0.2 N bias, the approach readings handed to :func:`vtcm_jax.filter.make_observations`;
* untared (the negative control): the same readings without the approach window.

The tared run's final mass is within 5 % of the unbiased run's for every object; the untared
run's misses the unbiased run's by more than 10 % for every object.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtcm_jax import filter as F
from vtcm_jax.errors import InputError
from vtcm_jax.filter import estimator as E
from vtcm_jax.io.logs import RETREAT_GAP
from vtcm_jax.pipelines import synthetic as S
from vtcm_jax.sim import sensors

N, STEPS, DT = 8, 40, 0.1
BIAS = 0.2  # N


def _readings(true_forces, key, bias):
    """Sensor readings ``[n0 + T, 2]`` of ``true_forces [T, 2]`` after the approach, plus a
    constant ``bias [2]`` (N)."""
    f = sensors.with_approach(true_forces, DT)
    r = sensors.force_sensor(f, key, sensors.ft300(bias_std=0.0), dt=DT,
                             oversample=sensors.FT300_OVERSAMPLE)
    return r + bias


@pytest.fixture(scope="module")
def finals():
    model, obs, truth = S.make_interactions(jax.random.PRNGKey(3), N, steps=STEPS,
                                            n_points=256, sigma_force=0.0,
                                            mass_range=(0.25, 0.4))
    n0 = sensors.approach_steps(DT)
    true_f = np.asarray(obs.touch)  # [N, T, 2], noise-free (sigma_force = 0)
    runs = {"unbiased": [], "tared": [], "untared": []}
    for i in range(N):
        mean_f = true_f[i].mean(0)
        bias = BIAS * mean_f / np.linalg.norm(mean_f)  # along the push force: the harmful axis
        k = jax.random.fold_in(jax.random.PRNGKey(7), i)
        clean = np.asarray(_readings(jnp.asarray(true_f[i]), k, 0.0))
        biased = clean + bias
        imgs = np.asarray(obs.vision[i]).reshape(STEPS, 64, 64)
        runs["unbiased"].append(F.make_observations(imgs, clean[n0:]))
        runs["tared"].append(F.make_observations(imgs, biased[n0:], approach=biased[:n0]))
        runs["untared"].append(F.make_observations(imgs, biased[n0:]))
    names = list(runs)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    all_obs = stack([o for n in names for o in runs[n]])  # [3 N] in one compiled call
    rep = lambda x: jnp.concatenate([x] * len(names))
    model3 = jax.tree.map(rep, model)
    pose0 = rep(truth.poses[:, 0])
    prior = S.priors(pose0, jnp.full(3 * N, 0.5), jnp.full(3 * N, 0.0625))
    keys = rep(jax.random.split(jax.random.PRNGKey(1), N))
    res = E.estimate_batch(prior, all_obs, model3, F.default_params(), keys=keys)
    m = np.asarray(res.means[:, -1, 3]).reshape(len(names), N)
    return dict(zip(names, m, strict=True)), np.asarray(truth.mass)


def test_tare_removes_a_0p2_newton_bias(finals):
    m, gt = finals
    tared = np.abs(m["tared"] - m["unbiased"]) / m["unbiased"]
    untared = np.abs(m["untared"] - m["unbiased"]) / m["unbiased"]
    print("true", gt.round(3), "unbiased", m["unbiased"].round(3))
    print("tared rel. diff", tared.round(3), "untared rel. diff", untared.round(3))
    assert (gt <= 0.4).all()
    assert tared.max() <= 0.05
    assert untared.min() > 0.10  # the negative control: without the tare the mass is off


def test_approach_rejects_bad_shapes():
    imgs, f = np.zeros((3, 8, 8)), np.zeros((3, 2))
    with pytest.raises(InputError, match="approach"):
        F.make_observations(imgs, f, approach=np.zeros((3, 3)))
    o = F.make_observations(imgs, f + 1.0, approach=np.array([[1.0, 1.0], [np.nan, 0.0]]))
    np.testing.assert_allclose(np.asarray(o.touch), 0.0)  # NaN approach readings skipped


def test_offline_tare_removes_a_linear_drift_and_online_keeps_it():
    """Readings = true force + offset + drift b t (closed form): the offset interpolated between
    the approach and the retreat (``retreat=``) recovers the true force exactly; the approach
    alone leaves the drift, b t at step t."""
    T, A, Q, gap = 20, 3, 3, RETREAT_GAP
    true = np.stack([np.linspace(0.2, 0.5, T), np.full(T, -0.1)], 1)
    off, b = np.array([0.7, -0.4]), np.array([0.01, -0.02])  # N, N per step
    at = lambda k: off + b * np.asarray(k, float)[:, None]
    appr, back = at(np.arange(-A, 0)), at(np.arange(T + gap, T + gap + Q))
    imgs = np.zeros((T, 4, 4))
    got = F.make_observations(imgs, true + at(np.arange(T)), approach=appr, retreat=back)
    np.testing.assert_allclose(np.asarray(got.touch), true, atol=1e-5)
    online = F.make_observations(imgs, true + at(np.arange(T)), approach=appr)
    drift = b * (np.arange(T)[:, None] + (A + 1) / 2)
    np.testing.assert_allclose(np.asarray(online.touch), true + drift, atol=1e-5)
    # one window alone: its mean; NaN readings skipped; none valid: no tare
    only = F.tare_offsets(T, None, back)
    np.testing.assert_allclose(only, np.broadcast_to(back.mean(0), (T, 2)), atol=1e-6)
    back_nan = np.concatenate([back, [[np.nan, np.nan]]])
    np.testing.assert_allclose(F.tare_offsets(T, appr, back_nan),
                               F.tare_offsets(T, appr, back), atol=1e-6)
    assert not F.tare_offsets(T, np.full((2, 2), np.nan), None).any()
    with pytest.raises(InputError, match="retreat"):
        F.make_observations(imgs, true, retreat=np.zeros((3, 3)))
