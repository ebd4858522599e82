"""The demo's summary and the paper's figures (Fig. 5, 6a-c and 7) from one exploration run."""

from __future__ import annotations

import os
import tempfile

import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax.explore import ALPHA, LoopHistory, converge_time


def summary(
    names,
    gt,
    hist: LoopHistory,
    flat_means,
    flat_vars,
    dt: float,
    seconds: float,
    orders: dict | None = None,
) -> dict:
    """The ``summary.json`` document (see ``vtcm demo --help``); per object in visiting order."""
    gt = np.asarray(gt)
    order = np.asarray(hist.order)
    cm_m = np.asarray(hist.mass_mean)  # [n, T+1], visiting order
    flat_m = np.asarray(flat_means)[order]
    t_cm = converge_time(cm_m, gt[order], dt)
    t_flat = converge_time(flat_m, gt[order], dt)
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
        alpha=ALPHA,
        dt=dt,
        seconds=float(seconds),
        notes="t_converge: seconds until the estimate stays within 10 % of gt_mass (null: never); "
        "mean_t_converge_* counts 'never' as the full push.",
    )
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


def _save(fig, path):
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, path)


def figures(
    out: str, gt, hist: LoopHistory, flat_means, dt: float, gp_s: cmgp.Model, gp_all: cmgp.Model
) -> list[str]:
    """Write the paper's figures as PNG files into ``out``; returns their paths."""
    from matplotlib.figure import Figure  # no pyplot: leaves the caller's backend alone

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
    ax.set(
        xlabel="push time (s)",
        ylabel="mass MSE (kg$^2$)",
        yscale="log",
        title="Fig. 5: dual-filter mass estimate over the push",
    )
    ax.legend()
    paths.append(os.path.join(out, "fig5_mass_mse.png"))
    _save(fig, paths[-1])

    k = np.arange(1, len(order) + 1)
    fig = Figure(figsize=(15, 3.4), layout="constrained")
    axs = fig.subplots(1, 3)
    axs[0].plot(k, hist.gp_mse_surprise, "b.-", label="with surprise")
    axs[0].plot(k, hist.gp_mse_all, "k.--", label="without surprise (all points)")
    axs[0].set(
        xlabel="interaction",
        ylabel="CM-GP MSE (kg$^2$)",
        yscale="log",
        title="Fig. 6a: CM-GP prediction error",
    )
    axs[0].legend()
    s = np.asarray(hist.surprise)
    added = np.asarray(hist.added)
    axs[1].bar(k, s, color=np.where(added, "tab:blue", "tab:gray"))
    axs[1].axhline(ALPHA, color="r", ls="--", label=f"threshold alpha = {ALPHA:g}")
    axs[1].set(
        xlabel="interaction",
        ylabel="surprise",
        yscale="log",
        title="Fig. 6b: surprise (blue: added)",
    )
    axs[1].legend()
    axs[2].plot(k, 100 * np.asarray(hist.data_used), "b.-", label="data used")
    axs[2].plot(k, 100 * (1 - np.asarray(hist.data_used)), "g.-", label="less data used")
    axs[2].set(xlabel="interaction", ylabel="%", ylim=(0, 105), title="Fig. 6c: share of data")
    axs[2].legend()
    paths.append(os.path.join(out, "fig6_cmgp.png"))
    _save(fig, paths[-1])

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
    ax.set(
        xlabel="volumetric scale sqrt(ax$^2$+ay$^2$+az$^2$) (m)",
        ylabel="predicted mass (kg)",
        title="Fig. 7: CM-GP at eps1 = eps2 = 0.5",
    )
    ax.legend()
    paths.append(os.path.join(out, "fig7_cmgp_scale.png"))
    _save(fig, paths[-1])
    return paths
