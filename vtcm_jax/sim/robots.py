"""Robot variant of the push scene (``vtcm simulate --robot ur5e-panda``): a UR5e with a Robotiq
2F-85 gripper pushes the object with a finger pad, a Panda holds the observation camera.

Robot models come from robosuite's wheel (``pip install robosuite``, the ``robots`` extra), which
bundles the UR5e, Panda and Robotiq MJCF files and meshes; they are located with
``importlib.util.find_spec`` without importing robosuite (its import pulls numba and OpenCV).
Without them
:func:`asset_dir` raises :class:`vtcm_jax.errors.InputError` naming the extra. MuJoCo
Menagerie is not used: it downloads its models at run time.

Units m, kg, N, s, rad; world frame as in :mod:`vtcm_jax.sim.scene` (table z = 0, z up, the
object starts at the origin).

Scene (built with ``mujoco.MjSpec``):

* table, object, its torsion support, the three initial-view cameras and every contact setting
  (elliptic cone, ``impratio``, priorities, frictions, timestep 5 ms, ``implicitfast``) are
  those of :func:`vtcm_jax.sim.scene.scene_xml` (``"mujoco"`` variant, the true shape geom),
  parsed into the spec; its free-floating pusher (slides, servos) and its world-fixed
  observation camera are deleted;
* UR5e (robosuite ``robots/ur5e/robot.xml``) on the table at ``UR5E_BASE``, facing -y; its
  torque motors are turned into joint position servos (``UR5E_KP``, MuJoCo's ``dampratio = 1``
  damping, force limits = the motors' torque limits), joints get the rotor inertia
  ``ARMATURE``, every body gravity compensation (``gravcomp = 1``, the controller's gravity
  feed-forward). The Robotiq 2F-85 (``grippers/robotiq_gripper_85.xml``) is attached rigidly
  at the flange, open: its joints, tendons and actuators are removed (it is never actuated) and
  its duplicate mesh name fixed. The tactile finger is the pad of the MJX scene, a sphere of
  ``PUSHER_RADIUS`` with friction ``mu_r`` on a free ``spin`` hinge (a vertical roller, see
  :mod:`vtcm_jax.sim.scene`), ``PAD_DROP`` below robosuite's grip site between the fingertips;
  the tool points straight down and its centre is the site ``tip``;
* Panda (robosuite ``robots/panda/robot.xml``) at ``PANDA_BASE``, facing +y, position servos
  (``PANDA_KP``), gravity compensation; the observation camera is robosuite's ``eye_in_hand``
  mount on its hand (5 cm off the flange axis, looking along the approach axis), with the 64 x
  64 intrinsics of :func:`vtcm_jax.geometry.camera.observation_camera`. Per push the arm is posed by
  inverse kinematics so that this camera has the pose of the MJX scene's observation camera
  (:func:`vtcm_jax.geometry.camera.observation_camera` of the object start, reached within 1e-6 m),
  and
  its servos hold it.

Every robot geom (links and gripper; the visual-only meshes are dropped unless ``visual=True``,
as no GL renderer uses them) has ``contype = conaffinity = 0`` and geom group ``GROUP_ROBOT`` =
5: nothing of the robots collides. The rays see each link as the convex hull of
``HULL_VERTS`` of its mesh's vertices (:func:`_hull_mesh`; its inertia is kept), which costs a
quarter of robosuite's meshes on the device at an IoU of 0.98 of the robot's pixels. Oracle
initial views' rays (groups 0-2,
:data:`vtcm_jax.sim.scene.RAY_GROUPS`) see the object, the table and the pad, as in the MJX
scene; realistic initial views (:func:`cast_views`) and the push images' rays also see the
robots (:data:`ARM_RAY_GROUPS`). Before segmentation the robots' own pixels are removed from the
initial views by ray casting the robot model alone at the logged joints (:func:`self_filter`,
as a robot's self-filter does). In the push images the gripper and
wrist above the pad hide part of the object (a quarter to two thirds of its pixels in the
pushes tried), and each log holds the joint path (``robot_joints``) from which
:func:`arm_masks` masks them out of the likelihood. The pad is the only robot geom that
touches anything (the object's shape geom, contact bit 2).

Cartesian controller (UR5e), run at every 5 ms physics step (the logs stay at 10 Hz): the
desired pad centre is ``start + direction * speed * t`` (``start`` = contact point minus
``PUSHER_RADIUS`` along the push, at the object's centre height) with the tool orientation held;
the 6-D task error (position error of the actual ``tip`` plus ``CART_GAIN``, orientation error
times ``ROT_GAIN``, plus the path velocity) goes through the damped least-squares inverse of the
site Jacobian (``mj_jacSite``, damping ``DLS_DAMPING``) to joint velocities, which are integrated
to the joint position targets of the servos (with the velocity feed-forward ``kv qd / kp``).
Because the feedback uses the actual tip, the integrated targets absorb the arm's deflection
under the pushing force (integral action). The Panda's targets stay at its IK pose.

Tactile reading: the force of the pad on the object, summed over their contacts with
``mj_contactForce`` and rotated to the world frame, (x, y), averaged over the 20 physics steps
of each 0.1 s control step: the same quantity, frame and timing as the MJX scene's servo force.

What differs from the MJX scene: CPU MuJoCo (``mj_step1`` / ``mj_step2``, float64), one push at
a time, no batching; the pad is carried by a real arm with finite stiffness and a feedback
controller instead of stiff slide servos (the pad follows the path within 0.06 mm once under
way, 1.3 mm at the start, see below); the force is a contact force instead of a servo force;
images are cast from the Panda-held camera (its pose, logged as ``observation``, is the IK
result); the three initial views are the MJX scene's world-fixed cameras (two of them lie
0.98 m from the Panda's base, beyond its 0.855 m reach).

Tracking, force and timing figures (tests/sim/test_robots.py checks the bounds) are in
benchmarks/README.md, "Figures moved from docstrings".

MJX: :mod:`vtcm_jax.sim.robot_mjx` runs this push as one batched MJX program (the same
controller in JAX, the ``"mjx"`` variant of the object's scene), the default of ``vtcm simulate
--robot ur5e-panda``; this module is its CPU MuJoCo reference (``--engine mujoco``), one push a
fraction of a second with nothing to compile.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from scipy import ndimage

from vtcm_jax.errors import InputError
from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.geometry.rotations import yaw_quat
from vtcm_jax.io.logs import CAMERA_NAMES, CameraRecord, Interaction
from vtcm_jax.sim import rollout, scene, sensors, views
from vtcm_jax.sim.objects import ObjectSpec, box

ROBOT_CHOICES = ("none", "ur5e-panda")
MISSING = ("the ur5e-panda variant needs robot models: pip install robosuite (the robots "
           "extra: pip install '.[robots]' in a clone; robosuite bundles UR5e, Panda and Robotiq)")
FILES = {"ur5e": "robots/ur5e/robot.xml", "panda": "robots/panda/robot.xml",
         "gripper": "grippers/robotiq_gripper_85.xml"}

GROUP_ROBOT = 5  # geom group of every robot geom
# what the push images see: the scene's ray groups and the robots, whose arm hides part of the
# object (masked from the logged joint path, :func:`arm_masks`); the initial views see no robot
ARM_RAY_GROUPS = tuple(int(g or i == GROUP_ROBOT) for i, g in enumerate(scene.RAY_GROUPS))
ROBOT_ONLY = tuple(int(i == GROUP_ROBOT) for i in range(6))
ARM_MARGIN_PX = 1  # px, the arm's mask grown by this (pixel centres grazing its rim)
UR5E_BASE = (0.0, 0.55, 0.0)  # m, on the table, facing -y
UR5E_YAW = -np.pi / 2
PANDA_BASE = (0.0, -0.80, 0.0)  # m, facing +y (behind the observation camera)
PANDA_YAW = np.pi / 2
ARMATURE = 0.1  # kg m^2, reflected rotor inertia per joint (both arms)
UR5E_KP = (2000.0,) * 3 + (500.0,) * 3  # N m / rad, joint position servos
PANDA_KP = (2000.0,) * 4 + (500.0,) * 3
UR5E_HOME = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)  # tool down, elbow up (IK start)
PANDA_HOME = (0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785)  # IK start and null-space posture
PAD_DROP = 0.01  # m, pad centre below robosuite's grip site (between the open fingertips)
PAD_MASS = 0.02  # kg
CART_GAIN = 10.0  # 1/s, position error feedback of the Cartesian controller
ROT_GAIN = 10.0  # 1/s, orientation error feedback
DLS_DAMPING = 1e-3  # damped least squares (m, rad)
SETTLE = 20  # physics steps before the push (0.1 s)
# vertices of each robot link's ray-cast hull (:func:`_hull_mesh`): the fewest whose robot
# pixels keep an IoU >= 0.98 with robosuite's meshes (benchmarks/choose_hull.py, held-out objects)
HULL_VERTS = 48


def asset_dir() -> str:
    """robosuite's ``models/assets`` folder, found without importing robosuite; raises
    :class:`InputError` (:data:`MISSING`) when robosuite or one of its robot files is absent."""
    spec = importlib.util.find_spec("robosuite")
    locs = list(spec.submodule_search_locations or []) if spec is not None else []
    for loc in locs:
        root = os.path.join(loc, "models", "assets")
        if all(os.path.isfile(os.path.join(root, f)) for f in FILES.values()):
            return root
    raise InputError(MISSING)


def _absolute_meshes(spec, folder: str) -> None:
    for mesh in spec.meshes:
        if mesh.file and not os.path.isabs(mesh.file):
            mesh.file = os.path.join(folder, mesh.file)


def _robot_spec(root: str, name: str, kp, *, visual: bool, hull_verts: int | None):
    """One arm's spec: non-colliding geoms in GROUP_ROBOT, position servos, gravcomp."""

    path = os.path.join(root, FILES[name])
    s = mujoco.MjSpec.from_file(path)
    _absolute_meshes(s, os.path.dirname(path))
    for cam in list(s.cameras):
        s.delete(cam)
    _strip(s, visual=visual, hull_verts=hull_verts)
    for b in s.bodies:
        b.gravcomp = 1.0
    for j in s.joints:
        j.armature = ARMATURE
    for a, k in zip(s.actuators, kp, strict=True):
        tau = tuple(a.ctrlrange)
        a.set_to_position(kp=k, dampratio=1.0)
        a.ctrllimited = 0
        a.forcelimited = 1
        a.forcerange = tau
    return s


