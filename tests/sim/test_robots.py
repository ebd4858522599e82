"""Robot variant of the push scene (vtcm_jax.sim.robots): UR5e + Robotiq pushing, Panda camera.

Everything runs in CPU MuJoCo with nothing to compile (a scene builds in about 0.2 s, a 1 s push
in about 0.05 s). Tests that need robosuite's robot models skip when they are absent; the
missing-models message is tested without them.
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from robotmodels import needs_models

from vtcm_jax.cli import main
from vtcm_jax.errors import InputError
from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.io.logs import read_interaction
from vtcm_jax.sim import dataset, robots
from vtcm_jax.sim.objects import parse_spec

HEAVY = {"objects": [{"name": "heavy", "shape": {"type": "box",
                                                 "half_extents": [0.04, 0.03, 0.025]},
                      "mass": 2.0}]}


def test_missing_models_message(monkeypatch, tmp_path, capsys):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a, **k: None if name == "robosuite" else real(name, *a, **k))
    with pytest.raises(InputError, match=r"pip install robosuite") as e:
        robots.asset_dir()
    assert "\n" not in str(e.value) and "robosuite" in str(e.value)
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(HEAVY))
    rc = main(["simulate", "--robot", "ur5e-panda", "--objects", str(spec),
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "pip install robosuite" in err and len(err.splitlines()) == 1


@pytest.fixture(scope="module")
def heavy():
    spec = parse_spec(HEAVY)[0]
    return spec, robots.RobotScene(spec)


def _centre_push(spec, phi=np.pi, yaw=0.2):
    pose0 = np.array([0.0, 0.0, yaw])
    c, d = dataset.boundary_push(spec, pose0, phi)  # through the centre
    return pose0, c, d


@needs_models
def test_scene_compiles_and_arms_hold_still(heavy):
    spec, rs = heavy
    m = rs.model
    assert rs.ur_act.size == 6 and rs.pa_act.size == 7
    # nothing of the robots collides but the pad, and the rays never see them
    robot = m.geom_group == robots.GROUP_ROBOT
    assert np.all(m.geom_contype[robot] == 0) and np.all(m.geom_conaffinity[robot] == 0)
    assert m.geom_contype[rs.pad_geom] == 2
    pose0, c, d = _centre_push(spec)
    r = robots.push(rs, pose0, c, d, speed=0.0, duration=0.5, object_present=False)
    assert r.tip_error.max() < 1e-4  # 0.1 mm
    assert r.camera_drift < 1e-6
    q = r.qpos[:, np.concatenate([rs.ur_q, rs.pa_q])]
    assert np.abs(q - q[0]).max() < 1e-4  # rad
    # the Panda-held camera has the MJX scene's observation camera pose
    obs = cam_mod.observation_camera()
    np.testing.assert_allclose(np.asarray(r.camera.R_cw), np.asarray(obs.R_cw), atol=1e-5)
    np.testing.assert_allclose(np.asarray(r.camera.t_cw), np.asarray(obs.t_cw), atol=1e-5)


@needs_models
def test_link_hulls_keep_inertia_and_sit_on_the_meshes(heavy):
    import mujoco

    spec, rs = heavy
    full = robots.scene_spec(spec, hull_verts=None).compile()
    m = rs.model
    for f in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        np.testing.assert_array_equal(getattr(m, f), getattr(full, f), err_msg=f)
    d, df = mujoco.MjData(m), mujoco.MjData(full)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_kinematics(full, df)

    def world(model, data, g):  # a mesh geom's vertices in the world frame, m
        i = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[i]:model.mesh_vertadr[i] + model.mesh_vertnum[i]]
        return data.geom_xpos[g] + v @ data.geom_xmat[g].reshape(3, 3).T

    meshes = [g for g in range(m.ngeom)
              if m.geom_dataid[g] >= 0 and m.geom_group[g] == robots.GROUP_ROBOT]
    assert len(meshes) > 10
    for g in meshes:
        assert m.mesh_vertnum[m.geom_dataid[g]] <= robots.HULL_VERTS
        hull, ref = world(m, d, g), world(full, df, g)
        # every hull vertex is one of the mesh's vertices, where the full model puts it
        gap = np.linalg.norm(hull[:, None] - ref[None], axis=-1).min(1)
        assert gap.max() < 1e-6, mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)


@needs_models
def test_controller_tracks_a_straight_line(heavy):
    spec, rs = heavy
    pose0, c, d = _centre_push(spec, phi=-np.pi / 2)
    r = robots.push(rs, pose0, c, d, duration=2.0, object_present=False)
    assert r.tip_error.max() < 1e-3  # within 1 mm from the start (0.2 mm measured)
    assert np.median(r.tip_error) < 1e-4
    np.testing.assert_allclose(r.pusher, r.target, atol=1e-3)


@needs_models
def test_short_push_slides_the_box_with_mu_m_g(heavy):
    spec, rs = heavy
    pose0, c, d = _centre_push(spec)
    r = robots.push(rs, pose0, c, d, duration=1.0)
    mu_m_g = spec.friction * spec.mass * 9.81
    f = r.forces[3:]  # sliding, after the start-up
    mag = np.linalg.norm(f, axis=1)
    assert np.all(np.abs(mag - mu_m_g) < 0.25 * mu_m_g)
    assert mag.mean() == pytest.approx(mu_m_g, rel=0.03)
    assert np.all(f @ d > 0.95 * mag)  # pad on object: along the push
    travel = (r.poses[-1, :2] - r.poses[0, :2]) @ d
    assert travel == pytest.approx(0.025, abs=3e-3)
    assert r.tip_error[40:].max() < 1e-3  # the arm follows the path under load
    assert abs(r.poses[-1, 2] - pose0[2]) < np.deg2rad(1.0)


@needs_models
def test_cli_writes_valid_logs(tmp_path, monkeypatch):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(HEAVY))
    out = tmp_path / "logs"
    assert main(["simulate", "--robot", "ur5e-panda", "--engine", "mujoco", "--objects",
                 str(spec), "--out", str(out), "--pushes", "1", "--duration", "1"]) == 0
    inter = read_interaction(str(out / "heavy-0.h5"))
    assert inter.steps == 10 and inter.images.shape == (10, 64, 64)
    assert (inter.images > 0).mean() > 0.05  # the object is in view
    assert inter.view_depth.shape[0] == 3 and len(inter.cloud) > 500
    assert inter.mass == pytest.approx(2.0)
    assert inter.robot == "ur5e-panda" and inter.simulator == "mujoco"
    assert inter.perception == "realistic"  # raw whole-scene views, the arms in them
    assert inter.robot_joints.shape == (11, 13)  # the joint path that masks the arm
    # re-estimation masks the arm from the joint path (pipelines.reestimate.build_inputs)
    res = tmp_path / "est.json"
    calls, real = [], robots.arm_masks
    monkeypatch.setattr(robots, "arm_masks", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert main(["estimate", str(out), "--out", str(res), "--chunk", "1",
                 "--sigma-points", "16"]) == 0
    (r,) = json.loads(res.read_text())["results"].values()
    assert np.isfinite(r["mass_mean"]) and abs(r["mass_mean"] - 2.0) < 0.5
    assert len(calls) == 4  # the self-filter of the 3 realistic views, then the push's mask
    # the FT 300-S readings are untared: the approach window's mean is the offset
    assert inter.approach_forces.shape == (3, 2)
    f = np.linalg.norm(inter.forces[3:] - inter.approach_forces.mean(0), axis=1)
    assert f.mean() == pytest.approx(0.3 * 2.0 * 9.81, rel=0.05)


@needs_models
def test_arm_hides_part_of_the_object_and_its_mask_covers_it():
    """The push images see the arm; the pixels it hides are masked from the logged joint path.

    A 6 cm box pushed 3 s by the UR5e, seen by the Panda's camera: the images cast with and
    without the robots in the rays (the push's own scene) give the pixels the arm hides.
    :func:`robots.arm_masks` (the robot model alone, in a scene without this object, at the
    logged joints) must cover them, and the filter on the occluded images with the mask must
    end within 2 mm of its run on the unoccluded images (same Monte-Carlo draws)."""
    import jax
    import jax.numpy as jnp
    import logfactory

    from vtcm_jax import filter as F
    from vtcm_jax.io import logs as L
    from vtcm_jax.sim import rollout
    from vtcm_jax.sim.objects import box

    half, steps, dt = (0.03, 0.03, 0.03), 30, 0.1
    spec = box("b", half, 0.3)
    rs = robots.RobotScene(spec)
    pose0 = np.zeros(3)
    c, d = dataset.boundary_push(spec, pose0, np.pi / 2)
    r = robots.push(rs, pose0, c, d, duration=steps * dt)
    cam = r.camera
    clear_z = robots.depth_images(rs, r.qpos[1:], cam)
    hidden_z = robots.depth_images(rs, r.qpos[1:], cam, arm=True)
    hidden = (clear_z > 0) & (hidden_z == 0)
    assert hidden.sum() > 0.2 * (clear_z > 0).sum()  # the arm hides a fifth of the object
    joints = robots.joint_path(rs, r.qpos)
    assert joints.shape == (steps + 1, L.ROBOT_JOINTS)
    mask = robots.arm_masks(joints[1:], cam)
    assert (hidden & mask).sum() >= 0.98 * hidden.sum()
    assert mask.mean() < 0.5  # a mask, not the whole image

    img = lambda z: np.asarray(rollout.depth_observation(cam, jnp.asarray(z)), np.float32)
    rng = np.random.default_rng(3)
    cams = logfactory.cameras()
    cams["observation"] = L.CameraRecord.from_camera(cam)
    base = dict(name="b", mass=spec.mass, friction=spec.friction, mu_r=rs.mu_r,
                beta=np.asarray(spec.beta, np.float32), poses=r.poses.astype(np.float32),
                cameras=cams, view_depth=np.zeros((3, 120, 160), np.float32),
                cloud=logfactory.box_cloud(rng, 512, half), contact=np.asarray(c, np.float32),
                direction=np.asarray(d, np.float32), speed=0.025, duration=steps * dt, dt=dt,
                forces=(r.forces + rng.normal(0, 0.03, r.forces.shape)).astype(np.float32),
                time=(np.arange(1, steps + 1) * dt).astype(np.float32),
                pusher=r.pusher.astype(np.float32), simulator="mujoco", robot="ur5e-panda",
                robot_joints=joints)
    clear = L.validate_interaction(L.Interaction(images=img(clear_z), **base))
    occluded = L.validate_interaction(L.Interaction(images=img(hidden_z), **base))
    inters = [clear, occluded]
    obs = F.observations_from_logs(inters, more_occluded=[None, mask])
    cloud = np.stack([clear.cloud] * 2)
    model = F.models_from_logs(inters, np.stack([clear.beta] * 2), np.zeros((2, 3), np.float32),
                               cloud, np.ones(cloud.shape[:2], bool))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *xs)
    prior = stack([F.make_prior(np.zeros(3), 0.5, 0.25**2)] * 2)
    res = F.estimate_batch(prior, jax.tree.map(jnp.asarray, obs), model, F.default_params(),
                           keys=jnp.stack([jax.random.PRNGKey(0)] * 2),
                           options=F.FilterOptions(n_sigma=32))
    m = np.asarray(res.means)
    assert np.linalg.norm(m[1, -1, :2] - m[0, -1, :2]) < 2e-3
    assert np.linalg.norm(m[0, -1, :2] - r.poses[-1, :2]) < 3e-3  # and both track the box


@needs_models
@pytest.mark.parametrize("name", ["cube_light", "cereal_box"])
def test_realistic_views_see_the_arm_and_the_self_filter_removes_it(name):
    """Whole-scene initial views of the robot scene (issue 13): table, object, pad and the arms
    where the push starts, labelled by each ray's hit geom. The self-filter (the robot model
    alone cast at the logged joints) removes the arm's pixels; segmentation then removes >= 95 %
    of the table and keeps >= 95 % of the object, with little of the robot left (a small cube,
    smaller than the gripper beside it, and a tall box)."""
    import jax
    import jax.numpy as jnp

    from vtcm_jax.shape import segmentation as seg
    from vtcm_jax.sim import objects, rollout, scene, views

    spec = {s.name: s for s in objects.paper30()}[name]
    rs = robots.RobotScene(spec)
    pose0 = np.array([0.01, -0.01, 0.4])
    c, d = dataset.boundary_push(spec, pose0, 2.0)
    r = robots.push(rs, pose0, c, d, duration=0.2)
    j0 = robots.joint_path(rs, r.qpos[:1])[0]
    cams = cam_mod.initial_view_cameras(tuple(pose0[:2]))
    true = robots.cast_views(rs, pose0, j0, cams)
    lab = true.labels
    assert (lab == scene.LABEL_ROBOT).sum() > 200  # the arm is in the views
    assert (lab == scene.LABEL_OBJECT).sum() > 500  # (the pad is mostly hidden in the gripper)
    # where no robot geom is in front, the object's pixels are the oracle caster's
    q0 = r.qpos[:1].copy()
    q0[0, rs.obj_q] = [pose0[0], pose0[1], 0.0, pose0[2]]  # at rest, as cast_views puts it
    oracle = robots.depth_images(rs, q0, cams[1])[0]
    obj1 = lab[1] == scene.LABEL_OBJECT
    np.testing.assert_allclose(true.depth[1][obj1], oracle[obj1], atol=1e-6)
    meas = views.measure(true, cams, key=jax.random.key(2))
    filt = robots.self_filter(meas.depth, j0, cams)
    robot = meas.labels == scene.LABEL_ROBOT
    assert (filt[robot] == 0).all()  # every robot pixel is removed
    obj = meas.labels == scene.LABEL_OBJECT
    assert (filt[obj] > 0).mean() > 0.85  # it loses the mask's 1-px rim where the arm borders it
    cb = rollout.stack_cameras(cams)
    pts, valid = seg.fuse(cb, jnp.asarray(filt))
    s = seg.segment(pts, valid, jax.random.key(3), cb, seg.segment_params())
    keep = np.asarray(s.object)
    flat = meas.labels.reshape(-1)
    table_removed = 1 - keep[flat == scene.LABEL_TABLE].mean()
    object_kept = keep[(flat == scene.LABEL_OBJECT) & (filt.reshape(-1) > 0)].mean()
    assert table_removed >= 0.95 and object_kept >= 0.95, (table_removed, object_kept)
    assert keep[flat == scene.LABEL_ROBOT].sum() == 0
    assert keep[flat == scene.LABEL_OBJECT].sum() > 0.8 * keep.sum()
    cloud = robots.realistic_cloud(meas.depth, j0, cams, jax.random.key(4), n_points=2000)
    assert len(cloud) > 500
