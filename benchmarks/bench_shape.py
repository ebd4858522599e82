"""Clouds per second of the batched EMS fit (``vtcm_jax.shape.fit_superquadrics``, the library
defaults) beside the per-cloud NumPy + SciPy EMS baseline (benchmarks/ref_ems_scipy.py) on the
same clouds, in the same run.

Clouds: ``--pool`` generated partial clouds (tests/shapegen.py: three views from above, 2,000
points, 0.5-2 mm noise, 0-30 % outliers); a batch larger than the pool repeats pool clouds, each
copy turned by a random yaw about its centre (still a valid cloud on the table). The fit is the
public entry point, host work included (checks, subsample, rounds); ``first_call_s`` compiles
every program the batch needs (the rounds' batch buckets depend on the clouds), ``run_s`` is the
median of ``--repeats`` further calls on the same clouds. The SciPy baseline runs on the first
``--ref-clouds`` clouds of each batch and its time is scaled per cloud (recorded as
``ref_clouds`` and ``ref_s_per_cloud``). Accuracy (surface distance / size): median and maximum
over every fitted cloud of the batch (``median_rel_err``, ``max_rel_err``), of the SciPy fits on
theirs, and, with ``--mesh``, of the fit on the 30 ``paper30`` mesh clouds of
tests/test_shape.py (``kind="mesh"``).

    python benchmarks/bench_shape.py                   # sizes 1, 64, 1024
    python benchmarks/bench_shape.py --sizes 1,32 --ref-clouds 8 --mesh
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, "..", "tests"), os.path.join(HERE, "..")]

import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
import shape_accuracy  # noqa: E402
import shapegen  # noqa: E402
from harness import Bench  # noqa: E402
from ref_ems_scipy import _yaw, fit_ems_scipy  # noqa: E402

from vtcm_jax import shape  # noqa: E402


def make_batch(shapes, clouds, n, rng):
    """``n`` clouds from the pool; copies beyond the pool are yawed about their own centre."""
    pts, truth = [], []
    for i in range(n):  # host-side data preparation
        k = i % len(clouds)
        s = dict(shapes[k])
        p = clouds[k]
        if i >= len(clouds):
            c = s["translation"]
            R = _yaw(rng.uniform(-np.pi, np.pi))
            p = (p - c) @ R.T + c
            s["rotation"] = R @ s["rotation"]
        pts.append(p)
        truth.append(s)
    return np.stack(pts).astype(np.float32), truth


def rel_error(s, beta, R, t):
    return shapegen.relative_error(s, beta, R, t, n=6000)


def time_fit(points, repeats, compact="auto"):
    """(first call s, median warm s, fit) of the public batched fit on ``points [B, N, 3]``."""
    fit = lambda: jax.block_until_ready(shape.fit_superquadrics(points, compact=compact))
    t0 = time.perf_counter()
    res = fit()
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fit()
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts)), jax.tree.map(np.asarray, res)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,64,1024", help="comma-separated batch sizes")
    ap.add_argument("--pool", type=int, default=64, help="distinct generated clouds")
    ap.add_argument("--ref-clouds", type=int, default=8, help="clouds the SciPy baseline runs on")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mesh", action="store_true", help="add the mesh-cloud accuracy row")
    ap.add_argument("--compact", default="auto",
                    help="comma-separated round compaction settings to time in turn: auto (the "
                         "default: on a CPU only), on, off. A later setting reuses the programs "
                         "an earlier one compiled, so only the first one's first_call_s is whole")
    args = ap.parse_args()
    compacts = [{"auto": "auto", "on": True, "off": False}[c] for c in args.compact.split(",")]
    sizes = [int(s) for s in args.sizes.split(",")]

    bench = Bench("shape")
    shapes, clouds = shapegen.make_dataset(min(args.pool, max(sizes)), seed=args.seed)
    common = dict(max_points=shape.MAX_POINTS, polish_iters=shape.POLISH_ITERS,
                  round_iters=shape.ROUND_ITERS)

    for n, compact in ((n, c) for n in sizes for c in compacts):
        pts, truth = make_batch(shapes, clouds, n, np.random.default_rng([args.seed + 1, n]))
        first_s, run_s, res = time_fit(pts, args.repeats, compact)
        k = min(n, args.ref_clouds)
        ref_s, errs_ref = 0.0, []
        for i in range(k):  # the baseline is one cloud at a time by design
            t0 = time.perf_counter()
            r = fit_ems_scipy(pts[i])
            ref_s += time.perf_counter() - t0
            errs_ref.append(rel_error(truth[i], r["beta"], _yaw(r["yaw"]), r["translation"]))
        m = min(n, len(clouds))  # copies beyond the pool repeat its clouds
        errs = np.array([rel_error(truth[i], res.beta[i], res.rotation[i], res.translation[i])
                         for i in range(m)])
        ref_per_cloud = ref_s / k
        bench.record(
            batch=n, points=int(pts.shape[1]), first_call_s=first_s, run_s=run_s,
            clouds_per_s=n / run_s, ref_clouds=k, ref_s_per_cloud=ref_per_cloud,
            ref_s_scaled=ref_per_cloud * n, ref_clouds_per_s=1.0 / ref_per_cloud,
            speedup=ref_per_cloud * n / run_s, median_rel_err=float(np.median(errs)),
            max_rel_err=float(errs.max()), err_clouds=m,
            ref_median_rel_err=float(np.median(errs_ref)),
            mean_iterations=float(np.mean(res.iterations)), compact=str(compact), **common,
            note=f"SciPy timed on {k} clouds and scaled per cloud; batch > {len(clouds)} repeats "
                 "pool clouds under random yaw")
    if args.mesh:
        truth, mesh_clouds = shape_accuracy.cloud_set("mesh")
        first_s, run_s, res = time_fit(mesh_clouds, 1)
        errs = shape_accuracy.errors(truth, res)
        bench.record(kind="mesh", batch=len(errs), first_call_s=first_s, run_s=run_s,
                     clouds_per_s=len(errs) / run_s, median_rel_err=float(np.median(errs)),
                     max_rel_err=float(errs.max()), **common,
                     note="paper30 mesh clouds (shape_accuracy.py set 'mesh'); the error includes "
                          "what a superquadric cannot represent")
    bench.save()


if __name__ == "__main__":
    main()
