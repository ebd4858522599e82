"""A second check of the surprise rule's default, on analytic study sets whose seeds no figure
reports (the default itself comes from ``cross_modal.py --sweep-seeds`` on the built-in sets;
this script has not been run to the end: the study's programs hung XLA's CPU pool before).

Runs :func:`vtcm_jax.pipelines.study.run_cell` for every (form, alpha) of ``cross_modal.GRID``
on the cells ``--cells`` (s_ln_density:sigma_force pairs) with the study seeds from ``--seed``
(default 1000; the reported study and demo figures use seeds 0-4), and applies the rule fixed
before it ran (:func:`cross_modal.choose`: among the rules whose surprise GP keeps <= 60 % of
the objects, the lowest ratio of its final MSE to the all-points GP's). Writes
choose_surprise.json outside the tree (``--out``, default
$XDG_DATA_HOME/vtcm_jax/bench/DATE-TIME).

    python benchmarks/choose_surprise.py --cells 0.33:0.5,0.67:0.5 --seeds 5
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from cross_modal import GRID, choose  # noqa: E402

from vtcm_jax import filter as F  # noqa: E402
from vtcm_jax.io.files import bench_results_dir, write_json_atomic  # noqa: E402
from vtcm_jax.pipelines import study  # noqa: E402
from vtcm_jax.util import compile_cache  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", default="0.33:0.5,0.67:0.5", help="s:sigma_force pairs")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--orders", type=int, default=2)
    ap.add_argument("--objects", type=int, default=15)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from vtcm_jax.cli import avoid_cpu_wedge

    avoid_cpu_wedge()  # before the first computation: XLA's CPU pool can wedge (cli.main)
    compile_cache.enable()
    out = a.out or bench_results_dir()
    cells = [tuple(float(v) for v in c.split(":")) for c in a.cells.split(",")]
    opts = F.FilterOptions()
    rows: dict = {}
    t0 = time.time()
    for form, alphas in GRID.items():
        for alpha in alphas:
            runs = rows.setdefault((form, alpha), [])
            for i, (s_ln, sf) in enumerate(cells):
                keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(a.seed), i),
                                        a.seeds)
                r = jax.block_until_ready(study.run_cell(
                    keys, jnp.float32(s_ln), jnp.float32(sf),
                    F.default_params(sigma_touch=sf), jnp.float32(alpha),
                    n_objects=a.objects, n_orders=a.orders, steps=a.steps, options=opts,
                    form=form, capacity=16))
                m = study.cell_metrics(r)
                gs, ga = np.asarray(r.gp_mse_surprise)[..., -1], np.asarray(r.gp_mse_all)[..., -1]
                runs += [dict(cell=[s_ln, sf], data_used_final=float(u), gp_mse_surprise=float(x),
                              gp_mse_all=float(y), early_ratio_flat=m["early_ratio_flat"])
                         for u, x, y in zip(np.asarray(r.data_used)[..., -1].ravel(), gs.ravel(),
                                            ga.ravel(), strict=True)]
                print(f"{form} {alpha}: cell {s_ln}/{sf}: data {m['data_used']:.2f}, GP ratio "
                      f"{m['gp_ratio']:.2f}, early CM/flat {m['early_ratio_flat']:.2f} "
                      f"[{time.time() - t0:.0f} s]", flush=True)
    form, alpha = choose(rows)
    doc = {"cells": cells, "seeds": a.seeds, "seed": a.seed, "orders": a.orders,
           "objects": a.objects, "steps": a.steps, "wall_s": time.time() - t0,
           "rows": {f"{f}:{al}": v for (f, al), v in rows.items()},
           "chosen": {"form": form, "alpha": alpha}, "env": {"jax": jax.__version__,
                                                             "cpus": os.cpu_count()}}
    path = write_json_atomic(os.path.join(out, "choose_surprise.json"), doc)
    print(f"chosen: {form}, alpha {alpha} -> {path}")


if __name__ == "__main__":
    main()
