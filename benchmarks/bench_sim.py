"""Simulated 5 s MJX pushes per second (physics only, and with the 50 observation images).

The 30 paper30 objects (every object shares one compiled program; sizes and masses are data);
batch elements cycle through them and push through the centre. Images (``--images``): ``mjx``,
mjx.ray on the device (primitives and padded ray meshes); ``host``, MuJoCo's ray caster on the
host, one frame at a time (``rollout.observations(method="cpu")``); ``auto`` (default), what
``rollout.observations`` picks: mjx on an accelerator, the host caster on a CPU, where mjx.ray
is slower (65 ms a frame). In the same run as the physics.

``--robot``: the UR5e + Panda scene as one MJX program (vtcm_jax.sim.robot_mjx: inverse
kinematics, Cartesian controller, contact force), images from the Panda camera seeing the arm's
links near it. Beside it, in the same run, the CPU MuJoCo robot path (vtcm_jax.sim.robots: one
push at a time, host-cast images with the arm) per push on the first ``--cpu-ref`` objects.

    python benchmarks/bench_sim.py [--sizes 1,30,1000] [--duration 5] [--no-images] [--quick]
                                   [--repeats 3] [--robot] [--cpu-ref 30]
                                   [--images auto|mjx|host]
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
    ap.add_argument("--sizes", default="1,30,1000", help="batch sizes (default 1,30,1000)")
    ap.add_argument("--duration", type=float, default=5.0, help="push duration, s")
    ap.add_argument("--no-images", action="store_true", help="physics only")
    ap.add_argument("--quick", action="store_true", help="sizes 1,4 and 1 s pushes")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs after the warm-up")
    ap.add_argument("--robot", action="store_true", help="the UR5e + Panda scene")
    ap.add_argument("--cpu-ref", type=int, default=30,
                    help="with --robot: CPU MuJoCo robot pushes timed as the reference "
                         "(default 30; 0: none)")
    ap.add_argument("--images", choices=("auto", "mjx", "host"), default="auto",
                    help="image caster (default auto: mjx on an accelerator, host on a CPU)")
    a = ap.parse_args(argv)
    sizes = [1, 4] if a.quick else [int(s) for s in a.sizes.split(",")]
    duration = 1.0 if a.quick else a.duration

    import jax
    import jax.numpy as jnp

    from vtcm_jax.geometry import camera
    from vtcm_jax.sim import robot_mjx, robots, rollout, scene
    from vtcm_jax.sim.dataset import boundary_push
    from vtcm_jax.sim.objects import paper30

    specs = paper30()
    group = robot_mjx.group_for(specs) if a.robot else rollout.make_group(specs)
    steps = int(round(duration / rollout.DT))
    n_sub = int(round(rollout.DT / float(group.mjm.opt.timestep)))
    bench = Bench("bench_sim_robot" if a.robot else "bench_sim")
    if a.robot and a.cpu_ref > 0:  # the reference first: it needs no compilation
        n = min(a.cpu_ref, len(specs))
        t_phys = t_img = 0.0
        for i in range(n):
            rs = robots.RobotScene(specs[i])
            c, d = boundary_push(specs[i], np.zeros(3), -np.pi / 2)
            t0 = time.perf_counter()
            r = robots.push(rs, np.zeros(3), c, d, duration=duration)
            t1 = time.perf_counter()
            robots.depth_images(rs, r.qpos[1:], r.camera, arm=True)  # host caster, the arm
            t_phys, t_img = t_phys + t1 - t0, t_img + time.perf_counter() - t1
        bench.record(engine="mujoco-cpu", pushes=n, duration_s=duration,
                     physics_s_per_push=t_phys / n, images_s_per_push=t_img / n,
                     pushes_per_s_with_images=n / (t_phys + t_img))
    for B in sizes:
        obj = np.arange(B) % len(specs)
        cd = [boundary_push(specs[i], np.zeros(3), -np.pi / 2) for i in obj]
        pb = rollout.PushBatch(jnp.asarray(obj, jnp.int32), jnp.zeros((B, 3), jnp.float32),
                               jnp.asarray(np.stack([c for c, _ in cd]), jnp.float32),
                               jnp.asarray(np.stack([d for _, d in cd]), jnp.float32),
                               jnp.full((B,), 0.025, jnp.float32))
        if a.robot:
            pos, R = (jnp.asarray(x) for x in robot_mjx.camera_goal(np.zeros((B, 3))))
            phys = lambda st, hh, pb, pos=pos, R=R: robot_mjx._push_batch(
                group, st, hh, pb, pos, R, steps=steps, n_sub=n_sub)
        else:
            phys = lambda st, hh, pb: rollout._push_batch(group, st, hh, pb, steps=steps,
                                                          n_sub=n_sub)
        c_s, r_s, res = bench.time_jax(phys, group.stacked, group.height, pb,
                                       repeats=a.repeats, output=True)
        bench.record(engine="mjx", batch=B, duration_s=duration, physics_steps=steps * n_sub,
                     compile_s=c_s, run_s=r_s, pushes_per_s=B / r_s)
        row = bench.rows[-1]  # completed below by the image timings (kept if they time out)
        if not a.no_images:
            if a.robot:
                cams = robot_mjx.cameras(res)
                tri = scene.RAY_FACES + group.arm_triangles
            else:
                cams = rollout.stack_cameras([camera.observation_camera()] * B)
                tri = scene.RAY_FACES
            if a.images == "host" or (a.images == "auto" and jax.default_backend() == "cpu"):
                host = lambda r=res, c=cams, o=pb.obj: jax.block_until_ready(
                    rollout.observations(group, o, r, c, method="cpu", arm=a.robot))
                host()  # warm-up: builds each object's CPU model once, as the mjx path compiles
                ri = bench.time_host(host, repeats=a.repeats)
                row.update(images="host", images_run_s=ri,
                           pushes_per_s_with_images=B / (r_s + ri))
                print(f"  images (host): run_s={ri:.4g}, pushes_per_s_with_images="
                      f"{B / (r_s + ri):.4g}", flush=True)
                jax.clear_caches()
                continue
            row.update(images="mjx")
            chunk = rollout.ray_chunk(camera.observation_camera(), tri)
            img = lambda st, rays, obj, q, cams, chunk=chunk: rollout._observations(
                group, st, rays, obj, q, cams, chunk=chunk, arm=a.robot)
            args = (group.stacked, group.rays, pb.obj, res.qpos[:, 1:], cams)
            print(f"  images: compiling ({B * (res.qpos.shape[1] - 1)} frames, {chunk} a call)",
                  flush=True)
            # as Bench.time_jax, each part recorded as it ends (kept if a later one times out)
            t0 = time.perf_counter()
            compiled = jax.jit(img).lower(*args).compile()
            ci = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))  # warm-up (allocations)
            row.update(images_compile_s=ci, images_first_run_s=time.perf_counter() - t0,
                       frames_per_call=chunk)
            print(f"  images: compile_s={ci:.4g}, first run "
                  f"{row['images_first_run_s']:.4g} s", flush=True)
            if os.environ.get("BENCH_AUTOSAVE") == "1":
                bench.save(quiet=True)
            ri = bench.time_host(lambda c=compiled, x=args: jax.block_until_ready(c(*x)),
                                 repeats=a.repeats)
            row.update(images_run_s=ri, pushes_per_s_with_images=B / (r_s + ri))
            print(f"  images: compile_s={ci:.4g}, run_s={ri:.4g}, "
                  f"pushes_per_s_with_images={B / (r_s + ri):.4g}", flush=True)
            if os.environ.get("BENCH_AUTOSAVE") == "1":
                bench.save(quiet=True)
        jax.clear_caches()
    bench.save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