def _strip(s, *, visual: bool, hull_verts: int | None) -> None:
    """Make every geom of ``s`` non-colliding and put it in GROUP_ROBOT; without ``visual`` drop
    the visual-only meshes (they serve no purpose without a GL renderer). The collision meshes,
    which the rays see, become their :func:`_hull_mesh` of ``hull_verts`` (None: as loaded)."""
    used, hull = set(), set()
    for g in list(s.geoms):
        visual_only = g.contype == 0 and g.conaffinity == 0
        if not visual and visual_only and g.meshname:
            s.delete(g)
            continue
        g.contype, g.conaffinity, g.group = 0, 0, GROUP_ROBOT
        if g.meshname:
            used.add(g.meshname)
            if not visual_only:
                hull.add(g.meshname)
    for mesh in list(s.meshes):
        if mesh.name not in used:
            s.delete(mesh)
    if hull_verts is None:
        return
    # the hulls are for the rays: bodies whose inertia came from their geoms keep it
    m = s.copy().compile()  # (a compiled spec keeps its meshes' file data)
    for b in s.bodies:
        if b.name != "world" and not b.explicitinertial and b.first_geom() is not None:
            i = m.body(b.name)
            b.explicitinertial = True
            b.mass, b.ipos, b.iquat, b.inertia = (float(i.mass[0]), i.ipos.copy(),
                                                  i.iquat.copy(), i.inertia.copy())
    for mesh in s.meshes:
        if mesh.name in hull:
            _hull_mesh(mesh, hull_verts)


