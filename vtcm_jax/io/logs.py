"""Logged interactions: one HDF5 file per push (h5py), schema version 6 (versions 1-5 still read).

The schema is one table, :data:`FIELDS` (and :data:`CAMERA_FIELDS`, repeated for each camera of
:data:`CAMERA_NAMES`): every field's HDF5 location, shape, dtype, unit, whether NaN is allowed,
its physical constraint, and whether it is required or has a default for older files. The
writer (:func:`write_interaction`), the reader (:func:`read_interaction`), the validation
(:func:`validate_interaction`) and the table in this docstring all follow from it.

Conventions: units m, kg, N, s, rad; world frame: table z = 0, z up. A location ``/g/name`` is a
dataset, ``/g.name`` an attribute of group ``/g`` (``/.name``: of the root). Shapes use ``T``
(steps, >= 1), ``N`` (cloud points), ``A`` (approach readings, >= 0), ``Q`` (retreat readings, >=
0), ``VH x VW`` (the initial views' size, from ``/cameras/view0``) and ``OH x OW`` (the observation
camera's). NaN is allowed
only where the table says so: a NaN image frame or force reading is masked out by the filter
(:func:`vtcm_jax.filter.make_observations`; at least one reading must remain), NaN depth is "no
return", and NaN ground truth (mass, shape, poses) means unknown (a real robot's log). Infinite
values are never allowed.

Version 2 adds the root attributes ``simulator`` and ``robot``; a version 1 file reads them as their
defaults. Version 3 adds what realistic perception needs (issue 13): ``perception`` says whether
``view_depth`` holds the raw whole-scene stereo images (``realistic``: table, pad, holes, flying
pixels; :mod:`vtcm_jax.shape.segmentation` cuts the object out) or the object's pixels only
(``oracle``, what older files hold), and ``approach_forces`` holds the force sensor's raw readings
in the zero-load approach before contact (:data:`vtcm_jax.sim.sensors.APPROACH_S`), whose mean is
the sensor offset the filter subtracts from ``forces`` (the tare,
:func:`vtcm_jax.filter.make_observations`); older files read as ``oracle`` with no window
(``forces`` used as they are). Version 4 adds ``robot_joints``, the robots' joint path, from
which the pixels the arm covers in the push images are masked
(:func:`vtcm_jax.sim.robots.arm_masks`); older files read with none. Version 5 adds
``settings``, the ``vtcm simulate`` settings that made the file (JSON), which a resumed run
compares with its own; older files read with none. Version 6 adds ``retreat_forces``, the
force sensor's raw readings once the pad has left the object after the push (reading ``q`` is
that of period ``T + RETREAT_GAP + q``, the settling readings between are not logged): with the
approach window it brackets the push, and the offset interpolated between the two is the
offline tare (``make_observations(..., retreat=)``); older files read with none.

:func:`write_interaction` writes atomically (:func:`vtcm_jax.io.files.atomic_write`), so an
interrupted write leaves no file. :func:`read_interaction` checks every field and raises
:class:`vtcm_jax.errors.InputError` naming the file and the field; a truncated or corrupt file (an
OSError inside h5py), a file locked by a process writing it, a link that cannot be followed and a
dataset declaring more than :data:`MAX_DATASET_BYTES` are reported the same way. Numeric fields
take integers or floats (not bools or complex numbers); masses must lie in
:data:`vtcm_jax.cmgp.MASS_RANGE`.

"""

from __future__ import annotations

import errno
import math
from typing import Any, NamedTuple

import h5py
import numpy as np

from vtcm_jax.cmgp.api import MASS_RANGE
from vtcm_jax.errors import InputError
from vtcm_jax.geometry.camera import make_camera
from vtcm_jax.io.files import atomic_write, file_problem

