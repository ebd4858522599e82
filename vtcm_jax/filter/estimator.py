"""The dual filter's models for one push interaction, and batched estimation over interactions.

:class:`InteractionModel` packs what the process and observation models need for one push (the
object's push parameters, the measured pusher path, the initial segmented cloud PC_0 and the
observation camera). :func:`process` and :func:`observe` are the per-sigma-point models that
:mod:`vtcm_jax.filter.dual` vmaps over sigma points; :func:`estimate_batch` vmaps the whole
filter over interactions in one compiled XLA program (a public entry point: the only ``jit``
of the filter).

Time indexing: the pusher is at ``pusher[k]`` at ``t_k = k dt``; filter step ``k`` moves the
sigma poses from ``t_k`` to ``t_{k+1}`` and then observes ``[image(pose_{k+1}), force]``, where
the force is the push model's for the contact at ``t_{k+1}`` (pose ``pose_{k+1}``, pusher
``pusher[k+1]``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from vtcm_jax import render as render_model
from vtcm_jax.dynamics import push as push_model
from vtcm_jax.dynamics.protocol import AnalyticParams, PushAction, PushState, analytic_step
from vtcm_jax.errors import InputError
from vtcm_jax.filter import dual as F
from vtcm_jax.filter import observation
from vtcm_jax.geometry import superquadric as sq
from vtcm_jax.geometry.camera import Camera, stack_cameras
from vtcm_jax.util import compile_cache
from vtcm_jax.util.padding import stack_rows


class InteractionModel(NamedTuple):
    """Process/observation-model inputs of one interaction (array leaves; batch on axis 0)."""

    push: push_model.PushParams  # object shape, friction moment, frictions
    pusher: jax.Array  # [T+1, 2] measured pusher positions at t_0..t_T, world, m
    pusher_vel: jax.Array  # [2] pusher velocity, world, m/s
    dt: jax.Array  # [] control period, s
    cloud: jax.Array  # [N, 3] initial segmented cloud PC_0, world, m
    cloud_mask: jax.Array  # [N] bool, real points of a padded cloud
    pose0: jax.Array  # [3] pose at which PC_0 was taken
    camera: Camera  # observation camera
    soft: render_model.SoftParams | None = None  # soft-splatting parameters (observe_soft only)


def _push(model: InteractionModel, pose, mass, k):
    """The push protocol's step (:mod:`vtcm_jax.dynamics.protocol`) from pusher sample ``k``."""
    return analytic_step(AnalyticParams(model.push, mass, model.dt), PushState(pose),
                         PushAction(model.pusher[k], model.pusher_vel))


def process(model: InteractionModel, pose, mass, k):
    """Process model for one sigma point: quasi-static push step ``k`` (mass unused, A13)."""
    return _push(model, pose, mass, k)[0].pose


def models_from_logs(inters, betas, pose0, clouds, cloud_masks, *,
                     pusher_radius: float | None = None) -> InteractionModel:
    """Batched filter inputs for logged pushes (:class:`vtcm_jax.io.logs.Interaction`, all of one
    step count), given their fitted superquadrics ``betas [B, 5]``, poses ``pose0 [B, 3]`` and
    padded clouds PC_0 ``[B, N, 3]`` + masks ``[B, N]``.

    The contact path is each logged pusher centre advanced by ``pusher_radius`` (m; default:
    each log's ``pusher_radius``) along the push direction: the front of the finger pad is the
    model's point pusher. Packed on the host, then one compiled call (no per-log device work).
    """
    f32 = lambda xs: np.asarray(xs, np.float32)
    d = np.stack([f32(it.direction) for it in inters])
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    r = f32([it.pusher_radius if pusher_radius is None else pusher_radius for it in inters])
    path = np.stack([f32(it.pusher)[:, :2] for it in inters]) + r[:, None, None] * d[:, None]
    return _pack_models(
        f32(betas), f32([it.friction for it in inters]), f32([it.mu_r for it in inters]), path,
        d * f32([it.speed for it in inters])[:, None], f32([it.dt for it in inters]),
        f32(clouds), np.asarray(cloud_masks, bool), f32(pose0),
        stack_cameras([it.cameras["observation"] for it in inters]))


