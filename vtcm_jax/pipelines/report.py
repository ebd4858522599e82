"""The demo's summary and the paper's figures (Fig. 5, 6a-c and 7) from one exploration run."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax.io.files import atomic_write
from vtcm_jax.loop.lifelong import LoopHistory
from vtcm_jax.loop.surprise import ALPHA, FORM

EARLY_S = 1.0  # s: the "early" window of the CM advantage (issue: mean MSE over the first 1 s)


TOLERANCE = 0.10  # "converged" = within 10 % of the truth


def converge_time(mass_mean, gt, dt, *, tol: float = TOLERANCE):
    """Seconds until the estimate stays within ``tol`` of the truth; NaN if it never does.

    ``mass_mean [..., T+1]`` (index 0 is the prior, time 0), ``gt [...]``. NumPy.
    """
    m = np.asarray(mass_mean)
    ok = np.abs(m - np.asarray(gt)[..., None]) <= tol * np.asarray(gt)[..., None]
    T1 = m.shape[-1]
    rev_first_bad = np.argmax(~ok[..., ::-1], axis=-1)  # 0 if the last one is bad
    last_bad = np.where(ok.all(axis=-1), -1, T1 - 1 - rev_first_bad)
    t = (last_bad + 1) * dt
    return np.where(last_bad == T1 - 1, np.nan, t)


def early_mask(n_steps: int, dt: float) -> np.ndarray:
    """``[n_steps]`` bool: the filter steps (index 0: the prior) with ``t <= EARLY_S``."""
    return np.arange(n_steps) * dt <= EARLY_S + 1e-9


def arm_metrics(mass_mean, gt, dt: float) -> dict:
    """Accuracy of one arm: ``mass_mean [n, T+1]`` (index 0: the prior), ``gt [n]`` kg.

    ``mass_mse`` [T+1] kg^2 (mean over objects at every step), ``mse_early`` (its mean over the
    steps with t <= 1 s), ``mse_steps`` (its mean over all steps), ``mse_final``,
    ``mean_t_converge`` (s until within 10 % for good; never = the full push) and
    ``median_final_rel_err``.
    """
    m, gt = np.asarray(mass_mean, np.float64), np.asarray(gt, np.float64)
    curve = np.mean((m - gt[:, None]) ** 2, axis=0)
    early = early_mask(curve.shape[0], dt)
    t = converge_time(m, gt, dt)
    return dict(
        mass_mse=[float(v) for v in curve],
        mse_early=float(curve[early].mean()),
        mse_steps=float(curve.mean()),
        mse_final=float(curve[-1]),
        mean_t_converge=_mean_censored(t, m.shape[1] - 1, dt),
        median_final_rel_err=float(np.median(np.abs(m[:, -1] - gt) / gt)),
    )


def calibration(hist: LoopHistory, gt) -> dict:
    """Calibration of the CM-GP prior as the loop runs, over every object after the first.

    ``gp_calibration_z2``: mean of ``(mu_H - mu_0)^2 / (sigma_0^2 + sigma_H^2)`` with the filter's
    final estimate ``mu_H`` (what the loop can see; target [0.5, 2]); ``..._true``: the same with
    the true mass, ``(m - mu_0)^2 / sigma_0^2`` (evaluation only).
    """
    order = np.asarray(hist.order)
    mu0, v0 = np.asarray(hist.prior_mean)[1:], np.asarray(hist.prior_var)[1:]
    mu_h, v_h = np.asarray(hist.mass_mean)[1:, -1], np.asarray(hist.mass_var)[1:, -1]
    m = np.asarray(gt)[order][1:]
    return dict(gp_calibration_z2=float(np.mean((mu_h - mu0) ** 2 / (v0 + v_h))),
                gp_calibration_z2_true=float(np.mean((m - mu0) ** 2 / v0)))


def summary(
    names,
    gt,
    hist: LoopHistory,
    flat_means,
    flat_vars,
    dt: float,
    seconds: float,
    orders: dict | None = None,
    set_means=None,
    alpha: float = ALPHA,
    form: str = FORM,
    robot: dict | None = None,
) -> dict:
    """The ``summary.json`` document (see ``vtcm demo --help``); per object in visiting order.

    ``set_means [n, T+1]`` (natural order) is the optional constant set-prior arm; ``robot``
    maps ``"cm"`` and ``"flat"`` to each arm's ``(robot time [n] s, pushes [n])`` (natural
    order): approaches, contact and repositioning (:mod:`vtcm_jax.pipelines.sequential`).
    """
    gt = np.asarray(gt)
    order = np.asarray(hist.order)
    cm_m = np.asarray(hist.mass_mean)  # [n, T+1], visiting order
    flat_m = np.asarray(flat_means)[order]
    t_cm = converge_time(cm_m, gt[order], dt)
    t_flat = converge_time(flat_m, gt[order], dt)
    arms = {"cm": arm_metrics(cm_m, gt[order], dt), "flat": arm_metrics(flat_m, gt[order], dt)}
    if set_means is not None:
        arms["set"] = arm_metrics(np.asarray(set_means)[order], gt[order], dt)
    nn = lambda v: None if not np.isfinite(v) else float(v)
    per = []
    for j, i in enumerate(order):
        per.append(
            dict(
                name=names[i],
                gt_mass=float(gt[i]),
                prior_mean=float(hist.prior_mean[j]),
                prior_std=float(np.sqrt(hist.prior_var[j])),
                final_mass_cm=float(cm_m[j, -1]),
                final_mass_flat=float(flat_m[j, -1]),
                final_std_cm=float(np.sqrt(hist.mass_var[j, -1])),
                final_std_flat=float(np.sqrt(np.asarray(flat_vars)[i, -1])),
                t_converge_cm=nn(t_cm[j]),
                t_converge_flat=nn(t_flat[j]),
                surprise=float(hist.surprise[j]),
                added=bool(hist.added[j]),
            )
        )
        if robot is not None:
            per[-1].update(robot_time_s=float(robot["cm"][0][i]), pushes=int(robot["cm"][1][i]),
                           robot_time_s_flat=float(robot["flat"][0][i]),
                           pushes_flat=int(robot["flat"][1][i]))
    doc = dict(
        objects=per,
        mse_final_cm=float(np.mean((cm_m[:, -1] - gt[order]) ** 2)),
        mse_final_flat=float(np.mean((flat_m[:, -1] - gt[order]) ** 2)),
        mean_t_converge_cm=_mean_censored(t_cm, cm_m.shape[1] - 1, dt),
        mean_t_converge_flat=_mean_censored(t_flat, cm_m.shape[1] - 1, dt),
        gp_mse_surprise=[float(v) for v in hist.gp_mse_surprise],
        gp_mse_all=[float(v) for v in hist.gp_mse_all],
        data_used_fraction=float(hist.data_used[-1]),
        data_used=[float(v) for v in hist.data_used],
        **{f"mass_mse_{a}": v["mass_mse"] for a, v in arms.items()},
        **{f"mse_early_{a}": v["mse_early"] for a, v in arms.items()},
        **{f"mse_steps_{a}": v["mse_steps"] for a, v in arms.items()},
        **calibration(hist, gt),
        alpha=float(alpha),
        surprise_form=form,
        dt=dt,
        seconds=float(seconds),
        notes="t_converge: seconds until the estimate stays within 10 % of gt_mass (null: never); "
        "mean_t_converge_* counts 'never' as the full push. mass_mse_*: mean over objects at "
        "every step (index 0: the prior), kg^2; mse_early_*: its mean over t <= 1 s; arms: cm "
        "(CM-GP prior), flat (N(0.5, 0.25^2)), set (N(mean, var) of the set's true masses).",
    )
    if robot is not None:
        doc.update(mean_robot_time_s_cm=float(np.mean(robot["cm"][0])),
                   mean_robot_time_s_flat=float(np.mean(robot["flat"][0])))
    if orders:
        doc["orders"] = orders
    return doc


def _mean_censored(t, steps, dt):
    return float(np.mean(np.where(np.isfinite(t), t, steps * dt)))


def order_spread(hist_k: LoopHistory, at: int = 15) -> dict:
    """Spread over K orders of the surprise GP's MSE after ``at`` interactions and of data used."""
    n = hist_k.gp_mse_surprise.shape[1]
    j = min(at, n) - 1
    mse = np.asarray(hist_k.gp_mse_surprise[:, j])
    used = np.asarray(hist_k.data_used[:, -1])
    s = lambda v: dict(
        mean=float(v.mean()),
        std=float(v.std()),
        min=float(v.min()),
        max=float(v.max()),
        values=[float(x) for x in v],
    )
    return dict(
        K=int(mse.shape[0]),
        after_interactions=j + 1,
        gp_mse_surprise=s(mse),
        data_used_fraction=s(used),
        gp_mse_all=s(np.asarray(hist_k.gp_mse_all[:, j])),
    )


