"""MJCF scene of one push: table, one object on support spheres, a kinematic pusher finger.

The scene (built as MJCF text and compiled with ``mujoco.MjModel.from_xml_string``):

* ``table``: plane at z = 0, friction ``mu`` (priority 1);
* ``object``: a body with joints x, y, z (slides) and yaw (hinge), ``qpos = (x, y, z - h,
  theta)``, with an explicit inertial (mass, principal inertia) and

  - the shape geom (group 0) that the finger and the cameras see; it collides with the finger
    only (contype/conaffinity 2), never with the table;
  - the table support (group 3, invisible to the cameras), the only geoms that touch the
    table (bit 1), one of two models (``scene_xml(support=...)``):

    ``"torsion"`` (default of the ``"mjx"`` variant, hence of every MJX push): ONE small sphere
    under the COM with ``condim 4`` and torsional friction ``mu c``, ``c`` the uniform-pressure
    ``tau_max / f_max`` of the true footprint (:func:`vtcm_jax.sim.objects.mean_distance`).
    MuJoCo's elliptic cone ``|f_t|^2 / mu^2 + tau^2 / (mu c)^2 <= f_n^2`` is then exactly the
    ellipsoidal limit surface of METHOD.md Sec. 4 (A14 default), with ``f_max = mu m g`` and
    ``tau_max = c f_max``.

    ``"spheres"`` (default of the ``"mujoco"`` variant, kept for its tests and the robot scene):
    ``N_SUPPORT`` spheres on equal-area cells of the footprint (two rings of equal-area sectors),
    scaled radially so that their mean distance equals the uniform-pressure ``c`` (so ``tau_max /
    f_max`` matches :func:`vtcm_jax.geometry.superquadric.friction_moment_ratio` within 2 % for the
    paper30 set). They give uniform pressure at rest and in pure translation, but not while the
    object turns: without roll/pitch the 16 normal loads are only constrained to sum to ``m g``, and
    MuJoCo's soft elliptic-cone solver shifts them (0 to 2.7x the uniform share, any ``impratio``)
    towards the spheres whose friction resists the turn. On a cylinder pushed 15 deg off its centre
    line the object then turned 2.2x slower than the sticking closed form and the wrench sat 8 %
    outside the limit surface, so the finger kept pushing at ``mu m g`` (paper30 pushes 15 deg off
    the centre line: mean force over t >= 1 s 0.99-1.00 ``mu m g`` with the spheres, 0.69-0.98 with
    the torsion support;
    tests/test_push.py::test_simulated_off_centre_disc_push_follows_the_ellipsoidal_limit_surface,
    benchmarks/validate_push.py);

* ``pusher``: the finger pad, a sphere of radius ``PUSHER_RADIUS`` at the object's centre
  height, friction ``mu_r`` (priority 2), on slide joints x, y driven by stiff position servos
  (``KP``, ``KV``, with a velocity feed-forward so that it tracks ``contact + direction speed t``
  without lag) and a free ``spin`` hinge about the horizontal axis across the push direction
  (set per push). The tactile reading is the servo force ``actuator_force`` (world x, y): the
  pad moves at constant velocity, so it equals the force of the pad on the object
  (pusher-on-object, world frame, A16 default).

  The free spin makes the pad a vertical roller: it transmits normal and lateral friction
  (``mu_r``) but no vertical friction. With a rigid pad, MuJoCo's soft contacts press the
  sliding object down through vertical friction at the finger (0.8 N on a 0.62 kg cube, 13 %
  more table friction), which neither the real finger nor the planar model does. (A mocap pad
  would avoid the servo, but its welded children do not follow it in MJX 3.17 kinematics and it
  has the same vertical-friction problem.)

Why no roll and pitch: the pusher acts at the centre height and the table friction at z = 0, a
couple of ``mu m g h`` that tilts a free body and shifts the pressure to its front. The
quasi-static planar model (METHOD.md Sec. 4) ignores tipping; without roll/pitch joints the
couple is taken by the joints (equal normal forces on the ``"spheres"`` support at rest,
checked in tests; the ``"torsion"`` support has one normal force).

Effective pair frictions: MuJoCo mixes frictions with ``max`` unless the geoms' priorities
differ, in which case the higher-priority geom's friction is used. Priorities: support spheres 2
(friction = the object's table friction, default 0.3), table 1, pad 2 (``mu_r`` = 0.5), shape
geom 0. Hence table-object = the object's ``friction`` and finger-object = ``mu_r``. Contacts
use ``condim 3`` and the elliptic cone (isotropic Coulomb friction, as in the analytic model)
with ``impratio = 10``: MuJoCo's soft friction lets a sticking contact creep under tangential
load; at the default ``impratio = 1`` a push 14 deg off a face normal drifted 3-5.5 mm from the
analytic prediction in 5 s, growing with the mass, and ``impratio = 10`` cut that to 0.4-1.3 mm
(benchmarks/validate_push.py).

Solver budget (the ``"mjx"`` models only, set by :func:`vtcm_jax.sim.rollout.make_group`):
Newton with at most ``ITERATIONS = 8`` iterations and ``LS_ITERATIONS = 10`` line-search steps
per physics step (MuJoCo's defaults are 100 and 50; CPU MuJoCo keeps them: with 8 / 10 its
solver lost the table contacts in tests/test_objects.py). MuJoCo stops early at
``tolerance = 1e-8``, a level float32 MJX never reaches, and under ``vmap`` the loop runs until
every batch element stops, so MJX ran all 100 iterations every step: 8 / 10 run the paper30
pushes 2.4x faster with the same validation figures (median position error 0.14 mm, every
force within 0.4 %), while 4 / 8 lost the finger contact on some pushes.

Two variants of the scene (same bodies and joints, so the same ``qpos``):

* ``"mujoco"`` (:func:`build_model` default): the object's true geom (box, cylinder, ellipsoid or
  convex mesh) is the shape geom. CPU MuJoCo uses it for physics checks and ray-cast images.
* ``"mjx"``: one contact geometry shared by every object, so that all objects run in ONE
  compiled MJX program (MJX compiles a program per geom-type set and per mesh, ~30 s each on a
  CPU). The body carries a box ``c_box``, a cylinder ``c_cyl``, an ellipsoid ``c_ell`` and
  ``N_WALLS`` thin boxes ``wall*``; per object the geoms that represent it sit at the body and
  the others are parked ``PARK_Z`` above it, out of the pad's reach (positions and sizes are
  model data, not program structure). Boxes, cylinders and ellipsoids use their own primitive;
  meshes whose z = 0 section is a circle (superquadrics with eps2 = 1, ax = ay) the cylinder of
  that radius and height; every other mesh (prisms, superquadric intermediates, files) the walls:
  the z = 0 section polygon (collinear vertices removed) split into ``N_WALLS`` edge segments,
  each the outer face of a box ``WALL_THICKNESS`` deep, as tall as the object. The pad sits at
  the centre height, where the surface of every object here is vertical (the superquadric's
  section at z = 0 is its widest), so it touches the same curve as on the true shape; the
  mass, inertia and supports come from the true shape in both variants. Ray-cast images always
  use the true shape (``"mujoco"`` variant, or the primitives themselves under mjx.ray).
"""

