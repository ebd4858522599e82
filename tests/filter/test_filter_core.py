"""Dual-filter core against closed forms: UKF = Kalman filter on linear-Gaussian models, the
Liu-West mass update = the conjugate Gaussian posterior of a static parameter, batched = single
runs, and boundary checks. Generic (toy-free) linear models keep compile time low; the push and
renderer models are tested end to end in test_estimator.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtcm_jax import filter as F
from vtcm_jax.errors import InputError

T = 20
GAIN = 3.0  # touch = GAIN * mass (N per kg), like mu g
VEL = jnp.array([0.002, -0.001, 0.01])  # constant pose increment per step


def process(params, pose, mass, k):
    return pose + VEL


def observe(params, pose, mass, k):
    # vision: a linear image of the pose (4 "pixels"); touch: linear in mass, pose-independent
    vision = params["H"] @ pose
    touch = jnp.stack([GAIN * mass, -0.5 * GAIN * mass])
    return vision, touch


def _simulate(rng, mass, pose0, H, sv, st):
    poses = pose0 + np.arange(1, T + 1)[:, None] * np.asarray(VEL)
    vision = poses @ H.T + sv * rng.normal(size=(T, H.shape[0]))
    touch = np.stack([GAIN * mass, -0.5 * GAIN * mass]) + st * rng.normal(size=(T, 2))
    obs = F.Observations(
        jnp.asarray(vision, jnp.float32),
        jnp.asarray(touch, jnp.float32),
        jnp.ones(T, bool),
        jnp.ones(T, bool),
    )
    return obs, poses


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(1)
    H = rng.normal(size=(4, 3)) * 50.0
    params = F.default_params(sigma_vision=0.05, sigma_touch=0.4, q_diag=[1e-10, 1e-10, 1e-10])
    return rng, H, params


run_jit = jax.jit(F.run, static_argnames=("process_fn", "observe_fn", "options"))


def test_ukf_equals_kalman_filter_on_linear_gaussian_model():
    rng = np.random.default_rng(0)
    n, D = 3, 40
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    m = rng.normal(size=n)
    H = rng.normal(size=(D, n))
    b = rng.normal(size=D)
    r = rng.uniform(0.5, 2.0, size=D)
    z = rng.normal(size=D)
    mask = np.ones(D)
    mask[::3] = 0.0  # masked entries must drop out exactly
    mu, cov = F.ukf_update(
        jnp.asarray(m, jnp.float32),
        jnp.asarray(P, jnp.float32),
        lambda x: jnp.asarray(H, jnp.float32) @ x + jnp.asarray(b, jnp.float32),
        jnp.asarray(z, jnp.float32),
        jnp.asarray(mask / r, jnp.float32),
    )
    keep = mask > 0
    Hk, rk, zk, bk = H[keep], r[keep], z[keep], b[keep]
    S = Hk @ P @ Hk.T + np.diag(rk)
    K = P @ Hk.T @ np.linalg.inv(S)
    np.testing.assert_allclose(mu, m + K @ (zk - Hk @ m - bk), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cov, P - K @ S @ K.T, rtol=1e-3, atol=1e-4)


def test_mass_update_matches_conjugate_posterior(setup):
    """A static mass seen through touch = GAIN m + N(0, st^2): the exact posterior after T steps
    is Gaussian with precision 1/v0 + 2 T' GAIN'^2 / st^2; over 40 seeds the filter's mean and
    variance must match it (Monte-Carlo error of C = 100 points only)."""
    rng, H, params = setup
    mass, m0, v0 = 0.4, 0.5, 0.25**2
    st = float(params.sigma_touch)
    prior = F.make_prior([0.0, 0.0, 0.0], m0, v0)
    g2 = GAIN**2 * (1 + 0.25)  # both touch components
    runs = []
    for s in range(40):
        obs, _ = _simulate(np.random.default_rng(100 + s), mass, np.zeros(3), H, 0.05, st)
        res = run_jit(
            prior,
            obs,
            {"H": jnp.asarray(H, jnp.float32)},
            params,
            key=jax.random.PRNGKey(s),
            process_fn=process,
            observe_fn=observe,
        )
        prec = 1 / v0 + T * g2 / st**2
        touch = np.asarray(obs.touch)
        ybar = np.sum(GAIN * touch[:, 0] - 0.5 * GAIN * touch[:, 1]) / st**2
        exact_mean = (m0 / v0 + ybar) / prec
        runs.append((float(res.means[-1, 3]), float(res.covs[-1, 3, 3]), exact_mean, 1 / prec))
    r = np.array(runs)
    # the mean follows the exact posterior mean closely, seed by seed
    sd = np.sqrt(r[0, 3])
    print(
        "median |mean err| / sd",
        np.median(np.abs(r[:, 0] - r[:, 2])) / sd,
        "bias / sd",
        np.mean(r[:, 0] - r[:, 2]) / sd,
        "var ratio",
        np.median(r[:, 1] / r[:, 3]),
        np.mean(r[:, 1] / r[:, 3]),
        "NEES",
        np.mean((r[:, 0] - mass) ** 2 / r[:, 1]),
    )
    assert np.median(np.abs(r[:, 0] - r[:, 2])) < 0.2 * sd  # Monte-Carlo error of C = 100
    assert abs(np.mean(r[:, 0] - r[:, 2])) < 0.1 * sd  # no bias
    # variance: unbiased moments + moment-matched draws keep it at the exact posterior's
    assert 0.85 < np.mean(r[:, 1] / r[:, 3]) < 1.15


def test_pose_tracks_and_batch_equals_single_runs(setup):
    rng, H, params = setup
    Hj = jnp.asarray(H, jnp.float32)
    priors, obss, truth = [], [], []
    for s in range(3):
        pose0 = np.array([0.01 * s, -0.02, 0.1 * s])
        obs, poses = _simulate(np.random.default_rng(s), 0.2 + 0.3 * s, pose0, H, 0.05, 0.4)
        priors.append(F.make_prior(pose0, 0.5, 0.0625))
        obss.append(obs)
        truth.append(poses[-1])
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    mp = {"H": jnp.stack([Hj] * 3)}
    batch = F.run_batch(
        stack(priors), stack(obss), mp, params, keys=keys, process_fn=process, observe_fn=observe
    )
    for i in range(3):
        single = run_jit(
            priors[i],
            obss[i],
            {"H": Hj},
            params,
            key=keys[i],
            process_fn=process,
            observe_fn=observe,
        )
        np.testing.assert_allclose(batch.means[i], single.means, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(batch.covs[i], single.covs, rtol=1e-3, atol=1e-8)
        np.testing.assert_allclose(single.means[-1, :3], truth[i], atol=2e-3)
    assert np.all(np.isfinite(np.asarray(batch.covs)))


def test_masked_frames_give_finite_belief_and_prediction_only_steps(setup):
    rng, H, params = setup
    obs, _ = _simulate(np.random.default_rng(3), 0.3, np.zeros(3), H, 0.05, 0.4)
    images = np.array(obs.vision).reshape(T, 2, 2)
    forces = np.array(obs.touch)
    images[5] = np.nan
    forces[5:9] = np.nan
    packed = F.make_observations(images, forces)
    assert not bool(packed.vision_valid[5]) and not bool(packed.touch_valid[6])
    prior = F.make_prior(np.zeros(3), 0.5, 0.0625)
    res = run_jit(
        prior,
        packed,
        {"H": jnp.asarray(H, jnp.float32)},
        params,
        key=jax.random.PRNGKey(0),
        process_fn=process,
        observe_fn=observe,
    )
    assert np.all(np.isfinite(np.asarray(res.means))) and np.all(np.isfinite(np.asarray(res.covs)))
    # with touch masked, the mass variance must not shrink (steps 6..8 predict only)
    v = np.asarray(res.covs[:, 3, 3])
    assert np.all(v[7:10] >= 0.95 * v[6])


def test_literal_options_run_and_stay_psd(setup):
    rng, H, params = setup
    obs, _ = _simulate(np.random.default_rng(4), 0.3, np.zeros(3), H, 0.05, 0.4)
    prior = F.make_prior(np.zeros(3), 0.5, 0.0625)
    opts = F.FilterOptions(mass_update="liu-west", mass_weights="joint", mass_variance="literal",
                           cross_cov="literal")
    res = run_jit(
        prior,
        obs,
        {"H": jnp.asarray(H, jnp.float32)},
        params,
        key=jax.random.PRNGKey(0),
        process_fn=process,
        observe_fn=observe,
        options=opts,
    )
    ev = np.linalg.eigvalsh(np.asarray(res.covs, np.float64))
    assert np.all(ev > -1e-9)
    # the literal h^2 V rule shrinks the mass variance about 100-fold per step (A17)
    assert float(res.covs[3, 3, 3]) < 1e-3 * float(res.covs[0, 3, 3])


def test_batched_priors_equal_the_single_ones_and_name_the_bad_element():
    """``make_priors`` (host, batched) against ``make_prior`` on each element: equal float32
    means and covariances; a bad element is named by its index."""
    rng = np.random.default_rng(3)
    pose0, mean, var = rng.normal(0, 0.05, (5, 3)), rng.uniform(0.1, 2, 5), rng.uniform(0.01, 1, 5)
    got = F.make_priors(pose0, mean, var)
    for i in range(5):
        want = F.make_prior(pose0[i], mean[i], var[i])
        np.testing.assert_array_equal(got.mean[i], np.asarray(want.mean))
        np.testing.assert_array_equal(got.cov[i], np.asarray(want.cov))
    assert got.mean.dtype == got.cov.dtype == np.float32
    with pytest.raises(InputError, match=r"variance \[2\] must be > 0"):
        F.make_priors(pose0, mean, np.where(np.arange(5) == 2, 0.0, var))
    with pytest.raises(InputError, match=r"pose0 \[4\]"):
        F.make_priors(np.where(np.arange(5)[:, None] == 4, np.nan, pose0), mean, var)
    with pytest.raises(InputError, match="expected pose0"):
        F.make_priors(pose0[:4], mean, var)


def test_boundary_checks():
    with pytest.raises(InputError, match="variance"):
        F.make_prior([0, 0, 0], 0.5, 0.0)
    with pytest.raises(InputError, match="variance"):
        F.make_prior([0, 0, 0], 0.5, -1.0)
    with pytest.raises(InputError, match="pose0"):
        F.make_prior([0, np.nan, 0], 0.5, 0.1)
    with pytest.raises(InputError, match="forces"):
        F.make_observations(np.zeros((5, 4, 4)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="length"):
        F.make_observations(np.zeros((5, 4, 4)), np.zeros((4, 2)))
    with pytest.raises(InputError, match="64x64"):
        F.make_observations(np.zeros((5, 4, 4)), np.zeros((5, 2)), image_size=64)
    with pytest.raises(InputError, match="tactile"):
        F.make_observations(np.zeros((5, 4, 4)), np.full((5, 2), np.nan))
    with pytest.raises(InputError, match="infinite"):
        F.make_observations(np.full((5, 4, 4), np.inf), np.zeros((5, 2)))
