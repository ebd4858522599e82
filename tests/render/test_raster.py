"""Renderer against the NumPy per-point z-buffer, closed forms of splatting, and gradient checks."""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_no_recompile
from jax.test_util import check_grads

from vtcm_jax import render
from vtcm_jax.geometry import camera
from vtcm_jax.geometry import superquadric as sq

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks"))
from ref_render_numpy import move_points_numpy, render_numpy  # noqa: E402

CAM = camera.observation_camera()
BETA = (0.8, 0.6, 0.04, 0.03, 0.035)
hard = jax.jit(render.render_hard, static_argnames=("encoding",))
soft = jax.jit(render.render_soft, static_argnames=("encoding", "kernel", "radius"))


_pts, _m = sq.sample_surface(jnp.asarray(BETA, jnp.float32), 40, 80)
_SURFACE = np.asarray(_pts, np.float64).reshape(-1, 3)[np.asarray(_m).reshape(-1)]


def _cloud(rng, n=600, pad=0):
    """Surface samples of an SQ resting on the table, plus noise, outliers and padding."""
    pts = _SURFACE[rng.choice(len(_SURFACE), n, replace=False)] + [0.0, 0.0, BETA[4]]
    pts = pts + rng.normal(0, 1e-3, pts.shape)
    pts[:5] = [[0, 0, 0.9], [0.5, 0, 0.02], [0, 0, 0.6], [0.0, -0.33, 0.5], [0, -1.0, 0.6]]
    mask = np.ones(n + pad, bool)
    if pad:
        pts = np.concatenate([pts, rng.normal(0, 0.02, (pad, 3)) + [0, 0, 0.04]])
        mask[n:] = False
    return pts, mask


def _cam_np():
    return (np.asarray(CAM.K, np.float64), np.asarray(CAM.R_cw, np.float64),
            np.asarray(CAM.t_cw, np.float64), CAM.height, CAM.width, float(CAM.z_near),
            float(CAM.z_far))


def _drop_ambiguous(pts, pose0, pose):
    """Remove points within 1e-3 px of a pixel border (float32 vs float64 may floor differently)."""
    K, R, t, *_ = _cam_np()
    pc = move_points_numpy(pts, pose0, pose) @ R.T + t
    u = (K[0, 0] * pc[:, 0] + K[0, 1] * pc[:, 1]) / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    frac = np.minimum(np.abs(u - np.round(u)), np.abs(v - np.round(v)))
    return frac > 1e-3


@pytest.mark.parametrize("encoding", ["depth", "luminance"])
def test_hard_matches_numpy_zbuffer_pixel_for_pixel(encoding, rng):
    pts, mask = _cloud(rng, pad=40)
    gray = rng.uniform(0, 1, len(pts)).astype(np.float32)
    pose0 = np.array([0.0, 0.0, 0.0])
    for pose in ([0.0, 0.0, 0.0], [0.012, -0.02, 0.5], [-0.03, 0.04, -2.0], [0.09, 0.0, 1.0]):
        keep = _drop_ambiguous(pts, pose0, np.asarray(pose))
        p, m, g = pts[keep], mask[keep], gray[keep]
        kw = dict(gray=g) if encoding == "luminance" else {}
        ref = render_numpy(p, pose0, pose, *_cam_np(), mask=m, **kw)
        img = np.asarray(hard(CAM, jnp.asarray(p, jnp.float32), jnp.asarray(pose0, jnp.float32),
                              jnp.asarray(pose, jnp.float32), mask=jnp.asarray(m),
                              gray=jnp.asarray(g), encoding=encoding))
        assert img.shape == (64, 64) and (ref > 0).sum() > 50
        np.testing.assert_array_equal(img > 0, ref > 0)
        np.testing.assert_allclose(img, ref, atol=2e-6)


