"""Sensor models (vtcm_jax.sim.sensors) against NumPy loop references and closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtcm_jax.sim import sensors as S


# ----------------------------------------------------------------------------- references
def occluded_ref(depth, fx, b, max_shift):
    """NumPy loop: pixel j is hidden from the right eye when some j + k has d - k >= d_j + 0.5."""
    H, W = depth.shape
    out = np.zeros((H, W), bool)
    for i in range(H):
        for j in range(W):
            if depth[i, j] <= 0:
                continue
            dj = fx * b / depth[i, j]
            for k in range(1, max_shift + 1):
                if j + k < W and depth[i, j + k] > 0 and fx * b / depth[i, j + k] - k >= dj + 0.5:
                    out[i, j] = True
    return out


def discontinuity_ref(depth, rel):
    H, W = depth.shape
    out = np.zeros((H, W), bool)
    for i in range(H):
        for j in range(W):
            if depth[i, j] <= 0:
                continue
            d = 1.0 / depth[i, j]

            def nb(a, c, d=d):
                ok = 0 <= a < H and 0 <= c < W and depth[a, c] > 0
                return 1.0 / depth[a, c] if ok else d

            ddx = nb(i, j - 1) - 2 * d + nb(i, j + 1)
            ddy = nb(i - 1, j) - 2 * d + nb(i + 1, j)
            out[i, j] = max(abs(ddx), abs(ddy)) > rel * d
    return out


def sensor_ref(force, key, p, dt, n):
    """NumPy loop version of force_sensor with the same random draws."""
    k_b, k_w, k_n = jax.random.split(key, 3)
    T = len(force)
    h = dt / n
    shape = (T * n, force.shape[1])
    w = np.asarray(jax.random.normal(k_w, shape), np.float64)
    e = np.asarray(jax.random.normal(k_n, shape), np.float64)
    b = float(p.bias_std) * np.asarray(jax.random.normal(k_b, (1, shape[1])), np.float64)[0]
    a = 1 - np.exp(-h / float(p.tau))
    y = np.zeros(shape[1])
    out = np.zeros((T, shape[1]))
    for k in range(T):
        for s in range(n):
            t = k * n + s
            y = y + a * (force[k] - y)
            b = b + np.sqrt(h) * float(p.drift_rw) * w[t]
            raw = y + b + float(p.noise_std) * e[t]
            lsb = float(p.lsb)
            out[k] += (lsb * np.round(raw / lsb)) / n
    return out


stereo = jax.jit(S.stereo_depth, static_argnames="max_shift")  # one program per image size
sensor = jax.jit(S.force_sensor, static_argnames=("dt", "oversample"))


def _quiet(**kw):
    base = dict(noise_std=0.0, lsb=0.0, tau=0.0, bias_std=0.0, drift_rw=0.0)
    base.update(kw)
    return S.ft300(**base)


# ----------------------------------------------------------------------------- stereo depth
@pytest.mark.parametrize("Z", [0.4, 0.8, 1.6, 3.0])
def test_depth_noise_follows_the_z_squared_law(Z):
    p = S.zed2i_stereo()
    depth = jnp.full((96, 96), Z, jnp.float32)  # a fronto-parallel wall: no edges, no holes
    out = stereo(depth, 150.0, jax.random.key(3), p)
    assert not bool(out.hole.any()) and not bool(out.flying.any())
    err = np.asarray(out.depth, np.float64) - Z
    law = Z**2 * 0.2 / (530.0 * 0.12)  # sigma_z = Z^2 sigma_d / (f b)
    assert abs(err.std() / law - 1) < 0.05, (err.std(), law)
    assert abs(err.mean()) < 4 * law / 96


def _step_scene(H=24, W=40):
    """A near box (0.40 m) in front of a table-like far plane (0.50 m) with a gap (no return)."""
    d = np.full((H, W), 0.5, np.float32)
    d[6:18, 14:26] = 0.40
    d[0, :5] = 0.0
    return d


def test_occlusion_holes_match_loop_reference():
    rng = np.random.default_rng(0)
    for depth in (_step_scene(), rng.uniform(0.3, 0.8, (12, 30)).astype(np.float32)):
        got = np.asarray(S.occluded_in_right_eye(jnp.asarray(depth), 150.0, 0.12, max_shift=24))
        np.testing.assert_array_equal(got, occluded_ref(depth, 150.0, 0.12, 24))
    got = np.asarray(S.occluded_in_right_eye(jnp.asarray(_step_scene()), 150.0, 0.12))
    # the shadow is on the far plane, left of the box: the disparity step (45 - 36 = 9 px) less
    # the half-pixel tolerance, 8 px
    assert got[10, 6:14].all() and not got[10, 14:].any() and not got[10, :6].any()


def test_discontinuities_match_loop_reference_and_skip_planes():
    depth = _step_scene()
    got = np.asarray(S.discontinuity(jnp.asarray(depth), 0.02))
    np.testing.assert_array_equal(got, discontinuity_ref(depth, 0.02))
    assert got[10, 13] and got[10, 14] and not got[10, 20]
    # a slanted plane (table seen at an angle): disparity is affine, no discontinuity
    i, j = np.mgrid[0:40, 0:40]
    plane = (1.0 / (2.0 + 0.02 * i + 0.01 * j)).astype(np.float32)  # 1/Z affine in (i, j)
    assert not bool(S.discontinuity(jnp.asarray(plane), 0.02).any())


def test_flying_pixels_rate_and_range():
    p = S.zed2i_stereo(sigma_disparity=0.0, p_flying=0.3)
    depth = jnp.asarray(np.tile(_step_scene(96, 96), (1, 1)))
    edge = np.asarray(S.discontinuity(depth, p.edge_rel)) & ~np.asarray(
        S.occluded_in_right_eye(depth, 150.0, p.baseline))
    fly = np.stack([np.asarray(stereo(depth, 150.0, jax.random.key(k), p).flying)
                    for k in range(20)])
    assert not fly[:, ~edge].any()  # only at discontinuities
    rate = fly[:, edge].mean()
    n = edge.sum() * 20
    assert abs(rate - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n), rate
    out = stereo(depth, 150.0, jax.random.key(0), p)
    z = np.asarray(out.depth)[np.asarray(out.flying)]
    assert z.size and (z >= 0.4 - 1e-6).all() and (z <= 0.5 + 1e-6).all()


def test_range_holes():
    depth = jnp.asarray(np.array([[0.2, 0.45, 25.0, 0.0]], np.float32))
    p = S.zed2i_stereo(sigma_disparity=0.0, p_flying=0.0)  # the 25 m pixel is at an edge
    out = stereo(depth, 150.0, jax.random.key(0), p)
    np.testing.assert_array_equal(np.asarray(out.depth) > 0, [[False, True, False, False]])
    np.testing.assert_array_equal(np.asarray(out.hole), [[True, False, True, False]])


# ----------------------------------------------------------------------------- force sensor
def test_lowpass_step_response_is_one_minus_exp():
    dt, tau, T = 0.002, 0.0064, 40
    f = jnp.ones((T, 2), jnp.float32)
    y = np.asarray(sensor(f, jax.random.key(0), _quiet(tau=tau), dt=dt))
    t = (np.arange(T) + 1) * dt
    np.testing.assert_allclose(y, np.repeat((1 - np.exp(-t / tau))[:, None], 2, 1), atol=1e-5)


def test_quantisation_step():
    f = jnp.linspace(-0.3, 0.3, 200)[:, None] * jnp.ones((1, 2))
    y = np.asarray(sensor(f, jax.random.key(1), _quiet(noise_std=0.1, lsb=0.01), dt=0.01),
                   np.float64)
    steps = y / 0.01
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)  # on the 0.01 N grid
    gaps = np.diff(np.unique(np.round(steps).astype(int)))
    assert gaps.min() == 1  # every 0.01 N step is reachable: LSB 0.01 N, not coarser


def test_sensor_matches_loop_reference():
    rng = np.random.default_rng(0)
    force = rng.normal(0, 1.0, (12, 2)).astype(np.float32)
    p = S.ft300()
    key = jax.random.key(5)
    got = np.asarray(sensor(jnp.asarray(force), key, p, dt=0.1, oversample=10))
    ref = sensor_ref(force.astype(np.float64), key, p, 0.1, 10)
    # float32 vs float64 may round a sample to the neighbouring LSB (0.01 N / 10 in a mean)
    np.testing.assert_allclose(got, ref, atol=0.01 / 10 * 2 + 1e-4)
    assert np.mean(np.abs(got - ref) < 2e-4) > 0.9


def test_noise_and_drift_statistics():
    keys = jax.random.split(jax.random.key(2), 2000)
    zero = jnp.zeros((50, 2), jnp.float32)
    run = jax.jit(jax.vmap(lambda k, p: sensor(zero, k, p, dt=0.1, oversample=10), (0, None)))
    white = np.asarray(run(keys, _quiet(noise_std=0.1)))
    want = float(S.step_noise_std(_quiet(noise_std=0.1), 10))
    assert abs(white.std() / want - 1) < 0.03 and abs(want - 0.1 / np.sqrt(10)) < 1e-6
    # the documented FT 300 reading noise, quantisation included (the --force-noise value)
    full = np.asarray(run(keys, S.ft300(bias_std=0.0, drift_rw=0.0)))
    assert abs(full.std() / S.FT300_STEP_NOISE_STD - 1) < 0.03
    walk = np.asarray(run(keys, _quiet(drift_rw=0.05)), np.float64)
    # variance of the mean of a random walk over the last step, about drift^2 t
    t = 50 * 0.1 - 0.05
    assert abs(walk[:, -1].var() / (0.05**2 * t) - 1) < 0.1


def test_tare_removes_the_bias_and_batches():
    T, dt = 30, 0.1
    n0 = S.approach_steps(dt)
    assert n0 == 3 and 0.2 <= n0 * dt <= 0.5
    force = jnp.tile(jnp.array([[1.5, -0.4]], jnp.float32), (T, 1))
    true = S.with_approach(force, dt)
    assert true.shape == (T + n0, 2) and not bool(true[:n0].any())
    keys = jax.random.split(jax.random.key(4), 256)
    p = S.ft300(bias_std=0.2)
    read = jax.jit(jax.vmap(lambda k: sensor(true, k, p, dt=dt, oversample=10)))(keys)
    tared = jax.vmap(lambda r: S.tare(r, n0))(read)
    err_tared = np.abs(np.asarray(tared).mean(1) - np.array([1.5, -0.4])).mean()
    err_raw = np.abs(np.asarray(read[:, n0:]).mean(1) - np.array([1.5, -0.4])).mean()
    assert err_tared < 0.03 and err_raw > 0.1, (err_tared, err_raw)
    one = sensor(true, keys[7], p, dt=dt, oversample=10)
    np.testing.assert_allclose(np.asarray(read[7]), np.asarray(one), atol=1e-6)


def test_push_readings_open_with_a_zero_load_window_that_tares_the_offset():
    dt = 0.1
    true = jnp.tile(jnp.array([[0.8, -0.3]]), (2, 20, 1))  # [B, T, 2]
    p = S.ft300(bias_std=1.0)
    appr, r, back = S.push_readings(true, jax.random.key(4), p, dt=dt)
    n0 = S.approach_steps(dt)
    assert appr.shape == (2, n0, 2) and r.shape == (2, 20, 2) and back.shape == (2, 3, 2)
    # the retreat continues the same sensor after the push: its offset is the approach's
    # (the drift moves it by about 0.005 N / sqrt(s) over 2.4 s, the mean of 3 readings' noise
    # is 0.018 N), and the windows leave the push's readings as they are without them
    np.testing.assert_allclose(np.asarray(back).mean(1), np.asarray(appr).mean(1), atol=0.08)
    a0, r0, b0 = S.push_readings(true, jax.random.key(4), p, dt=dt, retreat_s=0.0)
    np.testing.assert_array_equal(np.asarray(r0), np.asarray(r))
    np.testing.assert_array_equal(np.asarray(a0), np.asarray(appr))
    assert b0.shape == (2, 0, 2)
    off = np.asarray(appr).mean(1)  # [B, 2] the untared offsets, ~N(0, 1) N and per push
    assert np.abs(off).max() > 0.1 and not np.allclose(off[0], off[1])
    tared = np.asarray(r) - off[:, None]
    # after the 6.4 ms low-pass has settled, the tared reading is the true force within noise
    np.testing.assert_allclose(tared[:, 1:].mean(1), [[0.8, -0.3]] * 2, atol=0.03)