SCHEMA_VERSION = 6
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6)
RETREAT_GAP = 1  # settling readings between the last push reading and the first retreat one
PERCEPTION = ("oracle", "realistic")  # what view_depth holds (version 3)
CAMERA_NAMES = ("view0", "view1", "view2", "observation")
DEFAULT_PUSHER_RADIUS = 0.005  # m, the simulated finger pad (vtcm_jax.sim.scene.PUSHER_RADIUS)
SIMULATORS = ("mjx", "mujoco")
ROBOTS = ("none", "ur5e-panda")
ROBOT_JOINTS = 13  # ur5e-panda: the UR5e's 6 joints, then the Panda's 7
UNIT_TOLERANCE = 1e-3  # | |direction| - 1 | allowed
MAX_FORCE = 1e4  # N; a reading beyond it is a unit error or a diverged sensor
# Plausible ranges, beyond which a value is a unit error rather than a push: friction
# coefficients of everyday materials stay below about 1.5 (rubber on dry wood, Engineering
# ToolBox tables), so 3 leaves room; a pushing robot moves under 2 m/s (the UR5e's tool speed
# limit is 1 m/s); readings come at least once a second.
MAX_FRICTION = 3.0
MAX_SPEED = 2.0  # m/s
MAX_DT = 1.0  # s
TIME_TOLERANCE = 0.05  # relative: the time stamps' median spacing must match dt within it
# factor: the logged pusher path's median speed must lie within [1/F, F] x /push.speed. The
# filter's push model moves the pusher at that speed; MJX and robot pads track it within a few
# per cent, so a factor of 2 only catches another unit or another push's attribute
SPEED_TOLERANCE = 2.0
# The most one dataset may declare, checked before it is read: a chunked dataset can declare
# any shape in a small file, and reading it would allocate that much. A real log is far below:
# a 64 x 64 float32 image is 16 KiB a step, so 2 GiB holds 131072 steps (3.6 h at 0.1 s).
MAX_DATASET_BYTES = 2 * 2**30


class Field(NamedTuple):
    """One entry of the log schema."""

    attr: str  # Interaction (or CameraRecord) field
    where: str  # "/g/name": dataset; "/g.name": attribute of group /g
    shape: tuple | None  # dataset shape (ints and the symbols T, T+1, N, VH, VW, OH, OW); None
    dtype: str  # "f4" (float32 dataset), "f8" (float attribute), "i8", "str"
    unit: str
    doc: str
    check: str = ""  # "", ">0", ">=0", "unit" (norm 1), "range:lo:hi" (lo <= v < hi),
    #                  "choice" (one of `choices`), "maxabs:V" (|v| <= V), "in:lo:hi"
    #                  (lo < v <= hi, a plausible physical range), "closed:lo:hi" (lo <= v <= hi);
    #                  several, space-separated, are checked in turn
    nan: bool = False  # NaN allowed (masked or unknown); infinities never are
    required: bool = True  # False: files without it read as `default`
    default: Any = None
    gzip: bool = False
    choices: tuple = ()

    @property
    def is_attr(self) -> bool:
        return "." in self.where.rsplit("/", 1)[-1]

    @property
    def group(self) -> str:
        return self.where.rsplit(".", 1)[0] if self.is_attr else self.where.rsplit("/", 1)[0]

    @property
    def key(self) -> str:
        return self.where.rsplit(".", 1)[1] if self.is_attr else self.where.rsplit("/", 1)[1]


