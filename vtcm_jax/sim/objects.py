"""Object specifications for the simulated scenes: the built-in ``paper30`` set and JSON specs.

An :class:`ObjectSpec` carries everything the scene and the analytic model need: the MuJoCo
geom kind, its size, an optional convex mesh (object frame, centred at the COM), the ground-truth
superquadric ``beta = (eps1, eps2, ax, ay, az)`` (semi-axes, m), mass (kg), table friction and
the yaw inertia.

JSON schema (``vtcm simulate --objects SPEC.json``)::

    {"objects": [
      {"name": "red_box",                       # str, unique, [A-Za-z0-9_.-]
       "shape": {"type": "box", "half_extents": [ax, ay, az]},
       "mass": 0.3,                             # kg, > 0
       "friction": 0.3},                        # optional table friction, > 0 (default 0.3)
      ...]}

Shape types (lengths in m; ``ax >= ay`` is not required, the spec is used as given):

* ``box``: ``half_extents [3]``;
* ``cylinder``: ``radius``, ``half_height``;
* ``ellipsoid``: ``semi_axes [3]``;
* ``superquadric``: ``eps1``, ``eps2`` (in [0.1, 2]), ``semi_axes [3]`` -> convex mesh from
  :func:`vtcm_jax.geometry.superquadric.to_mesh`;
* ``prism``: ``sides`` (int >= 3), ``radius`` (circumradius), ``half_height``, optional
  ``rotation`` (rad, yaw of the first vertex from +x) -> convex mesh;
* ``mesh``: ``path`` to an STL/OBJ file (relative to the JSON file), optional ``scale``; the
  convex hull is used, re-centred at its centre of mass with its lowest point at ``-az``.

Every error names the field: ``objects[3].mass: must be > 0``. Objects the scene cannot see or
push are refused: semi-axes outside :data:`SIZE_RANGE`, a mass below :data:`MASS_MIN`, a
friction above :data:`vtcm_jax.io.logs.MAX_FRICTION`, or a sliding force ``friction m g`` above
:data:`FORCE_MAX`.

Ground-truth ``beta`` for non-superquadric shapes (used by the analytic push model and for
evaluation): boxes get ``eps = 0.1`` (EPS_MIN, the nearest superquadric), cylinders
``(0.1, 1)``, prisms and meshes the superellipse that best fits their footprint radius
(least squares on a grid of ``eps2``) with ``eps1 = 0.1``.
"""

from __future__ import annotations

import dataclasses
import os
import re

import numpy as np

from vtcm_jax.errors import InputError
from vtcm_jax.io.files import file_problem
from vtcm_jax.io.logs import MAX_FRICTION
from vtcm_jax.sim.sensors import FT300_LSB