TOUCH_REACH = 0.05
"""m, how far outside the fitted footprint a push's first pad position may lie and still be
taken as touching it (the guarded approach's reach, :data:`vtcm_jax.sim.dataset.REACH`)."""


def touch_start(model: InteractionModel, pose) -> InteractionModel:
    """``model`` [batch B] with each contact path moved along the push so that it starts on the
    fitted footprint at ``pose [B, 3]`` (the filter's pose belief at the push start).

    A push starts where a guarded approach touched the object (the logs' convention: the
    approach's readings are logged apart). Where the fitted shape is smaller than the object
    along the push line, or the pose estimate lags, the pad's first position lies outside the
    fitted footprint, and the push model would predict no contact, hence no information on the
    mass, until the pad reached it (0.2-1.4 s for the 5-36 mm misfits of a few per cent of the
    demo's pushes); where the fit is larger, the model's pad starts inside it and the model's
    first step jumps the object out. So the path is moved along the push to where the line
    first enters the footprint, searched from :data:`TOUCH_REACH` back to as far ahead and found
    on the host to 0.1 mm (no shift where the line misses the footprint, or where the search
    starts inside it). The pad's motion, and so the model's pose track, are unchanged.
    """
    path = np.asarray(model.pusher, np.float64)  # [B, T+1, 2]
    v = np.asarray(model.pusher_vel, np.float64)
    d = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    beta = np.asarray(model.push.beta, np.float64)
    pose = np.asarray(pose, np.float64)
    n = int(round(TOUCH_REACH / 1e-4))
    t = np.linspace(-TOUCH_REACH, TOUCH_REACH, 2 * n + 1)  # [S] m along the line, 0 at index n
    pts = path[:, :1] + t[None, :, None] * d[:, None]  # [B, S, 2] world
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    rel = pts - pose[:, None, :2]
    local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    e2 = np.clip(beta[:, 1], sq.EPS_MIN, sq.EPS_MAX)[:, None]
    g = (np.abs(local[..., 0] / beta[:, 2:3]) ** (2 / e2)
         + np.abs(local[..., 1] / beta[:, 3:4]) ** (2 / e2))  # [B, S], <= 1 inside
    inside = g <= 1.0
    ok = inside.any(1) & ~inside[:, 0] & (np.linalg.norm(v, axis=-1) > 0)
    shift = np.where(ok, t[np.argmax(inside, 1)], 0.0)
    moved = path + shift[:, None, None] * d[:, None]
    return model._replace(pusher=jax.numpy.asarray(moved, model.pusher.dtype))


def observations_from_log(it, *, occlusion: bool = True, offline: bool = False) -> F.Observations:
    """The filter's :class:`Observations` of one logged push (:class:`vtcm_jax.io.logs.
    Interaction`): its images and forces, tared by its approach window (``offline``: and its
    retreat window, the offset interpolated between them; for re-estimation after the push,
    not for beliefs reported during it), with the pixels the pad and finger cover masked out
    (``occlusion``; False: every pixel counts, the ablation).
    """
    return jax.tree.map(lambda a: a[0], observations_from_logs([it], occlusion=occlusion,
                                                               offline=offline))