def _hull_mesh(mesh, k: int) -> None:
    """Replace a spec mesh loaded from a file by the convex hull of at most ``k`` of its
    vertices: qhull stopped after ``k`` vertices (``TA``), each the farthest outside the hull so
    far, so the result lies inside the link's hull. The links are convex or nearly so; mjx.ray
    tests every triangle of every mesh for every pixel, and this cuts the 6,074 triangles of
    the links near the camera to 1,012 (48 vertices)."""
    verts, faces = _hull(mesh.file, tuple(float(x) for x in mesh.scale), k)
    mesh.file = ""
    mesh.scale = [1.0, 1.0, 1.0]
    mesh.usernormal, mesh.userfacenormal = [], []
    mesh.usertexcoord, mesh.userfacetexcoord = [], []
    mesh.uservert, mesh.userface = verts, faces


@functools.cache
def _hull(file: str, scale: tuple, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [3 NV] float64, faces [3 NF] int32)``, flat, of :func:`_hull_mesh`: every
    object's scene has the same robots, so each link's file is read and hulled once."""
    import trimesh
    from scipy.spatial import ConvexHull

    v = np.asarray(trimesh.load(file, force="mesh").vertices, np.float64) * np.asarray(scale)
    if len(v) > k:
        v = v[ConvexHull(v, qhull_options=f"Qt TA{k - 4}").vertices]
    h = trimesh.convex.convex_hull(v)  # outward-oriented faces
    return np.asarray(h.vertices, np.float64).ravel(), np.asarray(h.faces, np.int32).ravel()


def _gripper_spec(root: str, *, visual: bool, hull_verts: int | None):

    path = os.path.join(root, FILES["gripper"])
    with open(path) as f:
        text = f.read()
    # robosuite's file names the base-link mesh twice (the second points at a missing .stl)
    dup = ('<mesh name="robotiq_arg2f_base_link" '
           'file="meshes/robotiq_85_gripper/robotiq_arg2f_base_link_vis.stl" />')
    text = text.replace(dup, "")
    s = mujoco.MjSpec.from_string(text)
    _absolute_meshes(s, os.path.dirname(path))
    for group in (s.sensors, s.actuators, s.tendons, s.joints):  # a rigid, open gripper
        for x in list(group):
            s.delete(x)
    _strip(s, visual=visual, hull_verts=hull_verts)
    for b in s.bodies:
        b.gravcomp = 1.0
    return s


def scene_spec(obj: ObjectSpec, *, mu_r: float = scene.MU_R, visual: bool = False,
               variant: str = "mujoco", hull_verts: int | None = HULL_VERTS):
    """The robot scene's ``mujoco.MjSpec`` for ``obj`` (module docstring); ``variant`` of the
    object's scene (:func:`vtcm_jax.sim.scene.scene_xml`): ``"mujoco"`` (the true shape; CPU
    MuJoCo) or ``"mjx"`` (the shared contact geometry). Both stand on the torsion support, the
    ellipsoidal limit surface of the MJX scene (see :mod:`vtcm_jax.sim.scene`). ``hull_verts``:
    the robots' ray-cast link meshes as hulls of this many vertices (None: robosuite's meshes)."""
    root = asset_dir()
    s = mujoco.MjSpec.from_string(scene.scene_xml(obj, mu_r=mu_r, variant=variant,
                                                  support="torsion"))
    for a in list(s.actuators):  # the free pusher's servos, then the pusher
        s.delete(a)
    s.delete(s.body("pusher"))
    s.delete(s.camera("observation"))

    ur = _robot_spec(root, "ur5e", UR5E_KP, visual=visual, hull_verts=hull_verts)
    grip = _gripper_spec(root, visual=visual, hull_verts=hull_verts)
    flange = ur.body("right_hand").add_frame()
    flange.attach_body(grip.body("robotiq_85_adapter_link"), "gripper/", "")
    eef = ur.body("gripper/eef")
    eef.add_site(name="tip", pos=[0, 0, PAD_DROP], size=[0.003, 0, 0], group=GROUP_ROBOT)
    pad = eef.add_body(name="pad_body", pos=[0, 0, PAD_DROP], gravcomp=1.0)
    pad.add_joint(name="spin", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1, 0, 0])
    pad.add_geom(name="pad", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[scene.PUSHER_RADIUS, 0, 0],
                 group=scene.GROUP_PUSHER, contype=2, conaffinity=2, condim=3, priority=2,
                 friction=[mu_r, 0.005, 0.0001], rgba=[0.2, 0.4, 0.9, 1])
    # a roller of tiny inertia about the spin axis (see scene docstring)
    pad.explicitinertial = True
    pad.mass, pad.inertia = PAD_MASS, [1e-7, 1e-7, 1e-7]

    panda = _robot_spec(root, "panda", PANDA_KP, visual=visual, hull_verts=hull_verts)
    hand = panda.body("right_hand")
    obs = cam_mod.observation_camera()
    fovy = float(np.degrees(2 * np.arctan(obs.height / (2 * float(obs.K[1, 1])))))
    quat = [0.0, 0.707108, 0.707108, 0.0]  # robosuite's eye_in_hand mount
    hand.add_camera(name="observation", pos=[0.05, 0, 0], quat=quat, fovy=fovy)
    hand.add_site(name="camera", pos=[0.05, 0, 0], quat=quat, size=[0.003, 0, 0],
                  group=GROUP_ROBOT)

    s.attach(ur, prefix="ur5e/", frame=s.worldbody.add_frame(pos=list(UR5E_BASE),
                                                            quat=yaw_quat(UR5E_YAW)))
    s.attach(panda, prefix="panda/", frame=s.worldbody.add_frame(pos=list(PANDA_BASE),
                                                                quat=yaw_quat(PANDA_YAW)))
    return s


class RobotIds:
    """Indices of a compiled robot scene ``m`` that the controllers need (either variant)."""

    def __init__(self, m):
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
        sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
        self.obj_q = np.array([m.jnt_qposadr[jid(n)] for n in ("x", "y", "z", "yaw")])
        self.obj_v = np.array([m.jnt_dofadr[jid(n)] for n in ("x", "y", "z", "yaw")])
        self.spin = jid("ur5e/spin")
        self.pad_geom = gid("ur5e/pad")
        self.tip, self.cam_site = sid("ur5e/tip"), sid("panda/camera")
        self.tip_body = int(m.site_bodyid[self.tip])
        self.cam_body = int(m.site_bodyid[self.cam_site])

        def arm(prefix, n):
            js = [j for j in range(m.njnt)
                  if m.joint(j).name.startswith(prefix) and j != self.spin]
            assert len(js) == n, (prefix, len(js))
            acts = [next(a for a in range(m.nu) if m.actuator_trnid[a, 0] == j) for j in js]
            lo, hi = m.jnt_range[js, 0].copy(), m.jnt_range[js, 1].copy()
            free = ~m.jnt_limited[js].astype(bool)
            return (np.array([m.jnt_qposadr[j] for j in js]),
                    np.array([m.jnt_dofadr[j] for j in js]), np.array(acts),
                    np.where(free, -np.inf, lo), np.where(free, np.inf, hi))

        self.ur_q, self.ur_v, self.ur_act, self.ur_lo, self.ur_hi = arm("ur5e/", 6)
        self.pa_q, self.pa_v, self.pa_act, self.pa_lo, self.pa_hi = arm("panda/", 7)
        # feed-forward kv / kp of each servo (biasprm = (0, -kp, -kv))
        self.lead = m.actuator_biasprm[:, 2] / m.actuator_biasprm[:, 1]
        # the tool orientation held during pushes: the UR5e's tool-down home pose
        d = mujoco.MjData(m)
        d.qpos[self.ur_q] = UR5E_HOME
        d.qpos[self.pa_q] = PANDA_HOME
        mujoco.mj_kinematics(m, d)
        self.tool_R = _nearest_down(d.site_xmat[self.tip].reshape(3, 3).copy())


class RobotScene(RobotIds):
    """A compiled robot scene for one object (CPU MuJoCo), with the ids the controller needs."""

    def __init__(self, obj: ObjectSpec, *, mu_r: float = scene.MU_R, visual: bool = False):

        self.obj = obj
        self.mu_r = mu_r
        self.model = m = scene_spec(obj, mu_r=mu_r, visual=visual).compile()
        super().__init__(m)
        self.data = mujoco.MjData(m)
        self.height = scene.bottom_height(obj)
        self.shape_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "shape")
        self.data.qpos[self.ur_q] = UR5E_HOME
        self.data.qpos[self.pa_q] = PANDA_HOME
        mujoco.mj_kinematics(m, self.data)


def _nearest_down(R):
    """The rotation with z exactly down nearest to ``R`` (keeps R's heading)."""
    x = R[:, 0] - R[2, 0] * np.array([0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], 1)


def _rot_error(R, R_d):
    """Orientation error (world axis-angle, small-angle) taking R to R_d."""
    return 0.5 * (np.cross(R[:, 0], R_d[:, 0]) + np.cross(R[:, 1], R_d[:, 1])
                  + np.cross(R[:, 2], R_d[:, 2]))


def solve_ik(rs: RobotScene, site: int, qadr, vadr, pos, R, *, q0, posture=None,
             iters: int = 300, tol: float = 1e-9) -> np.ndarray:
    """Joint positions putting ``site`` at ``pos [3]`` with orientation ``R [3,3]`` (world),
    starting from ``q0``: damped least squares on a scratch MjData (kinematics only), with an
    optional null-space pull toward ``posture`` (redundant arms). Raises RuntimeError when the
    pose is out of reach."""

    m = rs.model
    d = mujoco.MjData(m)
    d.qpos[:] = rs.data.qpos
    q = np.array(q0, np.float64)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    jnt = [int(np.flatnonzero(m.jnt_qposadr == a)[0]) for a in qadr]
    lo, hi = m.jnt_range[jnt, 0], m.jnt_range[jnt, 1]
    free = ~m.jnt_limited[jnt].astype(bool)
    lo, hi = np.where(free, -np.inf, lo), np.where(free, np.inf, hi)
    for _ in range(iters):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        e = np.concatenate([pos - d.site_xpos[site],
                            _rot_error(d.site_xmat[site].reshape(3, 3), R)])
        if e @ e < tol**2:
            return q
        mujoco.mj_jacSite(m, d, jacp, jacr, site)
        J = np.vstack([jacp[:, vadr], jacr[:, vadr]])
        JJ = J @ J.T + 1e-6 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJ, e)
        if posture is not None and e @ e > 1e-8:  # the pull only far from the goal
            N = np.eye(len(q)) - J.T @ np.linalg.solve(JJ, J)
            dq += 0.1 * N @ (np.asarray(posture) - q)
        step = np.max(np.abs(dq))
        q = np.clip(q + dq * min(1.0, 0.3 / max(step, 1e-12)), lo, hi)
    raise RuntimeError(f"inverse kinematics did not converge (error {np.linalg.norm(e):.3g})")


