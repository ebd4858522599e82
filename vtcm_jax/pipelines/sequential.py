"""Sequential interaction: push an object again while the mass is uncertain, stop when sure.

Each object gets up to ``max_pushes`` pushes of ``segment_s`` s. Before each push the robot
chooses it on the *fitted* shape at the *estimated* pose (the belief's mean), from the belief
it has then (:func:`vtcm_jax.dynamics.affordance.stable_pushes` or ``info_pushes``); the MJX
scene runs it from where the last push left the object (at rest: the pushes are quasi-static),
batched over objects as one compiled program; the dual filter continues from the last
posterior (pose, mass and their cross-covariance) through the new push's images and forces.
Each push starts where a guarded approach along the chosen line first touches the object
(:func:`vtcm_jax.sim.dataset.touch_point`). The robot stops pushing at the first filter step
where the mass posterior's relative std ``sigma / mu`` falls to ``stop_std`` (the stopping
rule; ``None``: never).

Every object runs in every round at a fixed batch position until all have stopped, so its
pushes, noise and filter draws do not depend on when the others stop: the stopping rule is
applied to the rounds afterwards (:func:`apply_stop`), and gives exactly what stopping online would
(an object never pushes after its stop), for any threshold from one set of rounds.

Robot time per object: each push's zero-load approach (the tare window,
:data:`vtcm_jax.sim.sensors.APPROACH_S`, with the FT 300-S model) and contact time until the
stop, plus :data:`REPOSITION_S` before every push after the first.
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
from vtcm_jax.geometry.superquadric import canonical
from vtcm_jax.loop.lifelong import LoopConfig, LoopHistory, init_state, learn
from vtcm_jax.loop.surprise import ALPHA
from vtcm_jax.pipelines.demo import PUSH_CHOICES, PUSH_S, Seen
from vtcm_jax.sim import dataset, rollout, sensors

SEGMENT_S = PUSH_S
"""s, one push of a sequence: the paper's 5 s. Chosen on seeds 100-101 of both built-in sets
(``benchmarks/active_push.py``, not the reported seeds): sequences of 2 s pushes ended 1.6-3.4 %
off (median), against 1.3-1.5 % with 5 s pushes; each new push starts from rest again."""

REPOSITION_S = 2.0
"""s, moving the finger to the next push: lift, about 0.4 m around the object and down at
Polyscope's default linear speed of 250 mm/s (UR5e, ``moveL``) is 1.6 s, plus 0.4 s to
accelerate and settle (project estimate)."""


def approach_time(force_sensor: str, dt: float) -> float:
    """s of zero-load approach before each push's contact: the FT 300-S model's tare window,
    none for the ``"ideal"`` sensor."""
    return sensors.approach_steps(dt) * dt if force_sensor == "ft300" else 0.0


def robot_time(contact_s, pushes, approach_s: float):
    """Robot time per object (s): each push's approach and the contact, plus
    :data:`REPOSITION_S` before every push after the first."""
    return contact_s + pushes * approach_s + (pushes - 1) * REPOSITION_S


class Rounds(NamedTuple):
    """Every object's pushes before the stopping rule: ``R`` rounds of ``Ts`` filter steps."""

    mass_mean: np.ndarray  # [n, R, Ts+1] kg, the filter's mass mean (index 0: at the push start)
    mass_var: np.ndarray  # [n, R, Ts+1] kg^2
    contacts: np.ndarray  # [n, R, 2] world, m
    directions: np.ndarray  # [n, R, 2] unit, world
    est_pose: np.ndarray  # [n, R, 3] the pose estimate each push was chosen at
    true_pose: np.ndarray  # [n, R, Ts+1, 3] the simulator's pose during each push
    information: np.ndarray  # [n, R] nats, the chosen push's score (NaN for "stable")
    dt: float  # s, filter step
    approach_s: float  # s, zero-load approach before each push's contact


class Sequence(NamedTuple):
    """What each object's sequence of pushes gave, after the stopping rule."""

    mass_mean: np.ndarray  # [n, P*Ts+1] kg over contact time (index 0: the prior), held after
    mass_var: np.ndarray  # [n, P*Ts+1] kg^2                        the stop
    pushes: np.ndarray  # [n] int, pushes made
    contact_s: np.ndarray  # [n] s of pushing
    robot_time_s: np.ndarray  # [n] s: approaches, contact and repositioning
    stopped: np.ndarray  # [n] bool, the stopping rule fired (False: ran out of pushes)
    contacts: np.ndarray  # [n, P, 2] pushes made (NaN after the last)
    directions: np.ndarray  # [n, P, 2]
    dt: float


