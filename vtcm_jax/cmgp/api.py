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
from vtcm_jax.geometry.superquadric import EPS_MAX, EPS_MIN

_add = jax.jit(gp.add)
_refit = jax.jit(gp.refit, static_argnames=("n_steps", "shared_length"))
_predict = jax.jit(gp.predict, static_argnames=("include_noise",))
_lml = jax.jit(gp.log_marginal_likelihood, static_argnames=("natural",))

# the named CM-GP models of the CLI (`vtcm demo --cm-gp`, cmgp.json's "model") -> fit options
def _model(calibrated=True, learn_mean=False, density=False, robust_mean=False,
           volume_basis=False, volume_average=False) -> dict:
    return dict(calibrated=calibrated, learn_mean=learn_mean, density=density,
                robust_mean=robust_mean, volume_basis=volume_basis, volume_average=volume_average)


MODELS = {"calibrated": _model(), "learned-mean": _model(learn_mean=True),
          "robust-mean": _model(robust_mean=True), "density": _model(density=True),
          "volume-mean": _model(robust_mean=True, volume_basis=True),
          "volume-average": _model(robust_mean=True, volume_average=True),
          "plain": _model(calibrated=False)}
DEFAULT_MODEL = "robust-mean"  # the CLI's (`vtcm demo`, `vtcm study`); see benchmarks/README.md
LOOP_MODELS = tuple(m for m in MODELS if MODELS[m]["calibrated"])  # those a study compares


MASS_RANGE = (0.001, 100.0)
"""kg, the masses a CM-GP may learn or a prior give: from a gram (the object specs' least) to
what a tabletop pusher could move (100 kg needs 300 N at friction 0.3); beyond it the values
are in other units."""
AXIS_MAX = 2.0  # m: the largest semi-axis of a pushable object (beyond: millimetres?)


def check_masses(y, name: str = "y", *, least: float = 0.0) -> np.ndarray:
    """``y`` (kg) if every mass is > 0, >= ``least`` and <= the top of :data:`MASS_RANGE`, else
    InputError. (A filter's estimate of a 1 g object may fall below a gram: the GP learns it;
    a prior's ``least`` is the range's gram.)"""
    y = np.asarray(y, np.float64)
    if np.any(y <= 0):
        raise InputError(f"{name} (masses, kg) must be > 0, got {float(y[y <= 0].flat[0]):g}")
    lo, hi = max(least, 0.0), MASS_RANGE[1]
    bad = (y < lo) | (y > hi)
    if bad.any():
        span = f"[{lo:g}, {hi:g}]" if lo > 0 else f"(0, {hi:g}]"
        raise InputError(f"{name} = {float(y[bad].flat[0]):g} kg is outside {span} kg "
                         "(is it in grams?)")
    return y


def check_shapes(X, name: str = "X", *, axis_max: float = AXIS_MAX) -> np.ndarray:
    """``X [..., 5]`` (eps1, eps2, ax, ay, az) if the exponents lie in the superquadric's
    [EPS_MIN, EPS_MAX] and the semi-axes in (0, ``axis_max``] m, else InputError."""
    X = np.asarray(X, np.float64)
    eps, ax = X[..., :2], X[..., 2:]
    bad = (eps < EPS_MIN - 1e-6) | (eps > EPS_MAX + 1e-6)  # (float32 rounding of the bounds)
    if bad.any():
        raise InputError(f"{name}'s exponents (columns 1-2) must be in [{EPS_MIN:g}, "
                         f"{EPS_MAX:g}], got {float(eps[bad].flat[0]):g}")
    if np.any(ax <= 0) or np.any(ax > axis_max):
        v = float(ax[(ax <= 0) | (ax > axis_max)].flat[0])
        raise InputError(f"{name}'s semi-axes (columns 3-5) must be in (0, {axis_max:g}] m, got "
                         f"{v:g}" + (" (is the dataset in millimetres?)" if v > 0 else ""))
    return X


def add(model: Model, x, y) -> Model:
    """Insert ``(x [5], y [] kg)`` into the first free slot (no refit); raises
    :class:`InputError` for bad values or a full buffer. Call :func:`refit` afterwards."""
    check_shapes(as_finite_array(x, "x", shape=(D,)), "x")
    check_masses(as_finite_array(y, "y", shape=()), "y")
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
        learn_mean: bool = False, density: bool = False, robust_mean: bool = False,
        volume_basis: bool = False, volume_average: bool = False, n_steps: int = 30) -> Model:
    """Fit a CM-GP to shapes ``X [n, 5]`` and masses ``y [n]`` (kg); ``n <= capacity``.

    Deterministic without ``key`` (restart grid); ``key`` adds random restarts. See
    :mod:`vtcm_jax.cmgp.gp` for the models (A8, A9, ``learn_mean``, ``density``,
    ``robust_mean``). Raises
    :class:`InputError` on bad input.
    """
    X = check_shapes(as_finite_array(X, "X", shape=(None, D)), "X")
    y = check_masses(as_finite_array(y, "y", shape=(X.shape[0],)), "y")
    if X.shape[0] > capacity:
        raise InputError(f"X: {X.shape[0]} rows exceed the capacity {capacity}")
    m = gp.empty(capacity, calibrated=calibrated, additive=additive, log_mass=log_mass,
                 hyperprior=hyperprior, learn_mean=learn_mean, density=density,
                 robust_mean=robust_mean, volume_basis=volume_basis,
                 volume_average=volume_average)
    n = X.shape[0]
    Xp = np.zeros((capacity, D))
    Xp[:n] = X
    yp = np.zeros((capacity,))
    yp[:n] = y
    m = gp.with_data(m, Xp, yp, np.arange(capacity) < n)
    return refit(m, key=key, bounds=bounds, n_steps=n_steps, shared_length=shared_length)


def predict(model: Model, Xq, *, include_noise: bool = True, sigma_min: float = SIGMA_MIN,
            m_min: float = M_MIN):
    """Predictive mass ``(mean [m], variance [m])`` in kg and kg^2 at shapes ``Xq [m, 5]``
    (``Xq [5]`` gives scalars); :func:`vtcm_jax.cmgp.gp.predict`, validated and compiled."""
    Xq = as_finite_array(Xq, "Xq")
    if Xq.ndim not in (1, 2) or Xq.shape[-1] != D:
        raise InputError(f"Xq: expected shape mx5 or 5, got {Xq.shape}")
    check_shapes(Xq, "Xq", axis_max=np.inf)  # a big fitted shape is far from data, not wrong
    single = Xq.ndim == 1
    mu, var = _predict(model, jnp.atleast_2d(jnp.asarray(Xq, model.X.dtype)),
                       include_noise=include_noise, sigma_min=sigma_min, m_min=m_min)
    return (mu[0], var[0]) if single else (mu, var)


def log_marginal_likelihood(model: Model, *, natural: bool = False):
    """:func:`vtcm_jax.cmgp.gp.log_marginal_likelihood`, compiled."""
    return _lml(model, natural=natural)