def test_dropped_points_leave_background():
    # behind the near plane, masked, outside the image
    pts = jnp.array([[0.0, 0.0, 0.9], [0.0, 0.0, 0.03], [5.0, 0.0, 0.03]])
    # first point: above the camera (eye at z = 0.53, looking down), so Z <= z_near
    img = hard(CAM, pts, jnp.zeros(3), jnp.zeros(3), mask=jnp.array([True, False, True]))
    np.testing.assert_array_equal(np.asarray(img), 0.0)
    img = soft(CAM, pts, jnp.zeros(3), jnp.zeros(3), render.soft_params(),
               mask=jnp.array([True, False, True]))
    np.testing.assert_array_equal(np.asarray(img), 0.0)


def _same_image(a, b):
    """The same pixels hit, with codes equal up to float32 rounding (the vmapped and the single
    program may round the projection's products differently on some CPUs)."""
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_array_equal(a > 0, b > 0)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=0)


def test_render_poses_vmaps_over_sigma_points(rng):
    pts, _ = _cloud(rng)
    poses = jnp.asarray(rng.normal(0, [0.01, 0.01, 0.2], (5, 3)), jnp.float32)
    pts = jnp.asarray(pts, jnp.float32)
    batch = jax.jit(lambda p: render.render_poses(CAM, pts, jnp.zeros(3), p))(poses)
    for k in range(5):
        _same_image(batch[k], hard(CAM, pts, jnp.zeros(3), poses[k]))


def test_hard_renderer_nested_vmap_and_gradient_are_safe(rng):
    # sigma points x interactions: the custom vmap rule flattens both levels into one scatter
    pts = jnp.asarray(np.stack([_cloud(rng, n=200)[0] for _ in range(2)]), jnp.float32)
    poses = jnp.asarray(rng.normal(0, [0.01, 0.01, 0.2], (2, 3, 3)), jnp.float32)
    gray = jnp.asarray(rng.uniform(0, 1, 200), jnp.float32)
    for enc in ("depth", "luminance"):
        def one(p, q, enc=enc):
            return render.render_hard(CAM, p, jnp.zeros(3), q, gray=gray, encoding=enc)

        f = jax.vmap(jax.vmap(one, (None, 0)))
        imgs = np.asarray(jax.jit(f)(pts, poses))
        for b in range(2):
            for c in range(3):
                _same_image(imgs[b, c], hard(CAM, pts[b], jnp.zeros(3), poses[b, c], gray=gray,
                                             encoding=enc))
    g = jax.grad(lambda q: jnp.sum(render.render_hard(CAM, pts[0], jnp.zeros(3), q)))(poses[0, 0])
    np.testing.assert_array_equal(np.asarray(g), 0.0)  # a z-buffer has no useful gradient


def test_hard_renderer_has_no_dense_pixel_by_point_tensor():
    n = 2048
    pts = jnp.zeros((n, 3))
    jaxpr = jax.make_jaxpr(lambda p: render.render_hard(CAM, p, jnp.zeros(3), jnp.zeros(3)))(pts)
    sizes = [int(np.prod(v.aval.shape)) for eq in jaxpr.jaxpr.eqns for v in eq.outvars]
    assert max(sizes) < 4 * n + 64 * 64 + 1


def test_soft_single_point_closed_form():
    """One point: I = enc(Z) wherever the kernel reaches, alpha = o k, so out = o k enc(Z)."""
    p = jnp.array([[0.003, 0.004, 0.03]])
    prm = render.soft_params(sigma_px=0.6, beta_z=300.0, opacity=0.8)
    img = np.asarray(soft(CAM, p, jnp.zeros(3), jnp.zeros(3), prm, radius=2, eps=1e-12))
    u, v, Z = (float(a[0]) for a in render.camera_points(CAM, p, jnp.zeros(3), jnp.zeros(3)))
    enc = (float(CAM.z_far) - Z) / (float(CAM.z_far) - float(CAM.z_near))
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    floor = np.exp(-(2.5**2) / (2 * 0.6**2))
    k = np.maximum(np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * 0.6**2)) - floor, 0) / (1 - floor)
    win = (np.abs(np.floor(jj) - np.floor(u)) <= 2) & (np.abs(np.floor(ii) - np.floor(v)) <= 2)
    np.testing.assert_allclose(img, np.where(win, 0.8 * k * enc, 0.0), atol=1e-6)