def run_rounds(specs, seen: Seen, prior_mean, prior_var, *, key, params: F.FilterParams,
               options: F.FilterOptions = F.FilterOptions(), push_choice: str = "stable",
               rounds: int = 3, segment_s: float = SEGMENT_S, stop_std: float | None = None,
               sigma_force: float = 0.0, sigma_depth: float = 0.001,
               force_sensor: str = "ft300", objects=None, progress=None) -> Rounds:
    """Push the objects ``objects`` (indices into ``specs``, seen as ``seen``; default all)
    ``rounds`` times from the mass priors ``N(prior_mean [n], prior_var [n])`` (kg, kg^2; one
    per object pushed), each push chosen from the belief then (``push_choice``,
    :data:`vtcm_jax.pipelines.demo.PUSH_CHOICES`); ``stop_std`` (relative) only ends the rounds
    early once every object has stopped. Sensing as in :func:`vtcm_jax.pipelines.demo.prepare`;
    the MJX scene holds all of ``specs``, so pushing a subset compiles nothing new.
    ``progress(k)`` after each push batch."""
    if push_choice not in PUSH_CHOICES:
        raise ValueError(f"unknown push choice {push_choice!r}")
    idx = np.arange(len(specs)) if objects is None else np.asarray(objects, int)
    seen = take(seen, idx)
    n, dt = len(idx), rollout.DT
    steps = int(round(segment_s / dt))
    if steps < 1 or rounds < 1:
        raise ValueError("a sequence needs at least one push of at least one step")
    k_push, k_sim, k_filter = jax.random.split(key, 3)
    sensor = sensors.ft300() if force_sensor == "ft300" else None
    belief = jax.vmap(F.prior_belief)(jnp.asarray(seen.fit_pose, jnp.float32),
                                      jnp.asarray(prior_mean, jnp.float32),
                                      jnp.asarray(prior_var, jnp.float32))
    pose = np.asarray(seen.true_pose0, np.float64)
    out = {k: [] for k in Rounds._fields if k not in ("dt", "approach_s")}
    for r in range(rounds):  # sequential by nature: each push depends on the last one's belief
        est = np.asarray(belief.mean[:, :3])
        if push_choice == "info":
            cs, ds, info = info_pushes(seen.beta, est, np.asarray(belief.cov[:, :3, :3]),
                                       np.asarray(belief.cov[:, 3, 3]), steps=steps, dt=dt,
                                       sigma_touch=float(params.sigma_touch))
        else:
            k_r = jax.random.fold_in(k_push, r)
            keys = jax.vmap(lambda i, k=k_r: jax.random.fold_in(k, i))(jnp.arange(n))
            (cs, ds), info = stable_pushes(seen.beta, est, keys), np.full(n, np.nan)
        pushes = dataset.guarded_pushes(specs, idx, r, pose, cs, ds)
        at = {int(g): j for j, g in enumerate(idx)}
        records = [None] * n
        for p, inter in dataset.run_pushes(
                specs, pushes, key=jax.random.fold_in(k_sim, r), duration=segment_s, dt=dt,
                sigma_force=sigma_force, sigma_depth=sigma_depth, batch=n, progress=progress,
                force_sensor=sensor, with_views=False):
            records[at[p.obj]] = inter
        models = F.touch_start(models_from_logs(records, seen.beta, seen.fit_pose, seen.cloud,
                                                seen.cloud_mask), est)
        obs = jax.tree.map(jnp.asarray, F.observations_from_logs(records))
        res = estimate_batch(belief, obs, models, params,
                             keys=jax.random.split(jax.random.fold_in(k_filter, r), n),
                             options=options)
        belief = F.Belief(res.means[:, -1], res.covs[:, -1])
        true = np.stack([it.poses for it in records])
        pose = true[:, -1]
        for name, v in dict(mass_mean=res.means[:, :, 3], mass_var=res.covs[:, :, 3, 3],
                            contacts=cs, directions=ds, est_pose=est, true_pose=true,
                            information=info).items():
            out[name].append(np.asarray(v))
        if stop_std is not None and _first_stop(np.stack(out["mass_mean"], 1),
                                                np.stack(out["mass_var"], 1),
                                                stop_std)[1].all():
            break
    return Rounds(**{k: np.stack(v, 1) for k, v in out.items()}, dt=dt,
                  approach_s=approach_time(force_sensor, dt))


def _first_stop(mean, var, stop_std):
    """The flat index (over rounds x steps after each push start) of the first step whose
    relative std is at most ``stop_std``, and whether there is one: ``([n], [n] bool)``."""
    rel = np.sqrt(var[:, :, 1:]) / np.maximum(np.abs(mean[:, :, 1:]), 1e-9)
    hit = (rel <= stop_std).reshape(len(rel), -1)
    return np.argmax(hit, 1), hit.any(1)


