"""Differentiable experiments: learn the dual filter's noise parameters from logged pushes.

The paper tuned ``sigma_obs`` (vision, touch) and ``Q`` by hand. With fixed PRNG keys the whole
filter is a smooth function of them (reparameterised Monte-Carlo draws, log-sum-exp weights,
Cholesky factors, the soft splatting renderer), so the error of the mass estimate over a set of
training interactions can be minimised with optax.

Loss: the mean over interactions and time steps of the squared relative mass error,
``mean_{i,t} ((m_hat_it - m_i) / m_i)^2``, which rewards fast convergence as well as a good final
value, plus ``nll_weight`` times the Gaussian negative log-likelihood of the truth under the
final belief (calibration). Learned parameters (log space, so they stay positive):
``sigma_vision``, ``sigma_touch``, the diagonal of ``Q``, the soft renderer's width
``sigma_px`` and the Liu-West discount ``delta`` (through a logit; it only changes the estimate
under ``mass_variance="literal"``, and its gradient is 0 under the default moment rule, A17).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from vtcm_jax import render as render_model
from vtcm_jax.filter import dual as F
from vtcm_jax.filter.estimator import InteractionModel, observe_soft, process


class Tunables(NamedTuple):
    """Unconstrained parameters (log / logit space)."""

    log_sigma_vision: jax.Array  # []
    log_sigma_touch: jax.Array  # []
    log_q: jax.Array  # [3]
    logit_delta: jax.Array  # []
    log_sigma_px: jax.Array  # []


def to_tunables(params: F.FilterParams, sigma_px=0.7) -> Tunables:
    """The unconstrained :class:`Tunables` of filter parameters and a soft-renderer width."""
    return Tunables(
        jnp.log(params.sigma_vision),
        jnp.log(params.sigma_touch),
        jnp.log(params.q_diag),
        jnp.log(params.delta / (1 - params.delta)),
        jnp.log(jnp.float32(sigma_px)),
    )


def from_tunables(t: Tunables, m_min=0.01) -> tuple[F.FilterParams, render_model.SoftParams]:
    """``(FilterParams, SoftParams)`` from :class:`Tunables` (the inverse of
    :func:`to_tunables`)."""
    params = F.FilterParams(
        q_diag=jnp.exp(t.log_q),
        sigma_vision=jnp.exp(t.log_sigma_vision),
        sigma_touch=jnp.exp(t.log_sigma_touch),
        delta=jax.nn.sigmoid(t.logit_delta),
        m_min=jnp.float32(m_min),
    )
    soft = render_model.soft_params(sigma_px=jnp.exp(t.log_sigma_px))
    return params, soft


def _with_soft(model: InteractionModel, soft) -> InteractionModel:
    n = model.dt.shape[0]
    return model._replace(soft=jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), soft))


def _filter(t: Tunables, prior, obs, model, keys, options):
    """The batched filter with the soft renderer at the parameters ``t``."""
    params, soft = from_tunables(t)
    return F.run_batch(prior, obs, _with_soft(model, soft), params, keys=keys,
                       process_fn=process, observe_fn=observe_soft, options=options)


def loss(
    t: Tunables,
    prior: F.Belief,
    obs: F.Observations,
    model: InteractionModel,
    gt_mass,
    keys,
    *,
    nll_weight=0.0,
    options: F.FilterOptions = F.FilterOptions(),
):
    """Scalar training loss over a batch of interactions (see module docstring)."""
    res = _filter(t, prior, obs, model, keys, options)
    m = res.means[:, 1:, 3]
    rel = (m - gt_mass[:, None]) / gt_mass[:, None]
    P = res.covs[:, -1, 3, 3]
    nll = 0.5 * jnp.log(2 * jnp.pi * P) + 0.5 * (res.means[:, -1, 3] - gt_mass) ** 2 / P
    return jnp.mean(rel**2) + nll_weight * jnp.mean(nll)


# one compiled gradient for every caller (the training loop, the tests, the notebook)
loss_fn = jax.jit(loss, static_argnames=("options",))
"""Compiled :func:`loss` (a public entry point)."""
loss_and_grad = jax.jit(jax.value_and_grad(loss), static_argnames=("options",))
"""Compiled ``(loss, d loss / d tunables)`` (a public entry point)."""


def final_errors(
    t: Tunables, prior, obs, model, gt_mass, keys, options: F.FilterOptions = F.FilterOptions()
):
    """Per-interaction final relative mass error and time-averaged squared relative error."""
    res = _filter(t, prior, obs, model, keys, options)
    m = res.means[:, :, 3]
    rel = (m - gt_mass[:, None]) / gt_mass[:, None]
    return jnp.abs(rel[:, -1]), jnp.mean(rel[:, 1:] ** 2, axis=1)


def fit(
    t0: Tunables,
    prior,
    obs,
    model,
    gt_mass,
    *,
    key,
    steps: int = 30,
    learning_rate: float = 0.05,
    nll_weight: float = 0.0,
    options: F.FilterOptions = F.FilterOptions(),
    callback=None,
):
    """Minimise :func:`loss_fn` with Adam from ``t0``. A fresh key per step keeps the learned
    values from fitting one Monte-Carlo draw. Returns ``(tunables, losses)``."""
    opt = optax.adam(learning_rate)
    state = opt.init(t0)
    n = gt_mass.shape[0]
    t, losses = t0, []
    # the NLL weight is passed only when used: a call without it is the program that direct
    # calls of loss_and_grad compile (a keyword compiles another, 40 s on a 2-core CPU)
    extra = {"nll_weight": nll_weight} if nll_weight else {}
    for i, k in enumerate(jax.random.split(key, steps)):  # optimiser steps, not hot code
        value, g = loss_and_grad(
            t, prior, obs, model, gt_mass, jax.random.split(k, n), options=options, **extra
        )
        g = jax.tree.map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g)
        upd, state = opt.update(g, state, t)
        t = optax.apply_updates(t, upd)
        losses.append(float(value))
        if callback is not None:
            callback(i, float(value), t)
    return t, losses
