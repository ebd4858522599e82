"""The UR5e + Panda robot push (:mod:`vtcm_jax.sim.robots`) as one batched MJX program.

Every object's robot scene is built from the ``"mjx"`` variant of the push scene (the shared
contact geometry, the torsion support and the ray mesh of :mod:`vtcm_jax.sim.scene`) with the
robots attached, and the objects are stacked into one :class:`vtcm_jax.sim.rollout.SimGroup`:
objects, poses and pushes are data, one compiled program serves them all, ``vmap`` runs B
pushes.

Per push (written for one, vmapped), all in JAX on the device:

1. inverse kinematics (damped least squares on ``mjx.kinematics`` and ``mjx.jac``, ``IK_ITERS``
   fixed iterations, joint limits clipped, the step capped at 0.3 rad) puts the Panda's camera
   at the observation camera's pose for the object start (null-space pull toward
   ``PANDA_HOME``) and the UR5e's pad centre at the push start, tool down; both arms in one
   loop (their chains are disjoint: one kinematics per iteration);
2. ``SETTLE`` physics steps hold the start, then the push: at every 5 ms physics step the
   Cartesian controller of :func:`vtcm_jax.sim.robots.push` (the same gains, damping and
   integrated joint targets with velocity feed-forward) runs on the MJX kinematics and site
   Jacobian of the current state, then ``mjx.step``;
3. the tactile reading is the force of the pad on the object summed over their contacts
   (MJX's constraint forces in each contact frame, rotated to the world), averaged over the
   physics steps of each 0.1 s control step, as in the CPU path.

Images (:func:`run_pushes`) are one device call for the batch through
:func:`vtcm_jax.sim.rollout.observations` from each push's Panda camera; with the arm in view
the rays also test the links that come near the camera (the UR5e's wrists and the gripper,
:data:`ARM_IN_VIEW`; the rest of both robots is excluded, it never enters the 64 x 64 view).

What differs from the CPU path (:func:`vtcm_jax.sim.robots.push`): float32, MJX's Newton budget
(:data:`vtcm_jax.sim.scene.ITERATIONS`), the shared contact geometry and torsion support for the
true shape and support spheres, and the inverse kinematics' fixed iteration count (its residual
is returned and checked on the host). Agreement figures: benchmarks/README.md.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vtcm_jax.errors import InputError
from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.sim import robots, rollout, scene
from vtcm_jax.sim.objects import ObjectSpec

IK_ITERS = 150  # damped least-squares iterations (converged to < 1e-5 m in tests)
IK_TOL = 1e-4  # m / rad: a larger residual means the pose is out of reach
# bodies whose geoms can enter the push images (the rest of both robots never does)
ARM_IN_VIEW = ("ur5e/wrist_2_link", "ur5e/wrist_3_link", "ur5e/right_hand")


class RobotResult(NamedTuple):
    """What a batch of MJX robot pushes recorded (leading axis B)."""

    poses: jax.Array  # [B, T+1, 3] object (x, y, theta)
    forces: jax.Array  # [B, T, 2] mean force of the pad on the object during step k, world, N
    pusher: jax.Array  # [B, T+1, 3] pad centre, world, m
    qpos: jax.Array  # [B, T+1, nq] full state after each control step
    tip_error: jax.Array  # [B, T * n_sub] |actual - desired| pad centre per physics step, m
    cam_pos: jax.Array  # [B, 3] Panda camera site at the start, world, m
    cam_R: jax.Array  # [B, 3, 3] its rotation (MuJoCo camera frame: x right, y up, looks -z)
    camera_drift: jax.Array  # [B] max displacement of the camera site during the push, m
    ik_error: jax.Array  # [B, 2] residual of the Panda and UR5e inverse kinematics


def make_group(specs: list[ObjectSpec]) -> rollout.SimGroup:
    """The robot scenes of ``specs`` as one group (module docstring); needs the robot models
    (``pip install robosuite``, the ``robots`` extra)."""
    robots.asset_dir()
    g = rollout.make_group(specs, build=lambda s: robots.scene_spec(s, variant="mjx").compile(),
                           render_build=lambda s: robots.scene_spec(s).compile())
    g.robot = robots.RobotIds(g.mjm)
    g.arm_groups = robots.ARM_RAY_GROUPS
    g.arm_exclude, g.arm_triangles = arm_in_view(g.mjm)
    from mujoco import mjx

    # _pad_force reads 3 force rows per contact: every contact here has condim >= 3
    dims = np.asarray(mjx.make_data(g.model(g.take(0)))._impl.contact.dim)
    if dims.size and dims.min() < 3:
        raise ValueError("the robot scene has a contact of condim < 3")
    return g


def arm_in_view(m) -> tuple[tuple[int, ...], int]:
    """``(bodies, triangles)`` of a compiled robot scene ``m``: the robot bodies the push
    images' rays exclude (all but :data:`ARM_IN_VIEW` and their children) and the mesh
    triangles of those they test."""
    keep = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in ARM_IN_VIEW}
    sub = {b for b in range(m.nbody) if any(_ancestor(m, b, k) for k in keep)}
    robot = [i for i in range(m.ngeom) if m.geom_group[i] == robots.GROUP_ROBOT]
    exclude = tuple(sorted({int(m.geom_bodyid[i]) for i in robot} - sub))
    triangles = sum(int(m.mesh_facenum[m.geom_dataid[i]]) for i in robot
                    if m.geom_bodyid[i] in sub and m.geom_dataid[i] >= 0)
    return exclude, triangles


def _ancestor(m, b: int, k: int) -> bool:
    """Whether body ``k`` is ``b`` or one of its ancestors."""
    while b > 0:
        if b == k:
            return True
        b = int(m.body_parentid[b])
    return False


_GROUPS: dict = {}


def group_for(specs: list[ObjectSpec]) -> rollout.SimGroup:
    """:func:`make_group`, cached by the specs (equal specs reuse the compiled programs)."""
    key = tuple(rollout.spec_key(s) for s in specs)
    if key not in _GROUPS:
        _GROUPS[key] = make_group(specs)
    return _GROUPS[key]


def _rot_error(R, R_d):
    """Orientation error (world axis-angle, small-angle) taking R to R_d."""
    return 0.5 * (jnp.cross(R[:, 0], R_d[:, 0]) + jnp.cross(R[:, 1], R_d[:, 1])
                  + jnp.cross(R[:, 2], R_d[:, 2]))


def _site_jacobian(m, d, site: int, body: int, vadr):
    """6 x n Jacobian (position rows, then rotation) of ``site`` w.r.t. the dofs ``vadr``."""
    from mujoco import mjx

    jp, jr = mjx.jac(m, d, d.site_xpos[site], body)
    return jnp.concatenate([jp[vadr].T, jr[vadr].T])


class _Arm(NamedTuple):
    """One arm's inverse-kinematics goal: ``site`` (on ``body``) at ``pos`` with rotation ``R``
    by the joints ``qadr`` (dofs ``vadr``, limits ``lo``/``hi``) from ``q0``; ``posture`` the
    null-space pull's target (``None``: no pull)."""

    site: int
    body: int
    qadr: Any
    vadr: Any
    lo: jax.Array
    hi: jax.Array
    pos: jax.Array
    R: jax.Array
    q0: jax.Array
    posture: jax.Array | None = None