def camera_pose(rs: RobotScene, target=(0.0, 0.0)):
    """Panda joints that put the hand camera at the observation camera's pose for ``target``
    and the resulting :class:`vtcm_jax.geometry.camera.Camera` (from the reached site pose)."""

    cam = cam_mod.observation_camera(tuple(float(v) for v in target))
    q = solve_ik(rs, rs.cam_site, rs.pa_q, rs.pa_v, np.asarray(cam.position, np.float64),
                 site_rotation(cam), q0=PANDA_HOME, posture=PANDA_HOME)
    return q, cam


def site_rotation(cam) -> np.ndarray:
    """World rotation ``[3, 3]`` of a MuJoCo camera site (x right, y up, looking along -z) with
    the view of ``cam`` (OpenCV: x right, y down, looking along +z); the inverse of
    :func:`camera_from_site`."""
    Rcw = np.asarray(cam.R_cw, np.float64)
    return np.stack([Rcw[0], -Rcw[1], -Rcw[2]], 1)


class RobotPush(NamedTuple):
    """What one robot push recorded."""
    poses: np.ndarray  # [T+1, 3] object (x, y, theta)
    forces: np.ndarray  # [T, 2] mean force of the pad on the object during step k, world, N
    pusher: np.ndarray  # [T+1, 3] pad centre, world
    qpos: np.ndarray  # [T+1, nq] full state after each control step
    target: np.ndarray  # [T+1, 3] desired pad centre
    tip_error: np.ndarray  # [n_physics] |actual - desired| pad centre at each physics step, m
    camera: object  # geometry.camera.Camera: the Panda-held observation camera at the start
    camera_drift: float  # max displacement of the Panda camera site during the push, m


