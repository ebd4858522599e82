"""Dual filter over pose and mass (Dutta et al. 2023; the paper's Sec. II-D; METHOD.md Sec. 6).

The belief is a joint Gaussian ``N(mean [4], cov [4, 4])`` over ``s = (x, y, theta, m)``. One step:

1. **Prediction** with ``C`` Monte-Carlo sigma points ``chi_j = mean + L eps_j`` (``L`` the
   Cholesky factor, A10; by default the standard-normal draws are moment-matched, i.e. shifted
   and whitened to exact zero mean and unit covariance, which removes the resampling noise that
   otherwise makes C = 100 points overconfident; ``moment_match=False`` gives plain draws), mass
   clamped to ``m_min`` for evaluating the models while the raw draws
   enter the moments (A11 default: invalid points are kept so the variance is preserved), pose
   propagated by the process model plus sampled diagonal process noise ``Q`` (A12 default),
   moments with Bessel's correction (the paper's weight ``1/C`` biases the variance low step by
   step) and theta averaged as residuals about the previous mean.
2. **Parameter update**. Default (``mass_update="conjugate"``): a Rao-Blackwellised update.
   The quasi-static force is linear in mass (A13), so given each pose point redrawn from the
   predicted belief the Gaussian mass prior and the force reading are conjugate; the exact
   per-pose posteriors, weighted by their marginal likelihoods, are moment-matched to
   ``N(phi_bar, V)``. A confident, wrong prior is then overcome at the pace of exact Bayes.
   Option ``"liu-west"`` (Liu & West 2001, the paper's form): redraw ``C`` points, weight them
   by the observation likelihood in log space (log-sum-exp), and match moments with the
   unbiased weighted variance (divided by ``1 - sum w^2``): ``N(phi_bar, V)`` (A17 default,
   discount ``delta = 0.99``; literal option ``h^2 V``). Either way the weights use the tactile
   term alone by default (``mass_weights="tactile"``): the image carries no information about
   mass (METHOD.md Sec. 4), and over 4,096 pixels its pose-driven weight noise collapses the
   effective sample size. ``"joint"`` is the paper's literal form.
3. **Conditional pose update**: Gaussian conditioning of the predicted pose on ``phi* = phi_bar``
   (A18 standard form) followed by a UKF update (alpha = 1, kappa = 0, beta = 2; Thrun et al.
   Table 3.4) using the push-through Woodbury identity, so the 4,098 x 4,098 innovation
   covariance is never formed.
4. **Recombination** ``bel(psi, phi) = bel(psi | phi) bel(phi)`` with the regression matrix
   ``A = Sigma_psi,phi / Sigma_phi`` held fixed (A19 default, Bishop eq. 2.105, PSD by
   construction); literal option: the predicted cross-covariance kept constant, then
   eigenvalue clipping.

:func:`make_dual_filter` builds the filter as a :class:`DualFilter` ``(init, step)`` pair, the
shape of optax's ``GradientTransformation``: ``init(prior) -> Belief`` and
``step(belief, k, obs_k, key, model_params, params) -> (belief, StepInfo)``. :func:`run` is a
``lax.scan`` of ``step``. The models are plain functions, written for one sigma point::

    process_fn(params, pose [3], mass [], k) -> pose [3]
    observe_fn(params, pose [3], mass [], k) -> (vision [Dv], touch [Dt])

where ``params`` is any pytree (batched with the interactions) and ``k`` the step index. A whole
interaction is one ``lax.scan``; a batch is a ``vmap`` of it (see :func:`run_batch`). Everything
here is pure and un-jitted: the caller compiles (:func:`vtcm_jax.filter.estimator.estimate_batch`).
Missing frames are masked: ``Observations.vision_valid`` / ``touch_valid`` switch a term off
(its inverse noise becomes 0), so a dropped frame is a prediction-only step for that modality.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax.errors import InputError, as_finite_array
from vtcm_jax.filter import observation
from vtcm_jax.geometry.rotations import wrap_angle
from vtcm_jax.io.logs import RETREAT_GAP

POSE_DIM = 3
THETA = 2  # index of theta in the state


class Belief(NamedTuple):
    """Joint Gaussian belief over (x [m], y [m], theta [rad], m [kg])."""

    mean: jax.Array  # [..., 4]
    cov: jax.Array  # [..., 4, 4]


class Observations(NamedTuple):
    """Observations of one interaction, step ``k`` observing the state after step ``k``."""

    vision: jax.Array  # [T, Dv] encoded image, flattened
    touch: jax.Array  # [T, Dt] contact force, N (world frame, pusher on object)
    vision_valid: jax.Array  # [T] bool (False masks the frame out) or [T, Dv] per pixel
    touch_valid: jax.Array  # [T] bool; False masks the reading out


class FilterParams(NamedTuple):
    """Tunable (differentiable, vmappable) filter parameters."""

    q_diag: jax.Array  # [3] process-noise variances per step: m^2, m^2, rad^2
    sigma_vision: jax.Array  # [] std of one encoded pixel (dimensionless)
    sigma_touch: jax.Array  # [] std of one force component, N
    delta: jax.Array  # [] Liu-West discount in (0, 1]; h^2 = 1 - a^2, a = (3 delta - 1) / (2 delta)
    m_min: jax.Array  # [] smallest mass the models are evaluated at, kg (A11)


def default_params(**overrides) -> FilterParams:
    """Hand-tuned defaults (dt = 0.1 s steps, 64 x 64 depth images, forces in N)."""
    p = dict(
        q_diag=jnp.array([2e-4**2, 2e-4**2, 2e-3**2], jnp.float32),
        sigma_vision=jnp.float32(0.5),
        sigma_touch=jnp.float32(0.5),
        delta=jnp.float32(0.99),
        m_min=jnp.float32(0.01),
    )
    p.update({k: jnp.asarray(v, jnp.float32) for k, v in overrides.items()})
    return FilterParams(**p)


class FilterOptions(NamedTuple):
    """Static choices (hashable): METHOD.md's defaults; the paper's literal forms as options."""

    n_sigma: int = 100  # C, Monte-Carlo sigma points
    mass_update: str = "conjugate"  # "conjugate" (Rao-Blackwellised, exact given pose) | "liu-west"
    mass_weights: str = "tactile"  # "tactile" (default) | "joint" (paper: vision + touch)
    mass_variance: str = "moment"  # "moment": V (A17 default) | "literal": h^2 V
    cross_cov: str = "chain"  # "chain": A fixed, Bishop 2.105 (A19) | "literal": constant + clip
    zero_weak_cross: bool = False  # zero A when |corr| < 2 / sqrt(C) (Monte-Carlo noise)
    moment_match: bool = True  # draws with exact sample mean and covariance (variance reduction)
    var_floor: float = 1e-8  # floor on variances (kg^2, m^2) so a collapsed cloud stays PD


class Health(NamedTuple):
    """What the step had to repair (per step; :class:`FilterResult` stacks them to ``[T]``).

    Each repair is a documented fallback, counted here and never silent:

    * ``weights_nonfinite``: log-weights that were NaN/inf (a model output blew up) and were
      given weight 0;
    * ``weights_fallback``: no weight was finite (the reading overflowed the model), so the
      reading was dropped for this step: uniform weights, the mass prior kept, no force term
      in the pose update;
    * ``cov_clipped``: the pose posterior ``cov - K S K^T`` (not PSD by construction in finite
      precision) had a negative eigenvalue (any eigenvalue below ``var_floor`` is raised to it);
    * ``step_fallback``: the updated belief was non-finite, so the step kept the predicted one.
    """

    weights_nonfinite: jax.Array  # [] int32
    weights_fallback: jax.Array  # [] bool
    cov_clipped: jax.Array  # [] bool
    step_fallback: jax.Array  # [] bool


class StepInfo(NamedTuple):
    """Diagnostics of one filter step."""
    ess: jax.Array  # [] effective sample size of the parameter update
    loglik: jax.Array  # [] log mean likelihood of the redrawn points (model evidence proxy)
    health: Health


# ----------------------------------------------------------------------------- small pieces
def _chol(cov, floor):
    n = cov.shape[-1]
    cov = 0.5 * (cov + cov.T) + floor * jnp.eye(n, dtype=cov.dtype)
    return jnp.linalg.cholesky(cov)


def _std_normal(key, C: int, n: int, moment_match: bool):
    """``[C, n]`` standard-normal draws; with ``moment_match`` shifted and whitened so that their
    sample mean is exactly 0 and their (Bessel-corrected) sample covariance exactly I."""
    e = jax.random.normal(key, (C, n))
    if not moment_match:
        return e
    e = e - jnp.mean(e, axis=0)
    Le = jnp.linalg.cholesky(e.T @ e / (C - 1))
    return jax.scipy.linalg.solve_triangular(Le, e.T, lower=True).T


def _moments(points, ref_theta):
    """Mean and covariance (weight 1/C) of ``points [C, 4]``; theta as residuals about ref."""
    d_theta = wrap_angle(points[:, THETA] - ref_theta)
    mean_theta = ref_theta + jnp.mean(d_theta)
    pts = points.at[:, THETA].set(mean_theta + wrap_angle(points[:, THETA] - mean_theta))
    mean = jnp.mean(pts, axis=0).at[THETA].set(mean_theta)
    d = pts - mean
    # Bessel's correction: the paper's weight 1/C loses 1 % of the variance per step, which over
    # 50 steps (two draws each) makes the filter overconfident (NEES ~ 2)
    return mean, d.T @ d / (points.shape[0] - 1)


def _log_weight(pred, obs, r_inv):
    """The filter's log weight of one prediction: :func:`vtcm_jax.filter.observation.
    gaussian_loglik` without its constant, from the inverse noise ``r_inv`` (0 = masked)."""
    return observation.quadratic_loglik(pred, obs, r_inv)


def ukf_update(mean, cov, h: Callable, z, r_inv, *, alpha=1.0, kappa=0.0, beta=2.0):
    """UKF measurement update of ``N(mean [n], cov [n, n])`` for ``z = h(x) + v``, ``v ~ N(0, R)``.

    ``r_inv [D]`` is the diagonal of ``R^{-1}`` (0 masks an entry out). The innovation
    covariance ``S = Zc W Zc^T + R`` is never formed: with ``G = Zc^T R^{-1} Zc`` (2n+1 square),
    ``K (z - z_hat) = Xc W (I + G W)^{-1} Zc^T R^{-1} (z - z_hat)`` and
    ``K S K^T = Xc W (I + G W)^{-1} G W Xc^T`` (push-through Woodbury identity, valid for any
    weights). Theta residuals of the sigma points are wrapped. Returns ``(mean [n], cov [n, n])``.
    """
    n = mean.shape[0]
    lam = alpha**2 * (n + kappa) - n
    L = _chol((n + lam) * cov, 1e-12)
    offsets = jnp.concatenate([jnp.zeros((1, n)), L.T, -L.T])  # [2n+1, n]
    X = mean + offsets
    wm = jnp.full(2 * n + 1, 0.5 / (n + lam)).at[0].set(lam / (n + lam))
    wc = wm.at[0].add(1.0 - alpha**2 + beta)
    Z = jax.vmap(h)(X)  # [2n+1, D]
    z_hat = wm @ Z
    Zc = Z - z_hat  # rows are the centred columns of the text
    Xc = offsets  # X - mean (sigma points are symmetric, so the weighted mean is `mean`)
    ZR = Zc * r_inv  # Zc^T R^{-1} as rows
    G = ZR @ Zc.T  # [2n+1, 2n+1]
    M = jnp.eye(2 * n + 1) + G * wc[None, :]  # I + G W
    innov = ZR @ (z - z_hat)  # Zc^T R^{-1} (z - z_hat)
    XW = Xc.T * wc  # Xc W, [n, 2n+1]
    mean_new = mean + XW @ jnp.linalg.solve(M, innov)
    KSK = XW @ jnp.linalg.solve(M, G * wc[None, :]) @ Xc
    cov_new = cov - 0.5 * (KSK + KSK.T)
    return mean_new, cov_new


class _Weights(NamedTuple):
    w: jax.Array  # [C] normalised weights
    lse: jax.Array  # [] log-sum-exp of the finite log-weights (0 after a fallback)
    ess: jax.Array  # [] effective sample size
    nonfinite: jax.Array  # [] int32 count of NaN/inf log-weights (given weight 0)
    fallback: jax.Array  # [] bool: no finite log-weight, uniform weights used


def _weights(logw) -> _Weights:
    """Normalised weights from log-weights ``[C]``: NaN/+inf count as -inf (weight 0), and if
    none is finite the weights fall back to uniform (ESS = C); both are counted."""
    finite = jnp.isfinite(logw)
    logw = jnp.where(finite, logw, -jnp.inf)
    lse = jax.scipy.special.logsumexp(logw)
    ok = jnp.isfinite(lse)
    w = jnp.where(ok, jnp.exp(logw - jnp.where(ok, lse, 0.0)), 1.0 / logw.shape[0])
    return _Weights(w, jnp.where(ok, lse, 0.0), 1.0 / jnp.sum(w**2),
                    jnp.sum(~finite).astype(jnp.int32), ~ok)


def _liu_west_mass(chi2, zv, zt, rv, rt, k, model_params, params, observe_fn, options):
    """Liu & West (2001) kernel update of the mass from the redrawn points ``chi2 [C, 4]``:
    weighted mean and unbiased weighted variance (A17 default ``N(phi_bar, V)``)."""
    C = chi2.shape[0]
    m2 = jnp.maximum(chi2[:, 3], params.m_min)
    Zv, Zt = jax.vmap(observe_fn, (None, 0, 0, None))(model_params, chi2[:, :3], m2, k)
    ll_t = jax.vmap(_log_weight, (0, None, None))(Zt, zt, rt)
    ll_v = jax.vmap(_log_weight, (0, None, None))(Zv, zv, rv)
    wt = _weights(ll_t if options.mass_weights == "tactile" else ll_t + ll_v)
    w, ess = wt.w, wt.ess
    # the constraint m > 0 also holds for the reported mean (weights on raw draws can put it
    # below 0 for light objects early in a push); the variance is left as estimated
    phi_bar = jnp.maximum(w @ chi2[:, 3], params.m_min)
    # unbiased weighted variance (reliability weights): divide by 1 - sum w^2 = 1 - 1/ESS
    V = w @ (chi2[:, 3] - phi_bar) ** 2 / jnp.maximum(1.0 - 1.0 / ess, 1.0 / C)
    if options.mass_variance == "literal":
        a = (3 * params.delta - 1) / (2 * params.delta)
        V = (1 - a**2) * V
    return phi_bar, V, wt._replace(lse=wt.lse - jnp.log(C))


def _conjugate_mass(chi2, mu_bar, cov_bar, zv, zt, rv, rt, k, model_params, params, observe_fn,
                    options):
    """Rao-Blackwellised mass update: exact Bayes for the mass given each pose point.

    The quasi-static force is linear in mass (A13: ``f(psi, m) = m a(psi)``), so given a pose
    ``psi_j`` (the pose part of ``chi2 [C, 4]``, drawn from the predicted belief) the prior
    ``m | psi_j ~ N(mu_j, s)`` (Gaussian conditioning of the predicted joint) and the reading
    ``z_t ~ N(m a_j, R_t)`` are conjugate: the posterior is ``N(m_j, 1 / P_j)`` with
    ``P_j = 1/s + a_j^T R_t^-1 a_j`` and ``m_j = (mu_j / s + a_j^T R_t^-1 z_t) / P_j``, and
    ``psi_j`` is weighted by its marginal likelihood ``N(z_t; mu_j a_j, R_t + s a_j a_j^T)``
    (matrix determinant lemma, rank one). The mixture is moment-matched to ``N(phi_bar, V)``.
    Unlike the Liu-West draws, the update moves the mean as far as the data say, however far
    the prior is off. Requires ``observe_fn``'s touch output to be linear in mass.
    """
    C = chi2.shape[0]
    s_pp, s_pm, s_mm = cov_bar[:3, :3], cov_bar[:3, 3], cov_bar[3, 3]
    b = jnp.linalg.solve(s_pp + options.var_floor * jnp.eye(3), s_pm)
    s = jnp.maximum(s_mm - s_pm @ b, options.var_floor)  # var(m | psi)
    poses = chi2[:, :3]
    d_pose = poses - mu_bar[:3]
    d_pose = d_pose.at[:, THETA].set(wrap_angle(d_pose[:, THETA]))
    mu_j = mu_bar[3] + d_pose @ b  # [C] E[m | psi_j]
    Zv, A = jax.vmap(observe_fn, (None, 0, None, None))(model_params, poses, 1.0, k)
    aRa = jnp.sum(A * A * rt, axis=1)  # [C] a^T R^-1 a
    aRz = jnp.sum(A * zt * rt, axis=1)  # [C] a^T R^-1 z
    P = 1.0 / s + aRa
    m_j = (mu_j / s + aRz) / P
    # log N(z; mu a, R + s a a^T) up to a constant: Woodbury and the determinant lemma
    e_R_e = jnp.sum(rt * (zt - mu_j[:, None] * A) ** 2, axis=1)
    aRe = aRz - mu_j * aRa
    ll_t = -0.5 * (e_R_e - s * aRe**2 / (1.0 + s * aRa) + jnp.log1p(s * aRa))
    logw = ll_t
    if options.mass_weights == "joint":
        logw = logw + jax.vmap(_log_weight, (0, None, None))(Zv, zv, rv)
    wt = _weights(logw)
    # no usable weight: the reading is unusable (e.g. overflowed), so the prior stands
    m_j = jnp.where(wt.fallback, mu_j, m_j)
    P = jnp.where(wt.fallback, 1.0 / s, P)
    mean = wt.w @ m_j
    V = wt.w @ (1.0 / P + (m_j - mean) ** 2)
    return jnp.maximum(mean, params.m_min), V, wt._replace(lse=wt.lse - jnp.log(C))


# ----------------------------------------------------------------------------- one step
def filter_step(
    belief: Belief,
    k,
    obs_k,
    key,
    *,
    model_params: Any,
    params: FilterParams,
    process_fn: Callable,
    observe_fn: Callable,
    options: FilterOptions = FilterOptions(),
) -> tuple[Belief, StepInfo]:
    """One dual-filter step from the belief after step ``k - 1`` to the belief after step ``k``.

    ``obs_k`` is ``(vision [Dv], touch [Dt], vision_valid [] or [Dv], touch_valid [])``.
    """
    C = options.n_sigma
    zv, zt, v_ok, t_ok = obs_k
    k_draw, k_q, k_redraw = jax.random.split(key, 3)

    # 1. prediction
    L = _chol(belief.cov, options.var_floor)
    chi = belief.mean + _std_normal(k_draw, C, 4, options.moment_match) @ L.T
    m_eval = jnp.maximum(chi[:, 3], params.m_min)  # A11: clamp for evaluation only
    pose = jax.vmap(process_fn, (None, 0, 0, None))(model_params, chi[:, :3], m_eval, k)
    pose = pose + _std_normal(k_q, C, 3, options.moment_match) * jnp.sqrt(params.q_diag)
    pred = jnp.concatenate([pose, chi[:, 3:]], axis=1)
    mu_bar, cov_bar = _moments(pred, belief.mean[THETA])

    # 2. parameter update, weights in log space
    Lb = _chol(cov_bar, options.var_floor)
    chi2 = mu_bar + _std_normal(k_redraw, C, 4, options.moment_match) @ Lb.T
    rv, rt = observation.inverse_noise(params.sigma_vision, params.sigma_touch, v_ok, t_ok,
                                       n_pixels=zv.shape[-1])
    if options.mass_update == "conjugate":
        phi_bar, V, wt = _conjugate_mass(chi2, mu_bar, cov_bar, zv, zt, rv, rt, k,
                                         model_params, params, observe_fn, options)
    else:
        phi_bar, V, wt = _liu_west_mass(chi2, zv, zt, rv, rt, k, model_params, params,
                                        observe_fn, options)
    V = jnp.maximum(V, options.var_floor)

    # 3. conditional pose: condition on phi* = phi_bar, then UKF on the full observation
    s_pp, s_pm, s_mm = cov_bar[:3, :3], cov_bar[:3, 3], cov_bar[3, 3]
    A = s_pm / s_mm
    if options.zero_weak_cross:
        corr = s_pm / jnp.sqrt(jnp.diag(s_pp) * s_mm + 1e-30)
        A = jnp.where(jnp.abs(corr) < 2.0 / np.sqrt(C), 0.0, A)
    mu_c = mu_bar[:3] + A * (phi_bar - mu_bar[3])
    cov_c = s_pp - jnp.outer(A, A) * s_mm
    cov_c = 0.5 * (cov_c + cov_c.T) + options.var_floor * jnp.eye(3)

    def h(x):
        v, t = observe_fn(model_params, x, jnp.maximum(phi_bar, params.m_min), k)
        return jnp.concatenate([v, t])

    # a reading that left no usable weight is dropped from the pose update too
    rt = jnp.where(wt.fallback, 0.0, rt)
    z = jnp.concatenate([zv, jnp.where(wt.fallback, 0.0, zt)])
    mu_p, cov_p = ukf_update(mu_c, cov_c, h, z, jnp.concatenate([rv, rt]))
    # cov - K S K^T can lose definiteness in float32: raise its eigenvalues to the floor
    ev, U = jnp.linalg.eigh(0.5 * (cov_p + cov_p.T))
    cov_p = jnp.where(jnp.min(ev) < options.var_floor,
                      (U * jnp.maximum(ev, options.var_floor)) @ U.T, cov_p)
    clipped = jnp.min(ev) < 0.0  # counted when definiteness was truly lost

    # 4. recombine
    if options.cross_cov == "literal":
        cov = jnp.zeros((4, 4)).at[:3, :3].set(cov_p).at[3, 3].set(V)
        cov = cov.at[:3, 3].set(s_pm).at[3, :3].set(s_pm)
        ev, U = jnp.linalg.eigh(cov)
        cov = (U * jnp.maximum(ev, options.var_floor)) @ U.T
    else:
        cov_psi = cov_p + jnp.outer(A, A) * V
        cov = jnp.zeros((4, 4)).at[:3, :3].set(cov_psi).at[3, 3].set(V)
        cov = cov.at[:3, 3].set(A * V).at[3, :3].set(A * V)
    mean = jnp.concatenate([mu_p, phi_bar[None]])
    cov = 0.5 * (cov + cov.T)
    # a non-finite update (a model output blew up) keeps the predicted belief, counted
    bad = ~(jnp.all(jnp.isfinite(mean)) & jnp.all(jnp.isfinite(cov)))
    mean = jnp.where(bad, mu_bar, mean)
    cov = jnp.where(bad, cov_bar, cov)
    health = Health(wt.nonfinite, wt.fallback, clipped, bad)
    return Belief(mean, cov), StepInfo(wt.ess, wt.lse, health)


class DualFilter(NamedTuple):
    """A dual filter as a pair of pure functions (optax's ``GradientTransformation`` shape).

    ``init(prior: Belief) -> Belief`` (the carry is the belief);
    ``step(belief, k, obs_k, key, model_params, params) -> (belief, StepInfo)`` with ``k`` the
    step index (an input, like the observation: the models read the pusher at ``k``),
    ``obs_k`` one step of :class:`Observations` (``(vision [Dv], touch [Dt], vision_valid [],
    touch_valid [])``), ``model_params`` the models' pytree and ``params`` the
    :class:`FilterParams`.
    """

    init: Callable
    step: Callable


def make_dual_filter(process: Callable, observe: Callable,
                     options: FilterOptions = FilterOptions()) -> DualFilter:
    """The dual filter over the models ``process`` and ``observe`` (module docstring)."""

    def init(prior: Belief) -> Belief:
        return prior

    def step(belief: Belief, k, obs_k, key, model_params, params: FilterParams):
        return filter_step(belief, k, obs_k, key, model_params=model_params, params=params,
                           process_fn=process, observe_fn=observe, options=options)

    return DualFilter(init, step)


class FilterResult(NamedTuple):
    """The filter's output over one interaction (leading batch axis from :func:`run_batch`)."""
    means: jax.Array  # [T+1, 4] (index 0 is the prior)
    covs: jax.Array  # [T+1, 4, 4]
    ess: jax.Array  # [T]
    loglik: jax.Array  # [T]
    health: Health  # [T] per-step repairs (see Health)


def run(
    prior: Belief,
    obs: Observations,
    model_params: Any,
    params: FilterParams,
    *,
    key,
    process_fn: Callable,
    observe_fn: Callable,
    options: FilterOptions = FilterOptions(),
) -> FilterResult:
    """Filter one interaction of ``T`` steps: a ``lax.scan`` of :func:`make_dual_filter`'s
    ``step``. Pure and jittable."""
    T = obs.vision.shape[0]
    keys = jax.random.split(key, T)
    f = make_dual_filter(process_fn, observe_fn, options)

    def body(bel, xs):
        k, ob, kk = xs
        bel, info = f.step(bel, k, ob, kk, model_params, params)
        return bel, (bel, info)

    _, (bels, infos) = jax.lax.scan(body, f.init(prior), (jnp.arange(T), tuple(obs), keys))
    means = jnp.concatenate([prior.mean[None], bels.mean])
    covs = jnp.concatenate([prior.cov[None], bels.cov])
    return FilterResult(means, covs, infos.ess, infos.loglik, infos.health)


def run_batch(
    prior: Belief,
    obs: Observations,
    model_params,
    params: FilterParams,
    *,
    keys,
    process_fn,
    observe_fn,
    options: FilterOptions = FilterOptions(),
) -> FilterResult:
    """Filter a batch of interactions: ``vmap`` of :func:`run` over the leading axis of
    ``prior``, ``obs``, ``model_params`` and ``keys``; ``params`` is shared. Pure; jit it with
    ``process_fn``, ``observe_fn`` and ``options`` static."""
    f = partial(run, process_fn=process_fn, observe_fn=observe_fn, options=options)
    return jax.vmap(lambda p, o, mp, k: f(p, o, mp, params, key=k))(prior, obs, model_params, keys)


# ----------------------------------------------------------------------------- boundary checks
POSE_VAR = (1e-6, 1e-6, 1e-4)  # prior pose variances (m^2, m^2, rad^2): the pose is seen


def prior_belief(pose0, mass_mean, mass_var, *, pose_var=POSE_VAR) -> Belief:
    """Initial belief (pure, jittable, vmappable): pose ``pose0 [3]`` with the small variances
    ``pose_var``, mass ``N(mass_mean, mass_var)`` (kg, kg^2); float32."""
    m = jnp.concatenate([pose0, jnp.reshape(mass_mean, (1,))])
    d = jnp.concatenate([jnp.asarray(pose_var, pose0.dtype), jnp.reshape(mass_var, (1,))])
    return Belief(m.astype(jnp.float32), jnp.diag(d).astype(jnp.float32))


def make_prior(pose0, mass_mean, mass_var, *, pose_var=POSE_VAR) -> Belief:
    """Initial belief: pose ``pose0 (x, y, theta)`` with small variances, mass ``N(mean, var)``.

    Raises InputError for a non-positive variance or non-finite values.
    """
    pose0 = as_finite_array(pose0, "pose0", shape=(3,))
    mm = float(as_finite_array(mass_mean, "prior mass mean", shape=()))
    mv = float(as_finite_array(mass_var, "prior mass variance", shape=()))
    pv = as_finite_array(pose_var, "prior pose variance", shape=(3,))
    if mv <= 0:
        raise InputError(f"prior mass variance must be > 0, got {mv}")
    if np.any(pv <= 0):
        raise InputError(f"prior pose variance must be > 0, got {pv.tolist()}")
    return prior_belief(jnp.asarray(pose0, jnp.float32), mm, mv, pose_var=tuple(pv.tolist()))


def make_priors(pose0, mass_mean, mass_var, *, pose_var=POSE_VAR) -> Belief:
    """:func:`make_prior` of a batch, on the host: ``pose0 [B, 3]``, ``mass_mean [B]``,
    ``mass_var [B]`` -> a Belief of NumPy float32 arrays ``[B, 4]``, ``[B, 4, 4]``.

    Raises InputError naming the first bad element."""
    try:
        pose0 = np.asarray(pose0, np.float64)
        mm, mv = (np.asarray(a, np.float64).reshape(-1) for a in (mass_mean, mass_var))
    except (TypeError, ValueError) as e:
        raise InputError(f"priors: expected numbers ({e})") from None
    pv = as_finite_array(pose_var, "prior pose variance", shape=(3,))
    if pose0.ndim != 2 or pose0.shape[1] != 3 or not len(pose0) == len(mm) == len(mv):
        raise InputError(f"priors: expected pose0 [B, 3], mass mean and variance [B]; got "
                         f"{pose0.shape}, {mm.shape}, {mv.shape}")
    for name, a in (("pose0", pose0), ("prior mass mean", mm), ("prior mass variance", mv)):
        bad = ~np.isfinite(a).all(axis=tuple(range(1, a.ndim)))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"{name} [{i}]: must be finite, got {a[i].tolist()}")
    if (mv <= 0).any():
        i = int(np.flatnonzero(mv <= 0)[0])
        raise InputError(f"prior mass variance [{i}] must be > 0, got {mv[i]}")
    if np.any(pv <= 0):
        raise InputError(f"prior pose variance must be > 0, got {pv.tolist()}")
    mean = np.concatenate([pose0, mm[:, None]], 1).astype(np.float32)
    cov = np.zeros((len(mm), 4, 4), np.float32)
    cov[:, np.arange(3), np.arange(3)] = pv.astype(np.float32)
    cov[:, 3, 3] = mv
    return Belief(mean, cov)


def _window_mean(readings, name, first: int):
    """``(mean [2], mean period)`` of the valid rows of a zero-load window ``[A, 2]`` whose first
    reading is of period ``first`` (None if none)."""
    if readings is None:
        return None
    r = np.asarray(readings, dtype=np.float32)
    if r.ndim != 2 or r.shape[1] != 2:
        raise InputError(f"{name}: expected shape [A, 2], got {r.shape}")
    if np.isinf(r).any():
        raise InputError(f"{name}: readings contain infinite values")
    ok = ~np.isnan(r).any(axis=1)
    return (r[ok].mean(axis=0), first + np.flatnonzero(ok).mean()) if ok.any() else None


def tare_offsets(steps: int, approach=None, retreat=None, gap: int = RETREAT_GAP):
    """The sensor offset ``[steps, 2]`` (N) at each push reading, from zero-load windows: the
    mean of ``approach [A, 2]`` (readings of periods ``-A..-1``) alone, constant (online: all
    that exists during the push); with ``retreat [Q, 2]`` (periods ``steps + gap + q``) too,
    the line through the two windows' means at their mean periods (offline: the offset's
    linear drift removed, and the error of either mean halved in variance). One window alone:
    its mean. None (no valid reading in either): zeros. NaN readings are skipped."""
    a = _window_mean(approach, "approach", -len(approach) if approach is not None else 0)
    b = _window_mean(retreat, "retreat", steps + gap)
    if a is None and b is None:
        return np.zeros((steps, 2), np.float32)
    if a is None or b is None:
        return np.broadcast_to((a or b)[0], (steps, 2)).astype(np.float32)
    k = np.arange(steps, dtype=np.float64)[:, None]
    w = (k - a[1]) / (b[1] - a[1])
    return ((1.0 - w) * a[0] + w * b[0]).astype(np.float32)


def make_observations(images, forces, *, approach=None, retreat=None, occluded=None,
                      image_size: int | None = None, host: bool = False) -> Observations:
    """Validate and pack one interaction's observations.

    ``images [T, H, W]`` (encoded, see :mod:`vtcm_jax.geometry.camera`) and ``forces [T, 2]`` (N).
    ``approach [A, 2]`` (N, optional): the sensor's readings in the zero-load approach before
    contact (:data:`vtcm_jax.sim.sensors.APPROACH_S`); their mean (NaN readings skipped) is the
    sensor's offset, subtracted from ``forces`` (the tare), so a biased sensor does not bias the
    mass. ``None``, or ``A = 0``: ``forces`` are used as they are (already tared, or a log
    without the window). ``retreat [Q, 2]`` (N, optional): the readings without load after the push
    (:data:`vtcm_jax.io.logs.RETREAT_GAP`); with it the offset is interpolated between the two
    windows (:func:`tare_offsets`, the offline tare: only once the push is over). ``occluded [T, H,
    W]`` (bool, optional; e.g. :func:`vtcm_jax.filter.observation.occlusion_masks`): pixels the
    pusher covers, masked out of the likelihood; ``vision_valid`` is then per pixel, ``[T, H W]``.
    A frame
    or reading containing NaN is masked out (documented missing-data handling: that step uses
    the prediction alone for that modality); infinities, wrong shapes, mismatched lengths, or no
    valid reading at all raise InputError. ``host``: NumPy arrays, for packing many logs
    without a device round trip per log.
    """
    images = np.asarray(images, dtype=np.float32)
    forces = np.asarray(forces, dtype=np.float32)
    if images.ndim != 3:
        raise InputError(f"images: expected shape [T, H, W], got {images.shape}")
    if image_size is not None and images.shape[1:] != (image_size, image_size):
        raise InputError(
            f"images: expected {image_size}x{image_size} frames, got "
            f"{images.shape[1]}x{images.shape[2]}"
        )
    if forces.ndim != 2 or forces.shape[1] != 2:
        raise InputError(f"forces: expected shape [T, 2], got {forces.shape}")
    if forces.shape[0] != images.shape[0]:
        raise InputError(
            f"images and forces differ in length: {images.shape[0]} vs {forces.shape[0]}"
        )
    if images.shape[0] == 0:
        raise InputError("observations: no time steps")
    if np.isinf(images).any() or np.isinf(forces).any():
        raise InputError("observations contain infinite values")
    forces = forces - tare_offsets(len(forces), approach, retreat)
    v_ok = ~np.isnan(images).reshape(len(images), -1).any(axis=1)
    t_ok = ~np.isnan(forces).any(axis=1)
    if not t_ok.any():
        raise InputError("forces: no valid tactile reading (all NaN); mass is unobservable")
    vision = np.where(v_ok[:, None], np.nan_to_num(images.reshape(len(images), -1)), 0.0)
    if occluded is not None:
        occluded = np.asarray(occluded, bool)
        if occluded.shape != images.shape:
            raise InputError(f"occluded: expected shape {images.shape}, got {occluded.shape}")
        v_ok = v_ok[:, None] & ~occluded.reshape(len(images), -1)
    touch = np.where(t_ok[:, None], np.nan_to_num(forces), 0.0)
    obs = Observations(vision.astype(np.float32, copy=False), touch.astype(np.float32, copy=False),
                       v_ok, t_ok)
    return obs if host else jax.tree.map(jnp.asarray, obs)