MU_TABLE = 0.3
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")  # no leading dot: a hidden log file
NAME_LEN = 200  # characters: a log is NAME-K.h5, and a file name holds 255 bytes
KINDS = ("box", "cylinder", "ellipsoid", "superquadric", "prism", "mesh")


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One object. ``geom`` is the MuJoCo geom type of its body: box, cylinder, ellipsoid, mesh."""

    name: str
    kind: str  # the spec's shape type
    geom: str  # MuJoCo geom type
    size: tuple  # MuJoCo geom size (half sizes; for a mesh: unused, ())
    beta: tuple  # ground-truth superquadric (eps1, eps2, ax, ay, az)
    mass: float  # kg
    friction: float = MU_TABLE  # table-object friction
    vertices: np.ndarray | None = None  # [V, 3] convex mesh vertices, object frame (mesh only)
    footprint: np.ndarray | None = None  # [P, 2] polygon of the z = 0 footprint (mesh only)
    mesh_key: str = ""  # identifies the mesh (identical meshes have equal keys)

    @property
    def inertia(self) -> np.ndarray:
        """Principal moments of inertia ``[3]`` (kg m^2) for a uniform solid."""
        m = self.mass
        if self.geom == "box":
            a, b, c = (2 * s for s in self.size)
            return m / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
        if self.geom == "cylinder":
            r, h = self.size[0], 2 * self.size[1]
            return m * np.array([(3 * r * r + h * h) / 12, (3 * r * r + h * h) / 12, r * r / 2])
        if self.geom == "ellipsoid":
            a, b, c = self.size
            return m / 5 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
        import trimesh

        hull = trimesh.Trimesh(self.vertices).convex_hull
        I = hull.moment_inertia * (m / hull.volume)  # trimesh uses unit density
        return np.maximum(np.diag(I), 1e-9)

    @property
    def group_key(self) -> tuple:
        """Objects with the same key share one compiled MJX program (sizes and masses are data).

        Every object has the same key: the ``"mjx"`` scene variant gives all of them one shared
        contact geometry (see :mod:`vtcm_jax.sim.scene`)."""
        return ("mjx",)


# ----------------------------------------------------------------------------- geometry helpers
def _fit_superellipse(poly_radius, phi) -> tuple[float, float, float]:
    """Best ``(eps2, ax, ay)`` for a star-shaped footprint radius ``rho(phi)`` (least squares)."""
    best = (1e9, 1.0, 0.0, 0.0)
    ext_x = np.max(np.abs(poly_radius * np.cos(phi)))
    ext_y = np.max(np.abs(poly_radius * np.sin(phi)))
    for e2 in np.linspace(0.1, 2.0, 96):
        for ry in np.linspace(0.8, 1.2, 21):  # aspect around the extents
            ax, ay = 1.0, ry * ext_y / ext_x
            g = np.abs(np.cos(phi) / ax) ** (2 / e2) + np.abs(np.sin(phi) / ay) ** (2 / e2)
            base = g ** (-e2 / 2)
            s = np.dot(base, poly_radius) / np.dot(base, base)  # closed-form scale
            err = np.sum((s * base - poly_radius) ** 2)
            if err < best[0]:
                best = (err, e2, s * ax, s * ay)
    return best[1], best[2], best[3]


def polygon_radius(poly, phi):
    """Boundary radius of a convex polygon (centred at 0) along the angles ``phi``."""
    d = np.stack([np.cos(phi), np.sin(phi)], -1)
    r = np.full(phi.shape, np.inf)
    n = len(poly)
    for k in range(n):  # few edges, host-side
        a, b = poly[k], poly[(k + 1) % n]
        e = b - a
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (a[0] * (-e[1]) - a[1] * (-e[0])) / den
            s = (d[:, 0] * a[1] - d[:, 1] * a[0]) / den
        ok = (np.abs(den) > 1e-12) & (t > 0) & (s >= -1e-9) & (s <= 1 + 1e-9)
        r = np.where(ok, np.minimum(r, t), r)
    return r


def _cross2(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _hull2d(p: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain)."""
    p = np.unique(np.round(p, 9), axis=0)

    def half(pts):
        h = []
        for q in pts:
            while len(h) >= 2 and _cross2(h[-1] - h[-2], q - h[-2]) <= 0:
                h.pop()
            h.append(q)
        return h[:-1]

    return np.array(half(p) + half(p[::-1]))


def _from_vertices(name, kind, verts, mass, friction, key, where=None) -> ObjectSpec:
    """Mesh object: centre the convex hull at its COM, footprint = hull section at the COM."""
    import trimesh

    v = np.asarray(verts, dtype=np.float64)
    sv = np.linalg.svd(v - v.mean(0), compute_uv=False) if len(v) >= 4 else np.zeros(3)
    if sv[-1] <= 1e-6 * max(sv[0], 1e-12):  # a flat or degenerate mesh has no volume
        raise InputError(f"{where or name}: the mesh is flat or degenerate (no volume)")
    hull = trimesh.Trimesh(v).convex_hull
    v = np.asarray(hull.vertices) - hull.center_mass
    sec = hull.section(plane_origin=hull.center_mass, plane_normal=[0, 0, 1])
    if sec is None:
        raise InputError(f"{name}: mesh has no cross-section at its centre of mass")
    pts = np.asarray(sec.vertices)[:, :2] - hull.center_mass[:2]
    fp = _hull2d(pts)
    phi = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    e2, ax, ay = _fit_superellipse(polygon_radius(fp, phi), phi)
    az_half = 0.5 * (v[:, 2].max() - v[:, 2].min())
    return ObjectSpec(name, kind, "mesh", (), (0.1, float(e2), float(ax), float(ay), az_half),
                      float(mass), float(friction), v.astype(np.float32), fp.astype(np.float32),
                      key)