F = Field
FIELDS = (
    F("created_by", "/.created_by", None, "str", "", "writer of the file", required=False,
      default="unknown"),
    F("simulator", "/.simulator", None, "str", "", "simulator of the push (version 2)",
      "choice", required=False, default="mjx", choices=SIMULATORS),
    F("robot", "/.robot", None, "str", "", "the pusher: none (the finger pad scene) or the "
      "UR5e + Panda robots (version 2)", "choice", required=False, default="none",
      choices=ROBOTS),
    F("settings", "/.settings", None, "str", "", "the vtcm simulate settings that made the "
      "file, JSON (a resumed run skips files with its own settings; version 5)",
      required=False, default=""),
    F("name", "/object.name", None, "str", "", "object name"),
    # the masses a prior may give (a gram to what a tabletop pusher could move): beyond them the
    # file is in other units (grams?), and a batch's mass errors would be meaningless
    F("mass", "/object.mass", None, "f8", "kg", "ground-truth mass (NaN: unknown)",
      f">0 closed:{MASS_RANGE[0]:g}:{MASS_RANGE[1]:g}", nan=True),
    F("friction", "/object.friction", None, "f8", "", "table-object friction",
      f"in:0:{MAX_FRICTION:g}"),
    F("mu_r", "/object.mu_r", None, "f8", "", "finger-object friction",
      f"closed:0:{MAX_FRICTION:g}"),
    F("beta", "/object/beta", (5,), "f4", "-, -, m, m, m",
      "ground-truth superquadric (eps1, eps2, ax, ay, az)", nan=True),
    F("poses", "/object/poses", ("T+1", 3), "f4", "m, m, rad",
      "ground-truth pose trajectory (x, y, theta); poses[0] = start", nan=True),
    F("perception", "/initial_views.perception", None, "str", "",
      "what view_depth holds: realistic (the whole scene through the stereo model) or oracle "
      "(the object's pixels only) (version 3)", "choice", required=False, default="oracle",
      choices=PERCEPTION),
    F("view_depth", "/initial_views/depth", (3, "VH", "VW"), "f4", "m",
      "camera-frame depth of views 0-2: raw stereo depth of the whole scene (realistic) or of "
      "the object only (oracle); 0 (or NaN): no return", nan=True, gzip=True),
    F("cloud", "/initial_views/cloud", ("N", 3), "f4", "m",
      "world point cloud of the object: fused oracle views, or the segmented realistic views "
      "with their outliers (N may be 0)"),
    F("speed", "/push.speed", None, "f8", "m/s", "pusher speed", f"in:0:{MAX_SPEED:g}"),
    F("duration", "/push.duration", None, "f8", "s", "push duration", ">0"),
    F("dt", "/push.dt", None, "f8", "s", "control and reading period", f"in:0:{MAX_DT:g}"),
    F("pusher_radius", "/push.pusher_radius", None, "f8", "m",
      "finger pad radius; its front is the contact", "range:0:0.1", required=False,
      default=DEFAULT_PUSHER_RADIUS),
    F("finger_length", "/push.finger_length", None, "f8", "m",
      "length of the finger above the pad centre that the cameras see (a capsule of the pad's "
      "radius, upright; 0: the pad alone); with `pusher` it masks the occluded pixels",
      "range:0:2", required=False, default=0.0),
    F("contact", "/push/contact", (2,), "f4", "m", "contact point (world)"),
    F("direction", "/push/direction", (2,), "f4", "", "unit push direction (world)", "unit"),
    F("images", "/steps/images", ("T", "OH", "OW"), "f4", "",
      "observation image k+1: encoded depth in [0, 1], background 0 (A15); NaN frame: masked",
      "closed:0:1", nan=True, gzip=True),
    F("forces", "/steps/forces", ("T", 2), "f4", "N",
      "force reading of the pusher on the object during step k (world; untared when "
      "approach_forces is not empty); NaN reading: masked", f"maxabs:{MAX_FORCE:g}", nan=True),
    F("approach_forces", "/steps/approach_forces", ("A", 2), "f4", "N",
      "force readings of the zero-load approach before contact, period dt (A may be 0: no "
      "window); their mean is the tare offset (version 3); NaN reading: skipped",
      f"maxabs:{MAX_FORCE:g}", nan=True, required=False, default=np.zeros((0, 2), np.float32)),
    F("retreat_forces", "/steps/retreat_forces", ("Q", 2), "f4", "N",
      "force readings without load after the push, period dt, the first RETREAT_GAP = 1 period "
      "after the last push reading (Q may be 0: no window); with approach_forces, the offline "
      "tare (version 6); NaN reading: skipped", f"maxabs:{MAX_FORCE:g}", nan=True,
      required=False, default=np.zeros((0, 2), np.float32)),
    F("time", "/steps/time", ("T",), "f4", "s", "time stamps t_{k+1} = (k + 1) dt"),
    F("pusher", "/steps/pusher", ("T+1", 3), "f4", "m", "pusher position (world)"),
    F("robot_joints", "/steps/robot_joints", ("R", "J"), "f4", "rad",
      "joint positions of the robots at t_0..t_T (R = T+1; ur5e-panda: J = 13, the UR5e's 6 "
      "then the Panda's 7); with the robot model they mask the pixels the arm covers; 0 x 0: "
      "no robot (version 4)", required=False, default=np.zeros((0, 0), np.float32)),
)
CAMERA_FIELDS = (  # relative to /cameras/<name>; vtcm_jax.geometry.camera conventions (OpenCV)
    F("height", ".height", None, "i8", "px", "image height", ">0"),
    F("width", ".width", None, "i8", "px", "image width", ">0"),
    F("K", "/K", (3, 3), "f4", "px", "intrinsics"),
    F("R_cw", "/R_cw", (3, 3), "f4", "", "rotation world -> camera"),
    F("t_cw", "/t_cw", (3,), "f4", "m", "translation world -> camera"),
    F("z_near", "/z_near", (), "f4", "m", "near plane", ">0"),
    F("z_far", "/z_far", (), "f4", "m", "far plane", ">0"),
)
del F


def _camera_fields(name: str) -> tuple[Field, ...]:
    return tuple(f._replace(where=f"/cameras/{name}{f.where}") for f in CAMERA_FIELDS)


_CHECK_TEXT = {"unit": "|v| = 1"}


