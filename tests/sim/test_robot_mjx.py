"""The UR5e + Panda push as one batched MJX program (vtcm_jax.sim.robot_mjx), against the CPU
MuJoCo robot (vtcm_jax.sim.robots.push) and the host caster; ``vtcm simulate --robot`` on it,
resumed.

One module fixture compiles the 1 s push program once (about 90 s on a CPU) for a box and a
cylinder, one push each; the CLI test reuses it (same objects, batch and duration).
"""

from __future__ import annotations

import json

import h5py
import jax
import numpy as np
import pytest
from robotmodels import needs_models

from vtcm_jax.cli import main
from vtcm_jax.io.logs import read_interaction
from vtcm_jax.sim import dataset, robot_mjx, robots, rollout
from vtcm_jax.sim.objects import parse_spec

SPEC = {"objects": [
    {"name": "block", "shape": {"type": "box", "half_extents": [0.035, 0.03, 0.025]},
     "mass": 0.8},
    {"name": "can", "shape": {"type": "cylinder", "radius": 0.033, "half_height": 0.06},
     "mass": 0.4}]}
DURATION = 1.0


pytestmark = needs_models


@pytest.fixture(scope="module")
def run():
    specs = parse_spec(SPEC)
    pushes = dataset.sample_pushes(specs, 1, seed=3)
    group = robot_mjx.group_for(specs)
    pb = rollout.PushBatch(np.array([p.obj for p in pushes]),
                           np.stack([p.pose0 for p in pushes]),
                           np.stack([p.contact for p in pushes]),
                           np.stack([p.direction for p in pushes]), np.full(2, 0.025))
    res = jax.tree_util.tree_map(np.asarray, robot_mjx.push_batch(group, pb, duration=DURATION))
    return specs, pushes, group, res


def test_controller_tracks_the_path_and_the_camera_holds(run):
    specs, pushes, group, res = run
    assert res.ik_error.max() < robot_mjx.IK_TOL
    # the pad centre within 1 mm of its path from 0.2 s on (40 physics steps of 5 ms)
    assert res.tip_error[:, 40:].max() < 1e-3
    assert res.camera_drift.max() < 1e-5
    # the Panda holds the observation camera of the CPU path's inverse kinematics
    for p, pos, R in zip(pushes, res.cam_pos, res.cam_R, strict=True):
        rs = robots.RobotScene(specs[p.obj])
        _, cam = robots.camera_pose(rs, p.pose0[:2])
        mine = robots.camera_from_site(pos, R)
        np.testing.assert_allclose(np.asarray(mine.R_cw), np.asarray(cam.R_cw), atol=1e-4)
        np.testing.assert_allclose(np.asarray(mine.t_cw), np.asarray(cam.t_cw), atol=1e-4)


def test_pushes_agree_with_cpu_mujoco(run):
    """MJX robot against the CPU MuJoCo robot (float64, true shape, support spheres): final
    position within 2 mm, mean sliding force within 5 %."""
    specs, pushes, group, res = run
    for j, p in enumerate(pushes):
        rs = robots.RobotScene(specs[p.obj])
        r = robots.push(rs, p.pose0, p.contact, p.direction, duration=DURATION)
        assert np.linalg.norm(res.poses[j, -1, :2] - r.poses[-1, :2]) < 2e-3
        f_cpu = np.linalg.norm(r.forces[3:], axis=1).mean()
        f_mjx = np.linalg.norm(res.forces[j, 3:], axis=1).mean()
        assert f_mjx == pytest.approx(f_cpu, rel=0.05)
        np.testing.assert_allclose(res.pusher[j], r.pusher, atol=1e-3)


def test_device_images_see_the_arm_as_the_host_does(run):
    """The push images by mjx.ray (object ray mesh, the arm's links near the camera) against
    the host caster (true shape, the whole robot): IoU >= 0.98, depth code within 1e-3 inside."""
    from scipy.ndimage import binary_erosion

    specs, pushes, group, res = run
    cams = robot_mjx.cameras(res)
    frame = rollout.PushResult(None, None, None, res.qpos[:, -2:])  # the last frame
    obj = np.array([p.obj for p in pushes])
    host = np.asarray(rollout.observations(group, obj, frame, cams, method="cpu", arm=True))
    dev = np.asarray(rollout.observations(group, obj, frame, cams, method="mjx", arm=True))
    bare = np.asarray(rollout.observations(group, obj, frame, cams, method="cpu"))
    assert ((bare > 0) & ~(host > 0)).sum() > 50  # the arm hides part of the object
    for a, b in zip(host[:, 0], dev[:, 0], strict=True):
        A, B = a > 0, b > 0
        assert A.sum() > 100
        assert (A & B).sum() / (A | B).sum() >= 0.98
        inner = binary_erosion(A, iterations=2)
        assert np.abs(a - b)[inner].max() <= 1e-3


def test_cli_simulates_with_mjx_and_resumes(run, tmp_path, capsys):
    specs, pushes, group, res = run
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(SPEC))
    out = tmp_path / "logs"
    args = ["simulate", "--robot", "ur5e-panda", "--objects", str(spec), "--out", str(out),
            "--pushes", "1", "--duration", str(DURATION), "--seed", "3", "--batch", "2"]
    n_programs = robot_mjx._push_batch._cache_size()
    assert main(args) == 0
    assert robot_mjx._push_batch._cache_size() == n_programs  # the fixture's program reused
    first = {f: read_interaction(str(out / f)) for f in ("block-0.h5", "can-0.h5")}
    it = first["block-0.h5"]
    assert it.simulator == "mjx" and it.robot == "ur5e-panda" and it.robot_joints.shape == (11, 13)
    assert (it.images > 0).mean() > 0.02 and len(it.cloud) > 500
    np.testing.assert_allclose(it.poses, res.poses[0], atol=1e-6)  # the fixture's push
    assert json.loads(it.settings)["engine"] == "mjx"
    # resumed: complete logs are kept, a missing one is made again, identical
    (out / "can-0.h5").unlink()
    capsys.readouterr()
    assert main(args) == 0
    assert "wrote 1 interactions" in capsys.readouterr().out
    again = read_interaction(str(out / "can-0.h5"))
    np.testing.assert_array_equal(again.forces, first["can-0.h5"].forces)
    np.testing.assert_array_equal(again.images, first["can-0.h5"].images)
    # a log made with other settings stops the run before any work, and stays as it was
    with h5py.File(out / "block-0.h5", "r+") as f:
        f.attrs["settings"] = json.dumps({"seed": 9})
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "block-0.h5 was made with other settings (seed 9 -> 3, " in err, err
    assert len(err.splitlines()) == 1
    assert json.loads(read_interaction(str(out / "block-0.h5")).settings) == {"seed": 9}
