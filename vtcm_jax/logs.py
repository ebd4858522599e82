"""Logged interactions: one HDF5 file per push (h5py), schema version 1.

Layout (all float32 unless noted; units m, kg, N, s, rad; world frame: table z = 0, z up)::

    /                     attrs: schema_version (int) = 1, created_by (str)
    /object               attrs: name (str), mass (kg), friction (table), mu_r (finger)
        beta      [5]     ground-truth superquadric (eps1, eps2, ax, ay, az)
        poses     [T+1,3] ground-truth pose trajectory (x, y, theta); poses[0] = start
    /cameras/<name>       one group per camera: view0, view1, view2, observation
                          attrs: height, width (int)
        K [3,3], R_cw [3,3], t_cw [3], z_near [], z_far []   (vtcm_jax.camera conventions)
    /initial_views
        depth     [3,H,W] camera-frame depth of the object (m), 0 off the object
        cloud     [N,3]   fused world point cloud of the object (N may be 0)
    /push                 attrs: speed (m/s), duration (s), dt (s), pusher_radius (m; the finger
                          pad's radius, its front is the contact; optional, files without it
                          read as 0.005, the simulated pad)
        contact   [2]     contact point (world)
        direction [2]     unit push direction (world)
    /steps
        images    [T,64,64] observation image k+1 (encoded depth in [0,1], background 0, A15)
        forces    [T,2]   force of the pusher on the object during step k (world)
        time      [T]     time stamps t_{k+1} = (k + 1) dt (s)
        pusher    [T+1,3] pusher position (world)

:func:`write_interaction` writes atomically (a temporary file in the target directory, then
``os.replace``), so an interrupted write leaves no file. :func:`read_interaction` validates
everything and raises :class:`vtcm_jax.errors.InputError` naming the file and what is wrong.
"""

from __future__ import annotations

import os
import tempfile
from typing import NamedTuple

import numpy as np

from vtcm_jax.errors import InputError

SCHEMA_VERSION = 1
CAMERA_NAMES = ("view0", "view1", "view2", "observation")
DEFAULT_PUSHER_RADIUS = 0.005  # m, the simulated finger pad (vtcm_jax.sim.scene.PUSHER_RADIUS)


class CameraRecord(NamedTuple):
    K: np.ndarray  # [3, 3]
    R_cw: np.ndarray  # [3, 3]
    t_cw: np.ndarray  # [3]
    z_near: float
    z_far: float
    height: int
    width: int

    @classmethod
    def from_camera(cls, cam) -> CameraRecord:
        f = lambda a: np.asarray(a, dtype=np.float32)
        return cls(f(cam.K), f(cam.R_cw), f(cam.t_cw), float(cam.z_near), float(cam.z_far),
                   int(cam.height), int(cam.width))

    def to_camera(self):
        from vtcm_jax.camera import make_camera

        return make_camera(self.K, self.R_cw, self.t_cw, height=self.height, width=self.width,
                           z_near=self.z_near, z_far=self.z_far)


class Interaction(NamedTuple):
    """One logged push (fields documented in the module docstring)."""

    name: str
    mass: float
    friction: float
    mu_r: float
    beta: np.ndarray  # [5]
    poses: np.ndarray  # [T+1, 3]
    cameras: dict  # name -> CameraRecord (CAMERA_NAMES)
    view_depth: np.ndarray  # [3, H, W]
    cloud: np.ndarray  # [N, 3]
    contact: np.ndarray  # [2]
    direction: np.ndarray  # [2]
    speed: float
    duration: float
    dt: float
    images: np.ndarray  # [T, 64, 64]
    forces: np.ndarray  # [T, 2]
    time: np.ndarray  # [T]
    pusher: np.ndarray  # [T+1, 3]
    pusher_radius: float = DEFAULT_PUSHER_RADIUS  # m

    @property
    def steps(self) -> int:
        return int(self.forces.shape[0])