def _save(fig, path) -> str:
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"), suffix=".png")
    return path


def _label(ax, **kw):
    ax.set(**kw)
    ax.legend()


def figures(
    out: str, gt, hist: LoopHistory, flat_means, dt: float, gp_s: cmgp.Model, gp_all: cmgp.Model,
    *, alpha: float = ALPHA,
) -> list[str]:
    """Write the paper's figures as PNG files into ``out``; returns their paths. ``alpha``: the
    run's surprise threshold (drawn in Fig. 6b)."""
    # matplotlib costs about a second of every CLI start; only the figures need it
    from matplotlib.figure import Figure

    gt = np.asarray(gt)
    order = np.asarray(hist.order)
    cm_m = np.asarray(hist.mass_mean)
    flat_m = np.asarray(flat_means)[order]
    t = np.arange(cm_m.shape[1]) * dt
    paths = []

    fig = Figure(figsize=(5, 3.2), layout="constrained")
    ax = fig.subplots()
    ax.plot(t, np.mean((cm_m - gt[order, None]) ** 2, 0), "b-", label="with CM prior")
    ax.plot(t, np.mean((flat_m - gt[order, None]) ** 2, 0), "r-", label="without CM (flat prior)")
    _label(ax, xlabel="push time (s)", ylabel="mass MSE (kg$^2$)", yscale="log",
           title="Fig. 5: dual-filter mass estimate over the push")
    paths.append(_save(fig, os.path.join(out, "fig5_mass_mse.png")))

    k = np.arange(1, len(order) + 1)
    fig = Figure(figsize=(15, 3.4), layout="constrained")
    axs = fig.subplots(1, 3)
    axs[0].plot(k, hist.gp_mse_surprise, "b.-", label="with surprise")
    axs[0].plot(k, hist.gp_mse_all, "k.--", label="without surprise (all points)")
    _label(axs[0], xlabel="interaction", ylabel="CM-GP MSE (kg$^2$)", yscale="log",
           title="Fig. 6a: CM-GP prediction error")
    s = np.asarray(hist.surprise)
    added = np.asarray(hist.added)
    axs[1].bar(k, s, color=np.where(added, "tab:blue", "tab:gray"))
    axs[1].axhline(alpha, color="r", ls="--", label=f"threshold alpha = {alpha:g}")
    _label(axs[1], xlabel="interaction", ylabel="surprise", yscale="log",
           title="Fig. 6b: surprise (blue: added)")
    axs[2].plot(k, 100 * np.asarray(hist.data_used), "b.-", label="data used")
    axs[2].plot(k, 100 * (1 - np.asarray(hist.data_used)), "g.-", label="less data used")
    _label(axs[2], xlabel="interaction", ylabel="%", ylim=(0, 105), title="Fig. 6c: share of data")
    paths.append(_save(fig, os.path.join(out, "fig6_cmgp.png")))

    # Fig. 7: eps1 = eps2 = 0.5, ax = ay = az = a; the paper's caption prints the "volumetric
    # scale" as 1/sqrt(ax^2 + ay^2 + az^2) but describes it as growing with size: plot against
    # sqrt(ax^2 + ay^2 + az^2) (m), which does.
    a = np.linspace(0.015, 0.08, 60)
    Xq = jnp.asarray(
        np.stack([np.full_like(a, 0.5), np.full_like(a, 0.5), a, a, a], 1), gp_s.X.dtype
    )
    scale = np.sqrt(3) * a
    fig = Figure(figsize=(5, 3.2), layout="constrained")
    ax = fig.subplots()
    for gp, col, lab in ((gp_s, "b", "with surprise"), (gp_all, "k", "without surprise")):
        mu, var = (np.asarray(v) for v in cmgp.predict(gp, Xq))
        ax.plot(scale, mu, col + "-", label=lab)
        ax.fill_between(scale, mu - 2 * np.sqrt(var), mu + 2 * np.sqrt(var), color=col, alpha=0.15)
    _label(ax, xlabel="volumetric scale sqrt(ax$^2$+ay$^2$+az$^2$) (m)",
           ylabel="predicted mass (kg)", title="Fig. 7: CM-GP at eps1 = eps2 = 0.5")
    paths.append(_save(fig, os.path.join(out, "fig7_cmgp_scale.png")))
    return paths