from __future__ import annotations

import numpy as np

from vtcm_jax.sim.objects import ObjectSpec, footprint_polygon, mean_distance

TIMESTEP = 0.005  # s; 20 physics steps per 0.1 s control step
N_SUPPORT = 16
SUPPORT_RADIUS = 0.002  # m
PUSHER_RADIUS = 0.005  # m (logs.DEFAULT_PUSHER_RADIUS reads old logs with this value)
PAD_MASS = 0.5  # kg; with KP: natural frequency 200 rad/s, stable at TIMESTEP (implicitfast)
KP = 20000.0  # N/m, pusher position servo
KV = 200.0  # N s/m, critical damping 2 sqrt(KP PAD_MASS)
IMPRATIO = 10.0  # friction 10x stiffer than normal: less creep at the finger (see docstring)
MU_R = 0.5
ITERATIONS, LS_ITERATIONS = 8, 10  # MJX Newton budget (see module docstring)
GROUP_SHAPE, GROUP_TABLE, GROUP_PUSHER, GROUP_SUPPORT = 0, 1, 2, 3
GROUP_HIDDEN = 4  # MJX contact geoms that the cameras must not see (walls, cylinder)
RAY_GROUPS = (1, 1, 1, 0, 0, 0)  # what the cameras see: shape, table, pusher (not the supports)
N_WALLS = 24  # wall boxes of the "mjx" contact geometry (hexagon 6 x 4, octagon 8 x 3, ...)
WALL_THICKNESS = 0.004  # m, depth of a wall box (its inner face is never touched)
PARK_Z = 5.0  # m above the object: where unused contact geoms of the "mjx" variant wait
# The ray mesh of the "mjx" variant (geom "r_mesh", cast by mjx.ray, never in contact): every
# object's mesh is padded to RAY_VERTS vertices and RAY_FACES triangles so that one program casts
# all of them. A cylinder is a RAY_SIDES-gon prism inscribed in it: radial error r (1 - cos(pi /
# RAY_SIDES)), 0.02 mm at r = 7 cm; the largest set mesh (a 12 x 24 superquadric) has 480 faces.
RAY_SIDES = 128
RAY_VERTS, RAY_FACES = 2 * RAY_SIDES + 2, 4 * RAY_SIDES  # 258, 512