def _check_text(c: str, f: Field) -> str:
    """One check of ``f`` as the schema table shows it."""
    if c == "choice":
        return "|".join(f.choices)
    if c.startswith("range:"):
        return "[{}, {})".format(*c.split(":")[1:])
    if c.startswith("closed:"):
        return "[{}, {}]".format(*c.split(":")[1:])
    if c.startswith("maxabs:"):
        return f"|v| <= {float(c.split(':')[1]):g}"
    return _CHECK_TEXT.get(c, c)


def schema_table() -> str:
    """The schema as a text table (the one in this module's docstring)."""
    rows = [("location", "shape", "dtype", "unit", "NaN", "check", "description")]
    fields = (*FIELDS, *_camera_fields("<name>"))
    for f in fields:
        shape = "attr" if f.shape is None else "[" + ",".join(map(str, f.shape)) + "]"
        check = " ".join(_check_text(c, f) for c in f.check.split())
        desc = f.doc + ("" if f.required else f" (optional, default {f.default!r})")
        rows.append((f.where, shape, f.dtype, f.unit, "yes" if f.nan else "", check, desc))
    w = [max(len(r[i]) for r in rows) for i in range(6)]
    return "\n".join("    " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r[:6])) + "  " + r[6]
                     for r in rows)


__doc__ += (f"Schema (root attribute ``/.schema_version`` = {SCHEMA_VERSION}; cameras "
            "``<name>`` in " + ", ".join(CAMERA_NAMES) + ")::\n\n" + schema_table() + "\n")


class CameraRecord(NamedTuple):
    """One camera of a log (the ``/cameras/<name>`` group)."""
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
        return make_camera(self.K, self.R_cw, self.t_cw, height=self.height, width=self.width,
                           z_near=self.z_near, z_far=self.z_far)


class Interaction(NamedTuple):
    """One logged push (fields: the schema table in the module docstring)."""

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
    simulator: str = "mjx"  # "mjx" | "mujoco"
    robot: str = "none"  # "none" | "ur5e-panda"
    created_by: str = "vtcm_jax"
    perception: str = "oracle"  # "oracle" | "realistic": what view_depth holds
    approach_forces: np.ndarray = np.zeros((0, 2), np.float32)  # [A, 2] zero-load readings, N
    retreat_forces: np.ndarray = np.zeros((0, 2), np.float32)  # [Q, 2] zero-load after, N
    finger_length: float = 0.0  # m, the finger seen above the pad (0: the pad alone)
    robot_joints: np.ndarray = np.zeros((0, 0), np.float32)  # [T+1, J] rad; 0 x 0: no robot
    settings: str = ""  # JSON of the vtcm simulate settings that made the file ("": unknown)

    @property
    def steps(self) -> int:
        return int(self.forces.shape[0])


# ----------------------------------------------------------------------------- values
def _convert(f: Field, v, file: str):
    """A raw value (from a file or an Interaction) as the field's Python/NumPy type."""
    if f.dtype == "str":
        v = v.decode() if isinstance(v, bytes) else v
        if not isinstance(v, str | np.str_):
            raise InputError(f"{file}: {f.where} must be a string, got {v!r}")
        return str(v)
    if isinstance(v, h5py.Empty):
        raise InputError(f"{file}: {f.where} is not numeric (an empty HDF5 value)")
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):  # e.g. a ragged list
        raise InputError(f"{file}: {f.where} is not numeric") from None
    # integers and floats only: a bool would read as 0/1 and a complex value would lose its
    # imaginary part, both silently (no field of the schema stores either)
    if a.dtype.kind in "bc":
        what = "a real number" if f.shape in (None, ()) else "real numbers"
        raise InputError(f"{file}: {f.where} has dtype {a.dtype}, expected {what}")
    if a.dtype.kind not in "iuf":  # strings ("0.3" is not a number here), compounds, objects
        raise InputError(f"{file}: {f.where} is not numeric (dtype {a.dtype})")
    a = a.astype(np.float32 if f.dtype == "f4" else np.float64, copy=False)
    if f.shape is None:
        if a.ndim != 0 and a.size != 1:
            raise InputError(f"{file}: {f.where} must be a number, got shape {a.shape}")
        x = float(a.reshape(()))
        if f.dtype == "i8":
            if not np.isfinite(x) or x != int(x):
                raise InputError(f"{file}: {f.where} must be an integer, got {x!r}")
            return int(x)
        return x
    if a.size == 0 and len(f.shape) == 2 and isinstance(f.shape[1], int):
        a = a.reshape(0, f.shape[1])  # an empty cloud, however it was stored
    return a