def prism_vertices(sides: int, radius: float, half_height: float, rotation: float = 0.0):
    """Vertices ``[2 sides, 3]`` of a regular prism centred at 0."""
    a = rotation + 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
    return np.concatenate([np.c_[ring, np.full(sides, -half_height)],
                           np.c_[ring, np.full(sides, half_height)]])


def sq_vertices(beta, n_eta: int = 12, n_omega: int = 24) -> np.ndarray:
    """Vertices of a modest superquadric mesh (MJX convex collision cost grows with the count)."""
    from vtcm_jax.geometry.superquadric import to_mesh

    return np.asarray(to_mesh(beta, n_eta=n_eta, n_omega=n_omega).vertices)


# ----------------------------------------------------------------------------- constructors
def box(name, half_extents, mass, friction=MU_TABLE) -> ObjectSpec:
    """A box of ``half_extents`` (3,) m and ``mass`` kg; ``friction`` with the table."""
    a = tuple(float(x) for x in half_extents)
    return ObjectSpec(name, "box", "box", a, (0.1, 0.1) + a, float(mass), float(friction))


def cylinder(name, radius, half_height, mass, friction=MU_TABLE) -> ObjectSpec:
    """An upright cylinder, ``radius`` and ``half_height`` m, ``mass`` kg."""
    r, h = float(radius), float(half_height)
    return ObjectSpec(name, "cylinder", "cylinder", (r, h), (0.1, 1.0, r, r, h), float(mass),
                      float(friction))


def ellipsoid(name, semi_axes, mass, friction=MU_TABLE) -> ObjectSpec:
    """An ellipsoid of ``semi_axes`` (3,) m and ``mass`` kg."""
    a = tuple(float(x) for x in semi_axes)
    return ObjectSpec(name, "ellipsoid", "ellipsoid", a, (1.0, 1.0) + a, float(mass),
                      float(friction))


def superquadric(name, eps1, eps2, semi_axes, mass, friction=MU_TABLE) -> ObjectSpec:
    """A superquadric (``eps1``, ``eps2``, ``semi_axes`` (3,) m), ``mass`` kg, as a mesh."""
    beta = (float(eps1), float(eps2)) + tuple(float(x) for x in semi_axes)
    v = sq_vertices(beta)
    # the mesh is for the images and the inertia; MJX pushes the shared contact geometry
    key = "sq:" + ",".join(f"{b:.5f}" for b in beta)
    spec = _from_vertices(name, "superquadric", v, mass, friction, key)
    return dataclasses.replace(spec, beta=beta)


def prism(name, sides, radius, half_height, mass, friction=MU_TABLE, rotation=0.0) -> ObjectSpec:
    """A regular ``sides``-gon prism: circumradius ``radius`` m, ``half_height`` m, turned by
    ``rotation`` rad about z; ``mass`` kg."""
    v = prism_vertices(int(sides), float(radius), float(half_height), float(rotation))
    key = f"prism:{int(sides)},{radius:.5f},{half_height:.5f},{rotation:.5f}"
    spec = _from_vertices(name, "prism", v, mass, friction, key)
    b = spec.beta
    return dataclasses.replace(spec, beta=(b[0], b[1], b[2], b[3], float(half_height)))


# ----------------------------------------------------------------------------- the paper's set
def paper30() -> list[ObjectSpec]:
    """30 objects standing in for the paper's set (Sec. IV): 20 configurable shapes with masses
    0.07 to 1.0 kg, similar shapes carrying different masses, and the 10 everyday trimesh
    meshes of :func:`everyday`.

    Every object satisfies ``mu az < min footprint half-width`` so that a push at the centre
    height cannot tip it."""
    s = [
        box("cube_light", (0.03, 0.03, 0.03), 0.15),
        box("cube_heavy", (0.03, 0.03, 0.03), 0.62),
        box("cuboid_long", (0.06, 0.03, 0.03), 0.30),
        box("cuboid_flat", (0.05, 0.04, 0.02), 0.80),
        box("cuboid_tall", (0.035, 0.03, 0.05), 0.45),
        cylinder("cyl_light", 0.03, 0.04, 0.12),
        cylinder("cyl_heavy", 0.03, 0.04, 0.70),
        cylinder("cyl_wide", 0.05, 0.025, 0.50),
        cylinder("cyl_tall", 0.03, 0.06, 0.25),
        ellipsoid("ellipsoid_light", (0.05, 0.035, 0.03), 0.20),
        ellipsoid("ellipsoid_heavy", (0.05, 0.035, 0.03), 0.90),
        ellipsoid("ball", (0.04, 0.04, 0.04), 0.35),
        prism("hex_light", 6, 0.035, 0.03, 0.18),
        prism("hex_heavy", 6, 0.035, 0.03, 0.75),
        prism("octagon", 8, 0.04, 0.025, 0.40, rotation=np.pi / 8),
        prism("diamond", 4, 0.045, 0.03, 0.55),
        superquadric("rounded_box_light", 0.5, 0.5, (0.045, 0.035, 0.03), 0.30),
        superquadric("rounded_box_heavy", 0.5, 0.5, (0.045, 0.035, 0.03), 1.00),
        superquadric("barrel", 0.5, 1.0, (0.035, 0.035, 0.04), 0.07),
        superquadric("pillow", 1.5, 0.3, (0.05, 0.04, 0.025), 0.65),
    ]
    return s + everyday()


