"""When does the cross-modal prior pay? A sweep of shape-mass predictability against force noise.

Each cell of the grid is a set of ``n_objects`` analytic interactions
(:func:`vtcm_jax.pipelines.synthetic.make_interactions`: random superquadrics, pushes and the
analytic models' trajectories, images and forces) whose masses are the true volume times a density
with ``ln rho ~ N(ln RHO, s^2)``: ``s`` (the spread of ln density across the set) sets how well
shape predicts mass, and ``sigma_force`` (N) is the force sensor's white noise, which the filter is
told. The loop sees the true superquadrics (this study is about the prior, not about EMS; the MJX
pipeline with fitted shapes is ``vtcm demo``). Per cell, ``seeds`` sets, each visited in ``orders``
random orders, run as one jitted program vmapped over seeds and orders, with three arms filtered
from common random numbers:

* CM: the lifelong loop (:func:`vtcm_jax.loop.lifelong.lifelong`, surprise GP);
* flat: N(0.5, 0.25^2) (the paper's "without CM");
* set: a constant prior at the set's own mean and variance of the true masses.

Metrics per seed (orders averaged), then their mean and a 95 % bootstrap interval over seeds:
``early_ratio_flat`` / ``early_ratio_set`` (CM arm's mean mass MSE over the first 1 s over
the other arm's), ``dt10_flat`` (flat arm's mean time to within 10 % minus CM's, s: > 0 means
CM is earlier), ``gp_ratio`` (surprise GP's MSE over the all-points GP's after the last
object) and ``data_used`` (fraction of the objects in the surprise GP).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.loop import surprise
from vtcm_jax.loop.lifelong import LoopData, lifelong
from vtcm_jax.pipelines import report, synthetic
from vtcm_jax.pipelines.demo import constant_baseline, flat_baseline
from vtcm_jax.util import compile_cache

# the paper's literal settings (METHOD.md A9-A20): joint vision + touch mass weights, plain 1/C
# draws, Liu-West with h^2 V, the constant cross-covariance, contact_gain 0, the printed surprise
LITERAL = dict(options=F.FilterOptions(mass_update="liu-west", mass_weights="joint",
                                       mass_variance="literal", cross_cov="literal",
                                       moment_match=False),
               form="literal", contact_gain=0.0)
RHO = 400.0  # kg/m^3: median density, in the household range (softwood 350-700, filled boxes)
PREDICTABILITY = (0.0, 0.33, 0.67, 1.0)  # std of ln density across a set
FORCE_NOISE = (0.1, 0.5, 1.0, 2.0)  # N, white noise per force component
DT = 0.1  # s, the synthetic push's step


class CellRuns(NamedTuple):
    """Raw outputs of one cell, batched over seeds [S] and orders [K]."""

    gt: jax.Array  # [S, n] true masses, natural order
    order: jax.Array  # [S, K, n]
    cm: jax.Array  # [S, K, n, T+1] CM arm's mass mean, in visiting order
    flat: jax.Array  # [S, n, T+1] natural order
    set: jax.Array  # [S, n, T+1]
    gp_mse_surprise: jax.Array  # [S, K, n]
    gp_mse_all: jax.Array  # [S, K, n]
    data_used: jax.Array  # [S, K, n]


@compile_cache.jit(static_argnames=("n_objects", "n_orders", "steps", "options", "form",
                                    "capacity", "cm_gp"))
def run_cell(keys, s_ln_density, sigma_force, params: F.FilterParams, alpha, contact_gain=1.0,
             *, n_objects: int, n_orders: int, steps: int, options: F.FilterOptions, form: str,
             capacity: int, cm_gp: str = cmgp.DEFAULT_MODEL) -> CellRuns:
    """One grid cell for the seeds' ``keys [S]``: one program, vmapped over seeds and orders;
    ``s_ln_density``, ``sigma_force`` (N), ``params``, ``alpha`` and the filter model's
    ``contact_gain`` (:func:`vtcm_jax.dynamics.push.make_params`; the truth always uses 1) are
    values (one compiled program serves the whole grid). ``cm_gp``: the loop's CM-GP, a key of
    :data:`vtcm_jax.cmgp.MODELS`."""

    def one_seed(key):
        k_set, k_ord, k_filter = jax.random.split(key, 3)
        model, obs, truth = synthetic.make_interactions(
            k_set, n_objects, steps=steps, n_points=512, dt=DT, sigma_force=sigma_force,
            density=(RHO, s_ln_density))
        cg = jnp.broadcast_to(jnp.asarray(contact_gain, jnp.float32), (n_objects,))
        model = model._replace(push=model.push._replace(contact_gain=cg))
        data = LoopData(truth.beta, truth.mass, model, obs, model.pose0)
        orders = jax.vmap(lambda k: jax.random.permutation(k, n_objects))(
            jax.random.split(k_ord, n_orders))
        # one filter key for every order and arm: common random numbers (loop.lifelong)
        hist, _, _ = jax.vmap(lambda o: lifelong(
            data, o, k_filter, params, alpha=alpha, options=options, capacity=capacity,
            form=form, cm_gp=cm_gp))(orders)
        flat = flat_baseline(data, k_filter, params, options=options)
        gt = truth.mass
        var = jnp.maximum(jnp.var(gt), 1e-6)
        set_arm = constant_baseline(data, k_filter, params, jnp.mean(gt), var, options=options)
        return CellRuns(gt, orders, hist.mass_mean, flat.means[..., 3], set_arm.means[..., 3],
                        hist.gp_mse_surprise, hist.gp_mse_all, hist.data_used)

    return jax.vmap(one_seed)(keys)


def _bootstrap(x, key: int = 0, n: int = 2000) -> tuple[float, float]:
    """95 % percentile interval of the mean of ``x [S]`` (resampling seeds)."""
    x = np.asarray(x, np.float64)
    idx = np.random.default_rng(key).integers(0, len(x), (n, len(x)))
    lo, hi = np.percentile(x[idx].mean(1), [2.5, 97.5])
    return float(lo), float(hi)


def cell_metrics(runs: CellRuns, dt: float = DT) -> dict:
    """Per-seed metrics (``per_seed``) and their means with 95 % bootstrap intervals."""
    r = jax.tree.map(np.asarray, runs)
    S, K = r.order.shape[:2]
    seeds: dict = {k: [] for k in ("early_ratio_flat", "early_ratio_set", "dt10_flat",
                                   "gp_ratio", "data_used")}
    for s in range(S):  # a handful of seeds, host-side reporting
        flat = report.arm_metrics(r.flat[s], r.gt[s], dt)
        set_ = report.arm_metrics(r.set[s], r.gt[s], dt)
        cm = [report.arm_metrics(r.cm[s, k], r.gt[s][r.order[s, k]], dt) for k in range(K)]
        early = np.mean([c["mse_early"] for c in cm])
        seeds["early_ratio_flat"].append(early / flat["mse_early"])
        seeds["early_ratio_set"].append(early / set_["mse_early"])
        seeds["dt10_flat"].append(flat["mean_t_converge"]
                                  - np.mean([c["mean_t_converge"] for c in cm]))
        seeds["gp_ratio"].append(float(np.mean(r.gp_mse_surprise[s, :, -1]
                                               / np.maximum(r.gp_mse_all[s, :, -1], 1e-12))))
        seeds["data_used"].append(float(np.mean(r.data_used[s, :, -1])))
    out = {"per_seed": {k: [float(v) for v in vs] for k, vs in seeds.items()}}
    for k, vs in seeds.items():
        out[k] = float(np.mean(vs))
        out[k + "_ci95"] = _bootstrap(vs)
    return out


def run_study(*, predictability=PREDICTABILITY, force_noise=FORCE_NOISE, seeds: int = 5,
              orders: int = 3, n_objects: int = 15, steps: int = 50, seed: int = 0,
              options: F.FilterOptions = F.FilterOptions(), form: str | None = None,
              alpha: float | None = None, params: F.FilterParams | None = None,
              contact_gain: float = 1.0, cm_gp: str = cmgp.DEFAULT_MODEL, progress=None) -> dict:
    """The whole grid; returns the study document (settings, one record per cell). ``**LITERAL``
    gives the paper's literal settings; ``cm_gp`` names the CM-GP (:data:`cmgp.MODELS`)."""
    form = surprise.FORM if form is None else form
    alpha = surprise.ALPHA if alpha is None else alpha
    base = F.default_params() if params is None else params
    cap = max(8, 1 << int(np.ceil(np.log2(n_objects))))
    cells = []
    for i, s_ln in enumerate(predictability):  # the grid's cells: one compiled program
        for j, sf in enumerate(force_noise):
            keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), i * 1000 + j),
                                    seeds)
            runs = run_cell(keys, jnp.float32(s_ln), jnp.float32(sf),
                            base._replace(sigma_touch=jnp.float32(sf)), jnp.float32(alpha),
                            jnp.float32(contact_gain), n_objects=n_objects, n_orders=orders,
                            steps=steps, options=options, form=form, capacity=cap,
                            cm_gp=cm_gp)
            cells.append({"s_ln_density": float(s_ln), "sigma_force": float(sf),
                          **cell_metrics(jax.block_until_ready(runs))})
            if progress:
                progress(1)
    return {"settings": {"predictability": [float(v) for v in predictability],
                         "force_noise": [float(v) for v in force_noise], "seeds": seeds,
                         "orders": orders, "objects": n_objects, "steps": steps, "dt": DT,
                         "seed": seed, "rho": RHO, "form": form, "alpha": float(alpha),
                         "cm_gp": cm_gp,
                         "filter_options": options._asdict(), "contact_gain": contact_gain,
                         "flat_prior": [cmgp.PRIOR_MEAN, float(np.sqrt(cmgp.PRIOR_VAR))]},
            "cells": cells}