def contact_force(rs: RobotScene) -> np.ndarray:
    """Force of the pad on the object (world, [3]) summed over their current contacts."""

    m, d = rs.model, rs.data
    f6 = np.zeros(6)
    total = np.zeros(3)
    for i in range(d.ncon):
        c = d.contact[i]
        g = (c.geom1, c.geom2)
        if g == (rs.pad_geom, rs.shape_geom) or g == (rs.shape_geom, rs.pad_geom):
            mujoco.mj_contactForce(m, d, i, f6)
            fw = c.frame.reshape(3, 3).T @ f6[:3]  # on geom2, from geom1 (normal 1 -> 2)
            total += fw if c.geom2 == rs.shape_geom else -fw
    return total


def push(rs: RobotScene, pose0, contact, direction, *, speed: float = 0.025,
         duration: float = 5.0, dt: float = rollout.DT, object_present: bool = True,
         start=None) -> RobotPush:
    """Run one push in CPU MuJoCo (module docstring). ``object_present=False`` parks the
    object 1 m away (controller tracking checks); ``start`` overrides the pad's start centre
    (default: ``contact - PUSHER_RADIUS direction`` at the object's centre height)."""

    m, d = rs.model, rs.data
    h = float(m.opt.timestep)
    n_sub = int(round(dt / h))
    steps = int(round(duration / dt))
    direction = np.asarray(direction, np.float64)
    direction = direction / np.linalg.norm(direction)
    if start is None:
        c = np.asarray(contact, np.float64)
        start = np.array([*(c - scene.PUSHER_RADIUS * direction), rs.height])
    start = np.asarray(start, np.float64)
    vel = np.array([*(direction * speed), 0.0])

    mujoco.mj_resetData(m, d)
    pose0 = np.asarray(pose0, np.float64)
    d.qpos[rs.obj_q] = [pose0[0], pose0[1], 0.0, pose0[2]]
    if not object_present:
        d.qpos[rs.obj_q[:2]] += [1.0, 1.0]
    q_pa, _ = camera_pose(rs, pose0[:2])
    d.qpos[rs.pa_q] = q_pa
    q_ur = solve_ik(rs, rs.tip, rs.ur_q, rs.ur_v, start, rs.tool_R, q0=UR5E_HOME)
    d.qpos[rs.ur_q] = q_ur
    # the spin hinge's axis: horizontal, across the push, in the pad's (tool) frame
    m.jnt_axis[rs.spin] = rs.tool_R.T @ np.array([-direction[1], direction[0], 0.0])
    d.ctrl[rs.pa_act] = q_pa
    q_des = q_ur.copy()
    d.ctrl[rs.ur_act] = q_des
    mujoco.mj_forward(m, d)
    cam0 = d.site_xpos[rs.cam_site].copy()
    camera = site_camera(rs, d)

    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    lam = DLS_DAMPING**2 * np.eye(6)
    lead = rs.lead[rs.ur_act]

    def physics_step(x_d, v_d):
        nonlocal q_des
        mujoco.mj_step1(m, d)  # kinematics, Jacobians, contacts of the current state
        x = d.site_xpos[rs.tip]
        R = d.site_xmat[rs.tip].reshape(3, 3)
        mujoco.mj_jacSite(m, d, jacp, jacr, rs.tip)
        J = np.vstack([jacp[:, rs.ur_v], jacr[:, rs.ur_v]])
        v = np.concatenate([v_d + CART_GAIN * (x_d - x), ROT_GAIN * _rot_error(R, rs.tool_R)])
        qd = J.T @ np.linalg.solve(J @ J.T + lam, v)
        q_des = q_des + qd * h
        d.ctrl[rs.ur_act] = q_des + lead * qd
        mujoco.mj_step2(m, d)
        return np.linalg.norm(x - x_d)  # actual vs desired at the step's start

    for _ in range(SETTLE):  # hold the start pose, the pad just touching
        physics_step(start, np.zeros(3))

    q_log = [d.qpos.copy()]
    forces, errs, drift = [], [], 0.0
    for k in range(steps):
        acc = np.zeros(3)
        for j in range(n_sub):
            t = (k * n_sub + j) * h  # the path at the start of this physics step
            errs.append(physics_step(start + vel * t, vel))
            acc += contact_force(rs)
        forces.append(acc[:2] / n_sub)
        q_log.append(d.qpos.copy())
        drift = max(drift, float(np.linalg.norm(d.site_xpos[rs.cam_site] - cam0)))
    qpos = np.asarray(q_log)
    pusher = np.empty((steps + 1, 3))
    dd = mujoco.MjData(m)
    for i, q in enumerate(qpos):  # pad centre of each logged state
        dd.qpos[:] = q
        mujoco.mj_kinematics(m, dd)
        pusher[i] = dd.site_xpos[rs.tip]
    poses = qpos[:, rs.obj_q[[0, 1, 3]]]
    target = start + vel * (np.arange(steps + 1) * dt)[:, None]
    return RobotPush(poses, np.asarray(forces), pusher, qpos, target, np.asarray(errs), camera,
                     drift)


