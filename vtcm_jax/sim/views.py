"""Initial views as a real robot gets them: whole-scene depth images with per-pixel labels.

Today's oracle (:func:`vtcm_jax.sim.rollout.initial_views`) keeps only the rays whose first hit
is the object's shape geom. Here every ray returns its first hit among the camera-visible geoms
(shape, table, pad: :data:`vtcm_jax.sim.scene.RAY_GROUPS`), and the hit geom's label
(:func:`vtcm_jax.sim.scene.geom_labels`) is kept per pixel for tests and ablations;
``mode="oracle"`` gives the old object-only images. The pad waits where its approach starts
(:func:`park_pusher`), ``sensors.APPROACH_S`` before contact, so it is in the views.

Casting is CPU MuJoCo (``mj_multiRay`` on the ``"mujoco"`` scene variant after
``mj_kinematics``): one C call per view, every geom type, nothing to compile.
:func:`measure` then applies the stereo model of :mod:`vtcm_jax.sim.sensors` (vmapped over the
views) and relabels flying pixels ``LABEL_FLYING`` and holes ``LABEL_NONE``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.sim import scene, sensors
from vtcm_jax.sim.objects import ObjectSpec


class Views(NamedTuple):
    """``V`` depth images (true or measured) and the hit-geom label of each pixel."""

    depth: np.ndarray  # [V, H, W] camera-frame depth Z, m (0: no return)
    labels: np.ndarray  # [V, H, W] int8, scene.LABEL_* of the pixel


def park_pusher(contact, direction, *, speed: float = 0.025,
                approach_s: float = sensors.APPROACH_S) -> np.ndarray:
    """Pad centre ``[2]`` (world, m) where the approach starts: ``approach_s`` s at ``speed``
    before its front touches ``contact`` moving along the unit ``direction``."""
    c, u = np.asarray(contact, np.float64), np.asarray(direction, np.float64)
    return c - u * (scene.PUSHER_RADIUS + speed * approach_s)


def _rays(cam: cam_mod.Camera):
    """``(origin [3], unit rays [N, 3], Z per unit distance [N])`` in float64."""
    rays = np.asarray(cam_mod.pixel_rays(cam), np.float64).reshape(-1, 3)
    return (np.asarray(cam.position, np.float64), np.ascontiguousarray(rays),
            rays @ np.asarray(cam.R_cw, np.float64)[2])


def cast_views(spec: ObjectSpec, pose0, pusher_xy, cams, *, mode: str = "scene",
               model=None) -> Views:
    """Ray-cast depth and labels of the views ``cams`` (list of V Cameras of one size) of the
    scene with the object at ``pose0 = (x, y, theta)`` resting on the table and the pad at
    ``pusher_xy``; ``mode`` ``"scene"`` (every first hit) or ``"oracle"`` (object hits only).
    ``model``: an optional ``(MjModel, MjData)`` of ``scene.build_model(spec)`` to reuse."""
    import mujoco

    m, d = model if model is not None else (lambda m: (m, mujoco.MjData(m)))(
        scene.build_model(spec))
    p = np.asarray(pose0, np.float64)
    q = np.asarray(pusher_xy, np.float64)
    return cast_scene(m, d, [p[0], p[1], 0.0, p[2], q[0], q[1], 0.0], cams,
                      scene.geom_labels(m), scene.RAY_GROUPS, mode=mode)


def cast_scene(m, d, qpos, cams, labels, groups, *, mode: str = "scene") -> Views:
    """Depth and labels of the views ``cams`` of compiled scene ``m`` (data ``d``) at ``qpos``:
    every ray's first hit among geom ``groups`` (6 flags), labelled by ``labels [ngeom + 1]``
    (:func:`vtcm_jax.sim.scene.geom_labels`; ``LABEL_NONE`` geoms count as no return);
    ``mode="oracle"`` keeps the object's hits only."""
    import mujoco

    if mode not in ("scene", "oracle"):
        raise ValueError(f"unknown view mode {mode!r}")
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    groups = np.asarray(groups, np.uint8)
    depth, labs = [], []
    for cam in cams:  # three views, one C call each
        origin, rays, zs = _rays(cam)
        n = len(rays)
        gid, dist = np.zeros(n, np.int32), np.zeros(n, np.float64)
        mujoco.mj_multiRay(m, d, origin, rays.reshape(-1), groups, 1, -1, gid, dist, None, n,
                           1e3)
        li = labels[gid + 1]
        hit = (dist > 0) & (li != scene.LABEL_NONE)
        if mode == "oracle":
            hit &= li == scene.LABEL_OBJECT
        depth.append(np.where(hit, dist * zs, 0.0).reshape(cam.height, cam.width))
        labs.append(np.where(hit, li, scene.LABEL_NONE).reshape(cam.height, cam.width))
    return Views(np.stack(depth).astype(np.float32), np.stack(labs).astype(np.int8))


@jax.jit
def _measure(depth, labels, fx, key, params):
    keys = jax.random.split(key, depth.shape[0])
    out = jax.vmap(sensors.stereo_depth, (0, 0, 0, None))(depth, fx, keys, params)
    lab = jnp.where(out.flying, scene.LABEL_FLYING, labels)
    lab = jnp.where(out.depth > 0, lab, scene.LABEL_NONE)
    return out.depth, lab.astype(jnp.int8)


def measure(views: Views, cams, *, key, params: sensors.StereoParams | None = None) -> Views:
    """The stereo camera's reading of true ``views`` (:func:`sensors.stereo_depth` per view, one
    compiled program for every view size): holes labelled ``LABEL_NONE``, flying pixels
    ``LABEL_FLYING``."""
    params = sensors.zed2i_stereo() if params is None else params
    fx = jnp.asarray([float(np.asarray(c.K)[0, 0]) for c in cams], jnp.float32)
    dep, lab = _measure(jnp.asarray(views.depth), jnp.asarray(views.labels), fx, key, params)
    return Views(np.asarray(dep), np.asarray(lab))
