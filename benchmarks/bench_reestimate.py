"""Whole batch re-estimation (``vtcm estimate``): interactions per second from logs to masses.

Synthetic pushes (vtcm_jax.pipelines.synthetic: C = 100 sigma points, 2,048-point clouds, 64 x 64
images, 50 steps of 0.1 s) are written as HDF5 logs (vtcm_jax.io.logs, untimed), then
re-estimated by :func:`vtcm_jax.pipelines.reestimate.reestimate` with the whole batch as one
chunk (or chunks of ``--chunk``, the next ones read while one runs), each run writing a fresh
results file (``--out``): read and validate each file, one batched EMS fit of the initial clouds
(table prior), host-side packing, one jitted, vmapped dual filter call
(``estimator.estimate_batch``), the results JSON. The first call compiles; the second, on the
same files, is the throughput figure (``interactions_per_s``), and ``main_<stage>_s`` are the
seconds its main thread spent in each stage (``reestimate(timings=...)``; reading ahead and
writing run beside it, so only their waits count). The stages of one chunk are also timed apart
with the same functions: ``read_s`` (read_interaction, in reader processes for 128+ logs, and
the checks), ``fit_s`` (pad_clouds + fit_superquadrics), ``pack_s`` (build_inputs), ``filter_s``
(the compiled ``estimate_batch``) and ``write_s`` (the chunk's results as JSON,
write_json_atomic). Logs beyond ``--unique`` are file copies of the first ones (writing is slow
and not what is measured).

Reference in the same run, on the same machine's CPU: the NumPy loop filter
(benchmarks/ref_filter_numpy.py, Python loops over sigma points) on ``--ref-interactions``
interactions; ``x_numpy_filter`` compares filter throughput, ``x_numpy_end_to_end`` the whole
re-estimation against the NumPy filter alone (which does not read, fit or pack).

    python benchmarks/bench_reestimate.py                    # batches 1, 100, 1000
    python benchmarks/bench_reestimate.py --sizes 1,8 --ref-interactions 1
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_filter import numpy_reference  # noqa: E402
from harness import Bench  # noqa: E402

from vtcm_jax import filter as F  # noqa: E402
from vtcm_jax import shape  # noqa: E402
from vtcm_jax.filter import estimator  # noqa: E402
from vtcm_jax.geometry import camera  # noqa: E402
from vtcm_jax.io import clouds as pointcloud
from vtcm_jax.io import logs  # noqa: E402
from vtcm_jax.pipelines import reestimate  # noqa: E402
from vtcm_jax.pipelines import synthetic as S  # noqa: E402


def write_logs(folder, model, obs, truth, n: int, *,
               pusher_radius: float = logs.DEFAULT_PUSHER_RADIUS) -> list[str]:
    """``n`` HDF5 logs: one per synthetic interaction, then copies of them (``syn{i:05d}.h5`` is
    interaction ``i % B``). The logged pusher is the contact path moved back by the pusher radius
    (re-estimation advances it again, reestimate.build_inputs)."""
    cams = {name: logs.CameraRecord.from_camera(c) for name, c in zip(
        logs.CAMERA_NAMES, [*camera.initial_view_cameras(), camera.observation_camera()],
        strict=True)}
    m, o, t = (jax.tree.map(np.asarray, x) for x in (model, obs, truth))
    B, T = o.touch.shape[:2]
    paths = []
    for i in range(B):  # host-side file writing, untimed
        vel = m.pusher_vel[i]
        d = vel / np.linalg.norm(vel)
        pusher = np.concatenate([m.pusher[i] - pusher_radius * d, np.full((T + 1, 1), 0.02)], 1)
        inter = logs.Interaction(
            name=f"syn{i}", mass=float(t.mass[i]), friction=float(m.push.mu[i]),
            mu_r=float(m.push.mu_r[i]), beta=t.beta[i], poses=t.poses[i], cameras=cams,
            view_depth=np.zeros((3, 120, 160), np.float32), cloud=m.cloud[i],
            contact=m.pusher[i, 0], direction=d, speed=float(np.linalg.norm(vel)),
            duration=float(T * m.dt[i]), dt=float(m.dt[i]), images=o.vision[i].reshape(T, 64, 64),
            forces=o.touch[i], time=((np.arange(T) + 1) * m.dt[i]).astype(np.float32),
            pusher=pusher, pusher_radius=pusher_radius)
        paths.append(logs.write_interaction(os.path.join(folder, f"syn{i:05d}.h5"), inter))
    for i in range(B, n):
        paths.append(shutil.copyfile(paths[i % B], os.path.join(folder, f"syn{i:05d}.h5")))
    return paths


def stages(b: Bench, paths, opts, params, repeats):
    """Seconds of each stage of ``reestimate._run_group`` on one chunk (warm)."""
    t0 = time.perf_counter()  # as reestimate reads: 128+ logs in its (warm) reader processes
    with reestimate._Reader(None, 1, len(paths)) as reader:
        loaded = reader.read_here([(str(i), p) for i, p in enumerate(paths)])
    inters = [reestimate._check_log(it, p, lambda msg: None)
              for (it, _, _, _), p in zip(loaded, paths, strict=True)]
    base = [obs for _, obs, _, _ in loaded]
    read_s = time.perf_counter() - t0
    t0 = time.perf_counter()  # compiled by the end-to-end calls already (same call)
    pts, mask = pointcloud.pad_clouds([it.cloud for it in inters])
    fits = jax.block_until_ready(shape.fit_superquadrics(pts, mask, table=True))
    fit_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    pri, obs, models, _ = reestimate.build_inputs(inters, fits, reestimate.Prior("flat"),
                                                  base_obs=base)
    jax.block_until_ready((pri, obs, models))
    pack_s = time.perf_counter() - t0
    keys = jax.random.split(jax.random.PRNGKey(0), len(paths))
    # the program compiled by the end-to-end calls (same shapes: no recompilation)
    run = lambda: jax.block_until_ready(
        estimator.estimate_batch(pri, obs, models, params, keys=keys, options=opts))
    run()
    filter_s = b.time_host(run, repeats=repeats)
    res = run()
    t0 = time.perf_counter()  # the results as reestimate writes them (one JSON per chunk)
    means, var = np.asarray(res.means[:, :, 3]), np.asarray(res.covs[:, :, 3, 3])
    doc = {"results": {f"r{i}": {"mass_mean": float(means[i, -1]),
                                 "mass_trajectory": means[i].tolist(),
                                 "mass_std_trajectory": np.sqrt(var[i]).tolist()}
                       for i in range(len(paths))}, "errors": {}}
    with tempfile.TemporaryDirectory() as d:
        reestimate.write_json_atomic(os.path.join(d, "out.json"), doc)
    write_s = time.perf_counter() - t0
    return dict(read_s=read_s, fit_s=fit_s, pack_s=pack_s, filter_s=filter_s, write_s=write_s)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,100,1000", help="comma-separated batch sizes")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--ref-interactions", type=int, default=2,
                    help="interactions the NumPy filter is timed on (0: skip)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--unique", type=int, default=100, help="distinct interactions written")
    ap.add_argument("--tmp", default=None, help="folder for the logs (default: a temporary one)")
    ap.add_argument("--chunk", type=int, default=0,
                    help="logs per chunk (0: each batch as one chunk); stages on the first chunk")
    a = ap.parse_args(argv)
    b = Bench("reestimate")
    params = F.default_params()
    opts = F.FilterOptions()
    sizes = [int(s) for s in a.sizes.split(",")]
    model, obs, truth = S.make_interactions(jax.random.PRNGKey(7), min(a.unique, max(sizes)),
                                              steps=a.steps)
    ref_step_s = None
    if a.ref_interactions:
        ref_step_s = numpy_reference(model, obs, truth, params, a.ref_interactions, a.steps,
                                     opts.n_sigma)
        b.record(kind="numpy_filter", interactions=a.ref_interactions, step_s=ref_step_s,
                 interactions_per_s=1 / (ref_step_s * a.steps))
    with tempfile.TemporaryDirectory(dir=a.tmp) as tmp:
        t0 = time.perf_counter()
        paths = write_logs(tmp, model, obs, truth, max(sizes))
        b.record(kind="logs", files=len(paths), unique=len(truth.mass),
                 write_s=time.perf_counter() - t0,
                 mb_per_file=os.path.getsize(paths[0]) / 1e6)
        for n in sizes:
            c = min(a.chunk, n) if a.chunk > 0 else n
            def run(tag, timings=None, n=n, c=c):  # each run writes a fresh results file
                return reestimate.reestimate(
                    paths[:n], prior=reestimate.Prior("flat"), chunk=c, params=params,
                    options=opts, out=os.path.join(tmp, f"results-{n}-{tag}.json"),
                    timings=timings)

            t0 = time.perf_counter()
            doc = run("cold")  # compiles the fit and the filter for this chunk size
            cold_s = time.perf_counter() - t0
            main_s: dict = {}
            t0 = time.perf_counter()
            doc = run("warm", main_s)
            warm_s = time.perf_counter() - t0
            assert len(doc["results"]) == n, doc["errors"]
            est = np.array([doc["results"][f"syn{i:05d}"]["mass_mean"] for i in range(n)])
            gt = np.asarray(truth.mass)[np.arange(n) % len(truth.mass)]
            rel = np.abs(est - gt) / gt
            row = dict(kind="reestimate", batch=n, chunk=c, steps=a.steps,
                       sigma_points=opts.n_sigma, first_call_s=cold_s, run_s=warm_s,
                       interactions_per_s=n / warm_s,
                       **stages(b, paths[:c], opts, params, a.repeats),
                       **{f"main_{k}_s": v for k, v in main_s.items()},
                       median_mass_rel_err=float(np.median(rel)))
            row["filter_interactions_per_s"] = c / row["filter_s"]
            if ref_step_s is not None:
                ref_ips = 1 / (ref_step_s * a.steps)
                row.update(numpy_filter_interactions_per_s=ref_ips,
                           x_numpy_filter=row["filter_interactions_per_s"] / ref_ips,
                           x_numpy_end_to_end=row["interactions_per_s"] / ref_ips)
            b.record(**row)
    b.save()


if __name__ == "__main__":
    main()