def _dims(shape, env: dict) -> tuple:
    """Concrete dimensions of a symbolic shape (None where the symbol is free, e.g. N)."""
    out = []
    for s in shape:
        if isinstance(s, int):
            out.append(s)
        elif s.endswith("+1"):
            base = env.get(s[:-2])
            out.append(None if base is None else base + 1)
        else:
            out.append(env.get(s))
    return tuple(out)


def _check(f: Field, v, file: str, env: dict):
    """Shape, finiteness and the physical constraint of one converted value."""
    where = f"{file}: {f.where}"
    if f.shape is not None:
        want = _dims(f.shape, env)
        if v.ndim != len(want) or any(w is not None and w != d
                                      for w, d in zip(want, v.shape, strict=True)):
            sym = "x".join(str(w) if w is not None else str(s)
                           for w, s in zip(want, f.shape, strict=True)) or "scalar"
            raise InputError(f"{where} has shape {v.shape}, expected {sym}")
    if f.dtype == "str":
        if f.check == "choice" and v not in f.choices:
            raise InputError(f"{where} must be one of {', '.join(f.choices)}, got {v!r}")
        return
    a = np.asarray(v, dtype=np.float64)
    if np.isinf(a).any():
        raise InputError(f"{where} contains infinite values")
    if not f.nan and np.isnan(a).any():
        raise InputError(f"{where} contains NaN values")
    fin = a[np.isfinite(a)]
    first = lambda bad: fin[bad][0].item()
    unit = f" {f.unit}" if f.unit else ""
    for c in f.check.split():
        if c == ">0" and (fin <= 0).any():
            raise InputError(f"{where} must be > 0, got {first(fin <= 0):g}")
        if c == ">=0" and (fin < 0).any():
            raise InputError(f"{where} must be >= 0, got {first(fin < 0):g}")
        if c.startswith(("range:", "closed:")):
            lo, hi = (float(x) for x in c.split(":")[1:])
            closed = c.startswith("closed:")
            bad = (fin < lo) | ((fin > hi) if closed else (fin >= hi))
            if bad.any():
                raise InputError(f"{where} = {first(bad):g}{unit} is outside [{lo:g}, {hi:g}"
                                 + ("]" if closed else ")") + unit)
        if c.startswith("maxabs:"):
            lim = float(c.split(":")[1])
            if fin.size and np.abs(fin).max() > lim:
                raise InputError(f"{where} reaches {np.abs(fin).max():.3g} {f.unit} in magnitude, "
                                 f"beyond {lim:g} {f.unit} (a unit error or a diverged sensor)")
        if c.startswith("in:"):
            lo, hi = (float(x) for x in c.split(":")[1:])
            if (fin <= lo).any():
                raise InputError(f"{where} must be > {lo:g}, got {first(fin <= lo):g}")
            if (fin > hi).any():
                raise InputError(f"{where} = {first(fin > hi):g}{unit} is above {hi:g}{unit}, the "
                                 "most a push can plausibly have (a unit error?)")
        if c == "unit":
            n = float(np.linalg.norm(a))
            if not abs(n - 1.0) <= UNIT_TOLERANCE:
                raise InputError(f"{where} must be a unit vector (|d| = 1 within "
                                 f"{UNIT_TOLERANCE:g}), got |d| = {n:.4g}")


def _field_value(inter: Interaction, f: Field, cam: str | None):
    return getattr(inter.cameras[cam] if cam else inter, f.attr)


def _all_fields():
    """(field, camera name or None) for every field, cameras first (they size the images)."""
    for n in CAMERA_NAMES:
        for f in _camera_fields(n):
            yield f, n
    for f in FIELDS:
        yield f, None


_SIZE_SYMBOLS = {("view0", "height"): "VH", ("view0", "width"): "VW",
                 ("observation", "height"): "OH", ("observation", "width"): "OW"}


def _collect(get, file: str) -> Interaction:
    """Build a checked :class:`Interaction` from ``get(field, camera) -> raw value``: every
    field converted and checked against the schema, then the cross-field rules."""
    forces = next(x for x in FIELDS if x.attr == "forces")
    env = _env(_convert(forces, get(forces, None), file), file)
    vals: dict = {}
    cams: dict = {n: {} for n in CAMERA_NAMES}
    for fld, cam in _all_fields():
        v = _convert(fld, get(fld, cam), file)
        if (cam, fld.attr) in _SIZE_SYMBOLS:
            env[_SIZE_SYMBOLS[cam, fld.attr]] = v
        try:
            _check(fld, v, file, env)
        except InputError:
            _blame_step_count(fld, v, get, file, env["T"])
            raise
        (cams[cam] if cam else vals)[fld.attr] = float(v) if fld.shape == () else v
    vals["cameras"] = {n: CameraRecord(**c) for n, c in cams.items()}
    inter = Interaction(**vals)
    _cross_checks(inter, file)
    return inter