def _ik(m, qpos, arms: list[_Arm], ref):
    """Joints putting each arm's site at its goal (the CPU :func:`vtcm_jax.sim.robots.solve_ik`
    with a fixed iteration count), both arms in one loop: their chains are disjoint, so one
    ``mjx.kinematics`` per iteration serves both and each takes its own damped least-squares
    step. ``ref``: a scalar of the push (:func:`vtcm_jax.sim.rollout.batched_from_start`).
    Returns ``([q per arm], [|e| per arm])``, the residuals those of the returned joints."""
    from mujoco import mjx

    d0 = mjx.make_data(m)

    def body_fn(i, carry):
        qs, _ = carry
        full = qpos
        for a, q in zip(arms, qs, strict=True):
            full = full.at[a.qadr].set(q)
        d = mjx.com_pos(m, mjx.kinematics(m, d0.replace(qpos=full)))
        new, errs = [], []
        for a, q in zip(arms, qs, strict=True):
            e = jnp.concatenate([a.pos - d.site_xpos[a.site],
                                 _rot_error(d.site_xmat[a.site], a.R)])
            J = _site_jacobian(m, d, a.site, a.body, a.vadr)
            JJ = J @ J.T + 1e-6 * jnp.eye(6)
            dq = J.T @ jnp.linalg.solve(JJ, e)
            if a.posture is not None:  # the pull only far from the goal
                N = jnp.eye(len(a.qadr)) - J.T @ jnp.linalg.solve(JJ, J)
                dq = dq + jnp.where(e @ e > 1e-8, 0.1, 0.0) * N @ (a.posture - q)
            step = jnp.max(jnp.abs(dq))
            q1 = jnp.clip(q + dq * jnp.minimum(1.0, 0.3 / jnp.maximum(step, 1e-12)), a.lo, a.hi)
            new.append(jnp.where(i < IK_ITERS, q1, q))  # the last pass only measures
            errs.append(jnp.linalg.norm(e))
        return new, errs

    init = rollout.batched_from_start(([a.q0 for a in arms], [jnp.float32(0.0)] * len(arms)),
                                      ref)
    return jax.lax.fori_loop(0, IK_ITERS + 1, body_fn, init)