def support_points(spec: ObjectSpec, n: int = N_SUPPORT) -> np.ndarray:
    """Support-sphere centres ``[n, 2]`` in the object frame (see module docstring).

    Two rings (inner n/2 - staggered by half a sector, outer n/2) of equal-area sectors of the
    star-shaped footprint; each point sits at the mean radius of its annulus, then all are scaled
    so that their mean distance equals the footprint's uniform-pressure ``c``.
    """
    poly = footprint_polygon(spec)
    from vtcm_jax.sim.objects import polygon_radius

    k = n // 2
    phi = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    rho = polygon_radius(poly, phi)
    cdf = np.concatenate([[0.0], np.cumsum(rho**2)])
    cdf /= cdf[-1]
    grid = np.concatenate([phi, [2 * np.pi]])
    pts = []
    for s0, s1, off in [(0.0, np.sqrt(0.5), 0.0), (np.sqrt(0.5), 1.0, 0.5)]:
        s = 2.0 / 3.0 * (s1**3 - s0**3) / (s1**2 - s0**2)  # area-mean radius of the annulus
        q = (np.arange(k) + 0.5 + off) / k % 1.0
        ang = np.interp(q, cdf, grid)
        r = s * polygon_radius(poly, ang)
        pts.append(np.stack([r * np.cos(ang), r * np.sin(ang)], -1))
    p = np.concatenate(pts)
    p -= p.mean(0)  # centre of pressure at the COM
    c_target = mean_distance(poly)
    return p * (c_target / np.mean(np.linalg.norm(p, axis=1)))


def bottom_height(spec: ObjectSpec) -> float:
    """Height of the object's centre (= COM) above the table when it rests on it, m."""
    if spec.geom == "mesh":
        return float(-np.min(spec.vertices[:, 2]))
    return float(spec.size[2] if spec.geom in ("box", "ellipsoid") else spec.size[1])