def _steps_implied(fld: Field, v) -> int | None:
    """The step count T that the leading dimension of ``v`` implies (None: not a T field)."""
    if fld.shape is None or not fld.shape or fld.shape[0] not in ("T", "T+1"):
        return None
    n = np.shape(v)[0] if np.ndim(v) else None
    return None if n is None else n - (fld.shape[0] == "T+1")


def _blame_step_count(fld: Field, v, get, file: str, t_forces: int) -> None:
    """Raise a clearer error when ``fld`` fails its shape check on the step count because
    /steps/forces (which sets T) is the odd one out: the other per-step fields agree on another
    T. Returns (leaving the original error to stand) otherwise. Runs on the error path only."""
    t_here = _steps_implied(fld, v)
    if t_here is None or t_here == t_forces:
        return
    votes = {}
    for g in FIELDS:
        if g.attr != "forces" and g.shape and g.shape[0] in ("T", "T+1"):
            try:
                t = _steps_implied(g, _convert(g, get(g, None), file))
            except InputError:
                continue
            if t is not None:
                votes.setdefault(t, []).append(g.where)
    best = max(votes.items(), key=lambda kv: len(kv[1]), default=None)
    if best and best[0] != t_forces and len(best[1]) >= 2:
        raise InputError(f"{file}: /steps/forces has {t_forces} rows, but "
                         f"{' and '.join(best[1])} imply T = {best[0]} steps")


def validate_interaction(inter: Interaction, name: str = "interaction") -> Interaction:
    """Check every field of an in-memory record against the schema (shapes, finiteness, physics:
    friction > 0, |direction| = 1, >= 1 step, dt > 0, mass in MASS_RANGE kg, ...) and the
    cross-field rules (pinhole K, rotation R_cw, z_far > z_near, at least one force reading).
    Returns the record with every field in its schema dtype; raises :class:`InputError` naming
    ``name`` and the field."""
    for n in CAMERA_NAMES:
        if n not in inter.cameras:
            raise InputError(f"{name}: missing group /cameras/{n}")
    return _collect(lambda f, cam: _field_value(inter, f, cam), name)


def _env(forces, file: str) -> dict:
    fo = np.asarray(forces)
    if fo.ndim != 2 or fo.shape[1] != 2:
        raise InputError(f"{file}: /steps/forces has shape {fo.shape}, expected Tx2")
    if fo.shape[0] < 1:
        raise InputError(f"{file}: /steps/forces is empty (a log needs at least one step)")
    return {"T": int(fo.shape[0])}


def _cross_checks(inter: Interaction, file: str) -> None:
    for n in CAMERA_NAMES:
        c = inter.cameras[n]
        K, R = np.asarray(c.K, np.float64), np.asarray(c.R_cw, np.float64)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1], atol=1e-6)):
            raise InputError(f"{file}: /cameras/{n}/K is not a pinhole intrinsic matrix "
                             "(focal lengths > 0, last row [0, 0, 1])")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) <= 0:
            raise InputError(f"{file}: /cameras/{n}/R_cw is not a rotation matrix")
        if not c.z_far > c.z_near:
            raise InputError(f"{file}: /cameras/{n}/z_far ({c.z_far:g} m) must exceed z_near "
                             f"({c.z_near:g} m)")
    rj = np.asarray(inter.robot_joints)
    if rj.size and rj.shape[0] != inter.steps + 1:
        raise InputError(f"{file}: /steps/robot_joints has {rj.shape[0]} rows, expected T+1 = "
                         f"{inter.steps + 1} (one per pusher sample)")
    if inter.robot == "ur5e-panda" and rj.size and rj.shape[1] != ROBOT_JOINTS:
        raise InputError(f"{file}: /steps/robot_joints has {rj.shape[1]} columns, expected "
                         f"{ROBOT_JOINTS} for ur5e-panda (the UR5e's 6, then the Panda's 7)")
    if inter.robot == "none" and rj.size:
        raise InputError(f"{file}: /steps/robot_joints is not empty, but /.robot is none")
    t = np.asarray(inter.time, np.float64)
    if t.size >= 2:
        gap = np.diff(t)
        if not (gap > 0).all():
            raise InputError(f"{file}: /steps/time must increase from step to step")
        if abs(np.median(gap) - inter.dt) > TIME_TOLERANCE * inter.dt:
            raise InputError(f"{file}: /steps/time is {np.median(gap):.4g} s apart, but /push.dt "
                             f"is {inter.dt:.4g} s")
    step = np.linalg.norm(np.diff(np.asarray(inter.pusher, np.float64), axis=0), axis=1)
    v = float(np.median(step)) / inter.dt if step.size else inter.speed
    if not inter.speed / SPEED_TOLERANCE <= v <= inter.speed * SPEED_TOLERANCE:
        raise InputError(f"{file}: /steps/pusher moves at {v:.4g} m/s (median), but /push.speed "
                         f"is {inter.speed:.4g} m/s (more than {SPEED_TOLERANCE:g}x apart)")
    if np.isnan(np.asarray(inter.forces)).any(axis=1).all():
        raise InputError(f"{file}: /steps/forces: every reading is NaN (mass is unobservable)")


