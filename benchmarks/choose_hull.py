"""Choose the vertex count of the robots' ray-cast link hulls (``vtcm_jax.sim.robots.HULL_VERTS``).

mjx.ray tests every triangle of every mesh in view for every pixel, so the push images of the
robot scene cost in proportion to the links' triangle count (robosuite's meshes: 6,074 near the
camera against the object's 512). Each link mesh is replaced by the convex hull of at most K of
its vertices (``robots._hull_mesh``). This measures, against robosuite's meshes, on held-out
objects (the household set, never the paper30 objects of the tests and bars), one seeded CPU
MuJoCo robot push each, every 5th frame of the push images (arm in view):

* the IoU of the robots' pixels (``arm_masks`` without margin) per frame;
* the share of the object's pixels whose visibility changes (seen with one mesh set, hidden by
  the arm with the other), per push;
* the triangles each ray tests (the MJX images' cost).

    python benchmarks/choose_hull.py [--objects 12] [--sizes 16,24,32,48,64]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import Bench  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=12, help="household objects (default 12)")
    ap.add_argument("--sizes", default="16,24,32,48,64", help="hull vertex counts K")
    ap.add_argument("--seed", type=int, default=5, help="push seed (default 5)")
    a = ap.parse_args(argv)

    import mujoco

    from vtcm_jax.sim import dataset, household, robot_mjx, robots, rollout, scene

    specs = household.household()[:a.objects]
    sizes = [int(k) for k in a.sizes.split(",")]
    bench = Bench("choose_hull")
    pushes = dataset.sample_pushes(specs, 1, seed=a.seed)
    iou = {k: [] for k in sizes}
    flip = {k: [] for k in sizes}
    for p in pushes:
        spec = specs[p.obj]
        rs = robots.RobotScene(spec)
        r = robots.push(rs, p.pose0, p.contact, p.direction)
        q = r.qpos[1::5]

        def cast(hull, spec=spec, q=q, cam=r.camera, shape=rs.shape_geom):
            m = robots.scene_spec(spec, hull_verts=hull).compile()
            d = mujoco.MjData(m)
            arm, _ = rollout.ray_hits(m, d, q, cam, robots.ROBOT_ONLY)
            obj = rollout.ray_depth(m, d, shape, q, cam, robots.ARM_RAY_GROUPS)
            return arm >= 0, obj > 0

        arm0, obj0 = cast(None)
        for k in sizes:
            arm, obj = cast(k)
            union = (arm | arm0).sum((1, 2))
            inter = (arm & arm0).sum((1, 2))
            iou[k] += list((inter / union)[union > 0])
            seen = (obj | obj0).sum()
            flip[k].append(float((obj ^ obj0).sum() / max(seen, 1)))
        print(f"{spec.name}: {len(q)} frames", flush=True)

    for k in [None] + sizes:
        m = robots.scene_spec(specs[0], hull_verts=k).compile()
        row = {"hull_verts": k or "full",
               "robot_triangles": int(m.mesh_facenum.sum()),
               "ray_triangles_in_view": robot_mjx.arm_in_view(m)[1] + scene.RAY_FACES}
        if k is not None:
            v = np.asarray(iou[k])
            row.update(frames=len(v), iou_median=float(np.median(v)), iou_p5=float(
                np.percentile(v, 5)), iou_min=float(v.min()),
                object_pixels_flipped_median=float(np.median(flip[k])),
                object_pixels_flipped_max=float(np.max(flip[k])))
        bench.record(**row)
    bench.save()


if __name__ == "__main__":
    main()