def contact_kind(spec: ObjectSpec) -> str:
    """Which contact geometry of the ``"mjx"`` variant stands for ``spec``: ``"box"``,
    ``"cylinder"``, ``"ellipsoid"`` or ``"walls"`` (module docstring)."""
    if spec.geom in ("box", "cylinder", "ellipsoid"):
        return spec.geom
    e1, e2, ax, ay, _ = spec.beta
    if spec.kind == "superquadric" and abs(e2 - 1.0) < 1e-9 and abs(ax - ay) < 1e-9:
        return "cylinder"
    return "walls"


def _simplify(poly: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """Drop vertices where the polygon does not turn (|sin(turn)| < tol): sections of meshes
    carry extra collinear points where the cut crosses a triangulated face."""
    while len(poly) > 3:
        a, b = np.roll(poly, 1, 0) - poly, np.roll(poly, -1, 0) - poly
        sin = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / (
            np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        k = int(np.argmin(np.abs(sin)))
        if abs(sin[k]) >= tol:
            break
        poly = np.delete(poly, k, 0)
    return poly


def wall_segments(spec: ObjectSpec, n: int = N_WALLS) -> np.ndarray:
    """The ``n`` boundary segments ``[n, 2, 2]`` (start, end; counter-clockwise, object frame)
    that the wall boxes' outer faces cover: the footprint polygon without collinear vertices;
    with more than ``n`` corners the least-turning ones are dropped (the section then loses at
    most a sliver at a nearly straight stretch), with fewer the edges are split, each into a
    number of equal parts proportional to its length (largest remainder, at least one)."""
    poly = _simplify(np.asarray(footprint_polygon(spec), dtype=np.float64))
    while len(poly) > n:  # Visvalingam: drop the corner of least triangle area
        a, b = np.roll(poly, 1, 0) - poly, np.roll(poly, -1, 0) - poly
        poly = np.delete(poly, int(np.argmin(np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))), 0)
    ends = np.roll(poly, -1, 0)
    length = np.linalg.norm(ends - poly, axis=1)
    parts = np.ones(len(poly), int)
    share = (n - len(poly)) * length / length.sum()
    parts += np.floor(share).astype(int)
    rest = n - parts.sum()
    parts[np.argsort(-(share - np.floor(share)))[:rest]] += 1
    segs = []
    for a, b, k in zip(poly, ends, parts, strict=True):  # <= n edges, host-side
        t = np.linspace(0.0, 1.0, k + 1)[:, None]
        pts = a + t * (b - a)
        segs += [(pts[j], pts[j + 1]) for j in range(k)]
    return np.asarray(segs)


def prism_mesh(ring: np.ndarray, half_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangle mesh of the prism over the convex polygon ``ring [n, 2]`` (counter-
    clockwise, m), ``|z| <= half_height``: vertices ``[2 n + 2, 3]`` (the rings, then the two cap
    centres), faces ``[4 n, 3]``."""
    n = len(ring)
    v = np.concatenate([np.c_[ring, np.full(n, -half_height)], np.c_[ring, np.full(n, half_height)],
                        [[0.0, 0.0, -half_height], [0.0, 0.0, half_height]]])
    i = np.arange(n)
    j = (i + 1) % n
    f = np.concatenate([np.c_[i, j, n + j], np.c_[i, n + j, n + i],
                        np.c_[np.full(n, 2 * n), j, i], np.c_[np.full(n, 2 * n + 1), n + i, n + j]])
    return v, f.astype(np.int32)


def _ray_placeholder() -> tuple[np.ndarray, np.ndarray]:
    """The ``"mjx"`` variant's compiled ray mesh before an object's own is put in: a 1 cm
    RAY_SIDES-gon prism (RAY_VERTS vertices, RAY_FACES faces)."""
    a = 2 * np.pi * np.arange(RAY_SIDES) / RAY_SIDES
    return prism_mesh(0.01 * np.c_[np.cos(a), np.sin(a)], 0.01)


def ray_mesh(spec: ObjectSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """The triangles that :func:`mujoco.mjx.ray` casts for ``spec``, in the object's body frame:
    ``(vertices [RAY_VERTS, 3] float32 m, faces [RAY_FACES, 3] int32)``, padded with copies of
    the first vertex and face (a repeated triangle gives the same hit). A cylinder is the
    inscribed RAY_SIDES-gon prism; a mesh is MuJoCo's own compiled mesh of the ``"mujoco"``
    variant (the triangles the host caster casts), moved into the body frame. ``None`` for boxes
    and ellipsoids (mjx.ray casts the primitives) and for meshes over the budget."""
    import mujoco

    if spec.geom in ("box", "ellipsoid"):
        return None
    if spec.geom == "cylinder":
        r, h = spec.size
        a = 2 * np.pi * np.arange(RAY_SIDES) / RAY_SIDES
        v, f = prism_mesh(r * np.c_[np.cos(a), np.sin(a)], h)
    else:
        m = build_model(spec)
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "shape")
        k = m.geom_dataid[g]
        va, nv = m.mesh_vertadr[k], m.mesh_vertnum[k]
        fa, nf = m.mesh_faceadr[k], m.mesh_facenum[k]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        v = m.mesh_vert[va:va + nv] @ R.reshape(3, 3).T + m.geom_pos[g]
        f = m.mesh_face[fa:fa + nf]
        if nv > RAY_VERTS or nf > RAY_FACES:
            return None
    v = np.concatenate([v, np.repeat(v[:1], RAY_VERTS - len(v), 0)])
    f = np.concatenate([f, np.repeat(f[:1], RAY_FACES - len(f), 0)])
    return v.astype(np.float32), f.astype(np.int32)


def _yaw_quat(a: float) -> np.ndarray:
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


def _mjx_shape_geoms(spec: ObjectSpec, common: str) -> str:
    """The shared contact geometry of the ``"mjx"`` variant (module docstring)."""
    kind = contact_kind(spec)
    h = bottom_height(spec)
    park = f"0 0 {PARK_Z}"
    hid = common.replace(f'group="{GROUP_SHAPE}"', f'group="{GROUP_HIDDEN}"')
    out = []
    # the primitives: box and ellipsoid stay visible to mjx.ray (group 0), which casts them
    size = spec.size if kind == "box" else (0.01, 0.01, 0.01)
    out.append(f'<geom name="c_box" type="box" size="{_f(size)}" '
               f'pos="{"0 0 0" if kind == "box" else park}" {common}/>')
    size = spec.size if kind == "ellipsoid" else (0.01, 0.01, 0.01)
    out.append(f'<geom name="c_ell" type="ellipsoid" size="{_f(size)}" '
               f'pos="{"0 0 0" if kind == "ellipsoid" else park}" {common}/>')
    if kind == "cylinder":
        size = spec.size if spec.geom == "cylinder" else (spec.beta[2], spec.beta[4])
    else:
        size = (0.01, 0.01)
    out.append(f'<geom name="c_cyl" type="cylinder" size="{_f(size)}" '
               f'pos="{"0 0 0" if kind == "cylinder" else park}" {hid}/>')
    if kind == "walls":
        segs = wall_segments(spec)
    else:  # parked: any valid boxes
        segs = np.tile(np.array([[[0.01, -0.01], [0.01, 0.01]]]), (N_WALLS, 1, 1))
    for i, (a, b) in enumerate(segs):
        e = b - a
        half = 0.5 * np.linalg.norm(e)
        normal = np.array([e[1], -e[0]]) / (2 * half)  # outward (counter-clockwise polygon)
        c = 0.5 * (a + b) - WALL_THICKNESS / 2 * normal
        z = 0.0 if kind == "walls" else PARK_Z
        out.append(f'<geom name="wall{i}" type="box" size="{half:.9g} {WALL_THICKNESS / 2:.9g} '
                   f'{h:.9g}" pos="{_f([c[0], c[1], z])}" '
                   f'quat="{_f(_yaw_quat(np.arctan2(e[1], e[0])))}" {hid}/>')
    # the ray mesh (module constants): the placeholder here, the object's own triangles put in
    # by vtcm_jax.sim.rollout.make_group; at the body for cylinders and meshes, else parked
    at = "0 0 0" if spec.geom not in ("box", "ellipsoid") else park
    out.append(f'<geom name="r_mesh" type="mesh" mesh="ray" pos="{at}" group="{GROUP_SHAPE}" '
               f'contype="0" conaffinity="0" rgba="0.8 0.3 0.2 1"/>')
    return "\n      ".join(out)


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _mj_camera(name, cam) -> str:
    """A MuJoCo camera equivalent to a vtcm Camera (MuJoCo looks along -z with y up)."""
    R = np.asarray(cam.R_cw, dtype=np.float64)
    pos = -R.T @ np.asarray(cam.t_cw, dtype=np.float64)
    K = np.asarray(cam.K, dtype=np.float64)
    fovy = np.degrees(2 * np.arctan(cam.height / (2 * K[1, 1])))
    return (f'<camera name="{name}" pos="{_f(pos)}" xyaxes="{_f(R[0])} {_f(-R[1])}" '
            f'fovy="{fovy:.6g}"/>')


def scene_xml(spec: ObjectSpec, *, mu_r: float = MU_R, timestep: float = TIMESTEP,
              variant: str = "mujoco", support: str | None = None) -> str:
    """MJCF text of the scene for one object at the origin (pose and pusher set at run time);
    ``variant`` ``"mujoco"`` (the true shape geom) or ``"mjx"`` (the shared contact geometry);
    ``support`` ``"torsion"`` (one COM support with torsional friction, the ``"mjx"`` default) or
    ``"spheres"`` (``N_SUPPORT`` spheres, the ``"mujoco"`` default; see the module docstring)."""
    if variant not in ("mujoco", "mjx"):
        raise ValueError(f"unknown scene variant {variant!r}")
    from vtcm_jax.geometry import camera

    h = bottom_height(spec)
    inertia = spec.inertia
    # a material, so that mjx.ray can index mat_rgba (it fails on an empty table in 3.17)
    asset, shape = '<material name="plain" rgba="1 1 1 1"/>', ""
    common = (f'group="{GROUP_SHAPE}" contype="2" conaffinity="2" condim="3" priority="0" '
              f'friction="{spec.friction:.6g} 0.005 0.0001" rgba="0.8 0.3 0.2 1"')
    if variant == "mjx":
        shape = _mjx_shape_geoms(spec, common)
        v, f = _ray_placeholder()
        asset += f'<mesh name="ray" vertex="{_f(v)}" face="{" ".join(map(str, f.ravel()))}"/>'
    elif spec.geom == "mesh":
        asset += f'<mesh name="shape" vertex="{_f(spec.vertices)}"/>'
        shape = f'<geom name="shape" type="mesh" mesh="shape" {common}/>'
    else:
        shape = f'<geom name="shape" type="{spec.geom}" size="{_f(spec.size)}" {common}/>'
    support = support or ("torsion" if variant == "mjx" else "spheres")
    if support == "torsion":
        # one support at the COM with torsional friction mu c: the ellipsoidal limit surface of
        # METHOD.md Sec. 4 with the uniform-pressure c of the true footprint (module docstring)
        c = mean_distance(footprint_polygon(spec))
        sup = (f'<geom name="support0" type="sphere" size="{SUPPORT_RADIUS}" '
               f'pos="{_f([0.0, 0.0, -h + SUPPORT_RADIUS])}" group="{GROUP_SUPPORT}" contype="1" '
               f'conaffinity="1" condim="4" priority="2" '
               f'friction="{spec.friction:.6g} {spec.friction * c:.6g} 0.0001" '
               f'rgba="0.2 0.2 0.2 1"/>')
    elif support == "spheres":
        sup = "\n".join(
            f'<geom name="support{i}" type="sphere" size="{SUPPORT_RADIUS}" '
            f'pos="{_f([p[0], p[1], -h + SUPPORT_RADIUS])}" group="{GROUP_SUPPORT}" contype="1" '
            f'conaffinity="1" condim="3" priority="2" friction="{spec.friction:.6g} 0.005 0.0001" '
            f'rgba="0.2 0.2 0.2 1"/>'
            for i, p in enumerate(support_points(spec)))
    else:
        raise ValueError(f"unknown support model {support!r}")
    cams = [_mj_camera(f"view{i}", c) for i, c in enumerate(camera.initial_view_cameras())]
    cams.append(_mj_camera("observation", camera.observation_camera()))
    return f"""<mujoco model="vtcm_push">
  <compiler angle="radian"/>
  <option timestep="{timestep}" cone="elliptic" impratio="{IMPRATIO}" integrator="implicitfast"
          gravity="0 0 -9.81"/>
  <asset>{asset}</asset>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.01" group="{GROUP_TABLE}" contype="1"
          conaffinity="1" condim="3" priority="1" friction="{spec.friction:.6g} 0.005 0.0001"
          rgba="0.6 0.6 0.6 1"/>
    {chr(10).join(cams)}
    <body name="object" pos="0 0 {h + SUPPORT_RADIUS * 0:.9g}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{spec.mass:.9g}" diaginertia="{_f(inertia)}"/>
      {shape}
      {sup}
    </body>
    <body name="pusher" pos="0 0 {h:.9g}" gravcomp="1">
      <joint name="px" type="slide" axis="1 0 0"/>
      <joint name="py" type="slide" axis="0 1 0"/>
      <joint name="spin" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="{PAD_MASS}" diaginertia="1e-7 1e-7 1e-7"/>
      <geom name="pad" type="sphere" size="{PUSHER_RADIUS}" group="{GROUP_PUSHER}" contype="2"
            conaffinity="2" condim="3" priority="2" friction="{mu_r:.6g} 0.005 0.0001"
            rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <position name="ax" joint="px" kp="{KP}" kv="{KV}"/>
    <position name="ay" joint="py" kp="{KP}" kv="{KV}"/>
  </actuator>
</mujoco>
"""


def build_model(spec: ObjectSpec, **kw):
    """Compiled ``mujoco.MjModel`` of the scene for ``spec`` (keywords of :func:`scene_xml`)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(scene_xml(spec, **kw))


# ----------------------------------------------------------------------------- ray labels
# What a camera ray's first hit is (whole-scene views, vtcm_jax.sim.views); flying pixels of the
# stereo model are labelled by vtcm_jax.sim.views as LABEL_FLYING, the arms of the robot variant
# LABEL_ROBOT (vtcm_jax.sim.robots.scene_labels).
LABEL_NONE, LABEL_OBJECT, LABEL_TABLE, LABEL_PUSHER, LABEL_FLYING, LABEL_ROBOT = 0, 1, 2, 3, 4, 5


def geom_labels(m) -> np.ndarray:
    """Label of every geom of a compiled scene ``m`` ``[ngeom + 1]`` (int8), indexed by geom id
    + 1 so that mj_multiRay's "no hit" (-1) maps to ``LABEL_NONE``: the object's geoms (body
    ``object``) ``LABEL_OBJECT``, the table ``LABEL_TABLE``, the pad (body ``pusher``)
    ``LABEL_PUSHER``."""
    import mujoco

    body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
    lab = np.full(m.ngeom + 1, LABEL_NONE, np.int8)
    lab[1:][m.geom_bodyid == body("object")] = LABEL_OBJECT
    lab[1:][m.geom_bodyid == body("pusher")] = LABEL_PUSHER
    lab[1 + mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")] = LABEL_TABLE
    return lab
