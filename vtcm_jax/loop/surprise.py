"""Surprise rule: decide whether an explored object enters the CM-GP's dataset (METHOD.md Sec. 7).

With the GP prior ``N(mu_0, sigma_0^2)`` on the object's mass and the filter's final mean ``mu_H``:

* ``"mahalanobis"`` (default, **A20**): ``(mu_H - mu_0)^2 / sigma_0^2``, which equals
  ``2 (NLL - 1/2 log(2 pi sigma_0^2))`` with ``NLL = -log N(mu_H; mu_0, sigma_0^2)``;
* ``"literal"``: the paper's printed form ``(mu_H - mu_0)^2 sigma_0^2`` (units kg^4);
* ``"nll"``: the full Gaussian NLL ``1/2 (mahalanobis + log(2 pi sigma_0^2))`` (favours vague
  priors);
* ``"bayesian"``: Bayesian surprise (Itti & Baldi 2009, "Bayesian surprise attracts human
  attention"), the KL divergence of the filter's posterior ``N(mu_H, sigma_H^2)`` from the prior,
  ``1/2 (sigma_H^2 / sigma_0^2 + (mu_H - mu_0)^2 / sigma_0^2 - 1 + log(sigma_0^2 / sigma_H^2))``
  (nats). It is large when the prior is wrong *or* much wider than what the push revealed, so
  an uncertain GP keeps learning instead of starving.

The object is added when ``surprise >= alpha`` or when the dataset is empty (A9: the first
object is always added); a calibrated CM-GP always takes its first ``cmgp.MIN_FIT`` objects
(:func:`vtcm_jax.cmgp.warmup`: before then its hyper-parameters are not fitted and its width is
its hyperprior's, which nothing surprises, so it would never be fitted).

The default, Mahalanobis with ``alpha = 0.25``, is the choice of ``benchmarks/cross_modal.py``'s
sweep (Mahalanobis 0.125 / 0.25 / 0.5 / 1, Bayesian 2 / 3 / 4 nats) on seeds 7 and 8 of
paper30, household and printed15, which the reported figures (seeds 0-4) do not use, by a rule
fixed before it ran: of the settings whose surprise GP kept at most 60 % of household's objects
(the bound of issue 12, which sets it for household), the lowest mean ratio over all runs of its
MSE after 15 objects to the all-points GP's (benchmarks/README.md). All functions are jnp
code that broadcasts over objects.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax.errors import InputError, as_finite_array
from vtcm_jax.geometry.superquadric import canonical

FORMS = ("mahalanobis", "literal", "nll", "bayesian")
ALPHA = 0.25  # the sweep's choice (module docstring)
FORM = "mahalanobis"


def surprise(mu_h, mu_0, var_0, *, form: str = "mahalanobis", var_h=None):
    """Surprise of the filter's result ``mu_h`` (kg; posterior variance ``var_h`` kg^2, needed by
    ``"bayesian"`` only) under the prior ``N(mu_0, var_0)`` (kg, kg^2)."""
    if form not in FORMS:
        raise InputError(f"surprise form: expected one of {', '.join(FORMS)}, got {form!r}")
    d2 = jnp.square(jnp.asarray(mu_h) - mu_0)
    if form == "literal":
        return d2 * var_0
    maha = d2 / var_0
    if form == "nll":
        return 0.5 * (maha + jnp.log(2.0 * np.pi * var_0))
    if form == "bayesian":
        if var_h is None:
            raise InputError("surprise form 'bayesian' needs the posterior variance var_h")
        ratio = jnp.asarray(var_h) / var_0
        return 0.5 * (ratio + maha - 1.0 - jnp.log(ratio))
    return maha


def should_add(score, n_data, *, alpha: float = ALPHA, warmup: int = 1):
    """Add the object if ``score >= alpha`` or the dataset holds fewer than ``warmup`` objects
    (``n_data``; A9: the first is always added)."""
    return (score >= alpha) | (jnp.asarray(n_data) < warmup)


def data_fraction(added) -> jax.Array:
    """Fraction of explored objects kept in the dataset, from the boolean decisions ``added``."""
    added = jnp.asarray(added)
    return jnp.mean(added.astype(jnp.float32)) if added.size else jnp.asarray(0.0)


def update(model: cmgp.Model, beta, mu_h, *, alpha: float = ALPHA, form: str = "mahalanobis",
           var_h=None, **refit_kwargs):
    """One step of the lifelong loop after exploring shape ``beta [5]`` with filter mean ``mu_h``.

    Scores ``mu_h`` against the model's prior at ``beta``; if it is surprising (or the dataset
    holds fewer than ``cmgp.warmup(model)`` objects) inserts ``(beta, mu_h)`` and refits.
    Returns ``(model, score, added)``. Host-level: the refit runs only when the point is added.
    The GP sees ``superquadric.canonical(beta)``, as in :func:`vtcm_jax.loop.lifelong.lifelong`.
    """
    beta = canonical(jnp.asarray(as_finite_array(beta, "beta", shape=(cmgp.D,))))
    mu_0, var_0 = cmgp.predict(model, beta)
    score = surprise(mu_h, mu_0, var_0, form=form, var_h=var_h)
    added = bool(should_add(score, model.n, alpha=alpha, warmup=cmgp.warmup(model)))
    if added:
        model = cmgp.refit(cmgp.add(model, beta, mu_h), **refit_kwargs)
    return model, score, added