# ----------------------------------------------------------------------------- everyday meshes
def _revolved(profile, sections: int = 24):
    """Vertices of a solid of revolution about z from a ``[(radius, z), ...]`` profile, m."""
    import trimesh

    return trimesh.creation.revolve(np.asarray(profile, np.float64), sections=sections).vertices


def _mesh(name, verts, mass, friction=MU_TABLE) -> ObjectSpec:
    key = "everyday:" + name
    return _from_vertices(name, "mesh", np.asarray(verts, np.float64), mass, friction, key)


def everyday() -> list[ObjectSpec]:
    """The 10 everyday objects of ``paper30``, built as trimesh meshes with sizes, masses and
    frictions of typical items. Like every mesh object, the scene uses the convex hull (a mug's
    handle fills out to a D-shaped footprint) and the ground-truth ``beta`` is the superellipse
    fitted to the hull's footprint."""
    import trimesh

    mug = np.concatenate([  # body + handle
        trimesh.creation.cylinder(0.04, 0.10, sections=24).vertices,
        trimesh.creation.box((0.012, 0.02, 0.06)).vertices + [0.048, 0.0, 0.0]])
    apple = trimesh.creation.icosphere(2, 0.038).vertices * [1.0, 1.0, 0.92]
    soap = trimesh.creation.capsule(0.06, 0.015, count=[10, 10]).vertices  # along z; <= 24 walls
    soap = soap[:, [2, 0, 1]] * [1.0, 2.0, 1.0]  # lying down, widened to a bar
    return [
        _mesh("mug", mug, 0.35, 0.35),
        _mesh("bottle", _revolved([(0, 0), (0.035, 0), (0.035, 0.12), (0.014, 0.16),
                                   (0.013, 0.18), (0, 0.18)]), 0.55),
        _mesh("soda_can", _revolved([(0, 0), (0.027, 0), (0.033, 0.008), (0.033, 0.112),
                                     (0.027, 0.122), (0, 0.122)]), 0.37, 0.25),
        _mesh("book", trimesh.creation.box((0.2, 0.15, 0.03)).vertices, 0.60, 0.4),
        _mesh("cereal_box", trimesh.creation.box((0.2, 0.14, 0.06)).vertices, 0.37, 0.35),
        _mesh("apple", apple, 0.16, 0.4),
        _mesh("soap_bar", soap, 0.12, 0.3),
        _mesh("tuna_can", _revolved([(0, 0), (0.043, 0), (0.043, 0.04), (0, 0.04)]), 0.18, 0.25),
        _mesh("sponge", trimesh.creation.box((0.1, 0.07, 0.04)).vertices, 0.05, 0.5),
        _mesh("jam_jar", _revolved([(0, 0), (0.04, 0), (0.04, 0.085), (0.042, 0.087),
                                    (0.042, 0.1), (0, 0.1)]), 0.80, 0.3),
    ]


