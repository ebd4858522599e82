"""The lifelong predictive cross-modal exploration loop (the paper's Fig. 2 and Sec. III).

For each object of a sequence: the CM-GP predicts a mass prior from the fitted superquadric, the
dual filter infers the mass during the push with that prior, the surprise of the result under
the prior decides whether ``(shape, mass)`` joins the GP's dataset, and the GP is refitted. A
second GP is given every result (the no-surprise baseline; trained on the same filter
estimates).

Pure and jittable: :func:`loop_step` maps a :class:`LoopState` carry and one object to the next
carry and a :class:`LoopHistory` row, and :func:`lifelong` is a ``lax.scan`` of it over the
visiting order (``vmap`` of it runs several orders at once). The compiled entry points are in
:mod:`vtcm_jax.pipelines.demo`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vtcm_jax.cmgp import gp as cmgp
from vtcm_jax.cmgp.api import DEFAULT_MODEL, MODELS
from vtcm_jax.filter import dual as F
from vtcm_jax.filter.estimator import InteractionModel, estimate
from vtcm_jax.geometry.superquadric import canonical
from vtcm_jax.loop import surprise as surprise_mod
from vtcm_jax.loop.surprise import ALPHA, FORM


class LoopData(NamedTuple):
    """Per-object inputs of the loop, batched over objects on axis 0 (natural order)."""

    beta: jax.Array  # [n, 5] fitted superquadrics (the GP sees superquadric.canonical of them)
    gt_mass: jax.Array  # [n] kg (for evaluation only; the loop never reads it)
    model: InteractionModel  # [n] process/observation-model inputs
    obs: F.Observations  # [n] observations of the push
    pose0: jax.Array  # [n, 3] fitted initial pose


class LoopConfig(NamedTuple):
    """Static choices of the loop (hashable): the filter's options, the GP's capacity and refit
    budget, the surprise form (:mod:`vtcm_jax.loop.surprise`) and the CM-GP model, a name of
    :data:`vtcm_jax.cmgp.MODELS` (default the CLI's, :data:`vtcm_jax.cmgp.DEFAULT_MODEL`)."""

    options: F.FilterOptions = F.FilterOptions()
    capacity: int = cmgp.CAPACITY
    gp_steps: int = 30
    form: str = FORM
    cm_gp: str = DEFAULT_MODEL


class LoopState(NamedTuple):
    """The carry of the loop's scan."""

    gp_surprise: cmgp.Model  # the CM-GP that keeps only surprising objects
    gp_all: cmgp.Model  # the CM-GP given every object (baseline)
    seen: jax.Array  # [] int32, objects explored so far


class LoopHistory(NamedTuple):
    """What happened at each interaction, in the order the objects were met."""

    order: jax.Array  # [n] object index of each interaction
    prior_mean: jax.Array  # [n] CM-GP prior mean, kg
    prior_var: jax.Array  # [n] kg^2
    mass_mean: jax.Array  # [n, T+1] filter mass mean over the push (index 0: prior)
    mass_var: jax.Array  # [n, T+1]
    surprise: jax.Array  # [n]
    added: jax.Array  # [n] bool
    gp_mse_surprise: jax.Array  # [n] MSE of the surprise GP over all objects, after the step
    gp_mse_all: jax.Array  # [n] the same for the GP given every point
    data_used: jax.Array  # [n] points in the surprise GP / points seen so far


def init_state(config: LoopConfig = LoopConfig()) -> LoopState:
    """The carry before the first object: two empty CM-GPs (the flat prior, A9)."""
    if config.cm_gp not in MODELS:
        raise ValueError(f"cm_gp {config.cm_gp!r} is not one of {', '.join(MODELS)}")
    gp0 = cmgp.empty(config.capacity, **MODELS[config.cm_gp])
    return LoopState(gp0, gp0, jnp.int32(0))


def _gp_mse(gp, beta, gt):
    mu, _ = cmgp.predict(gp, beta)
    return jnp.mean((mu - gt) ** 2)


def loop_step(state: LoopState, i, key, data: LoopData, params: F.FilterParams, alpha,
              config: LoopConfig = LoopConfig()) -> tuple[LoopState, LoopHistory]:
    """Explore object ``i`` with filter key ``key``: GP prior -> filter -> surprise -> refit.

    Returns the next carry and this interaction's :class:`LoopHistory` row (without ``order``).
    """
    # the GP's inputs: one representative per shape (a square fitted as a diamond would look
    # like a new shape to the GP and get its twin's mass with false confidence)
    gp_beta = canonical(data.beta)
    mean0, var0 = cmgp.predict(state.gp_surprise, gp_beta[i])
    take = lambda tree: jax.tree.map(lambda a: a[i], tree)
    res = estimate(F.prior_belief(data.pose0[i], mean0, var0), take(data.obs), take(data.model),
                   params, key=key, options=config.options)
    state, row = learn(state, gp_beta, i, mean0, var0, res.means[-1, 3], res.covs[-1, 3, 3],
                       data.gt_mass, alpha, config)
    return state, dict(prior_mean=mean0, prior_var=var0, mass_mean=res.means[:, 3],
                       mass_var=res.covs[:, 3, 3], **row)


def learn(state: LoopState, gp_beta, i, mean0, var0, mu_h, var_h, gt_mass, alpha,
          config: LoopConfig = LoopConfig()):
    """The loop's second half for object ``i`` of the shapes ``gp_beta [n, 5]`` (canonical):
    the surprise of the filter's estimate ``N(mu_h, var_h)`` under the prior ``N(mean0, var0)``
    (kg, kg^2), the add rule and the refits. ``gt_mass [n]`` only scores the GPs. Returns the
    next carry and the row's ``surprise, added, gp_mse_surprise, gp_mse_all, data_used``."""
    refit = lambda g, b, m: cmgp.refit(cmgp.add(g, b, m), n_steps=config.gp_steps)
    beta = gp_beta[i]
    s = surprise_mod.surprise(mu_h, mean0, var0, form=config.form, var_h=var_h)
    added = surprise_mod.should_add(s, state.gp_surprise.n, alpha=alpha,
                                    warmup=cmgp.warmup(state.gp_surprise))
    # only a changed dataset needs a refit (a real branch unless vmapped over orders)
    gp_s = jax.lax.cond(added, lambda g: refit(g, beta, mu_h), lambda g: g, state.gp_surprise)
    gp_all = refit(state.gp_all, beta, mu_h)
    seen = state.seen + 1
    row = dict(surprise=s, added=added, gp_mse_surprise=_gp_mse(gp_s, gp_beta, gt_mass),
               gp_mse_all=_gp_mse(gp_all, gp_beta, gt_mass), data_used=gp_s.n / seen)
    return LoopState(gp_s, gp_all, seen), row


def lifelong(data: LoopData, order, key, params: F.FilterParams, *, alpha=ALPHA,
             options: F.FilterOptions = F.FilterOptions(), capacity: int = cmgp.CAPACITY,
             gp_steps: int = 30, form: str = FORM, cm_gp: str = DEFAULT_MODEL):
    """Run the loop over ``order [n]`` (object indices) as one ``lax.scan`` of :func:`loop_step`.

    Pure (jit it, or use :func:`vtcm_jax.pipelines.demo.run_loop`) and vmappable. ``cm_gp``
    names the CM-GP model (:data:`vtcm_jax.cmgp.MODELS`); ``form`` and ``alpha`` the surprise
    rule. Returns ``(LoopHistory, final surprise GP, final all-points GP)``.
    """
    config = LoopConfig(options, capacity, gp_steps, form, cm_gp)
    n = order.shape[0]
    # one filter key per object, not per step: with the key of the constant-prior baselines
    # every arm filters each object with the same Monte-Carlo draws, so their difference is
    # the prior's alone
    keys = jax.random.split(key, n)[order]

    def body(state, xs):
        i, k = xs
        return loop_step(state, i, k, data, params, alpha, config)

    final, rows = jax.lax.scan(body, init_state(config), (order, keys))
    return LoopHistory(order=order, **rows), final.gp_surprise, final.gp_all


def lifelong_orders(data: LoopData, orders, keys, params: F.FilterParams, *, alpha=ALPHA,
                    **config):
    """``K`` orders at once: ``vmap`` of :func:`lifelong` over ``orders [K, n]``, ``keys [K]``
    (pure; :func:`vtcm_jax.pipelines.demo.run_orders` compiles it and splits the orders over
    the devices)."""
    one = lambda o, k: lifelong(data, o, k, params, alpha=alpha, **config)
    return jax.vmap(one)(orders, keys)
