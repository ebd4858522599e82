"""Validated, compiled entry points of the CM-GP for host code (NumPy in, arrays out).

Each checks its inputs (:class:`vtcm_jax.errors.InputError` on bad ones) and runs one compiled
program of the pure core :mod:`vtcm_jax.cmgp.gp`; a second call with new values of the same
shapes does not recompile. Code that is itself traced (the lifelong loop) calls the core.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.cmgp import gp
from vtcm_jax.cmgp.gp import (
    CAPACITY,
    DEFAULT_BOUNDS,
    M_MIN,
    SIGMA_MIN,
    Bounds,
    D,
    HyperPrior,
    Model,
)
from vtcm_jax.errors import InputError, as_finite_array

_add = jax.jit(gp.add)
_refit = jax.jit(gp.refit, static_argnames=("n_steps", "shared_length"))
_predict = jax.jit(gp.predict, static_argnames=("include_noise",))
_lml = jax.jit(gp.log_marginal_likelihood, static_argnames=("natural",))

# the named CM-GP models of the CLI (`vtcm demo --cm-gp`, cmgp.json's "model") -> fit options
MODELS = {"calibrated": {"calibrated": True, "learn_mean": False},
          "learned-mean": {"calibrated": True, "learn_mean": True},
          "plain": {"calibrated": False, "learn_mean": False}}


def _check_mass(y, name):
    if np.any(y <= 0):
        bad = y.ravel()[np.argmax(y.ravel() <= 0)]
        raise InputError(f"{name}: masses must be > 0 kg, got {bad!r}")
    return y


def add(model: Model, x, y) -> Model:
    """Insert ``(x [5], y [] kg)`` into the first free slot (no refit); raises
    :class:`InputError` for bad values or a full buffer. Call :func:`refit` afterwards."""
    as_finite_array(x, "x", shape=(D,))
    _check_mass(as_finite_array(y, "y", shape=()), "y")
    if bool(np.all(np.asarray(model.mask))):
        raise InputError(f"cmgp.add: dataset full (capacity {model.mask.shape[0]})")
    return _add(model, jnp.asarray(x, model.X.dtype), jnp.asarray(y, model.y.dtype))


def refit(model: Model, *, key=None, bounds: Bounds = DEFAULT_BOUNDS, n_steps: int = 30,
          shared_length: bool = False) -> Model:
    """:func:`vtcm_jax.cmgp.gp.refit`, compiled (one program per ``n_steps``,
    ``shared_length``)."""
    bounds = Bounds(*(tuple(float(v) for v in b) for b in bounds))
    return _refit(model, key=key, bounds=bounds, n_steps=n_steps, shared_length=shared_length)


def fit(X, y, *, key=None, capacity: int = CAPACITY, calibrated: bool = True,
        additive: bool = False, log_mass: bool = False, shared_length: bool = False,
        bounds: Bounds = DEFAULT_BOUNDS, hyperprior: HyperPrior | None = None,
        learn_mean: bool = False, n_steps: int = 30) -> Model:
    """Fit a CM-GP to shapes ``X [n, 5]`` and masses ``y [n]`` (kg); ``n <= capacity``.

    Deterministic without ``key`` (restart grid); ``key`` adds random restarts. See
    :mod:`vtcm_jax.cmgp.gp` for the models (A8, A9, ``learn_mean``). Raises
    :class:`InputError` on bad input.
    """
    X = as_finite_array(X, "X", shape=(None, D))
    y = _check_mass(as_finite_array(y, "y", shape=(X.shape[0],)), "y")
    if X.shape[0] > capacity:
        raise InputError(f"X: {X.shape[0]} rows exceed the capacity {capacity}")
    m = gp.empty(capacity, calibrated=calibrated, additive=additive, log_mass=log_mass,
                 hyperprior=hyperprior, learn_mean=learn_mean)
    n = X.shape[0]
    Xp = np.zeros((capacity, D))
    Xp[:n] = X
    yp = np.zeros((capacity,))
    yp[:n] = y
    m = m._replace(X=jnp.asarray(Xp, m.X.dtype), y=jnp.asarray(yp, m.y.dtype),
                   mask=jnp.asarray(np.arange(capacity) < n))
    return refit(m, key=key, bounds=bounds, n_steps=n_steps, shared_length=shared_length)


def predict(model: Model, Xq, *, include_noise: bool = True, sigma_min: float = SIGMA_MIN,
            m_min: float = M_MIN):
    """Predictive mass ``(mean [m], variance [m])`` in kg and kg^2 at shapes ``Xq [m, 5]``
    (``Xq [5]`` gives scalars); :func:`vtcm_jax.cmgp.gp.predict`, validated and compiled."""
    Xq = as_finite_array(Xq, "Xq")
    if Xq.ndim not in (1, 2) or Xq.shape[-1] != D:
        raise InputError(f"Xq: expected shape mx5 or 5, got {Xq.shape}")
    single = Xq.ndim == 1
    mu, var = _predict(model, jnp.atleast_2d(jnp.asarray(Xq, model.X.dtype)),
                       include_noise=include_noise, sigma_min=sigma_min, m_min=m_min)
    return (mu[0], var[0]) if single else (mu, var)


def log_marginal_likelihood(model: Model, *, natural: bool = False):
    """:func:`vtcm_jax.cmgp.gp.log_marginal_likelihood`, compiled."""
    return _lml(model, natural=natural)
