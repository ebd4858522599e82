"""Simulated interactions: choose pushes, run them in MJX (batched, one compiled program), render
the views and package :class:`vtcm_jax.io.logs.Interaction` records.

Pushes (the paper's push affordance, on the true footprint): the object starts at the table
centre ``(0, 0)`` with a seeded random yaw; push k of K contacts the footprint boundary at the
stratified polar angle ``phi_k = 2 pi (k + u_k) / K`` (object frame) and is directed at the
centre, turned by ``delta_k ~ U(-max_offset, max_offset)`` ("through or near the centre").
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.io.logs import CAMERA_NAMES, CameraRecord, Interaction
from vtcm_jax.shape.segmentation import object_cloud
from vtcm_jax.sim import rollout, scene, sensors, views
from vtcm_jax.sim.objects import ObjectSpec, footprint_polygon, polygon_radius
from vtcm_jax.util.padding import pad_leading


class Push(NamedTuple):
    """One push to simulate: object index, push number, start pose, contact and direction."""
    obj: int  # index into the spec list
    k: int  # push number for this object
    pose0: np.ndarray  # [3]
    contact: np.ndarray  # [2] world
    direction: np.ndarray  # [2] world, unit


def boundary_push(spec: ObjectSpec, pose0, phi: float, offset: float = 0.0):
    """Contact on the true footprint boundary at object-frame angle ``phi`` and the direction to
    the centre turned by ``offset`` (rad); world frame. Returns ``(contact [2], direction [2])``."""
    poly = footprint_polygon(spec)
    r = float(polygon_radius(poly, np.array([phi]))[0])
    c = np.array([np.cos(pose0[2]), np.sin(pose0[2])])
    R = np.array([[c[0], -c[1]], [c[1], c[0]]])
    p_obj = r * np.array([np.cos(phi), np.sin(phi)])
    contact = np.asarray(pose0[:2]) + R @ p_obj
    a = phi + np.pi + offset
    direction = R @ np.array([np.cos(a), np.sin(a)])
    return contact, direction


REACH = 0.05
"""m, how far before and after its chosen contact a guarded approach looks for the object: the
approach starts this far back along the push line, clear of the fitted boundary's misfits. On
the built-in sets and printed15 (seeds 0-4, 7 and 8; 567 pushes) the chosen contact lay within
0.9-2.1 mm of the true surface for 90 % of the pushes (median 0.1 mm) and 5-36 mm inside it for
13 (the most: a hardcover fitted 140 degrees off in yaw); started there, the pad rode over the
object or the settle kicked it away, and the push gave no force for a while or at all."""


def touch_point(poly, pose, contact, direction, reach: float = REACH):
    """Where a guarded approach along the chosen push line first touches the object: the first
    crossing of the line ``contact + t direction`` (``t`` from ``-reach``) with the true
    footprint ``poly [P, 2]`` (object frame) at ``pose [3]``; ``contact`` itself if the line
    misses it. World, m.

    The contact is chosen on the *fitted* shape at the *estimated* pose (mm off, or cm where a
    partial view misfits the shape); a real robot moves to the push line and closes in until
    its force sensor reads contact, so the pad neither starts inside the object (which would
    kick it away, or ride over a thin one) nor hits it at speed. The pad's front then starts
    where :func:`boundary_push` puts it for a push on the true footprint.
    """
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = np.asarray(poly, np.float64) @ np.array([[c, s], [-s, c]]) + np.asarray(pose[:2])
    a, b = world, np.roll(world, -1, axis=0)
    d = np.asarray(direction, np.float64)
    o = np.asarray(contact, np.float64) - reach * d
    e = b - a  # o + t d = a + u e  ->  [d, -e] [t, u]^T = a - o
    det = -d[0] * e[:, 1] + d[1] * e[:, 0]
    r = a - o
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (-r[:, 0] * e[:, 1] + r[:, 1] * e[:, 0]) / det
        u = (d[0] * r[:, 1] - d[1] * r[:, 0]) / det
    ok = (np.abs(det) > 1e-12) & (u >= 0) & (u <= 1) & (t >= 0) & (t <= 2 * reach)
    return o + np.min(t[ok]) * d if ok.any() else np.asarray(contact, np.float64)


def guarded_pushes(specs, objs, k: int, poses, contacts, directions) -> list[Push]:
    """Push ``k`` of the objects ``specs[objs[j]]`` at their true ``poses [n, 3]`` along the lines
    ``contacts [n, 2]``, ``directions [n, 2]`` (world, chosen on the fitted shapes), each started
    where a guarded approach touches the true footprint (:func:`touch_point`)."""
    return [Push(int(g), k, np.asarray(poses[j]),
                 touch_point(footprint_polygon(specs[g]), poses[j], contacts[j], directions[j]),
                 np.asarray(directions[j])) for j, g in enumerate(objs)]


def sample_pushes(specs, pushes_per_object: int, *, seed: int,
                  max_offset: float = np.deg2rad(15.0)) -> list[Push]:
    """Seeded pushes on the true footprint of every object (see module docstring); the loop's
    pushes on a *fitted* shape are :func:`vtcm_jax.dynamics.affordance.stable_pushes`."""
    rng = np.random.default_rng(seed)
    out = []
    for i, s in enumerate(specs):
        yaw = rng.uniform(-np.pi, np.pi)
        pose0 = np.array([0.0, 0.0, yaw])
        for k in range(pushes_per_object):
            phi = 2 * np.pi * (k + rng.uniform()) / pushes_per_object
            c, d = boundary_push(s, pose0, phi, rng.uniform(-max_offset, max_offset))
            out.append(Push(i, k, pose0, c, d))
    return out


PERCEPTION = ("realistic", "oracle")


def run_pushes(specs, pushes: list[Push], *, key, duration=5.0, dt=rollout.DT, speed=0.025,
               batch: int = 32, images: bool = True, sigma_force=0.0,
               sigma_depth=0.0, n_points=2000, progress=None, status=None,
               perception: str = "oracle", force_sensor: sensors.ForceSensorParams | None = None,
               robot: str = "none", arm_in_view: bool = True, skip=frozenset(),
               with_views: bool = True):
    """Run ``pushes`` and yield ``(push, Interaction)`` one by one.

    ``robot``: ``"none"`` (the MJX finger-pad scene) or ``"ur5e-panda"``: the MJX robot push
    (:mod:`vtcm_jax.sim.robot_mjx`), images from each push's Panda camera, seeing the arm's
    links near the camera unless ``arm_in_view`` is False; its realistic initial views see the
    arms where the push starts, removed by a self-filter before segmentation
    (:func:`vtcm_jax.sim.robots.realistic_cloud`).
    ``with_views``: False skips the initial views and the cloud (a later push of a sequence, whose
    filter keeps the first push's PC_0); the log then holds empty ones.
    ``skip``: ``(obj, k)`` of pushes already logged (a resumed run): a batch of only such pushes
    is not run, and they are not yielded from a batch that runs. Batch ``b`` always holds the
    same pushes and its noise comes from ``fold_in(key, b)``, so a resumed run logs what an
    uninterrupted one would.

    ``perception``: ``"realistic"``: the initial views are the whole scene (table, object, the
    pad parked where its approach starts, :func:`vtcm_jax.sim.views.park_pusher`) ray-cast and
    read by the ZED 2i stereo model (:func:`vtcm_jax.sim.views.measure`); the log's
    ``view_depth`` holds these raw images and its cloud is their segmentation
    (:func:`vtcm_jax.shape.segmentation.object_cloud`, outliers kept). ``"oracle"`` (the
    ablation): object pixels only, Gaussian ``sigma_depth`` noise on the cloud.
    ``force_sensor``: the force sensor's parameters (e.g. :func:`vtcm_jax.sim.sensors.ft300`):
    each push starts with the zero-load approach, logged in ``approach_forces``, ends with the
    zero-load retreat, logged in ``retreat_forces``, and the
    readings (untared) get ``sigma_force`` N of extra white noise; ``None``: the servo force
    plus ``sigma_force`` white noise, no approach window.

    Pushes are grouped by ``group_key`` (one group: every object shares the MJX contact
    geometry) and run in fixed-size batches of ``batch`` (the last one padded), so the push
    program compiles once. ``key`` (a JAX PRNG key) drives the sensor noise
    (``sigma_force`` N, ``sigma_depth`` m, Gaussian) and the cloud subsampling.
    ``progress(n)`` is called after each batch with the number of finished pushes, and
    ``status(text)`` (e.g. a progress bar's postfix) at each stage of a batch, so that a long
    batch (the first compiles the push program: minutes on a CPU) is never silent.
    """

    say = status or (lambda text: None)
    if perception not in PERCEPTION:
        raise ValueError(f"unknown perception {perception!r}")

    if robot not in ("none", "ur5e-panda"):
        raise ValueError(f"unknown robot {robot!r}")
    say("building the MJX scenes")
    if robot == "none":
        groups = rollout.group_objects(specs)
    else:
        from vtcm_jax.sim import robot_mjx, robots

        groups = [(list(range(len(specs))), robot_mjx.group_for(specs))]
    n_batches = sum(-(-sum(p.obj in members for p in pushes) // batch)
                    for members in (set(idx) for idx, _ in groups))
    done = 0
    for idx, group in groups:
        local = {g: j for j, g in enumerate(idx)}
        mine = [p for p in pushes if p.obj in local]
        for b0 in range(0, len(mine), batch):
            chunk = mine[b0:b0 + batch]
            n = len(chunk)
            done += 1
            if all((p.obj, p.k) in skip for p in chunk):
                if progress is not None:
                    progress(n)
                continue
            fill = lambda xs: pad_leading(np.asarray(xs), batch)  # fixed batch shapes
            pb = rollout.PushBatch(
                obj=jnp.asarray(fill([local[p.obj] for p in chunk]), jnp.int32),
                pose0=jnp.asarray(fill([p.pose0 for p in chunk]), jnp.float32),
                contact=jnp.asarray(fill([p.contact for p in chunk]), jnp.float32),
                direction=jnp.asarray(fill([p.direction for p in chunk]), jnp.float32),
                speed=jnp.full((batch,), speed, jnp.float32))
            tag = f"batch {done}/{n_batches}"
            say(f"{tag}: MJX pushes" + (" (compiling, minutes on a CPU)" if done == 1 else ""))
            if robot == "none":
                res = rollout.push_batch(group, pb, duration=duration, dt=dt)
            else:
                res = robot_mjx.push_batch(group, pb, duration=duration, dt=dt)
            k_f, k_i, k_v = jax.random.split(jax.random.fold_in(key, done - 1), 3)
            forces = res.forces
            approach = retreat = np.zeros((batch, 0, 2), np.float32)
            if force_sensor is not None:
                approach, forces, retreat = sensors.push_readings(forces, k_f, force_sensor,
                                                                  dt=dt, extra_std=sigma_force)
            elif sigma_force > 0:
                forces = forces + sigma_force * jax.random.normal(k_f, forces.shape)
            if robot == "none":
                obs_cams = [cam_mod.observation_camera(tuple(np.asarray(p.pose0[:2])))
                            for p in chunk]
            else:  # the Panda-held camera where the inverse kinematics put it
                obs_cams = [robots.camera_from_site(res.cam_pos[j], res.cam_R[j])
                            for j in range(n)]
            view_cams = [cam_mod.initial_view_cameras(tuple(np.asarray(p.pose0[:2])))
                         for p in chunk]
            T = res.forces.shape[1]
            if images:
                say(f"{tag}: images and views")
                oc = rollout.stack_cameras(_pad_list(obs_cams, batch))
                imgs = rollout.observations(group, pb.obj, res, oc, key=k_i,
                                            sigma_depth=sigma_depth,
                                            arm=robot != "none" and arm_in_view)
                if perception == "oracle" and with_views:
                    vc = rollout.stack_cameras([rollout.stack_cameras(v)
                                                for v in _pad_list(view_cams, batch)])
                    depth = np.asarray(rollout.initial_views(group, pb.obj, res.qpos[:, 0], vc))
                imgs = np.asarray(imgs)
            res_np = jax.tree_util.tree_map(np.asarray, res)
            forces, approach, retreat = map(np.asarray, (forces, approach, retreat))
            say(f"{tag}: clouds and logs")
            for j, p in enumerate(chunk):
                if (p.obj, p.k) in skip:
                    continue
                spec = specs[p.obj]
                oc_j = obs_cams[j]
                joints = (np.zeros((0, 0), np.float32) if robot == "none" else
                          res_np.qpos[j][:, np.concatenate([group.robot.ur_q, group.robot.pa_q])])
                if images and with_views and perception == "realistic":
                    k_m, k_s = jax.random.split(jax.random.fold_in(k_v, j))
                    if robot == "none":  # the pad parked where its approach starts
                        pad = views.park_pusher(p.contact, p.direction, speed=speed)
                        true = views.cast_views(spec, p.pose0, pad, view_cams[j])
                    else:  # the arms where the push starts
                        true = robots.cast_views(robots.scene_of(spec), p.pose0, joints[0],
                                                 view_cams[j])
                    dep_j, img_j = views.measure(true, view_cams[j], key=k_m).depth, imgs[j]
                    cloud = (object_cloud(view_cams[j], dep_j, k_s, n_points=n_points)
                             if robot == "none" else  # the robot's self-filter first
                             robots.realistic_cloud(dep_j, joints[0], view_cams[j], k_s,
                                                    n_points=n_points))
                elif images and with_views:
                    cloud = rollout.views_to_cloud(depth[j], view_cams[j], n_points=n_points,
                                                   key=jax.random.fold_in(k_v, j),
                                                   sigma_depth=sigma_depth)
                    img_j, dep_j = imgs[j], depth[j]
                else:
                    img_j = (imgs[j] if images else
                             np.zeros((T, oc_j.height, oc_j.width), np.float32))
                    vh, vw = view_cams[j][0].height, view_cams[j][0].width
                    dep_j, cloud = np.zeros((3, vh, vw), np.float32), np.zeros((0, 3))
                cams = dict(zip(CAMERA_NAMES, [CameraRecord.from_camera(c)
                                                for c in (*view_cams[j], oc_j)], strict=True))
                inter = Interaction(
                    name=spec.name, mass=spec.mass, friction=spec.friction, mu_r=scene.MU_R,
                    beta=np.asarray(spec.beta, np.float32), poses=res_np.poses[j], cameras=cams,
                    view_depth=dep_j, cloud=cloud, contact=np.asarray(p.contact, np.float32),
                    direction=np.asarray(p.direction, np.float32), speed=float(speed),
                    duration=float(duration), dt=float(dt), images=img_j, forces=forces[j],
                    time=((np.arange(T) + 1) * dt).astype(np.float32),
                    pusher=res_np.pusher[j], pusher_radius=scene.PUSHER_RADIUS,
                    perception=perception if images and with_views else "oracle",
                    approach_forces=approach[j], retreat_forces=retreat[j], simulator="mjx",
                    robot=robot,
                    robot_joints=joints)
                yield p, inter
            if progress is not None:
                progress(n)


def _pad_list(xs, n):
    return list(xs) + [xs[-1]] * (n - len(xs))