def _soft_dense_numpy(u, v, Z, val, sigma, beta_z, o, radius, eps=1e-8):
    """Dense [pixels x points] softmax splatting in float64 (METHOD.md Sec. 5), window-limited."""
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    q = np.stack([jj.ravel(), ii.ravel()], 1)[:, None, :]  # [P, 1, 2]
    d2 = (q[..., 0] - u) ** 2 + (q[..., 1] - v) ** 2
    floor = np.exp(-((radius + 0.5) ** 2) / (2 * sigma**2))
    k = np.maximum(np.exp(-d2 / (2 * sigma**2)) - floor, 0) / (1 - floor)
    win = ((np.abs(np.floor(q[..., 0]) - np.floor(u)) <= radius)
           & (np.abs(np.floor(q[..., 1]) - np.floor(v)) <= radius))
    k = np.where(win, k, 0.0)
    zref = np.min(np.where(k > 0, Z, np.inf), axis=1, keepdims=True)
    w = k * np.exp(-beta_z * np.where(k > 0, Z - zref, 0.0))
    img = w @ val / (w.sum(1) + eps)
    alpha = 1 - np.prod(1 - o * k, axis=1)
    return (alpha * img).reshape(64, 64)


def test_soft_matches_dense_numpy_splatting(rng):
    pts, _ = _cloud(rng, n=80)
    pts = jnp.asarray(pts[5:], jnp.float32)
    pose = jnp.array([0.01, -0.01, 0.4])
    prm = render.soft_params(sigma_px=0.7, beta_z=150.0, opacity=0.85)
    img = np.asarray(soft(CAM, pts, jnp.zeros(3), pose, prm, radius=2))
    uvz = render.camera_points(CAM, pts, jnp.zeros(3), pose)
    u, v, Z = (np.asarray(a, np.float64) for a in uvz)
    enc = np.clip((float(CAM.z_far) - Z) / (float(CAM.z_far) - float(CAM.z_near)), 0, 1)
    ref = _soft_dense_numpy(u, v, Z, enc, 0.7, 150.0, 0.85, 2)
    assert (ref > 0.01).sum() > 100
    np.testing.assert_allclose(img, ref, atol=1e-5)


def test_soft_sharp_depth_weights_keep_the_front_point():
    # two points on one camera ray, 2 cm apart: with a large beta_z the front value wins
    eye = np.asarray(CAM.position, np.float64)
    d = np.asarray(CAM.R_cw, np.float64).T @ np.linalg.solve(np.asarray(CAM.K, np.float64),
                                                             [30.5, 33.5, 1.0])  # pixel centre
    d /= np.linalg.norm(d)
    pts = jnp.asarray(np.stack([eye + 0.57 * d, eye + 0.55 * d]), jnp.float32)
    img = np.asarray(soft(CAM, pts, jnp.zeros(3), jnp.zeros(3),
                          render.soft_params(beta_z=2000.0, opacity=0.999)))
    enc = (float(CAM.z_far) - 0.55 * d @ np.asarray(CAM.R_cw[2])) / 0.5
    np.testing.assert_allclose(img[33, 30], enc, rtol=1e-3)


def test_soft_close_to_hard_on_a_dense_cloud(rng):
    pts, _ = _cloud(rng, n=1500)
    pts = jnp.asarray(pts, jnp.float32)
    pose = jnp.array([0.01, 0.0, 0.3])
    h = np.asarray(hard(CAM, pts, jnp.zeros(3), pose))
    s = np.asarray(soft(CAM, pts, jnp.zeros(3), pose,
                        render.soft_params(sigma_px=0.5, beta_z=2000.0, opacity=0.95)))
    both = (h > 0) & (s > 0.5 * s.max())
    assert both.sum() > 0.5 * (h > 0).sum()
    # soft blends neighbouring pixels and fills the holes through which the hard z-buffer of a
    # sparse cloud sees the back surface (2 cm farther in depth): compare typical errors
    err = np.abs(s[both] - h[both])
    assert np.median(err) < 0.02 and np.quantile(err, 0.75) < 0.04