# ----------------------------------------------------------------------------- JSON specs
def _num(d, key, where, *, positive=True, length=None):
    if key not in d:
        raise InputError(f"{where}.{key}: missing")
    v = d[key]
    if isinstance(v, (bool, str)) or (isinstance(v, list) and any(
            isinstance(x, (bool, str)) for x in v)):  # JSON true is not 1 kg, "0.5" not 0.5
        raise InputError(f"{where}.{key}: not a number: {v!r}")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}.{key}: not a number") from None
    if length is None and a.ndim != 0:
        raise InputError(f"{where}.{key}: expected a number, got {v!r}")
    if length is not None and a.shape != (length,):
        raise InputError(f"{where}.{key}: expected a list of {length} numbers, got {v!r}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}.{key}: must be finite")
    if positive and np.any(a <= 0):
        raise InputError(f"{where}.{key}: must be > 0")
    return a.tolist() if length is not None else float(a)


SIZE_RANGE = (0.005, 0.15)
"""m, the semi-axes a spec may give (1 to 30 cm across): the 64 x 64 observation camera sees
22 cm at the object (3.4 mm a pixel) and the initial views about 50 cm."""
MASS_MIN = 0.001
"""kg: a gram, the least mass a spec may give (the priors' and logs' least too)."""
FORCE_MIN = FT300_LSB
"""N, the least sliding force ``friction m g`` a spec may ask for: the FT 300-S's 10 mN step;
below it the pushes say nothing about the mass."""
FORCE_MAX = 30.0
"""N, the largest sliding force ``friction m g`` a spec may ask for: the pad's position servo
(:data:`vtcm_jax.sim.scene.KP`, 20 kN/m) lags 1.5 mm behind its path there; beyond it the pad
sinks into the object."""


def _check_physical(spec: ObjectSpec, w: str):
    """Refuse objects the scene cannot see or push (sizes, mass and force above)."""
    ax = np.asarray(spec.beta[2:], np.float64)
    lo, hi = SIZE_RANGE
    if ax.min() < lo or ax.max() > hi:
        raise InputError(f"{w}.shape: semi-axes {np.round(ax, 4).tolist()} m are outside "
                         f"[{lo:g}, {hi:g}] m, what the scene's cameras can see (is the size "
                         "in metres?)")
    if spec.friction > MAX_FRICTION:
        raise InputError(f"{w}.friction: {spec.friction:g} is above {MAX_FRICTION:g}, more than "
                         "any everyday material pair has")
    if spec.mass < MASS_MIN:
        raise InputError(f"{w}.mass: {spec.mass:g} kg is below {MASS_MIN:g} kg: its sliding "
                         "force would be under the force sensor's resolution")
    f = spec.friction * spec.mass * 9.81
    if f < FORCE_MIN:
        raise InputError(f"{w}: sliding force friction x mass x g = {f * 1e3:.2g} mN is below "
                         f"the force sensor's {FORCE_MIN * 1e3:g} mN step: the pushes would say "
                         "nothing about its mass")
    if f > FORCE_MAX:
        raise InputError(f"{w}: sliding force friction x mass x g = {f:.0f} N is above the "
                         f"{FORCE_MAX:g} N the pusher can apply without sinking into the object")