def _pad_force(ids: robots.RobotIds, d):
    """Force of the pad on the object (world, [3]) summed over their contacts in ``d``."""
    c = d._impl.contact
    rows = jnp.asarray(c.efc_address)[:, None] + jnp.arange(3)
    f = jnp.where(jnp.asarray(c.efc_address)[:, None] >= 0, d._impl.efc_force[rows], 0.0)
    world = jnp.einsum("ci,cij->cj", f, c.frame)  # on geom2, from geom1
    pad = (c.geom[:, 0] == ids.pad_geom) | (c.geom[:, 1] == ids.pad_geom)
    sign = jnp.where(c.geom[:, 1] == ids.pad_geom, -1.0, 1.0)
    return jnp.sum(jnp.where(pad, sign, 0.0)[:, None] * world, 0)


def push_one(group, leaves, height, pose0, contact, direction, speed, cam_pos0, cam_R, *,
             steps: int, n_sub: int):
    """One robot push (module docstring); ``cam_pos0`` / ``cam_R`` the Panda camera site's goal
    pose for the object start. Returns the fields of :class:`RobotResult` for one push."""
    from mujoco import mjx

    ids = group.robot
    m = group.model(leaves)
    h = m.opt.timestep
    tool_R = jnp.asarray(ids.tool_R, jnp.float32)
    axis = tool_R.T @ jnp.stack([-direction[1], direction[0], 0.0])
    m = m.replace(jnt_axis=m.jnt_axis.at[ids.spin].set(axis))
    start = jnp.concatenate([contact - scene.PUSHER_RADIUS * direction, height[None]])
    vel = jnp.concatenate([direction * speed, jnp.zeros(1)])

    qpos = jnp.asarray(m.qpos0).at[ids.obj_q].set(
        jnp.stack([pose0[0], pose0[1], 0.0, pose0[2]]))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    (q_pa, q_ur), (e_pa, e_ur) = _ik(m, qpos, [
        _Arm(ids.cam_site, ids.cam_body, ids.pa_q, ids.pa_v, f32(ids.pa_lo), f32(ids.pa_hi),
             cam_pos0, cam_R, f32(robots.PANDA_HOME), f32(robots.PANDA_HOME)),
        _Arm(ids.tip, ids.tip_body, ids.ur_q, ids.ur_v, f32(ids.ur_lo), f32(ids.ur_hi), start,
             tool_R, f32(robots.UR5E_HOME))], speed)
    qpos = qpos.at[ids.pa_q].set(q_pa).at[ids.ur_q].set(q_ur)
    ctrl = jnp.zeros(m.nu).at[ids.pa_act].set(q_pa).at[ids.ur_act].set(q_ur)
    d = mjx.forward(m, mjx.make_data(m).replace(qpos=qpos, ctrl=ctrl))
    cam0, camR = d.site_xpos[ids.cam_site], d.site_xmat[ids.cam_site]
    lam = robots.DLS_DAMPING**2 * jnp.eye(6)
    lead = f32(ids.lead[ids.ur_act])

    # the settle and the push in one scan over control steps (one mjx.step to compile): the
    # first n_hold hold the start
    n_hold = rollout.settle_steps(robots.SETTLE, n_sub)

    def physics_step(carry, target):
        d, q_des = carry
        x_d, v_d, live = target
        dk = mjx.com_pos(m, mjx.kinematics(m, d))  # the current state, as mj_step1
        x, R = dk.site_xpos[ids.tip], dk.site_xmat[ids.tip]
        J = _site_jacobian(m, dk, ids.tip, ids.tip_body, ids.ur_v)
        v = jnp.concatenate([v_d + robots.CART_GAIN * (x_d - x),
                             robots.ROT_GAIN * _rot_error(R, tool_R)])
        qd = J.T @ jnp.linalg.solve(J @ J.T + lam, v)
        new = (mjx.step(m, d.replace(ctrl=d.ctrl.at[ids.ur_act].set(q_des + qd * h
                                                                   + lead * qd))),
               q_des + qd * h)
        if robots.SETTLE % n_sub:  # static: a settle of a part of a control step
            new = rollout.idle_unless(live, new, (d, q_des))
        return new, (jnp.linalg.norm(x - x_d), _pad_force(ids, new[0]))

    def control(carry, k):
        i = k * n_sub + jnp.arange(n_sub)  # physics steps from the push start (< 0: settle)
        v = jnp.where(i[:, None] >= 0, vel, 0.0)  # the path at the start of each physics step
        path = (start + v * (i * h)[:, None], v, i >= -robots.SETTLE)
        carry, (err, f) = jax.lax.scan(physics_step, carry, path)
        dk = mjx.kinematics(m, carry[0])
        out = (carry[0].qpos, jnp.mean(f, 0)[:2], dk.site_xpos[ids.tip], err,
               jnp.linalg.norm(dk.site_xpos[ids.cam_site] - cam0))
        return carry, out

    init = rollout.batched_from_start((d, q_ur), speed)
    _, (qs, fs, tips, errs, drift) = jax.lax.scan(control, init, jnp.arange(-n_hold, steps))
    # the state after the settle, then after each control step of the push
    qpos, pusher = qs[n_hold - 1:], tips[n_hold - 1:]
    fs, errs, drift = fs[n_hold:], errs[n_hold:], drift[n_hold:]
    poses = qpos[:, ids.obj_q[np.array([0, 1, 3])]]
    return (poses, fs, pusher, qpos, errs.reshape(-1), cam0, camR, jnp.max(drift),
            jnp.stack([e_pa, e_ur]))