@pytest.mark.parametrize("kernel", ["gaussian", "bilinear"])
def test_soft_gradients_check_grads_float64(kernel, rng):
    pts, _ = _cloud(rng, n=150)
    with jax.enable_x64(True):
        cam = camera.Camera(*(jnp.asarray(a, jnp.float64) for a in
                              (CAM.K, CAM.R_cw, CAM.t_cw, CAM.z_near, CAM.z_far)), 64, 64)
        P = jnp.asarray(pts[5:], jnp.float64)
        target = jnp.asarray(rng.uniform(0, 1, (64, 64)), jnp.float64)
        prm = render.SoftParams(jnp.float64(0.8), jnp.float64(200.0), jnp.float64(0.9))

        def loss(pose, sigma):
            img = render.render_soft(cam, P, jnp.zeros(3, jnp.float64), pose,
                                     prm._replace(sigma_px=sigma), kernel=kernel, radius=2)
            return jnp.sum((img - target) ** 2)

        pose = jnp.array([0.004, -0.003, 0.2], jnp.float64)
        check_grads(loss, (pose, jnp.float64(0.8)), order=1, modes=("fwd", "rev"),
                    eps=1e-7, atol=1e-4, rtol=1e-4)


def test_soft_gradient_points_back_to_the_true_pose(rng):
    pts, _ = _cloud(rng, n=1000)
    pts = jnp.asarray(pts, jnp.float32)
    prm = render.soft_params(sigma_px=0.8, beta_z=300.0)
    kw = dict(radius=2)
    true = jnp.array([0.0, 0.0, 0.2])
    target = soft(CAM, pts, jnp.zeros(3), true, prm, **kw)
    loss = jax.jit(jax.value_and_grad(lambda p: jnp.sum((soft(CAM, pts, jnp.zeros(3), p, prm, **kw)
                                                         - target) ** 2)))
    for delta in ([0.004, 0, 0], [0, -0.004, 0], [0, 0, 0.06]):
        delta = jnp.asarray(delta)
        val, g = loss(true + delta)
        assert float(val) > 0 and float(g @ delta) > 0  # descent direction points back
        val2, _ = loss(true + delta - 0.5 * delta)
        assert float(val2) < float(val)


def test_no_recompile_with_new_values(rng):
    pts1, m1 = _cloud(rng, n=300)
    pts2, m2 = _cloud(rng, n=300)
    cam2 = camera.observation_camera((0.05, 0.0))
    a = (CAM, jnp.asarray(pts1, jnp.float32), jnp.zeros(3), jnp.array([0.01, 0.0, 0.1]))
    b = (cam2, jnp.asarray(pts2, jnp.float32), jnp.ones(3) * 0.01, jnp.array([0.0, 0.02, -0.3]))
    f = jax.jit(lambda c, p, q0, q: render.render_hard(c, p, q0, q))
    assert_no_recompile(f, a, b)
    g = jax.jit(lambda c, p, q0, q, prm: render.render_soft(c, p, q0, q, prm))
    assert_no_recompile(g, a + (render.soft_params(),), b + (render.soft_params(0.9, 100.0, 0.5),))


def test_bad_static_options_raise():
    pts = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match="encoding"):
        render.render_hard(CAM, pts, jnp.zeros(3), jnp.zeros(3), encoding="rgb")
    with pytest.raises(ValueError, match="gray"):
        render.render_hard(CAM, pts, jnp.zeros(3), jnp.zeros(3), encoding="luminance")
    with pytest.raises(ValueError, match="kernel"):
        render.render_soft(CAM, pts, jnp.zeros(3), jnp.zeros(3), render.soft_params(), kernel="box")