def observations_from_logs(inters, *, occlusion: bool = True, more_occluded=None,
                           offline: bool = False, base=None,
                           on_device: bool | None = None) -> F.Observations:
    """:func:`observations_from_log` of logged pushes of one step count and image size, stacked
    on axis 0; the occlusion masks of all of them come from one compiled call.
    ``more_occluded``: per log, ``None`` or further occluded pixels ``[T, H, W]`` (bool), e.g.
    the robot arm's (:func:`vtcm_jax.sim.robots.arm_masks`), joined to the pad's. ``base``: per
    log, its unmasked host observations if already made (``make_observations(..., host=True)``
    with the same tare; the logs' ``images`` are then not read). ``on_device``: the masks are
    made and applied on the device, so that the per-pixel ``vision_valid`` is a device array
    (the rest are host arrays); None: on an accelerator, not on the CPU (benchmarks/README.md,
    re-estimation: faster on an H100, slower on a 2-core CPU)."""
    if base is None:
        base = [unmasked_observations(it, offline=offline) for it in inters]
    obs = F.Observations(*(stack_rows(a) for a in zip(*base, strict=True)))
    B, T = obs.touch_valid.shape
    more = None
    if more_occluded is not None and any(m is not None for m in more_occluded):
        more = np.zeros(obs.vision.shape, bool)
        for b, m in enumerate(more_occluded):
            if m is not None:
                m = np.asarray(m, bool)
                if m.size != T * obs.vision.shape[2]:
                    raise InputError(f"more_occluded[{b}]: expected {T} frames of "
                                     f"{obs.vision.shape[2]} pixels, got shape {m.shape}")
                more[b] = m.reshape(T, -1)
    if occlusion:
        f32 = lambda xs: np.asarray(xs, np.float32)
        pads = (stack_cameras([it.cameras["observation"] for it in inters]),
                np.stack([f32(it.pusher)[1:] for it in inters]),
                f32([it.pusher_radius for it in inters]),
                f32([it.finger_length for it in inters]))
        if on_device is None:
            on_device = jax.default_backend() != "cpu"
        if on_device:
            # the validity [B, T, H W] (52 MB for a chunk of 256 logs) never crosses to the
            # host and back, and this thread does not wait behind the device's queue
            obs, more = obs._replace(vision_valid=_unoccluded(obs.vision_valid, *pads, more)), None
        else:
            occluded = np.asarray(_occlusion_masks(*pads)).reshape(B, T, -1)
            more = occluded if more is None else occluded | more
    if more is not None:  # the masked pixels leave the likelihood (per pixel validity)
        obs = obs._replace(vision_valid=obs.vision_valid[:, :, None] & ~more)
    return obs


def unmasked_observations(it, *, offline: bool = False) -> F.Observations:
    """A log's observations as host arrays, tared (``offline``: by both zero-load windows),
    without occlusion masks: what :func:`observations_from_logs` masks and stacks."""
    return F.make_observations(it.images, it.forces, approach=it.approach_forces,
                               retreat=it.retreat_forces if offline else None, host=True)


@compile_cache.jit
def _occlusion_masks(cams, pushers, radii, finger_lengths):
    return jax.vmap(observation.occlusion_masks)(cams, pushers, radii, finger_lengths)


@compile_cache.jit
def _unoccluded(frame_valid, cams, pushers, radii, finger_lengths, more=None):
    """Per-pixel validity ``[B, T, H W]``: the frames' ``frame_valid [B, T]`` without the pixels
    the pusher covers (:func:`vtcm_jax.filter.observation.occlusion_masks`) or ``more [B, T,
    H W]`` marks (optional)."""
    occluded = _occlusion_masks(cams, pushers, radii, finger_lengths)
    occluded = occluded.reshape(*frame_valid.shape, -1)
    if more is not None:
        occluded = occluded | more
    return frame_valid[:, :, None] & ~occluded


@compile_cache.jit
def _pack_models(beta, mu, mu_r, path, vel, dt, cloud, cloud_mask, pose0, camera):
    push = jax.vmap(lambda b, m, mr: push_model.make_params(b, mu=m, mu_r=mr))(beta, mu, mu_r)
    return InteractionModel(push, path, vel, dt, cloud, cloud_mask, pose0, camera)


def observe(model: InteractionModel, pose, mass, k):
    """Observation model for one sigma point after step ``k``: ``(image [H W], force [2])``."""
    img = render_model.render_hard(
        model.camera, model.cloud, model.pose0, pose, mask=model.cloud_mask
    )
    force = _push(model, pose, mass, k + 1)[1].force
    return img.reshape(-1), force


