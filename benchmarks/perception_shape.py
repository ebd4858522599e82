"""Shape error of EMS fits on realistic (segmented whole-scene) clouds against oracle clouds, on
paper30 (issue 13 Must-show: median <= 2x the oracle's, no object above 10 %).

Per object and seed: the object at a random yaw and offset, the pad parked at its approach start
beside a random boundary push (vtcm_jax.sim.views.park_pusher); three initial views cast by CPU
MuJoCo in two modes:

* ``oracle``: object-only first hits, no noise (today's pipeline);
* ``oracle_noisy``: the same pixels through the ZED 2i stereo model (noise, holes, flying
  pixels), then only the object's pixels (isolates the sensor from the segmentation);
* ``realistic``: whole-scene views through the stereo model, fused and segmented
  (vtcm_jax.segment: RANSAC table, largest cluster).

``--robot``: the UR5e + Panda scene (vtcm_jax.sim.robots) instead, the UR5e holding the pad at
its approach start (the inverse kinematics of the push's first step); the whole-scene views see
the arms, and ``realistic`` removes them by the robot's self-filter at those joints
(``robots.self_filter``) before the segmentation.

Each cloud is fitted by ``shape.fit_superquadrics(..., table=True)`` (library defaults) and
scored by tests/shapegen.py's two-sided surface distance / size (the shape tests' error).

    python benchmarks/perception_shape.py --seeds 0,1,2 [--robot]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, "..", "tests"), os.path.join(HERE, "..")]

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import shapegen  # noqa: E402
from harness import Bench  # noqa: E402

from vtcm_jax import shape  # noqa: E402
from vtcm_jax.geometry import camera as cam_mod  # noqa: E402
from vtcm_jax.io import clouds as pointcloud  # noqa: E402
from vtcm_jax.shape import segmentation as seg_mod  # noqa: E402
from vtcm_jax.sim import dataset, objects, scene, views  # noqa: E402
from vtcm_jax.util import compile_cache  # noqa: E402

MODES = ("oracle", "oracle_noisy", "realistic")


def clouds_for_seed(specs, meshes, seed: int, robot: bool = False):
    """(truth dicts, {mode: list of [M, 3] clouds}, segmentation figures) of one seed."""
    if robot:
        from vtcm_jax.sim import robots
    rng = np.random.default_rng(1000 + seed)
    key = jax.random.key(seed)
    truth, out, figs = [], {m: [] for m in MODES}, []
    for i, (spec, (name, mesh)) in enumerate(zip(specs, meshes, strict=True)):  # host side
        pose = np.array([*rng.uniform(-0.03, 0.03, 2), rng.uniform(-np.pi, np.pi)])
        contact, direction = dataset.boundary_push(spec, pose, rng.uniform(0, 2 * np.pi))
        pad = views.park_pusher(contact, direction)
        cams = cam_mod.initial_view_cameras(tuple(pose[:2]))
        cb = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *cams)
        k_m, k_s = jax.random.split(jax.random.fold_in(key, i))
        if robot:  # the arms where the push starts
            rs = robots.scene_of(spec)
            j0 = robots.joint_path(rs, robots.push(rs, pose, contact, direction,
                                                   duration=0.1).qpos[:1])[0]
            oracle = robots.cast_views(rs, pose, j0, cams, mode="oracle")
            whole = robots.cast_views(rs, pose, j0, cams)
        else:
            oracle = views.cast_views(spec, pose, pad, cams, mode="oracle")
            whole = views.cast_views(spec, pose, pad, cams)
        meas = views.measure(whole, cams, key=k_m)
        depth = robots.self_filter(meas.depth, j0, cams) if robot else meas.depth
        pts, valid = seg_mod.fuse(cb, jnp.asarray(depth))
        pts, valid = np.asarray(pts), np.asarray(valid)
        po, vo = seg_mod.fuse(cb, jnp.asarray(oracle.depth))
        out["oracle"].append(np.asarray(po)[np.asarray(vo)])
        out["oracle_noisy"].append(pts[meas.labels.reshape(-1) == scene.LABEL_OBJECT])
        seg = seg_mod.segment(jnp.asarray(pts), jnp.asarray(valid), k_s, cb,
                              seg_mod.segment_params())
        keep = np.asarray(seg.object)
        out["realistic"].append(pts[keep])
        lab = meas.labels.reshape(-1)
        figs.append(dict(name=name, table_removed=float(1 - keep[lab == scene.LABEL_TABLE].mean()),
                         object_kept=float(keep[lab == scene.LABEL_OBJECT].mean()),
                         robot_kept=float(keep[lab == scene.LABEL_ROBOT].sum()),
                         outliers_kept=float(np.mean(lab[keep] != scene.LABEL_OBJECT))))
        posed = mesh.copy()
        T = np.eye(4)
        T[:3, :3] = shapegen._yaw(pose[2])
        T[:3, 3] = [pose[0], pose[1], scene.bottom_height(spec)]
        posed.apply_transform(T)
        half = 0.5 * (mesh.bounds[1] - mesh.bounds[0])
        truth.append(dict(name=name, mesh=posed, size=float(np.linalg.norm(half))))
    return truth, out, figs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--objects", type=int, default=30, help="first N paper30 objects")
    ap.add_argument("--robot", action="store_true", help="the UR5e + Panda scene")
    a = ap.parse_args(argv)
    compile_cache.enable()
    specs = objects.paper30()[: a.objects]
    meshes = shapegen.object_meshes()[: a.objects]
    bench = Bench("perception_shape_robot" if a.robot else "perception_shape")
    errs = {m: [] for m in MODES}
    names = []
    for seed in (int(s) for s in a.seeds.split(",")):
        t0 = time.perf_counter()
        truth, clouds, figs = clouds_for_seed(specs, meshes, seed, robot=a.robot)
        t_views = time.perf_counter() - t0
        seg_fig = {k: [f[k] for f in figs] for k in ("table_removed", "object_kept",
                                                     "outliers_kept", "robot_kept")}
        print(f"seed {seed}: views+segmentation {t_views:.1f} s; table removed min "
              f"{min(seg_fig['table_removed']):.4f}, object kept min "
              f"{min(seg_fig['object_kept']):.4f}, outliers kept median "
              f"{np.median(seg_fig['outliers_kept']):.4f}, robot points kept max "
              f"{max(seg_fig['robot_kept']):.0f}", flush=True)
        names += [t["name"] for t in truth]
        for mode in MODES:
            pts, mask = pointcloud.pad_clouds(clouds[mode])
            fit = jax.tree.map(np.asarray, jax.block_until_ready(
                shape.fit_superquadrics(pts, mask, table=True)))
            e = [shapegen.relative_error(t, fit.beta[i], fit.rotation[i], fit.translation[i],
                                         n=8000, seed=i) for i, t in enumerate(truth)]
            errs[mode] += e
            print(f"  {mode:12s} median {100 * np.median(e):.2f} %  max {100 * max(e):.2f} % "
                  f"({truth[int(np.argmax(e))]['name']})", flush=True)
        bench.record(seed=seed, **{f"{m}_rel_err": errs[m][-len(truth):] for m in MODES},
                     segmentation=figs)
    print("all seeds:")
    for m in MODES:
        e = np.asarray(errs[m])
        print(f"  {m:12s} median {100 * np.median(e):.2f} %  p90 {100 * np.quantile(e, 0.9):.2f}"
              f" %  max {100 * e.max():.2f} % ({names[int(e.argmax())]})")
    ratio = np.median(errs["realistic"]) / np.median(errs["oracle"])
    print(f"  realistic / oracle median: {ratio:.2f}")
    bench.save()


if __name__ == "__main__":
    main()