# ----------------------------------------------------------------------------- writing
def write_interaction(path: str, inter: Interaction) -> str:
    """Validate ``inter`` (:func:`validate_interaction`) and write it to ``path`` atomically.
    Returns ``path``."""


    inter = validate_interaction(inter, path)

    def write(tmp):
        with h5py.File(tmp, "w") as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            for fld, cam in _all_fields():
                v = _field_value(inter, fld, cam)
                g = f.require_group(fld.group) if fld.group not in ("", "/") else f
                if fld.is_attr:
                    g.attrs[fld.key] = v
                elif fld.gzip:
                    g.create_dataset(fld.key, data=v, compression="gzip")
                else:
                    g[fld.key] = np.float32(v) if fld.shape == () else v

    return atomic_write(path, write, suffix=".h5")


# ----------------------------------------------------------------------------- reading
_MISSING = object()


def _check_size(shape, dtype, where: str) -> None:
    """Refuse a dataset that declares more than :data:`MAX_DATASET_BYTES` before reading it."""
    size = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
    if size > MAX_DATASET_BYTES:
        raise InputError(f"{where} declares shape {tuple(shape)} ({size / 2**30:.1f} GiB), "
                         f"more than the {MAX_DATASET_BYTES / 2**30:g} GiB a log's dataset may "
                         "hold")


def _lookup(g, key: str, where: str):
    """``g.get(key)``, with a link h5py cannot follow (a soft-link loop, ...) an InputError
    naming ``where`` (h5py raises RuntimeError, which no caller would expect)."""
    try:
        return g.get(key)
    except RuntimeError as e:
        raise InputError(f"{where}: cannot follow its HDF5 link ({e})") from None


def _read_numeric(g, key: str, where: str):
    """A numeric dataset of group ``g`` read through h5py's low-level API (a third of the time
    of ``g.get(key)[()]``, whose Dataset object costs most of a small read), or None when
    ``key`` is not such a dataset (missing, a group, another type: the caller's slow path).
    ``where``: the dataset as errors name it."""
    try:
        did = h5py.h5d.open(g.id, key.encode())
    except Exception:  # noqa: BLE001 - missing or not a dataset: the slow path names it
        return None
    dt = did.dtype
    if dt.kind not in "biuf" or dt.subdtype is not None or did.shape is None:  # None: empty
        return None
    _check_size(did.shape, dt, where)
    out = np.empty(did.shape, dt)
    did.read(h5py.h5s.ALL, h5py.h5s.ALL, out)
    return out if out.ndim else out[()]


