"""The ``vtcm demo`` pipeline: look at, fit and push every object in the MJX scene, then run the
lifelong loop (:mod:`vtcm_jax.loop`) and its baselines on what was seen and felt.

Everything per object that does not depend on the GP (the three initial views, the shape fit,
the push, the flat-prior filter) is batched over all objects in :func:`prepare`; the loop itself
is one compiled ``lax.scan`` (:func:`run_loop`), and :func:`run_orders` runs several random
visiting orders at once (``vtcm demo --orders K``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.dynamics.affordance import info_pushes, stable_pushes
from vtcm_jax.filter.estimator import estimate_batch, models_from_logs
from vtcm_jax.geometry import camera as cam_mod
from vtcm_jax.io.clouds import pad_clouds
from vtcm_jax.loop.lifelong import LoopData, lifelong, lifelong_orders
from vtcm_jax.loop.surprise import ALPHA, FORM
from vtcm_jax.shape import fit_superquadrics
from vtcm_jax.shape.segmentation import object_cloud
from vtcm_jax.sim import dataset, rollout, sensors, views
from vtcm_jax.util import sharding
from vtcm_jax.util.padding import capacity, fixed_size_cloud

_LOOP_STATIC = ("options", "capacity", "gp_steps", "form", "cm_gp")

run_loop = jax.jit(lifelong, static_argnames=_LOOP_STATIC)
"""The lifelong loop (:func:`vtcm_jax.loop.lifelong.lifelong`), compiled: a public entry point."""

_run_orders = jax.jit(lifelong_orders, static_argnames=_LOOP_STATIC)


def run_orders(data: LoopData, orders, keys, params: F.FilterParams, *, alpha=ALPHA,
               options: F.FilterOptions = F.FilterOptions(), capacity: int = cmgp.CAPACITY,
               gp_steps: int = 30, form: str = FORM, cm_gp: str = cmgp.DEFAULT_MODEL):
    """``K`` visiting orders at once (:func:`vtcm_jax.loop.lifelong.lifelong_orders` over
    ``orders [K, n]``, ``keys [K]``), compiled; with several devices the orders are split over
    them (:mod:`vtcm_jax.util.sharding`)."""
    def fn(orders, keys, data, params, alpha):
        return _run_orders(data, orders, keys, params, alpha=alpha, options=options,
                           capacity=capacity, gp_steps=gp_steps, form=form, cm_gp=cm_gp)

    shared = (data, params, jnp.float32(alpha))
    if jax.device_count() > 1:
        return sharding.map_sharded(fn, (orders, keys), shared)
    return fn(orders, keys, *shared)


def constant_baseline(data: LoopData, key, params: F.FilterParams, mean, var, *,
                      options: F.FilterOptions = F.FilterOptions()):
    """Every object filtered in one compiled batch from the same mass prior ``N(mean, var)``
    (kg, kg^2), with the loop's per-object keys (common random numbers with :func:`run_loop`)."""
    n = data.beta.shape[0]
    prior = jax.vmap(lambda p: F.prior_belief(p, jnp.float32(mean), jnp.float32(var)))(data.pose0)
    return estimate_batch(prior, data.obs, data.model, params, keys=jax.random.split(key, n),
                          options=options)


def flat_baseline(data: LoopData, key, params: F.FilterParams, *,
                  options: F.FilterOptions = F.FilterOptions()):
    """The paper's "without CM" baseline: the flat prior N(0.5, 0.25^2) (A9) for every object."""
    return constant_baseline(data, key, params, cmgp.PRIOR_MEAN, cmgp.PRIOR_VAR, options=options)


# ----------------------------------------------------------------------------- the scene side
class Prepared(NamedTuple):
    """Everything the loop needs from the scene, plus what the report shows."""

    data: LoopData
    names: list
    fits: object  # batched SuperquadricFit
    true_poses: np.ndarray  # [n, T+1, 3]
    dt: float
    # the observations tared offline, the offset interpolated between the approach and the
    # retreat (for estimates made after the push; ``data`` holds the online tare), or None
    offline_obs: object = None


WAIT_R = 0.12  # m, the pad waits this far from the table centre while the views are taken


def waiting_pad(rng) -> np.ndarray:
    """Where the pad waits ``[2]`` (world, m) during the initial views of the demo: the push is
    chosen on the fitted shape, after the views, so the pad is parked at :data:`WAIT_R` from the
    table centre at a seeded bearing (``rng``, a NumPy Generator): in the views, inside the
    segmentation's workspace, a separate cluster beside the object."""
    a = rng.uniform(-np.pi, np.pi)
    return WAIT_R * np.array([np.cos(a), np.sin(a)])


