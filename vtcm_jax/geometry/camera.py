"""Pinhole cameras (Hartley & Zisserman 2004, ch. 6) shared by the renderer, the shape pipeline and
the simulated scenes.

Conventions (OpenCV):
  * camera frame C: z forward (optical axis), x right, y down; ``X_c = R_cw @ X_w + t_cw``;
  * pixel (row i, column j) covers ``u in [j, j+1), v in [i, i+1)``; its centre is
    ``(u, v) = (j + 0.5, i + 0.5)``; images are indexed ``image[i, j]``;
  * ``u = fx X/Z + s Y/Z + cx``, ``v = fy Y/Z + cy``.

A :class:`Camera` is a pytree: ``K``, ``R_cw``, ``t_cw``, ``z_near`` and ``z_far`` are array
leaves (vmappable, differentiable); ``height`` and ``width`` are static, so every image size is
its own compiled program and a new pose or intrinsics never recompiles.

``z_near``/``z_far`` (m) bound the depth range of the image encoding used by
:mod:`vtcm_jax.render` and the simulator: object pixel value ``(z_far - Z) / (z_far - z_near)``
clipped to [0, 1], background 0 (METHOD.md A15, depth option).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.errors import InputError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera (OpenCV conventions; a pytree: arrays are leaves, sizes static)."""
    K: jax.Array  # [3, 3] intrinsics, pixels
    R_cw: jax.Array  # [3, 3] world-to-camera rotation
    t_cw: jax.Array  # [3] world-to-camera translation, m
    z_near: jax.Array  # [] nearest encoded depth, m
    z_far: jax.Array  # [] farthest encoded depth, m
    height: int = dataclasses.field(default=64, metadata=dict(static=True))
    width: int = dataclasses.field(default=64, metadata=dict(static=True))

    @property
    def position(self) -> jax.Array:
        """Camera centre in the world frame, m: ``-R_cw^T t_cw``."""
        return -self.R_cw.T @ self.t_cw


def intrinsics(fx, fy, cx, cy, skew=0.0) -> np.ndarray:
    """Intrinsic matrix ``K [3, 3]`` (pixels)."""
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float32)