def site_camera(rs: RobotScene, d):
    """The :class:`vtcm_jax.geometry.camera.Camera` at the Panda's camera site in ``d`` (after
    kinematics), with the observation camera's intrinsics and depth range."""
    return camera_from_site(d.site_xpos[rs.cam_site], d.site_xmat[rs.cam_site].reshape(3, 3))


def camera_from_site(pos, R_site):
    """The observation Camera (its intrinsics and depth range) at a camera site's world
    position ``pos [3]`` and rotation ``R_site [3, 3]`` (MuJoCo camera: x right, y up, looks
    -z)."""
    obs = cam_mod.observation_camera()
    R_site = np.asarray(R_site, np.float64)
    R_cw = np.stack([R_site[:, 0], -R_site[:, 1], -R_site[:, 2]])
    t_cw = -R_cw @ np.asarray(pos, np.float64)
    return cam_mod.make_camera(obs.K, R_cw, t_cw, height=obs.height, width=obs.width,
                               z_near=obs.z_near, z_far=obs.z_far)


def depth_images(rs: RobotScene, qpos, cams, *, arm: bool = False) -> np.ndarray:
    """Camera-frame depth ``[F, H, W]`` (float32, m, 0 where the first hit is not the object's
    shape geom) of the states ``qpos [F, nq]``, by ``mj_multiRay`` through the pixel centres of
    ``cams`` (one Camera for every frame, or a list of F); rays see geom groups
    :data:`vtcm_jax.sim.scene.RAY_GROUPS` (object, table, pad) and, with ``arm``, the robots
    (:data:`ARM_RAY_GROUPS`: where the arm is in front, the object is hidden)."""

    return rollout.ray_depth(rs.model, mujoco.MjData(rs.model), rs.shape_geom, qpos, cams,
                             ARM_RAY_GROUPS if arm else scene.RAY_GROUPS)