@functools.partial(jax.jit, static_argnames=("group", "steps", "n_sub"))
def _push_batch(group, stacked, heights, batch: rollout.PushBatch, cam_pos0, cam_R, *, steps,
                n_sub):
    leaves = tuple(x[batch.obj] for x in stacked)
    f = lambda lv, hh, p, c, dd, s, cp: push_one(group, lv, hh, p, c, dd, s, cp, cam_R,
                                                 steps=steps, n_sub=n_sub)
    out = jax.vmap(f)(leaves, heights[batch.obj], batch.pose0, batch.contact, batch.direction,
                      batch.speed, cam_pos0)
    return RobotResult(*out)


def camera_goal(pose0) -> tuple[np.ndarray, np.ndarray]:
    """Goal pose of the Panda's camera site for object starts ``pose0 [B, 3]``: positions
    ``[B, 3]`` (the observation camera of each start, :func:`vtcm_jax.geometry.camera.
    observation_camera`) and the site rotation ``[3, 3]`` (the same for every start)."""
    cam = cam_mod.observation_camera()
    pos = np.asarray(cam.position, np.float64)[None] + np.c_[np.asarray(pose0)[:, :2],
                                                             np.zeros(len(pose0))]
    return pos.astype(np.float32), robots.site_rotation(cam).astype(np.float32)


def push_batch(group: rollout.SimGroup, batch: rollout.PushBatch, *, duration: float = 5.0,
               dt: float = rollout.DT) -> RobotResult:
    """Simulate a batch of robot pushes (vmapped, one compiled program for every object of
    the group). Raises InputError when a pose is out of the robots' reach."""
    steps = int(round(duration / dt))
    n_sub = int(round(dt / float(group.mjm.opt.timestep)))
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    batch = rollout.PushBatch(jnp.asarray(batch.obj, jnp.int32), f32(batch.pose0),
                              f32(batch.contact), f32(batch.direction), f32(batch.speed))
    pos, R = camera_goal(np.asarray(batch.pose0))
    res = _push_batch(group, group.stacked, group.height, batch, f32(pos), f32(R), steps=steps,
                      n_sub=n_sub)
    bad = np.flatnonzero(np.asarray(res.ik_error).max(1) > IK_TOL)
    if len(bad):
        raise InputError(f"push {int(bad[0])}: the start pose is out of the robots' reach "
                         f"(inverse kinematics residual {float(res.ik_error[bad[0]].max()):.3g})")
    return res


def cameras(res: RobotResult) -> cam_mod.Camera:
    """The Panda-held observation cameras of a batch (batched Camera, leading axis B)."""
    return rollout.stack_cameras([robots.camera_from_site(np.asarray(p), np.asarray(R))
                                  for p, R in zip(res.cam_pos, res.cam_R, strict=True)])