def figure(doc: dict, path: str) -> str:
    """One panel per metric against force noise, a line per predictability, with the 95 %
    intervals as error bars. Written atomically (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vtcm_jax.io.files import atomic_write

    panels = [("early_ratio_flat", "early MSE, CM / flat", 1.0),
              ("early_ratio_set", "early MSE, CM / set prior", 1.0),
              ("dt10_flat", "time to 10 %: flat - CM (s)", 0.0),
              ("gp_ratio", "GP MSE: surprise / all points", 1.0),
              ("data_used", "data used by the surprise GP", None)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.4))
    for ax, (key, title, ref) in zip(axes, panels, strict=True):
        for s_ln in doc["settings"]["predictability"]:
            cs = [c for c in doc["cells"] if c["s_ln_density"] == s_ln]
            x = [c["sigma_force"] for c in cs]
            y = np.array([c[key] for c in cs])
            ci = np.array([c[key + "_ci95"] for c in cs])
            ax.errorbar(x, y, yerr=[y - ci[:, 0], ci[:, 1] - y], marker="o", capsize=3,
                        label=f"s = {s_ln:g}")
        if ref is not None:
            ax.axhline(ref, color="k", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_xlabel("force noise (N)")
        ax.set_title(title, fontsize=10)
    axes[0].legend(title="std ln density", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"), suffix=".png")
    plt.close(fig)
    return path