def joint_path(rs: RobotScene, qpos) -> np.ndarray:
    """The robots' joints ``[F, 13]`` (rad: the UR5e's 6, then the Panda's 7) of the states
    ``qpos [F, nq]``: what a log's ``robot_joints`` holds."""
    return np.asarray(qpos)[:, np.concatenate([rs.ur_q, rs.pa_q])].astype(np.float32)


def arm_masks(joints, cam, *, margin_px: int = ARM_MARGIN_PX) -> np.ndarray:
    """Pixels ``[F, H, W]`` (bool) of camera ``cam`` that the robots cover at the logged
    joints ``joints [F, 13]`` (rad, :func:`joint_path`): the robot model alone ray cast at each
    state, as a robot's self-filter renders its own model, grown by ``margin_px``. Needs the
    robot models (``pip install robosuite``, the ``robots`` extra); the object plays no part."""
    joints = np.asarray(joints, np.float64)
    rs = _scene_cached(_MASK_OBJECT, scene.MU_R, False)
    q = np.tile(rs.data.qpos, (len(joints), 1))
    q[:, rs.ur_q], q[:, rs.pa_q] = joints[:, :len(rs.ur_q)], joints[:, len(rs.ur_q):]
    geoms, _ = rollout.ray_hits(rs.model, mujoco.MjData(rs.model), q, cam, ROBOT_ONLY)
    if margin_px <= 0:
        return geoms >= 0
    square = np.ones((1, 2 * margin_px + 1, 2 * margin_px + 1), bool)  # per frame, not across
    return ndimage.binary_dilation(geoms >= 0, structure=square)


def scene_labels(rs: RobotScene) -> np.ndarray:
    """:func:`vtcm_jax.sim.scene.geom_labels` of the robot scene: object, table, the pad
    ``LABEL_PUSHER`` and every other robot geom ``LABEL_ROBOT``."""
    lab = scene.geom_labels(rs.model)
    lab[1:][rs.model.geom_group == GROUP_ROBOT] = scene.LABEL_ROBOT
    lab[1 + rs.pad_geom] = scene.LABEL_PUSHER
    return lab


def cast_views(rs: RobotScene, pose0, joints, cams, *, mode: str = "scene") -> views.Views:
    """Whole-scene depth and labels of the views ``cams`` (a list of Cameras of one size) with
    the object at ``pose0 = (x, y, theta)`` resting on the table and the robots at ``joints
    [13]`` (rad, :func:`joint_path` order): table, object, the pad and the arms wherever the
    rays meet them first (:func:`vtcm_jax.sim.views.cast_scene`)."""
    joints = np.asarray(joints, np.float64)
    q = rs.model.qpos0.copy()
    q[rs.obj_q] = [pose0[0], pose0[1], 0.0, pose0[2]]
    q[rs.ur_q], q[rs.pa_q] = joints[:len(rs.ur_q)], joints[len(rs.ur_q):]
    return views.cast_scene(rs.model, mujoco.MjData(rs.model), q, cams, scene_labels(rs),
                            ARM_RAY_GROUPS, mode=mode)


def self_filter(depth, joints, cams, *, margin_px: int = ARM_MARGIN_PX) -> np.ndarray:
    """Depth views ``[V, H, W]`` (m) with the robots' pixels set to 0 (no return): the robot
    model alone ray cast at ``joints [13]`` (rad) through each of ``cams`` (:func:`arm_masks`),
    as a robot's self-filter removes its own body from its depth images before segmentation."""
    depth = np.array(depth, np.float32)
    joints = np.asarray(joints, np.float64)[None]
    for v, cam in enumerate(cams):  # three views
        depth[v][arm_masks(joints, cam, margin_px=margin_px)[0]] = 0.0
    return depth


def realistic_cloud(depth, joints, cams, key, *, n_points: int) -> np.ndarray:
    """The object's cloud of raw robot-scene views ``depth [V, H, W]``: self-filtered at the
    robots' ``joints [13]`` (:func:`self_filter`), then segmented
    (:func:`vtcm_jax.shape.segmentation.object_cloud`)."""
    from vtcm_jax.shape.segmentation import object_cloud

    return object_cloud(cams, self_filter(depth, joints, cams), key, n_points=n_points)


_SCENES: dict = {}  # the last few compiled scenes, by object spec
_MASK_OBJECT = box("mask", (0.01, 0.01, 0.01), 0.1)  # arm_masks' scene: the object is not seen


def scene_of(obj: ObjectSpec) -> RobotScene:
    """The compiled CPU robot scene of ``obj`` (cached: the last few objects)."""
    return _scene_cached(obj, scene.MU_R, False)