def realistic_clouds(specs, pose0s, pads, key, n_points: int):
    """The three whole-scene initial views of every object at rest (table, object, the pad at
    ``pads[i]`` [2]; MuJoCo ray casting read by the ZED 2i stereo model,
    :func:`vtcm_jax.sim.views.measure`), segmented into the object's cloud with its outliers
    (:func:`vtcm_jax.shape.segmentation.object_cloud`, at most ``n_points``). Returns the list of
    clouds ``[M_i, 3]`` and the raw depth views ``[n, 3, H, W]`` (m)."""
    clouds, raws = [], []
    for i, spec in enumerate(specs):  # CPU MuJoCo rays, one compiled stereo + segment program
        cams = cam_mod.initial_view_cameras(tuple(pose0s[i][:2]))
        k_m, k_s = jax.random.split(jax.random.fold_in(key, i))
        raw = views.measure(views.cast_views(spec, pose0s[i], pads[i], cams), cams, key=k_m)
        raws.append(raw.depth)
        clouds.append(object_cloud(cams, raw.depth, k_s, n_points=n_points))
    return clouds, np.stack(raws)


def _initial_clouds(specs, pose0s, key, n_points: int, sigma_depth: float = 0.0):
    """The oracle (ablation) initial views of every object at rest: object pixels only (MuJoCo
    ray casting, Gaussian depth noise ``sigma_depth`` m), fused into clouds."""
    clouds = [None] * len(specs)
    for idx, group in rollout.group_objects(specs):  # CPU MuJoCo rays: nothing to compile
        views = [cam_mod.initial_view_cameras(tuple(pose0s[i][:2])) for i in idx]
        cams = rollout.stack_cameras([rollout.stack_cameras(v) for v in views])
        far = np.array([0.6, 0.6])  # the pusher waits out of every view
        qpos0 = jnp.asarray([np.concatenate([pose0s[i][:2], [0.0], pose0s[i][2:3], far, [0.0]])
                             for i in idx], jnp.float32)
        depth = np.asarray(rollout.initial_views(group, jnp.arange(len(idx)), qpos0, cams))
        for j, i in enumerate(idx):
            clouds[i] = rollout.views_to_cloud(depth[j], views[j], n_points=n_points,
                                               key=jax.random.fold_in(key, i),
                                               sigma_depth=sigma_depth)
    return clouds


PERCEPTION = ("realistic", "oracle")
FORCE_SENSORS = ("ft300", "ideal")
PUSH_CHOICES = ("stable", "info")
PUSH_S = 5.0  # s, each object's push (the paper's)


class Seen(NamedTuple):
    """What the robot knows of every object before it pushes: the fitted shapes and poses and
    the padded initial clouds PC_0, plus each object's true pose at rest (the simulator's)."""

    names: list
    fits: object  # batched SuperquadricFit
    beta: np.ndarray  # [n, 5] fitted superquadrics
    fit_pose: np.ndarray  # [n, 3] fitted pose (x, y, yaw), world, m / rad
    cloud: np.ndarray  # [n, N, 3] PC_0, padded to ``n_points``
    cloud_mask: np.ndarray  # [n, N] bool
    true_pose0: np.ndarray  # [n, 3] the simulator's pose (evaluation and simulation only)


def look(specs, *, seed: int = 0, n_points: int = 2048, sigma_depth: float = 0.001,
         perception: str = "realistic", status=None) -> Seen:
    """Three initial views of every object at a seeded random yaw at the table centre, made into
    PC_0 and fitted (one batched EMS call); ``perception`` and ``status`` as in
    :func:`prepare`. The random streams are :func:`prepare`'s, so a push after :func:`look`
    sees the same scene."""
    if perception not in PERCEPTION:
        raise ValueError(f"unknown perception {perception!r}")
    say = status or (lambda text: None)
    say("initial views")
    k_cloud = jax.random.split(jax.random.PRNGKey(seed), 3)[0]
    rng = np.random.default_rng(seed)
    pose0s = [np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]) for _ in specs]
    if perception == "realistic":
        pads = [waiting_pad(rng) for _ in specs]
        clouds, _ = realistic_clouds(specs, pose0s, pads, k_cloud, n_points)
    else:
        clouds = _initial_clouds(specs, pose0s, k_cloud, n_points, sigma_depth)
    pts, mask = pad_clouds(clouds, capacity=capacity(n_points))
    say("superquadric fits (EMS)")
    fits = fit_superquadrics(pts, mask, table=True)  # every scene object rests on the table
    fit_pose = np.stack([np.asarray(fits.translation)[:, 0], np.asarray(fits.translation)[:, 1],
                         np.asarray(fits.yaw)], 1).astype(np.float32)
    pc, pm = zip(*(fixed_size_cloud(c, n_points, rng) for c in clouds), strict=True)
    return Seen([s.name for s in specs], fits, np.asarray(fits.beta), fit_pose, np.stack(pc),
                np.stack(pm), np.stack(pose0s))