def observe_soft(model: InteractionModel, pose, mass, k):
    """As :func:`observe` with the differentiable soft splatting renderer (``model.soft``), so
    that the filter's output is differentiable in its noise and renderer parameters."""
    img = render_model.render_soft(
        model.camera, model.cloud, model.pose0, pose, model.soft, mask=model.cloud_mask, radius=1
    )
    force = _push(model, pose, mass, k + 1)[1].force
    return img.reshape(-1), force


def estimate(
    prior: F.Belief,
    obs: F.Observations,
    model: InteractionModel,
    params: F.FilterParams,
    *,
    key,
    options: F.FilterOptions = F.FilterOptions(),
):
    """Filter one interaction (pure, jittable); see :func:`vtcm_jax.filter.dual.run`."""
    return F.run(
        prior, obs, model, params, key=key, process_fn=process, observe_fn=observe, options=options
    )


@compile_cache.jit(static_argnames=("options",))
def estimate_batch(
    prior: F.Belief,
    obs: F.Observations,
    model: InteractionModel,
    params: F.FilterParams,
    *,
    keys,
    options: F.FilterOptions = F.FilterOptions(),
):
    """Filter a batch of interactions (leading axis of every argument but ``params``) in one
    compiled call. A second call with new values of the same shapes does not recompile. Inside
    other traced code use the pure :func:`vtcm_jax.filter.dual.run_batch` with :func:`process`
    and :func:`observe`.

    Shapes are checked (InputError naming the argument); values are not (it is compiled):
    build priors with :func:`vtcm_jax.filter.make_priors`, which checks them, and read the
    result's ``health`` (non-finite weights, fallbacks) for what went wrong in a run."""
    _check_batch(prior, obs, model, keys)
    return F.run_batch(
        prior,
        obs,
        model,
        params,
        keys=keys,
        process_fn=process,
        observe_fn=observe,
        options=options,
    )


def _check_batch(prior: F.Belief, obs: F.Observations, model: InteractionModel, keys) -> None:
    """:func:`estimate_batch`'s arguments share one batch size B and one step count T (shapes
    only: runs while tracing, so a mismatch is named here, not deep inside ``vmap``)."""
    shape = lambda a: tuple(np.shape(a))
    v = shape(obs.vision)
    if len(v) != 3:
        raise InputError(f"obs.vision: expected [B, T, H W] (a batch of interactions), got {v}")
    B, T = v[:2]
    want = {"prior.mean": (shape(prior.mean), (B, 4)), "prior.cov": (shape(prior.cov), (B, 4, 4)),
            "obs.touch": (shape(obs.touch)[:2], (B, T)),
            "obs.touch_valid": (shape(obs.touch_valid)[:2], (B, T)),
            "obs.vision_valid": (shape(obs.vision_valid)[:2], (B, T)),
            "model.pusher": (shape(model.pusher)[:2], (B, T + 1))}
    for name, (got, expect) in want.items():
        if got != expect:
            raise InputError(f"{name}: expected leading shape {expect} (B = {B} interactions of "
                             f"T = {T} steps, from obs.vision), got {got}")
    for path, leaf in jax.tree_util.tree_leaves_with_path(model._replace(soft=None)):
        if not shape(leaf) or shape(leaf)[0] != B:
            raise InputError(f"model{jax.tree_util.keystr(path)}: expected a leading batch axis "
                             f"of {B}, got shape {shape(leaf)}")
    k = shape(keys)
    typed = jax.dtypes.issubdtype(getattr(keys, "dtype", np.uint32), jax.dtypes.prng_key)
    if not k or k[0] != B or (not typed and len(k) != 2):
        raise InputError(f"keys: expected one PRNG key per interaction ({B}, e.g. "
                         f"jax.random.split(key, {B})), got shape {k}")