def _scene_cached(obj: ObjectSpec, mu_r: float, visual: bool) -> RobotScene:
    key = (rollout.spec_key(obj), mu_r, visual)
    if key not in _SCENES:
        while len(_SCENES) >= 4:
            _SCENES.pop(next(iter(_SCENES)))
        _SCENES[key] = RobotScene(obj, mu_r=mu_r, visual=visual)
    return _SCENES[key]


def run_pushes(specs, pushes, *, key, duration=5.0, dt=rollout.DT, speed=0.025,
               images: bool = True, sigma_force=0.0, sigma_depth=0.0, n_points=2000,
               progress=None, visual: bool = False, perception: str = "oracle",
               force_sensor: sensors.ForceSensorParams | None = None, arm_in_view: bool = True,
               **_ignored):
    """As :func:`vtcm_jax.sim.dataset.run_pushes` for the robot scene: yields ``(push,
    Interaction)`` one push at a time (CPU MuJoCo, no batches; a ``batch`` keyword is
    accepted and ignored). One scene is compiled per object. ``key`` drives the sensor noise and the
    cloud subsampling. ``force_sensor``: as in the MJX runner (approach and retreat windows logged,
    readings untared). ``perception``: ``"oracle"`` (the object's pixels only) or
    ``"realistic"``: the whole scene, arms included, at the push's first state
    (:func:`cast_views`), read by the ZED 2i stereo model and logged raw; the cloud is their
    :func:`realistic_cloud` (self-filtered, segmented). ``arm_in_view``
    (default): the push images see the arm, which hides part of the object; each log holds the
    joint path (``robot_joints``) from which :func:`arm_masks` masks those pixels. False: the
    arm is invisible to the camera (the ablation)."""
    if perception not in ("oracle", "realistic"):
        raise InputError(f"perception: must be 'oracle' or 'realistic', got {perception!r}")
    asset_dir()  # fail early, with the install hint
    for p in pushes:
        spec = specs[p.obj]
        rs = _scene_cached(spec, scene.MU_R, visual)
        r = push(rs, p.pose0, p.contact, p.direction, speed=speed, duration=duration, dt=dt)
        key, k_f, k_i, k_v = jax.random.split(key, 4)
        forces = r.forces.astype(np.float32)
        approach = retreat = np.zeros((0, 2), np.float32)
        if force_sensor is not None:
            a, f, b = sensors.push_readings(forces[None], k_f, force_sensor, dt=dt,
                                            extra_std=sigma_force)
            approach, forces, retreat = np.asarray(a[0]), np.asarray(f[0]), np.asarray(b[0])
        elif sigma_force > 0:
            forces = forces + sigma_force * np.asarray(jax.random.normal(k_f, forces.shape))
        obs = r.camera
        view_cams = cam_mod.initial_view_cameras(tuple(float(v) for v in p.pose0[:2]))
        T = len(forces)
        if images:
            Z = jnp.asarray(depth_images(rs, r.qpos[1:], obs, arm=arm_in_view))
            img = rollout.depth_observation(obs, Z)
            if sigma_depth > 0:
                noise = sigma_depth / (obs.z_far - obs.z_near) * jax.random.normal(k_i, img.shape)
                img = jnp.where(img > 0, jnp.clip(img - noise, 0.0, 1.0), 0.0)
            img = np.asarray(img, np.float32)
            if perception == "realistic":
                k_m, k_s = jax.random.split(k_v)
                j0 = joint_path(rs, r.qpos[:1])[0]
                depth = views.measure(cast_views(rs, p.pose0, j0, view_cams), view_cams,
                                          key=k_m).depth
                cloud = realistic_cloud(depth, j0, view_cams, k_s, n_points=n_points)
            else:
                depth = np.concatenate([depth_images(rs, r.qpos[:1], c) for c in view_cams])
                cloud = rollout.views_to_cloud(depth, view_cams, n_points=n_points, key=k_v,
                                               sigma_depth=sigma_depth)
        else:
            img = np.zeros((T, obs.height, obs.width), np.float32)
            depth = np.zeros((3, view_cams[0].height, view_cams[0].width), np.float32)
            cloud = np.zeros((0, 3), np.float32)
        cams = dict(zip(CAMERA_NAMES, [CameraRecord.from_camera(c) for c in (*view_cams, obs)],
                        strict=True))
        inter = Interaction(
            name=spec.name, mass=spec.mass, friction=spec.friction, mu_r=rs.mu_r,
            beta=np.asarray(spec.beta, np.float32), poses=r.poses.astype(np.float32),
            cameras=cams, view_depth=depth, cloud=cloud,
            contact=np.asarray(p.contact, np.float32),
            direction=np.asarray(p.direction, np.float32), speed=float(speed),
            duration=float(duration), dt=float(dt), images=img, forces=forces,
            time=((np.arange(T) + 1) * dt).astype(np.float32),
            pusher=r.pusher.astype(np.float32), pusher_radius=scene.PUSHER_RADIUS,
            approach_forces=approach, retreat_forces=retreat, simulator="mujoco",
            robot="ur5e-panda",
            perception=perception if images else "oracle",
            robot_joints=joint_path(rs, r.qpos))
        yield p, inter
        if progress is not None:
            progress(1)
