"""MJX push scenes: sliding force, MJX vs CPU MuJoCo, ray-cast images, clouds, CLI.

MJX compiles slowly on a CPU, so one module fixture runs the push program once (two boxes, two
1.5 s pushes, observation images and initial views) and the CLI test reuses those shapes. The
device caster (mjx.ray) is checked against the host caster (mj_multiRay) on every paper30
object.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vtcm_jax.cli import main
from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.io.logs import read_interaction
from vtcm_jax.sim import dataset, objects, rollout, scene
from vtcm_jax.sim.objects import cylinder, paper30, parse_spec

DURATION = 1.5
SPEC = {"objects": [
    {"name": "cube", "shape": {"type": "box", "half_extents": [0.03, 0.03, 0.03]}, "mass": 0.4},
    {"name": "slab", "shape": {"type": "box", "half_extents": [0.05, 0.03, 0.02]}, "mass": 0.25}]}


@pytest.fixture(scope="module")
def sim():
    specs = parse_spec(SPEC)
    pushes = []
    for i, (yaw, phi) in enumerate([(0.3, -np.pi / 2), (-0.5, np.pi)]):
        pose0 = np.array([0.0, 0.0, yaw])
        c, d = dataset.boundary_push(specs[i], pose0, phi)  # through the centre
        pushes.append(dataset.Push(i, 0, pose0, c, d))
    out = list(dataset.run_pushes(specs, pushes, duration=DURATION, batch=2,
                                  key=jax.random.key(1)))
    return specs, pushes, [o[1] for o in out]


def test_sliding_force_approaches_mu_m_g(sim):
    specs, pushes, inters = sim
    for s, p, it in zip(specs, pushes, inters, strict=True):
        f = it.forces[5:]  # after the 0.5 s start-up
        mag = np.linalg.norm(f, axis=1)
        assert mag.mean() == pytest.approx(0.3 * s.mass * 9.81, rel=0.03)
        # pusher on object: along the push direction
        assert np.all(f @ p.direction > 0.95 * mag)
        # a push through the centre translates without turning, at the pusher's speed
        assert abs(it.poses[-1, 2] - p.pose0[2]) < np.deg2rad(0.5)
        travel = (it.poses[-1, :2] - it.poses[0, :2]) @ p.direction
        assert travel == pytest.approx(0.025 * DURATION, abs=2e-3)
        np.testing.assert_allclose(it.time, (np.arange(it.steps) + 1) * 0.1, rtol=1e-6)


def test_mjx_matches_cpu_mujoco(sim):
    """Replay push 0 in CPU MuJoCo (float64) with the same controls and compare."""
    specs, pushes, inters = sim
    s, p, it = specs[0], pushes[0], inters[0]
    m = scene.build_model(s)
    m.jnt_axis[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "spin")] = [
        -p.direction[1], p.direction[0], 0.0]
    d = mujoco.MjData(m)
    start = p.contact - scene.PUSHER_RADIUS * p.direction
    d.qpos[:] = [*p.pose0[:2], 0.0, p.pose0[2], *start, 0.0]
    d.ctrl[:] = start
    mujoco.mj_step(m, d, 10)  # settle, as push_one does
    vel, h = p.direction * 0.025, m.opt.timestep
    n_sub = int(round(0.1 / h))
    poses, forces = [d.qpos[[0, 1, 3]].copy()], []
    for k in range(it.steps):
        acc = np.zeros(2)
        for j in range(n_sub):
            d.ctrl[:] = start + vel * (k * n_sub + j + 1) * h + vel * scene.KV / scene.KP
            mujoco.mj_step(m, d)
            acc += d.actuator_force[:2]
        poses.append(d.qpos[[0, 1, 3]].copy())
        forces.append(acc / n_sub)
    np.testing.assert_allclose(it.poses, np.array(poses), atol=2e-4)
    forces = np.array(forces)
    mumg = 0.3 * s.mass * 9.81
    # the sliding force oscillates by a few % (soft-contact stick-slip of the supports) and
    # float32 vs float64 shifts its phase: per step within 8 %, the mean within 1 %
    np.testing.assert_allclose(it.forces, forces, atol=0.08 * mumg)
    np.testing.assert_allclose(it.forces[5:].mean(0), forces[5:].mean(0), atol=0.01 * mumg)


def _box_depth_reference(cam, pose, half, height):
    """NumPy slab-method ray/box intersection: camera-frame depth of the box, 0 elsewhere
    (the pusher is ignored: the caller masks pixels near it)."""
    K, R, t = (np.asarray(x, np.float64) for x in (cam.K, cam.R_cw, cam.t_cw))
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    d_cam = np.stack([j, i, np.ones_like(i)], -1) @ np.linalg.inv(K).T
    d_w = d_cam @ R
    o_w = -R.T @ t
    c, s_ = np.cos(pose[2]), np.sin(pose[2])
    Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    o = Rz.T @ (o_w - np.array([pose[0], pose[1], height]))
    dv = d_w @ Rz  # Rz^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half) - o) / dv, (np.asarray(half) - o) / dv
    tmin = np.minimum(t1, t2).max(-1)
    tmax = np.maximum(t1, t2).min(-1)
    hit = (tmax >= tmin) & (tmin > 0)
    return np.where(hit, tmin, 0.0)  # d_cam has z = 1: the ray parameter is Z


def test_images_match_numpy_ray_box(sim):
    specs, pushes, inters = sim
    s, it = specs[1], inters[1]
    cam = it.cameras["observation"].to_camera()
    k = it.steps - 1
    Z = _box_depth_reference(cam, it.poses[k + 1], s.size, scene.bottom_height(s))
    ref = np.where(Z > 0, np.clip((float(cam.z_far) - Z) / float(cam.z_far - cam.z_near), 0, 1),
                   0.0)
    img = it.images[k]
    # the finger may hide a few pixels: compare where the reference and image both see the box
    both = (ref > 0) & (img > 0)
    assert both.sum() > 100
    assert ((ref > 0) != (img > 0)).sum() < 0.05 * both.sum()
    np.testing.assert_allclose(img[both], ref[both], atol=2e-3)
    assert img.min() == 0.0 and img.max() <= 1.0  # table segmented away as background


def test_initial_views_cloud_on_the_surface(sim):
    specs, pushes, inters = sim
    s, it = specs[0], inters[0]
    assert 500 <= len(it.cloud) <= 2000
    pose = it.poses[0]
    c, sn = np.cos(pose[2]), np.sin(pose[2])
    p = it.cloud - np.array([pose[0], pose[1], scene.bottom_height(s)])
    local = p @ np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])  # R^T p for row vectors
    # the views are cast at the settled pose: soft contact lets the box sink a fraction of a mm
    top = local[:, 2] > s.size[2] - 2e-3
    sink = float(np.median(s.size[2] - local[top, 2]))
    assert 0.0 <= sink < 5e-4
    local[:, 2] += sink
    # every point lies on the box surface: max |local / half| = 1
    u = np.max(np.abs(local) / np.asarray(s.size), axis=1)
    np.testing.assert_allclose(u, 1.0, atol=2e-3)
    # the three views see more than one face (a multi-view cloud)
    assert (np.abs(local[:, 2] - s.size[2]) < 1e-3).mean() < 0.9


def test_second_batch_does_not_recompile(sim):
    specs, pushes, _ = sim
    (idx, group), = rollout.group_objects(specs)
    n0 = rollout._push_batch._cache_size()
    pb = rollout.PushBatch(jnp.array([1, 0]), jnp.array([[0.01, 0.0, 0.2], [0.0, 0.0, 0.0]]),
                           jnp.array([[0.01, -0.03], [-0.03, 0.0]]),
                           jnp.array([[0.0, 1.0], [1.0, 0.0]]), jnp.full(2, 0.02))
    jax.block_until_ready(rollout.push_batch(group, pb, duration=DURATION))
    assert rollout._push_batch._cache_size() == n0


def test_cli_simulate(sim, tmp_path, capsys):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(SPEC))
    out = tmp_path / "out"
    rc = main(["simulate", "--objects", str(spec), "--out", str(out), "--pushes", "1",
               "--duration", str(DURATION), "--seed", "3"])
    assert rc == 0
    assert sorted(os.listdir(out)) == ["cube-0.h5", "slab-0.h5"]
    it = read_interaction(str(out / "cube-0.h5"))
    assert it.name == "cube" and it.images.shape == (15, 64, 64)
    assert np.linalg.norm(it.forces[5:], axis=1).mean() > 0.5 * 0.3 * 0.4 * 9.81
    # bad input: one line, exit 2
    assert main(["simulate", "--objects", str(tmp_path / "none.json"), "--out", str(out)]) == 2
    assert "vtcm: error: --objects: no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"objects": [{"name": "a", "shape": {"type": "box",
                                            "half_extents": [0.1, 0.1, 0.1]}, "mass": -1}]}))
    assert main(["simulate", "--objects", str(bad), "--out", str(out)]) == 2
    assert "objects[0].mass: must be > 0" in capsys.readouterr().err


def test_cloud_noise_uses_the_key(sim):
    specs, pushes, inters = sim
    it = inters[0]
    cams = [it.cameras[n].to_camera() for n in ("view0", "view1", "view2")]
    k = jax.random.key(7)
    a = rollout.views_to_cloud(it.view_depth, cams, key=k, sigma_depth=1e-3)
    b = rollout.views_to_cloud(it.view_depth, cams, key=k, sigma_depth=1e-3)
    c = rollout.views_to_cloud(it.view_depth, cams, key=jax.random.key(8), sigma_depth=1e-3)
    clean = rollout.views_to_cloud(it.view_depth, cams, key=k)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # same pixels and subsample (the subsampling key is split the same way): the points move
    # along their rays by about sigma * |ray| / Z, a few tenths of a mm to a mm
    d = np.linalg.norm(a - clean, axis=1)
    assert len(a) == len(clean) and 0.5e-3 < d.mean() < 2e-3
    with pytest.raises(ValueError, match="needs a PRNG key"):
        rollout.views_to_cloud(it.view_depth, cams, sigma_depth=1e-3)


def _qpos(pose, pusher_xy=(0.6, 0.6)):
    """Joint vector of the scene: object (x, y, z - h = 0, yaw), pad (x, y, spin)."""
    return np.array([pose[0], pose[1], 0.0, pose[2], *pusher_xy, 0.0])


def test_cylinder_views_and_observations_are_not_blank():
    """On the CPU (method "auto": the host caster, the true cylinder) a cloud on the cylinder's
    surface and non-blank observation images (pad out of view: background elsewhere)."""
    from vtcm_jax.pipelines.demo import _initial_clouds

    spec = cylinder("can", 0.033, 0.061, 0.37)
    pose = np.array([0.01, -0.02, 0.4])
    (cloud,) = _initial_clouds([spec], [pose], jax.random.key(0), 1500)
    assert len(cloud) == 1500
    p = cloud - np.array([pose[0], pose[1], scene.bottom_height(spec)])
    r, z = np.linalg.norm(p[:, :2], axis=1), p[:, 2]
    # each point on the side (r = R, |z| <= h) or on the top (z = h, r <= R), within 1 mm
    side = (np.abs(r - 0.033) < 1e-3) & (np.abs(z) <= 0.061 + 1e-3)
    top = (np.abs(z - 0.061) < 1e-3) & (r <= 0.033 + 1e-3)
    assert np.all(side | top)
    assert side.mean() > 0.2 and top.mean() > 0.2  # three views from above see both
    # observation images of a short "push" (hand-made joint states: the object moves 1 cm)
    (idx, group), = rollout.group_objects([spec])
    q = np.stack([_qpos(pose + [0.005 * k, 0.0, 0.0]) for k in range(3)])
    res = rollout.PushResult(None, None, None, jnp.asarray(q[None], jnp.float32))
    cam = cam_mod.observation_camera((0.01, -0.02))
    imgs = np.asarray(rollout.observations(group, jnp.array([0]), res,
                                           rollout.stack_cameras([cam])))
    assert imgs.shape == (1, 2, 64, 64)
    for img in imgs[0]:
        assert (img > 0).sum() > 200 and img.max() <= 1.0
    assert not np.array_equal(imgs[0, 0], imgs[0, 1])  # the object moved between the frames


def test_cpu_rays_match_mjx_ray_on_a_box(sim):
    """The C caster (true-shape scene) and mjx.ray (the MJX model) see the same box."""
    specs, pushes, _ = sim
    (idx, group), = rollout.group_objects(specs)
    poses = np.array([[0.01, 0.0, 0.3], [-0.02, 0.01, -0.7]])
    # frames 0 (dropped by observations) and 1; the pad in view, clear of the object
    q = np.stack([[_qpos(p, (0.0, -0.2))] * 2 for p in poses])
    res = rollout.PushResult(None, None, None, jnp.asarray(q, jnp.float32))
    cams = rollout.stack_cameras([cam_mod.observation_camera(), cam_mod.observation_camera()])
    obj = jnp.array([1, 0])
    a = np.asarray(rollout.observations(group, obj, res, cams, method="cpu"))
    b = np.asarray(rollout.observations(group, obj, res, cams, method="mjx"))
    assert (a > 0).sum() > 500
    # the same pixels (a pixel whose centre ray grazes an edge may differ) and the same depth
    assert ((a > 0) != (b > 0)).sum() <= 0.01 * (a > 0).sum()
    both = (a > 0) & (b > 0)
    np.testing.assert_allclose(a[both], b[both], atol=1e-4)  # float32 vs float64 rays
    # the initial views: the same in both casters; new poses reuse both compiled programs
    vc = rollout.stack_cameras([rollout.stack_cameras(cam_mod.initial_view_cameras())] * 2)
    va = np.asarray(rollout.initial_views(group, obj, res.qpos[:, 0], vc, method="cpu"))
    vb = np.asarray(rollout.initial_views(group, obj, res.qpos[:, 0], vc, method="mjx"))
    assert ((va > 0) != (vb > 0)).sum() <= 0.01 * (va > 0).sum() and (va > 0).sum() > 500
    both = (va > 0) & (vb > 0)
    np.testing.assert_allclose(va[both], vb[both], atol=1e-4)
    n_obs, n_views = rollout._observations._cache_size(), rollout._views._cache_size()
    n_enc = rollout._encode_batch._cache_size()
    q2 = np.stack([[_qpos(p, (0.0, -0.2))] * 2 for p in poses[::-1] * [1.5, -1.0, 0.5]])
    res2 = rollout.PushResult(None, None, None, jnp.asarray(q2, jnp.float32))
    for method in ("cpu", "mjx"):
        jax.block_until_ready(rollout.observations(group, obj[::-1], res2, cams, method=method))
        jax.block_until_ready(rollout.initial_views(group, obj, res2.qpos[:, 0], vc,
                                                    method=method))
    assert (rollout._observations._cache_size(), rollout._views._cache_size(),
            rollout._encode_batch._cache_size()) == (n_obs, n_views, n_enc)
    # a mesh over the ray-mesh budget: no mjx.ray, a clear error naming it; "auto" uses the host
    ball = objects._mesh("ball", _sphere_points(400), 0.2)
    big = rollout.group_objects([ball])[0][1]
    assert not big.mjx_rays[0]
    with pytest.raises(ValueError, match="cannot cast ball.*budget"):
        one = rollout.PushResult(None, None, None, res.qpos[:1])
        rollout.observations(big, jnp.array([0]), one,
                             rollout.stack_cameras([cam_mod.observation_camera()]), method="mjx")


def _sphere_points(n, r=0.04):
    """``n`` points on a sphere (a Fibonacci lattice): a convex hull of ``2 n - 4`` triangles."""
    k = np.arange(n) + 0.5
    z, a = 1 - 2 * k / n, np.pi * (1 + 5**0.5) * k
    return r * np.c_[np.sqrt(1 - z * z) * np.cos(a), np.sqrt(1 - z * z) * np.sin(a), z]


def test_mjx_ray_matches_the_host_caster_on_every_paper30_object():
    """Device images (mjx.ray: primitives and the padded ray meshes, one program) against the
    host caster (mj_multiRay on the true primitive or mesh) for every paper30 object at a
    random pose, the pad beside it: depth code within 1e-3 on pixels at least 2 pixels inside
    the host silhouette, silhouette IoU >= 0.98."""
    from scipy.ndimage import binary_erosion

    specs = paper30()
    (idx, group), = rollout.group_objects(specs)
    assert group.mjx_rays.all()
    rng = np.random.default_rng(7)
    n = len(specs)
    poses = np.c_[rng.uniform(-0.03, 0.03, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    pads = poses[:, :2] + [0.0, -0.09]  # in view, in front of the object
    q = np.stack([[_qpos(p, pad)] * 2 for p, pad in zip(poses, pads, strict=True)])
    res = rollout.PushResult(None, None, None, jnp.asarray(q, jnp.float32))
    cams = rollout.stack_cameras([cam_mod.observation_camera()] * n)
    obj = jnp.arange(n)
    host = np.asarray(rollout.observations(group, obj, res, cams, method="cpu"))[:, 0]
    dev = np.asarray(rollout.observations(group, obj, res, cams, method="mjx"))[:, 0]
    for s, a, b in zip(specs, host, dev, strict=True):
        A, B = a > 0, b > 0
        assert A.sum() > 300, s.name
        assert (A & B).sum() / (A | B).sum() >= 0.98, s.name
        inner = binary_erosion(A, iterations=2)
        assert np.abs(a - b)[inner].max() <= 1e-3, s.name


def test_paper30_shares_one_program():
    """Every paper30 object maps onto the one shared MJX contact geometry (one group), and
    its walls trace the true footprint: every wall's outer face lies on the polygon."""
    specs = paper30()
    assert len({s.group_key for s in specs}) == 1
    for s in specs:
        if scene.contact_kind(s) != "walls":
            continue
        seg = scene.wall_segments(s)
        assert seg.shape == (scene.N_WALLS, 2, 2)
        np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1], atol=1e-12)  # a closed chain
        np.testing.assert_allclose(seg[0, 0], seg[-1, 1], atol=1e-12)
        from vtcm_jax.sim.objects import footprint_polygon, polygon_radius

        mid = seg.mean(1)
        r = polygon_radius(footprint_polygon(s), np.arctan2(mid[:, 1], mid[:, 0]))
        # within 0.3 mm of the true section (superquadric sections lose < 24-gon corners)
        assert np.all(np.abs(np.linalg.norm(mid, axis=1) - r) < 3e-4), s.name