def _read_field(f, fld: Field, file: str, groups: dict):
    """The raw value of ``fld`` in the open file ``f``, its default, or InputError if missing.
    ``groups``: the file's groups by path, filled as they are opened (h5py resolves a path
    anew on every lookup, about a third of the time a log takes to read)."""
    if fld.group in ("", "/"):
        g = f
    else:
        if fld.group not in groups:
            groups[fld.group] = _lookup(f, fld.group, f"{file}: {fld.group}")
        g = groups[fld.group]
    if fld.is_attr:
        v = _MISSING if g is None else g.attrs.get(fld.key, _MISSING)
        if v is not _MISSING:
            return v
        what = f"attribute {fld.where}"
    else:
        where = f"{file}: {fld.where}"
        v = None if g is None else _read_numeric(g, fld.key, where)
        if v is not None:
            return v
        ds = None if g is None else _lookup(g, fld.key, where)  # one lookup, not `in`, `[]`
        if ds is not None:
            if not hasattr(ds, "shape"):
                raise InputError(f"{where} is a group, expected a dataset")
            if ds.shape is not None:  # None: an empty dataset (h5py.Empty), nothing to read
                _check_size(ds.shape, ds.dtype, where)
            return ds[()]
        what = fld.where
    if not fld.required:
        return fld.default
    # name the missing group where a whole group is gone
    parts = fld.group.strip("/").split("/")
    for i in range(1, len(parts) + 1):
        grp = "/" + "/".join(parts[:i])
        if parts[0] and grp not in f:
            raise InputError(f"{file}: missing group {grp}")
    raise InputError(f"{file}: missing {what}")


def read_interaction(path: str) -> Interaction:
    """Read and validate one interaction file (schema versions 1 to 6). Raises
    :class:`InputError` naming the file and the field; a truncated or corrupt HDF5 file is an
    InputError too."""
    return _with_file(path, _read_open)


def read_settings(path: str) -> str:
    """The ``vtcm simulate`` settings (``/.settings``, JSON; "" when absent) of an interaction
    file, reading nothing else: what a resumed run compares. Errors as :func:`read_interaction`."""
    fld = next(x for x in FIELDS if x.attr == "settings")

    def settings(f, path):
        _check_version(f, path)
        return _convert(fld, _read_field(f, fld, path, {}), path)

    return _with_file(path, settings)


def _with_file(path: str, fn):
    """``fn(open h5py.File, path)``, with h5py's errors turned into InputErrors naming ``path``."""
    why = file_problem(path)
    if why:
        raise InputError(f"{path}: {why}")
    try:
        if not h5py.is_hdf5(path):
            raise InputError(f"{path}: not an HDF5 file")
        with h5py.File(path, "r") as f:
            return fn(f, path)
    except InputError:
        raise
    except OSError as e:  # h5py: truncated file, bad superblock, unreadable chunk, ...
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if e.errno == errno.EAGAIN or "unable to lock file" in msg:
            # HDF5's file lock: another process has it open for writing, the file may well be
            # intact (calling it corrupt could get it deleted)
            raise InputError(f"{path}: locked by another process (still being written?); "
                             "try again once it is closed") from None
        raise InputError(f"{path}: truncated or corrupt HDF5 file ({msg})") from None
    except MemoryError as e:  # a safety net: declared sizes are checked (MAX_DATASET_BYTES)
        raise InputError(f"{path}: not enough memory to read it ({e})") from None
    # a layout h5py balks at (RuntimeError: e.g. a link it cannot follow, outside _lookup)
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as e:
        msg = f"{type(e).__name__}: {e}".splitlines()[0]
        raise InputError(f"{path}: unexpected HDF5 layout ({msg})") from None


def _read_open(f, path: str) -> Interaction:
    _check_version(f, path)
    for grp in ("/object", "/cameras", "/initial_views", "/push", "/steps",
                *(f"/cameras/{n}" for n in CAMERA_NAMES)):
        if grp not in f:
            raise InputError(f"{path}: missing group {grp}")
    groups: dict = {}
    return _collect(lambda fld, cam: _read_field(f, fld, path, groups), path)


def _check_version(f, path: str) -> None:
    """Refuse a file whose ``/.schema_version`` is missing, not an integer or not one of
    :data:`READABLE_VERSIONS`."""
    ver = f.attrs.get("schema_version")
    if ver is None:
        raise InputError(f"{path}: missing attribute schema_version")
    # every version wrote a Python int (an int64 attribute); any integer type is read, and an
    # integral float (6.0, from a tool that stores numbers as doubles), but not 6.5, "6" or True
    a = np.asarray(ver)
    x = a.reshape(()).item() if a.size == 1 else None
    if a.dtype.kind not in "iuf" or x is None or not math.isfinite(x) or x != int(x):
        what = {"b": " (a bool)", "U": " (a string)", "S": " (a string)"}.get(a.dtype.kind, "")
        shown = a.tolist() if a.dtype.kind in "biufUS" else ver  # plain Python, not np.str_()
        raise InputError(f"{path}: schema_version {shown!r} is not an integer{what}")
    ver = int(x)
    if ver not in READABLE_VERSIONS:
        raise InputError(f"{path}: schema_version {ver} is not supported "
                         f"(expected one of {', '.join(map(str, READABLE_VERSIONS))})")