def apply_stop(rounds: Rounds, stop_std: float | None = None,
               max_pushes: int | None = None) -> Sequence:
    """The stopping rule on ``rounds``: each object's pushes up to the first filter step with
    ``sqrt(var) / mean <= stop_std`` (``None``: never), at most ``max_pushes`` (default: all
    rounds; more than ``rounds`` holds, i.e. rounds that ended early once all were sure, are
    padded). Exactly what stopping online gives (module docstring)."""
    have = rounds.mass_mean.shape[1]
    R = have if max_pushes is None else max_pushes
    if R > have:  # the rounds ended early, every object sure: what follows is held anyway
        last = lambda x: np.repeat(x[:, -1:, -1:], x.shape[2], 2)
        more = lambda x, fill: np.concatenate([x] + [fill(x)] * (R - have), 1)
        rounds = rounds._replace(
            mass_mean=more(rounds.mass_mean, last), mass_var=more(rounds.mass_var, last),
            contacts=more(rounds.contacts, lambda x: np.full_like(x[:, :1], np.nan)),
            directions=more(rounds.directions, lambda x: np.full_like(x[:, :1], np.nan)))
    mean, var = rounds.mass_mean[:, :R], rounds.mass_var[:, :R]
    n, _, T1 = mean.shape
    Ts = T1 - 1
    if stop_std is None:
        first, hit = np.full(n, R * Ts - 1), np.zeros(n, bool)
    else:
        first, hit = _first_stop(mean, var, stop_std)
        first = np.where(hit, first, R * Ts - 1)
    used = first + 1  # filter steps of contact
    pushes = (first // Ts) + 1
    curve_m = np.concatenate([mean[:, 0, :1], mean[:, :, 1:].reshape(n, -1)], 1)
    curve_v = np.concatenate([var[:, 0, :1], var[:, :, 1:].reshape(n, -1)], 1)
    after = np.arange(R * Ts + 1)[None] > used[:, None]
    held = lambda c: np.where(after, np.take_along_axis(c, used[:, None], 1), c)
    made = np.arange(R)[None] < pushes[:, None]
    nan = lambda x: np.where(made[..., None], x[:, :R], np.nan)
    contact_s = used * rounds.dt
    return Sequence(held(curve_m), held(curve_v), pushes, contact_s,
                    robot_time(contact_s, pushes, rounds.approach_s), hit,
                    nan(rounds.contacts), nan(rounds.directions), rounds.dt)


def run_sequences(specs, seen: Seen, prior_mean, prior_var, *, key, params: F.FilterParams,
                  max_pushes: int = 1, stop_std: float | None = None, **kw) -> Sequence:
    """:func:`run_rounds` then :func:`apply_stop`: every object's pushes until sure or out of
    pushes (keywords ``kw`` as :func:`run_rounds`)."""
    r = run_rounds(specs, seen, prior_mean, prior_var, key=key, params=params,
                   rounds=max_pushes, stop_std=stop_std, **kw)
    return apply_stop(r, stop_std, max_pushes)


def take(seen: Seen, idx) -> Seen:
    """The objects ``idx`` (a list of indices) of ``seen``."""
    idx = list(idx)
    fits = jax.tree.map(lambda a: np.asarray(a)[idx], seen.fits)
    return Seen([seen.names[i] for i in idx], fits, *(np.asarray(a)[idx] for a in seen[2:]))


_learn = jax.jit(learn, static_argnames=("config",))


def lifelong_sequences(specs, seen: Seen, key, params: F.FilterParams, *, alpha=ALPHA,
                       config: LoopConfig = LoopConfig(), max_pushes: int = 3,
                       stop_std: float | None = None, progress=None, **kw):
    """The lifelong loop (:mod:`vtcm_jax.loop.lifelong`) with a sequence of pushes per object:
    in the natural order, the CM-GP's prior for object ``i``, its pushes until sure
    (:func:`run_sequences`, one object at a time: the next prior depends on this result), then
    the surprise rule and the refits (:func:`vtcm_jax.loop.lifelong.learn`, compiled once).
    ``progress()`` after each object. Returns ``(LoopHistory, surprise GP, all-points GP,
    Sequence)`` with the objects' sequences stacked; keywords ``kw`` as :func:`run_rounds`
    (the filter's options are ``config.options``)."""
    kw = dict(kw, options=config.options)
    n = len(specs)
    gp_beta = canonical(jnp.asarray(seen.beta, jnp.float32))
    gt = jnp.asarray([s.mass for s in specs], jnp.float32)
    state = init_state(config)
    rows, seqs = [], []
    for i in range(n):  # sequential by nature: each prior is the GP after the objects before
        mean0, var0 = cmgp.predict(state.gp_surprise, gp_beta[i])
        seq = run_sequences(specs, seen, np.asarray([mean0]), np.asarray([var0]),
                            key=jax.random.fold_in(key, i), params=params, objects=[i],
                            max_pushes=max_pushes, stop_std=stop_std, **kw)
        state, row = _learn(state, gp_beta, i, mean0, var0, jnp.float32(seq.mass_mean[0, -1]),
                            jnp.float32(seq.mass_var[0, -1]), gt, jnp.float32(alpha),
                            config=config)
        rows.append(dict(prior_mean=mean0, prior_var=var0, mass_mean=seq.mass_mean[0],
                         mass_var=seq.mass_var[0], **row))
        seqs.append(seq)
        if progress is not None:
            progress()
    stack = lambda k: np.stack([np.asarray(r[k]) for r in rows])
    hist = LoopHistory(order=np.arange(n), **{k: stack(k) for k in rows[0]})
    seq = Sequence(*(np.concatenate([getattr(s, f) for s in seqs]) for f in Sequence._fields
                     if f != "dt"), dt=seqs[0].dt)
    return hist, state.gp_surprise, state.gp_all, seq