def crop_intrinsics(K, u0, v0, w, h, size: int = 64) -> np.ndarray:
    """Intrinsics after cropping the window ``(u0, v0, w, h)`` and resizing it to ``size x size``.

    ``fx' = size fx / w``, ``cx' = size (cx - u0) / w`` and likewise for y (METHOD.md Sec. 5).
    """
    K = np.asarray(K, dtype=np.float64)
    sx, sy = size / w, size / h
    return np.array(
        [
            [K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] - u0) * sx],
            [0.0, K[1, 1] * sy, (K[1, 2] - v0) * sy],
            [0.0, 0.0, 1.0],
        ],
        dtype=np.float32,
    )


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R_cw [3, 3], t_cw [3])`` for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`: any perpendicular x will do
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # y down in the image
    R = np.stack([x, y, z])
    return R.astype(np.float32), (-R @ eye).astype(np.float32)


def make_camera(K, R_cw, t_cw, *, height: int, width: int, z_near=0.1, z_far=2.0) -> Camera:
    """Build a :class:`Camera` from NumPy or JAX values."""
    f = lambda a: jnp.asarray(a, dtype=jnp.float32)
    return Camera(f(K), f(R_cw), f(t_cw), f(z_near), f(z_far), int(height), int(width))


def stack_cameras(cams) -> Camera:
    """Cameras of one image size (Camera, or anything with its fields, e.g. a log's
    CameraRecord) as one batched Camera of NumPy float32 arrays (``K [B, 3, 3]``, ...; a
    batched input gains a leading axis), packed on the host without a device call per camera."""
    sizes = {(int(c.height), int(c.width)) for c in cams}
    if len(sizes) != 1:
        raise InputError(f"cameras: expected one image size, got {sorted(sizes)}")
    f = lambda name: np.stack([np.asarray(getattr(c, name), np.float32) for c in cams])
    (h, w), = sizes
    return Camera(f("K"), f("R_cw"), f("t_cw"), f("z_near"), f("z_far"), height=h, width=w)


def project(cam: Camera, p_world):
    """Project one world point ``[3]``: returns ``(uv [2] in pixels, Z [] depth in m)``."""
    pc = cam.R_cw @ p_world + cam.t_cw
    Z = pc[2]
    Zs = jnp.where(jnp.abs(Z) > 1e-9, Z, 1e-9)
    uvw = cam.K @ (pc / Zs)
    return uvw[:2], Z


def pixel_rays(cam: Camera):
    """Unit ray directions through every pixel centre, world frame, ``[height, width, 3]``."""
    j, i = jnp.meshgrid(jnp.arange(cam.width) + 0.5, jnp.arange(cam.height) + 0.5)
    pix = jnp.stack([j, i, jnp.ones_like(i)], -1)
    d_cam = pix @ jnp.linalg.inv(cam.K).T  # z = 1 in the camera frame
    d_world = d_cam @ cam.R_cw  # R_cw^T d for each row vector
    return d_world / jnp.linalg.norm(d_world, axis=-1, keepdims=True)


def backproject_depth(cam: Camera, depth):
    """World points of a depth image ``[height, width]`` (Z along the optical axis, m).

    Returns ``(points [height*width, 3], valid [height*width])``; pixels with non-finite or
    non-positive depth are invalid (their points are 0).
    """
    j, i = jnp.meshgrid(jnp.arange(cam.width) + 0.5, jnp.arange(cam.height) + 0.5)
    valid = jnp.isfinite(depth) & (depth > 0)
    Z = jnp.where(valid, depth, 0.0)
    pix = jnp.stack([j, i, jnp.ones_like(i)], -1) * Z[..., None]
    pc = pix @ jnp.linalg.inv(cam.K).T
    pw = (pc - cam.t_cw) @ cam.R_cw  # R_cw^T (pc - t)
    return jnp.where(valid[..., None], pw, 0.0).reshape(-1, 3), valid.reshape(-1)


def capsule_silhouette(cam: Camera, a, b, radius):
    """Pixels ``[height, width]`` (bool) whose centre ray passes within ``radius`` (m) of the
    segment ``a [3]`` - ``b [3]`` (world, m): the image of a capsule, e.g. a finger above its
    pad; ``a == b`` gives a sphere. Pure; vmap it over frames.

    The ray-segment distance is the closest pair of two segments (Ericson, *Real-Time Collision
    Detection*, 2005, Sec. 5.1.9), the ray taken as a segment of 100 m from the camera.
    """
    o = cam.position
    d1 = 100.0 * pixel_rays(cam).reshape(-1, 3)  # [P, 3] the rays as segments o -> o + d1
    d2 = jnp.asarray(b, jnp.float32) - jnp.asarray(a, jnp.float32)
    r = o - jnp.asarray(a, jnp.float32)
    aa, e = jnp.sum(d1 * d1, -1), jnp.dot(d2, d2)
    bb, c, f = d1 @ d2, d1 @ r, jnp.dot(d2, r)
    point = e < 1e-12  # a sphere: the segment is one point
    e_safe = jnp.where(point, 1.0, e)
    denom = aa * e_safe - bb * bb
    s = jnp.where(point | (denom < 1e-12), jnp.clip(-c / aa, 0.0, 1.0),
                  jnp.clip((bb * f - c * e_safe) / jnp.where(denom < 1e-12, 1.0, denom), 0, 1))
    t = jnp.where(point, 0.0, (bb * s + f) / e_safe)
    s = jnp.where(t < 0.0, jnp.clip(-c / aa, 0.0, 1.0),
                  jnp.where(t > 1.0, jnp.clip((bb - c) / aa, 0.0, 1.0), s))
    t = jnp.clip(t, 0.0, 1.0)
    gap = (o + s[:, None] * d1) - (jnp.asarray(a, jnp.float32) + t[:, None] * d2)
    return (jnp.sum(gap * gap, -1) <= radius**2).reshape(cam.height, cam.width)


# ----------------------------------------------------------------------------- the default rig
# A Zed2i at HD720 has fx = fy of about 530 px (cx, cy) = (640, 360). The observation image is a
# 192 x 192 crop around the object's start, resized to 64 x 64 (fx' = 64 * 530 / 192, about 177),
# seen from 0.62 m; it covers about 0.22 m x 0.22 m at the table, enough for a 5 s push at 25 mm/s.
ZED2I_K = intrinsics(530.0, 530.0, 640.0, 360.0)
OBS_EYE = (0.0, -0.32, 0.53)
OBS_TARGET = (0.0, 0.0, 0.02)


def observation_camera(target=(0.0, 0.0), *, size: int = 64) -> Camera:
    """The default 64 x 64 observation camera looking at the planar ``target`` (object start), m.

    Depth range for the encoding: 0.35 to 0.85 m.
    """
    t = np.array([target[0], target[1], 0.0])
    R, tc = look_at(np.array(OBS_EYE) + t, np.array(OBS_TARGET) + t)
    K = crop_intrinsics(ZED2I_K, 640 - 96, 360 - 96, 192, 192, size)
    return make_camera(K, R, tc, height=size, width=size, z_near=0.35, z_far=0.85)


def initial_view_cameras(
    target=(0.0, 0.0),
    *,
    height: int = 120,
    width: int = 160,
    distance: float = 0.45,
    elevation_deg: float = 50.0,
) -> list[Camera]:
    """Three fixed views from above, 120 degrees apart, for the initial point cloud (paper II-B)."""
    cams = []
    el = np.deg2rad(elevation_deg)
    K = intrinsics(0.9 * width, 0.9 * width, width / 2, height / 2)  # about 58 deg horizontal FOV
    for az in np.deg2rad([-90.0, 30.0, 150.0]):
        eye = np.array(
            [
                target[0] + distance * np.cos(el) * np.cos(az),
                target[1] + distance * np.cos(el) * np.sin(az),
                distance * np.sin(el),
            ]
        )
        R, tc = look_at(eye, (target[0], target[1], 0.03))
        cams.append(make_camera(K, R, tc, height=height, width=width, z_near=0.05, z_far=2.0))
    return cams
