"""Clouds per second of the batched EMS fit (vtcm_jax.shape) beside the per-cloud NumPy + SciPy
EMS baseline (benchmarks/ref_ems_scipy.py) on the same clouds.

Clouds: ``--pool`` generated partial clouds (tests/shapegen.py: three views from above, 2,000
points, 0.5-2 mm noise, 0-30 % outliers); a batch larger than the pool repeats pool clouds, each
copy turned by a random yaw about its centre (still a valid cloud on the table). The SciPy
baseline runs on the first ``--ref-clouds`` clouds of each batch and its time is scaled per cloud
(recorded as ``ref_clouds`` and ``ref_s_per_cloud``). Accuracy (median surface distance / size) of
both is recorded on those clouds.

    python benchmarks/bench_shape.py                   # sizes 1, 64, 1024
    python benchmarks/bench_shape.py --sizes 1,64 --ref-clouds 8
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, "..", "tests"), os.path.join(HERE, "..")]

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import shapegen  # noqa: E402
from harness import Bench  # noqa: E402
from ref_ems_scipy import _yaw, fit_ems_scipy  # noqa: E402

from vtcm_jax import pointcloud, shape  # noqa: E402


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
    d = shapegen.surface_distance(s["beta"], s["rotation"], s["translation"], beta, R, t, n=6000)
    return d / np.linalg.norm(s["beta"][2:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,64,1024", help="comma-separated batch sizes")
    ap.add_argument("--pool", type=int, default=64, help="distinct generated clouds")
    ap.add_argument("--ref-clouds", type=int, default=8, help="clouds the SciPy baseline runs on")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]

    bench = Bench("shape")
    shapes, clouds = shapegen.make_dataset(min(args.pool, max(sizes)), seed=args.seed)
    rng = np.random.default_rng(args.seed + 1)
    fit = shape.batched_fitter()  # the library defaults, on padded arrays

    for n in sizes:
        pts, truth = make_batch(shapes, clouds, n, rng)
        pts_pad, mask = pointcloud.pad_clouds(list(pts))
        pts_d, mask_d = jnp.asarray(pts_pad), jnp.asarray(mask)
        compile_s, run_s = bench.time_jax(fit, pts_d, mask_d, repeats=args.repeats)
        res = jax.tree.map(np.asarray, jax.jit(fit)(pts_d, mask_d))
        k = min(n, args.ref_clouds)
        ref_s, errs_ref = 0.0, []
        for i in range(k):  # the baseline is one cloud at a time by design
            t = bench.time_host(fit_ems_scipy, pts[i])
            ref_s += t
            r = fit_ems_scipy(pts[i])
            errs_ref.append(rel_error(truth[i], r["beta"], _yaw(r["yaw"]), r["translation"]))
        errs = [rel_error(truth[i], res.beta[i], res.rotation[i], res.translation[i])
                for i in range(k)]
        ref_per_cloud = ref_s / k
        bench.record(
            batch=n, points=int(pts.shape[1]), compile_s=compile_s, run_s=run_s,
            clouds_per_s=n / run_s, ref_clouds=k, ref_s_per_cloud=ref_per_cloud,
            ref_s_scaled=ref_per_cloud * n, ref_clouds_per_s=1.0 / ref_per_cloud,
            speedup=ref_per_cloud * n / run_s,
            median_rel_err=float(np.median(errs)), ref_median_rel_err=float(np.median(errs_ref)),
            note=f"SciPy timed on {k} clouds and scaled per cloud; batch > {len(clouds)} repeats "
                 "pool clouds under random yaw")
    bench.save()


if __name__ == "__main__":
    main()