def prepare(specs, *, seed: int = 0, n_points: int = 2048, sigma_force: float = 0.0,
            sigma_depth: float = 0.001, perception: str = "realistic",
            force_sensor: str = "ft300", push_choice: str = "stable",
            progress=None, status=None, offline_obs: bool = False) -> Prepared:
    """Look at, fit and push every object in the MJX scene; return the loop's inputs.
    ``progress(n)`` is called as pushes finish (n of them) and ``status(text)`` (e.g. a progress
    bar's postfix) at each stage, so that the minutes before the first push ends are not silent.
    ``offline_obs``: also the observations with the offline tare (``Prepared.offline_obs``;
    the FT 300-S sensor only), for figures of estimates made after the push.

    Per object: a seeded random yaw at the table centre, three initial views made into PC_0, a
    batched EMS fit of all clouds (:func:`look`), a push chosen on the fitted boundary and
    started where a guarded approach along its line touches the object
    (:func:`vtcm_jax.sim.dataset.touch_point`), then the pushes in MJX (batched, one compiled
    program) with 64 x 64 ray-cast observations
    (Gaussian depth noise ``sigma_depth`` m) and the pad's force readings.

    ``perception``: ``"realistic"`` (default): whole-scene views with the pad waiting beside the
    object (:func:`waiting_pad`), read by the ZED 2i stereo model and segmented
    (:func:`realistic_clouds`); ``"oracle"`` (the ablation): object pixels only, with
    ``sigma_depth`` Gaussian noise. ``force_sensor``: ``"ft300"`` (default): the Robotiq FT
    300-S model (:func:`vtcm_jax.sim.sensors.ft300`: noise, untared offset, drift, low-pass,
    quantisation), each push opening with its zero-load approach, whose mean reading the filter
    subtracts (the tare); ``sigma_force`` N of extra white noise per reading on top.
    ``"ideal"``: the servo force plus ``sigma_force`` white noise, no approach (the old model).
    ``push_choice``: ``"stable"`` (default): one of the 4 most stable boundary pushes at random
    (:func:`vtcm_jax.dynamics.affordance.stable_pushes`); ``"info"``: of the 16 most stable, the
    one whose forces are expected to tell most about the mass under the flat prior and the
    filter's prior pose variance (:func:`vtcm_jax.dynamics.affordance.info_pushes`). Several
    pushes per object, chosen from the belief as it goes: :mod:`vtcm_jax.pipelines.sequential`.
    """
    if push_choice not in PUSH_CHOICES:
        raise ValueError(f"unknown push choice {push_choice!r}")
    if force_sensor not in FORCE_SENSORS:
        raise ValueError(f"unknown force sensor {force_sensor!r}")
    seen = look(specs, seed=seed, n_points=n_points, sigma_depth=sigma_depth,
                perception=perception, status=status)
    _, k_push, k_sim = jax.random.split(jax.random.PRNGKey(seed), 3)
    betas, fit_pose = seen.beta, seen.fit_pose
    keys = jax.vmap(lambda i: jax.random.fold_in(k_push, i))(jnp.arange(len(specs)))
    if push_choice == "info":
        n = len(specs)
        dt = rollout.DT
        cs, ds, _ = info_pushes(betas, fit_pose, np.broadcast_to(np.diag(F.POSE_VAR), (n, 3, 3)),
                                np.full(n, cmgp.PRIOR_VAR), steps=int(round(PUSH_S / dt)),
                                dt=dt, sigma_touch=float(F.default_params().sigma_touch))
    else:
        cs, ds = stable_pushes(betas, fit_pose, keys)
    pushes = dataset.guarded_pushes(specs, range(len(specs)), 0, seen.true_pose0, cs, ds)
    records = [None] * len(specs)
    sensor = sensors.ft300() if force_sensor == "ft300" else None
    for p, inter in dataset.run_pushes(specs, pushes, key=k_sim, duration=PUSH_S,
                                       sigma_force=sigma_force,
                                       sigma_depth=sigma_depth, batch=min(32, len(specs)),
                                       progress=progress, status=status,
                                       force_sensor=sensor):
        records[p.obj] = inter
    models = F.touch_start(models_from_logs(records, betas, fit_pose, seen.cloud,
                                            seen.cloud_mask), fit_pose)
    obss = jax.tree.map(jnp.asarray, F.observations_from_logs(records))
    offline = (jax.tree.map(jnp.asarray, F.observations_from_logs(records, offline=True))
               if offline_obs and sensor is not None else None)
    data = LoopData(jnp.asarray(betas), jnp.asarray([s.mass for s in specs], jnp.float32),
                    models, obss, jnp.asarray(fit_pose))
    return Prepared(data, seen.names, seen.fits,
                    np.stack([it.poses for it in records]), float(records[0].dt), offline)
