"""Roofline: each hot kernel's achieved memory traffic and scatter rate against the device's
measured limits (harness.device_limits: copy bandwidth and int32 scatter-max throughput).

Bytes and scatter updates per call are counted analytically (see each ``kernel_*``): the
arrays a call has to read and write at least once, plus the per-item intermediates the algorithm
must materialise (a rendered image that the likelihood reads back). Reaching a large fraction of
either limit means the kernel is memory- or scatter-bound at the hardware's speed; a small
fraction of both (under 20 %) means it is bound by arithmetic (transcendentals, small dense
solves) or by launch latency and while-loop trip counts; the last column names the resource.

    python benchmarks/roofline.py                        # CPU sizes (GPU sizes on a GPU)
    python benchmarks/roofline.py --kernels render,filter --mjx

Writes results/roofline-<backend>.json and results/roofline-<backend>.md.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, Bench, device_limits  # noqa: E402

F32 = 4
PIX = 64 * 64 + 1  # image bins of the hard renderer (4,096 pixels + the dump slot)
DZ = 64 * 64 + 2  # observation dimension (image + force)


def kernel_render(b, size, gpu):
    """Hard z-buffer render + Gaussian log-likelihood of C sigma points per interaction.

    Per render: N scatter-max updates; bytes: the image written by the scatter and read back by
    the likelihood, 2 * 4 * 4,097 (the cloud, poses and observation are read once per
    interaction and counted too: 12 N + 16 C + 4 * 4,098)."""
    from bench_render import BETA, make_fn, make_inputs

    from vtcm_jax.dynamics import push
    from vtcm_jax.filter import observation
    from vtcm_jax.geometry import camera

    B, C, N = size
    args = make_inputs(B, C, N, key=jax.random.PRNGKey(0))
    fn = make_fn(camera.observation_camera(), push.make_params(BETA),
                 observation.noise_diag(0.1, 0.5), mode="hard", chunk=min(100 if gpu else 1, B))
    c_s, r_s = b.time_jax(fn, *args, repeats=3)
    renders = B * C
    return dict(kernel="render+loglik", size=f"B={B} C={C} N={N}", compile_s=c_s, run_s=r_s,
                items_per_s=renders / r_s, item="renders",
                bytes=renders * 2 * F32 * PIX + B * (12 * N + 16 * C + F32 * DZ),
                updates=renders * N)


def kernel_filter(b, size, gpu):
    """The dual filter (estimator.estimate_batch): B interactions x T steps, C sigma points.

    Per interaction-step: 7 renders (the UKF's sigma points; the Liu-West weights use the force
    alone, so the redrawn points' renders are dead code), i.e. 7 N scatter updates; bytes: those
    7 images written and read (2 * 4 * 4,097 each) and the observation read (4 * 4,098). The
    2 C + 7 push-model evaluations and the 4 x 4 algebra stay in registers."""
    from vtcm_jax import filter as F
    from vtcm_jax.filter import estimator as E
    from vtcm_jax.pipelines import synthetic as S

    B, T, C, N = size
    model, obs, truth = S.make_interactions(jax.random.PRNGKey(1), B, steps=T, n_points=N)
    prior = S.priors(truth.poses[:, 0], jnp.full(B, 0.5), jnp.full(B, 0.0625))
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    params, opts = F.default_params(), F.FilterOptions(n_sigma=C)
    fn = lambda p, o, m, k: E.estimate_batch(p, o, m, params, keys=k, options=opts)
    c_s, r_s = b.time_jax(fn, prior, obs, model, keys, repeats=3)
    steps = B * T
    return dict(kernel="dual filter step", size=f"B={B} T={T} C={C} N={N}", compile_s=c_s,
                run_s=r_s, items_per_s=steps / r_s, item="interaction-steps",
                bytes=steps * (7 * 2 * F32 * PIX + F32 * DZ), updates=steps * 7 * N)


def kernel_shape(b, size, gpu):
    """Batched EMS fit (shape.fit_superquadrics) of B clouds padded to P points.

    Lower bound on traffic: every EM iteration passes over the cloud 9 times (E-step posterior,
    3 Levenberg-Marquardt steps of Jacobian + trial cost, M-step cost, sigma^2), reading
    xyz + weight (16 B a point), and writes and reads the 11-column Jacobian 3 times (2 * 44 B a
    point): 408 B per point per EM iteration, for the 2 starts and for as many iterations as the
    slowest cloud of the batch needs (the vmapped while loop runs until every cloud is done). The
    similarity-switch candidates (evaluated under the vmapped cond on every iteration) are not
    counted, so the achieved figure is a lower bound."""
    from vtcm_jax import shape
    from vtcm_jax.pipelines import synthetic as S

    B, P = size
    model, _, _ = S.make_interactions(jax.random.PRNGKey(2), B, steps=1, n_points=P)
    pts, mask = model.cloud, jnp.ones((B, P), bool)
    fit = shape.batched_fitter()
    c_s, r_s = b.time_jax(fit, pts, mask, repeats=3)
    iters = int(np.max(np.asarray(jax.jit(fit)(pts, mask).iterations)))
    return dict(kernel="EMS shape fit", size=f"B={B} P={P} EM-iters={iters}", compile_s=c_s,
                run_s=r_s, items_per_s=B / r_s, item="clouds",
                bytes=2 * iters * B * P * (9 * 16 + 3 * 2 * 44), updates=0)


def kernel_cmgp(b, size, gpu):
    """CM-GP predict (cmgp.gp.predict) at Q query shapes, 64-row buffers.

    Bytes: the buffers read once (X 64 x 5, y, mask, standardisation: about 1.6 kB), the
    queries (20 B each), the outputs (mean and variance, 8 B each) and the cross-kernel
    K* [Q, 64] written and read once (512 B a query). The 64 x 64 Cholesky is refactored on
    every call (tinygp's condition)."""
    from bench_cmgp import _data, _padded

    from vtcm_jax import cmgp

    (Q,) = size
    X, y = _data(64, seed=64)
    m = cmgp.refit(_padded(X, y))
    Xq = jnp.asarray(_data(Q, seed=99)[0], jnp.float32)
    fn = cmgp.gp.predict
    c_s, r_s = b.time_jax(fn, m, Xq, repeats=5)
    return dict(kernel="CM-GP predict", size=f"Q={Q} n=64", compile_s=c_s, run_s=r_s,
                items_per_s=Q / r_s, item="queries", bytes=64 * 25 * F32 + Q * (20 + 8 + 512),
                updates=0)


def kernel_push(b, size, gpu):
    """Analytic push steps (bench_push.make_fn): B poses rolled T steps in a scan.

    Per element-step: pose read and written (2 * 12 B), mass read (4 B), force written (8 B):
    36 B; the pusher position and the object parameters are shared."""
    from bench_push import BETA, make_fn

    from vtcm_jax.dynamics import push

    B, T = size
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    poses = jax.random.normal(k1, (B, 3)) * jnp.array([0.002, 0.002, 0.05])
    masses = jax.random.uniform(k2, (B,), minval=0.1, maxval=1.0)
    fn = make_fn(push.make_params(BETA), T)
    c_s, r_s = b.time_jax(fn, poses, masses, jnp.array([-BETA[2], 0.005]),
                          jnp.array([1.0, 0.1]), repeats=5)
    return dict(kernel="push step", size=f"B={B} T={T}", compile_s=c_s, run_s=r_s,
                items_per_s=B * T / r_s, item="steps", bytes=B * T * 36, updates=0)


def kernel_mjx(b, size, gpu):
    """MJX physics steps of the paper30 boxes (rollout._push_batch), pushes of ``steps`` 0.1 s.

    Lower bound per physics step and environment: the mjx.Data state read and written once
    (2 * its bytes; contacts and constraint rows included); the model is shared per object."""
    from mujoco import mjx

    from vtcm_jax.sim import rollout
    from vtcm_jax.sim.dataset import boundary_push
    from vtcm_jax.sim.objects import paper30

    specs = [s for s in paper30() if s.geom == "box"]
    group = rollout.make_group(specs)
    B, steps = size
    n_sub = int(round(rollout.DT / float(group.mjm.opt.timestep)))
    obj = np.arange(B) % len(specs)
    cd = [boundary_push(specs[i], np.zeros(3), -np.pi / 2) for i in obj]
    f32 = lambda x: jnp.asarray(np.stack(x) if isinstance(x, list) else x, jnp.float32)
    pb = rollout.PushBatch(jnp.asarray(obj, jnp.int32), jnp.zeros((B, 3), jnp.float32),
                           f32([c for c, _ in cd]), f32([d for _, d in cd]),
                           jnp.full((B,), 0.025, jnp.float32))
    fn = lambda st, h, pb: rollout._push_batch(group, st, h, pb, steps=steps, n_sub=n_sub)
    c_s, r_s = b.time_jax(fn, group.stacked, group.height, pb, repeats=3)
    d = mjx.make_data(group.model(group.take(0)))
    nbytes = sum(x.nbytes for x in jax.tree.leaves(d) if hasattr(x, "nbytes"))
    phys = B * (10 + steps * n_sub)  # 10 settling steps (push_one's default)
    return dict(kernel="MJX physics step", size=f"B={B} physics steps={10 + steps * n_sub}",
                compile_s=c_s, run_s=r_s, items_per_s=phys / r_s, item="physics steps",
                bytes=phys * 2 * nbytes, updates=0, data_bytes=nbytes)


KERNELS = {"render": kernel_render, "filter": kernel_filter, "shape": kernel_shape,
           "cmgp": kernel_cmgp, "push": kernel_push, "mjx": kernel_mjx}
# sizes per kernel: (gpu, cpu, quick); render (B, C, N), filter (B, T, C, N), shape (B, P),
# cmgp (Q,), push (B, T), mjx (B, control steps)
SIZES = {"render": ((1000, 100, 2048), (10, 100, 2048), (2, 20, 512)),
         "filter": ((1000, 50, 100, 2048), (4, 20, 100, 2048), (2, 5, 20, 512)),
         "shape": ((1024, 2048), (8, 2048), (2, 512)),
         "cmgp": ((65536,), (4096,), (256,)),
         "push": ((100000, 50), (10000, 50), (1000, 10)),
         "mjx": ((1000, 10), (8, 10), (2, 2))}


def _bound(row):
    """The resource nearest its limit when at least 20 % of it is used, else compute/latency."""
    bw, sc = row["bandwidth_fraction"], row.get("scatter_fraction", 0.0)
    if max(bw, sc) < 0.2:
        return "compute / latency"
    return "scatter" if sc >= bw else "memory"


def markdown(env, lim, rows) -> str:
    out = [f"Roofline on {env['backend']}:{env['device']} ({env['cpu_count']} CPUs), "
           f"jax {env['versions'].get('jax')}, {env['date']}. Measured limits: copy "
           f"{lim['copy_GBps']:.1f} GB/s, int32 scatter-max {lim['scatter_limit_Mupd_s']:.0f} M "
           "updates/s.", "",
           "| kernel | size | run | throughput | GB/s | % of copy BW | M scatter upd/s "
           "| % of scatter limit | bound by |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        sc = (f"{r['scatter_Mupd_s']:.0f} | {100 * r['scatter_fraction']:.1f} %"
              if r["updates"] else "- | -")
        out.append(f"| {r['kernel']} | {r['size']} | {r['run_s'] * 1e3:.3g} ms | "
                   f"{r['items_per_s']:.3g} {r['item']}/s | {r['GBps']:.3g} | "
                   f"{100 * r['bandwidth_fraction']:.2g} % | {sc} | {r['bound']} |")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kernels", default="render,filter,shape,cmgp,push",
                    help=f"comma-separated, of {','.join(KERNELS)}")
    ap.add_argument("--mjx", action="store_true", help="add the MJX physics step (slow compile)")
    ap.add_argument("--name", default="roofline", help="result file name")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test)")
    a = ap.parse_args(argv)
    names = a.kernels.split(",") + (["mjx"] if a.mjx else [])
    gpu = jax.default_backend() != "cpu"
    b = Bench(a.name)
    lim = device_limits(b, big=gpu)
    for k in names:
        size = SIZES[k][2 if a.quick else 0 if gpu else 1]
        row = KERNELS[k](b, size, gpu)
        row["GBps"] = row["bytes"] / row["run_s"] / 1e9
        row["bandwidth_fraction"] = row["GBps"] / lim["copy_GBps"]
        if row["updates"]:
            row["scatter_Mupd_s"] = row["updates"] / row["run_s"] / 1e6
            row["scatter_fraction"] = row["scatter_Mupd_s"] / lim["scatter_limit_Mupd_s"]
        row["bound"] = _bound(row)
        b.record(**row)
    b.save()
    md = markdown(b.env, lim, [r for r in b.rows if "kernel" in r])
    path = os.path.join(RESULTS, f"{a.name}-{b.env['backend']}.md")
    with open(path, "w") as f:
        f.write(md)
    print(md)


if __name__ == "__main__":
    main()