def parse_spec(data, base_dir: str = ".") -> list[ObjectSpec]:
    """Objects from a parsed JSON spec (schema in the module docstring). Raises InputError."""
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise InputError("objects: the spec must be a JSON object with a list 'objects'")
    if not data["objects"]:
        raise InputError("objects: empty list")
    import difflib

    shape_keys = {"box": ("half_extents",), "cylinder": ("radius", "half_height"),
                  "ellipsoid": ("semi_axes",), "superquadric": ("eps1", "eps2", "semi_axes"),
                  "prism": ("sides", "radius", "half_height", "rotation"),
                  "mesh": ("path", "scale")}

    def reject_unknown(d, allowed, where):  # a typo ("fricton") must not pass silently
        for k in d:
            if k not in allowed:
                close = difflib.get_close_matches(str(k), list(allowed), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else (
                    f" (known: {', '.join(allowed)})")
                raise InputError(f"{where}{k}: unknown key{hint}")

    reject_unknown(data, ("objects",), "")
    out, names = [], set()
    for i, o in enumerate(data["objects"]):
        w = f"objects[{i}]"
        if not isinstance(o, dict):
            raise InputError(f"{w}: expected a JSON object")
        reject_unknown(o, ("name", "shape", "mass", "friction"), f"{w}.")
        if isinstance(o.get("shape"), dict) and o["shape"].get("type") in shape_keys:
            reject_unknown(o["shape"], ("type", *shape_keys[o["shape"]["type"]]), f"{w}.shape.")
        name = o.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise InputError(f"{w}.name: missing or not a simple name ([A-Za-z0-9_.-]+, not "
                             "starting with a dot)")
        if len(name) > NAME_LEN:
            raise InputError(f"{w}.name: {len(name)} characters, at most {NAME_LEN} (it names "
                             "the log files)")
        if name in names:
            raise InputError(f"{w}.name: duplicate name {name!r}")
        names.add(name)
        mass = _num(o, "mass", w)
        fr = _num(o, "friction", w) if "friction" in o else MU_TABLE
        sh = o.get("shape")
        ws = f"{w}.shape"
        if not isinstance(sh, dict):
            raise InputError(f"{ws}: missing or not a JSON object")
        t = sh.get("type")
        if t not in KINDS:
            raise InputError(f"{ws}.type: unknown type {t!r} (expected one of {', '.join(KINDS)})")
        if t == "box":
            spec = box(name, _num(sh, "half_extents", ws, length=3), mass, fr)
        elif t == "cylinder":
            spec = cylinder(name, _num(sh, "radius", ws), _num(sh, "half_height", ws), mass, fr)
        elif t == "ellipsoid":
            spec = ellipsoid(name, _num(sh, "semi_axes", ws, length=3), mass, fr)
        elif t == "superquadric":
            e1, e2 = _num(sh, "eps1", ws), _num(sh, "eps2", ws)
            for k, e in (("eps1", e1), ("eps2", e2)):
                if not 0.1 <= e <= 2.0:
                    raise InputError(f"{ws}.{k}: must be in [0.1, 2], got {e}")
            spec = superquadric(name, e1, e2, _num(sh, "semi_axes", ws, length=3), mass, fr)
        elif t == "prism":
            n = sh.get("sides")
            if not isinstance(n, int) or n < 3:
                raise InputError(f"{ws}.sides: must be an integer >= 3")
            rot = _num(sh, "rotation", ws, positive=False) if "rotation" in sh else 0.0
            spec = prism(name, n, _num(sh, "radius", ws), _num(sh, "half_height", ws), mass, fr,
                         rot)
        else:  # mesh
            p = sh.get("path")
            if not isinstance(p, str):
                raise InputError(f"{ws}.path: missing")
            full = p if os.path.isabs(p) else os.path.join(base_dir, p)
            why = file_problem(full)
            if why:
                raise InputError(f"{ws}.path: {why}: {full}")
            scale = _num(sh, "scale", ws) if "scale" in sh else 1.0
            spec = mesh_from_file(name, full, mass, fr, scale=scale, where=f"{ws}.path")
        _check_physical(spec, w)
        out.append(spec)
    return out


def mesh_from_file(name, path, mass, friction=MU_TABLE, *, scale=1.0, where="path"):
    """Mesh object from an STL/OBJ file (its convex hull)."""
    import trimesh

    try:
        m = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise InputError(f"{where}: cannot read mesh {path} ({type(e).__name__})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.vertices) < 4:
        raise InputError(f"{where}: {path} holds no 3-D mesh")
    v = np.asarray(m.vertices) * scale
    with open(path, "rb") as f:
        import hashlib

        key = "file:" + hashlib.sha1(f.read()).hexdigest()[:16] + f":{scale}"
    return _from_vertices(name, "mesh", v, mass, friction, key, where=where)


def footprint_polygon(spec: ObjectSpec, n: int = 96) -> np.ndarray:
    """The true z = 0 footprint boundary ``[P, 2]`` (counter-clockwise), object frame."""
    if spec.geom == "mesh":
        return np.asarray(spec.footprint, dtype=np.float64)
    phi = 2 * np.pi * np.arange(n) / n
    if spec.geom == "box":
        a, b = spec.size[0], spec.size[1]
        return np.array([[a, b], [-a, b], [-a, -b], [a, -b]], dtype=np.float64)
    a, b = (spec.size[0], spec.size[0]) if spec.geom == "cylinder" else spec.size[:2]
    return np.stack([a * np.cos(phi), b * np.sin(phi)], -1)


def mean_distance(poly: np.ndarray, n: int = 200) -> float:
    """Mean distance from the origin over a star-shaped polygon's area (uniform pressure c), m."""
    phi = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
    rho = polygon_radius(poly, phi)
    return float(2.0 / 3.0 * np.sum(rho**3) / np.sum(rho**2))
