"""Observation images of simulated pushes: mjx.ray (device, compiled) vs mj_multiRay (CPU, C).

The 30 paper30 objects (mjx.ray: primitives and padded ray meshes), B pushes x T frames of
64 x 64 depth images at hand-made joint states (the object slides 2.5 mm per frame, the pad out
of view). Reports the mjx.ray compile and run seconds and the mj_multiRay seconds (no
compilation), and the largest depth-code difference between the two where both see the object.

    python benchmarks/bench_sim_rays.py [--sizes 1,30] [--frames 50] [--quick]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import Bench  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,30", help="batch sizes (default 1,30)")
    ap.add_argument("--frames", type=int, default=50, help="frames per push (default 50)")
    ap.add_argument("--quick", action="store_true", help="size 2, 5 frames")
    a = ap.parse_args(argv)
    sizes = [2] if a.quick else [int(s) for s in a.sizes.split(",")]
    T = 5 if a.quick else a.frames

    import jax
    import jax.numpy as jnp

    from vtcm_jax.geometry import camera
    from vtcm_jax.sim import rollout
    from vtcm_jax.sim.objects import paper30

    specs = paper30()
    group = rollout.make_group(specs)
    bench = Bench("bench_sim_rays")
    for B in sizes:
        obj = np.arange(B) % len(specs)
        yaw = np.linspace(-1.0, 1.0, B)
        t = np.arange(T) * 0.0025
        q = np.zeros((B, T, 7))
        q[:, :, 0], q[:, :, 3], q[:, :, 4:6] = t[None], yaw[:, None], 0.6
        cams = rollout.stack_cameras([camera.observation_camera()] * B)
        qj, oj = jnp.asarray(q, jnp.float32), jnp.asarray(obj, jnp.int32)
        img = lambda stacked, rays, o, qq, c: rollout._observations(
            group, stacked, rays, o, qq, c, chunk=rollout.ray_chunk(camera.observation_camera()))
        c_s, r_s = bench.time_jax(img, group.stacked, group.rays, oj, qj, cams, repeats=3)
        ref = np.asarray(img(group.stacked, group.rays, oj, qj, cams))
        res = rollout.PushResult(None, None, None, jnp.concatenate([qj[:, :1], qj], 1))
        t0 = time.perf_counter()
        cpu = np.asarray(rollout.observations(group, oj, res, cams, method="cpu"))
        cpu_s = time.perf_counter() - t0
        both = (cpu > 0) & (ref > 0)
        bench.record(batch=B, frames=T, rays=B * T * 64 * 64, mjx_compile_s=c_s, mjx_run_s=r_s,
                     multiray_s=cpu_s, mrays_per_s_mjx=B * T * 4096 / r_s / 1e6,
                     mrays_per_s_multiray=B * T * 4096 / cpu_s / 1e6,
                     max_abs_diff=float(np.abs(cpu - ref)[both].max()),
                     pixel_mismatch=int(((cpu > 0) != (ref > 0)).sum()))
        jax.clear_caches()
    bench.save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