def write_interaction(path: str, inter: Interaction) -> str:
    """Write ``inter`` to ``path`` atomically. Returns ``path``."""
    import h5py

    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".h5", dir=d)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; give it the usual mode
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            f.attrs["created_by"] = "vtcm_jax"
            o = f.create_group("object")
            o.attrs.update(name=inter.name, mass=float(inter.mass),
                           friction=float(inter.friction), mu_r=float(inter.mu_r))
            o["beta"] = f32(inter.beta)
            o["poses"] = f32(inter.poses)
            c = f.create_group("cameras")
            for n in CAMERA_NAMES:
                cam = inter.cameras[n]
                g = c.create_group(n)
                g.attrs.update(height=int(cam.height), width=int(cam.width))
                g["K"], g["R_cw"], g["t_cw"] = f32(cam.K), f32(cam.R_cw), f32(cam.t_cw)
                g["z_near"], g["z_far"] = np.float32(cam.z_near), np.float32(cam.z_far)
            v = f.create_group("initial_views")
            v.create_dataset("depth", data=f32(inter.view_depth), compression="gzip")
            v["cloud"] = f32(inter.cloud).reshape(-1, 3)
            p = f.create_group("push")
            p.attrs.update(speed=float(inter.speed), duration=float(inter.duration),
                           dt=float(inter.dt), pusher_radius=float(inter.pusher_radius))
            p["contact"], p["direction"] = f32(inter.contact), f32(inter.direction)
            s = f.create_group("steps")
            s.create_dataset("images", data=f32(inter.images), compression="gzip")
            s["forces"], s["time"], s["pusher"] = (f32(inter.forces), f32(inter.time),
                                                   f32(inter.pusher))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def _get(f, key, path, shape, *, allow_nonfinite=False):
    if key not in f:
        raise InputError(f"{path}: missing {key}")
    a = np.asarray(f[key][()])
    if len(shape) != a.ndim or any(
            s is not None and s != d for s, d in zip(shape, a.shape, strict=True)):
        want = "x".join("N" if s is None else str(s) for s in shape) or "scalar"
        raise InputError(f"{path}: {key} has shape {a.shape}, expected {want}")
    if not allow_nonfinite and not np.all(np.isfinite(a)):
        raise InputError(f"{path}: {key} contains NaN or infinite values")
    return a


def _attr(g, key, path, kind=float):
    if key not in g.attrs:
        raise InputError(f"{path}: missing attribute {g.name}.{key}")
    v = g.attrs[key]
    if kind is str:
        return v.decode() if isinstance(v, bytes) else str(v)
    v = kind(v)
    if not np.isfinite(v):
        raise InputError(f"{path}: attribute {g.name}.{key} is not finite")
    return v


def read_interaction(path: str) -> Interaction:
    """Read and validate one interaction file. Raises InputError saying what is wrong."""
    import h5py

    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: not an HDF5 file")
    with h5py.File(path, "r") as f:
        ver = f.attrs.get("schema_version")
        if ver is None:
            raise InputError(f"{path}: missing attribute schema_version")
        if int(ver) != SCHEMA_VERSION:
            raise InputError(f"{path}: schema_version {int(ver)} is not supported "
                             f"(expected {SCHEMA_VERSION})")
        for grp in ("object", "cameras", "initial_views", "push", "steps"):
            if grp not in f:
                raise InputError(f"{path}: missing group /{grp}")
        o, s, p = f["object"], f["steps"], f["push"]
        forces = _get(s, "forces", path, (None, 2))
        T = forces.shape[0]
        if T < 1:
            raise InputError(f"{path}: steps/forces is empty")
        cams = {}
        for n in CAMERA_NAMES:
            if n not in f["cameras"]:
                raise InputError(f"{path}: missing group /cameras/{n}")
            g = f["cameras"][n]
            h, w = _attr(g, "height", path, int), _attr(g, "width", path, int)
            cams[n] = CameraRecord(_get(g, "K", path, (3, 3)), _get(g, "R_cw", path, (3, 3)),
                                   _get(g, "t_cw", path, (3,)), float(_get(g, "z_near", path, ())),
                                   float(_get(g, "z_far", path, ())), h, w)
        vh, vw = cams["view0"].height, cams["view0"].width
        oh, ow = cams["observation"].height, cams["observation"].width
        inter = Interaction(
            name=_attr(o, "name", path, str), mass=_attr(o, "mass", path),
            friction=_attr(o, "friction", path), mu_r=_attr(o, "mu_r", path),
            beta=_get(o, "beta", path, (5,)), poses=_get(o, "poses", path, (T + 1, 3)),
            cameras=cams, view_depth=_get(f["initial_views"], "depth", path, (3, vh, vw)),
            cloud=_get(f["initial_views"], "cloud", path, (None, 3)),
            contact=_get(p, "contact", path, (2,)), direction=_get(p, "direction", path, (2,)),
            speed=_attr(p, "speed", path), duration=_attr(p, "duration", path),
            dt=_attr(p, "dt", path), images=_get(s, "images", path, (T, oh, ow)),
            forces=forces, time=_get(s, "time", path, (T,)),
            pusher=_get(s, "pusher", path, (T + 1, 3)),
            pusher_radius=(_attr(p, "pusher_radius", path) if "pusher_radius" in p.attrs
                           else DEFAULT_PUSHER_RADIUS))
        if not 0.0 <= inter.pusher_radius < 0.1:
            raise InputError(f"{path}: attribute /push.pusher_radius = {inter.pusher_radius} m "
                             "is outside [0, 0.1)")
        return inter
