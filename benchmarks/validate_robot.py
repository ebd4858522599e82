"""The MJX robot push (vtcm_jax.sim.robot_mjx) against the CPU MuJoCo robot and the free-pusher
scene on the paper30 objects, and `vtcm estimate` on its logs.

One seeded push per object (vtcm_jax.sim.dataset.sample_pushes, 5 s at 25 mm/s), three ways:
  * MJX robot (float32, MJX's Newton budget, the shared contact geometry, torsion support);
  * CPU MuJoCo robot (vtcm_jax.sim.robots.push: float64, true shape, support spheres, the
    same controller), the reference for the physics;
  * `vtcm simulate` logs of the MJX robot and of the MJX free pusher (``--perception``:
    realistic whole-scene views by default, the robot's arms removed by its self-filter, or
    oracle; FT 300-S model), each re-estimated by `vtcm estimate`.
Reported: final position difference MJX - CPU robot (mm) and the relative difference of the
mean sliding force (t >= 1 s) per push, with their medians (targets <= 2 mm, <= 5 %); the
median mass error of `vtcm estimate` on the MJX robot logs (target <= 5 %) and the median
relative difference between the robot's and the free pusher's final mass estimates (<= 3 %).

    python benchmarks/validate_robot.py [--seed 11] [--quick] [--perception oracle]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import Bench  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=11, help="push seed (default 11)")
    ap.add_argument("--quick", action="store_true", help="2 objects, 2 s pushes")
    ap.add_argument("--perception", choices=("realistic", "oracle"), default="realistic")
    a = ap.parse_args(argv)

    import jax

    from vtcm_jax.cli import main as vtcm
    from vtcm_jax.sim import dataset, robot_mjx, robots, rollout
    from vtcm_jax.sim.objects import paper30, parse_spec

    work = tempfile.mkdtemp(prefix="vtcm-validate-robot-")
    if a.quick:
        spec_arg = os.path.join(work, "spec.json")
        with open(spec_arg, "w") as f:
            json.dump(QUICK, f)
        specs = parse_spec(QUICK)
    else:
        spec_arg, specs = "paper30", paper30()
    duration = 2.0 if a.quick else 5.0
    bench = Bench("validate_robot")
    common = ["--objects", spec_arg, "--pushes", "1", "--seed", str(a.seed), "--duration",
              str(duration), "--perception", a.perception]
    est = {}
    for scene_name, extra in (("robot", ["--robot", "ur5e-panda"]), ("free", [])):
        logs = os.path.join(work, scene_name)
        t0 = time.perf_counter()
        assert vtcm(["simulate", *common, *extra, "--out", logs]) == 0
        t1 = time.perf_counter()
        out = os.path.join(work, f"{scene_name}.json")
        assert vtcm(["estimate", logs, "--out", out]) == 0
        est[scene_name] = {r["id"].rsplit("-", 1)[0]: r for r in
                           json.load(open(out))["results"].values()}
        print(f"{scene_name}: simulate {t1 - t0:.0f} s, estimate {time.perf_counter() - t1:.0f} s",
              flush=True)

    # the physics against CPU MuJoCo: the same pushes, no sensor model
    pushes = dataset.sample_pushes(specs, 1, seed=a.seed)
    group = robot_mjx.group_for(specs)
    pb = rollout.PushBatch(np.array([p.obj for p in pushes]), np.stack([p.pose0 for p in pushes]),
                           np.stack([p.contact for p in pushes]),
                           np.stack([p.direction for p in pushes]), np.full(len(pushes), 0.025))
    res = jax.tree_util.tree_map(np.asarray, robot_mjx.push_batch(group, pb, duration=duration))
    k1 = int(round(1.0 / rollout.DT))
    for j, p in enumerate(pushes):
        s = specs[p.obj]
        r = robots.push(robots.RobotScene(s), p.pose0, p.contact, p.direction, duration=duration)
        f_cpu = np.linalg.norm(r.forces[k1:], axis=1).mean()
        f_mjx = np.linalg.norm(res.forces[j, k1:], axis=1).mean()
        m_r, m_f = est["robot"][s.name]["mass_mean"], est["free"][s.name]["mass_mean"]
        bench.record(object=s.name,
                     position_diff_mm=1e3 * float(np.linalg.norm(res.poses[j, -1, :2]
                                                                 - r.poses[-1, :2])),
                     yaw_diff_deg=float(np.degrees(res.poses[j, -1, 2] - r.poses[-1, 2])),
                     force_rel_diff=float(f_mjx / f_cpu - 1), tip_error_max_mm=1e3 * float(
                         res.tip_error[j, 40:].max()),
                     mass_rel_err_robot=float(m_r / s.mass - 1),
                     mass_rel_err_free=float(m_f / s.mass - 1),
                     robot_vs_free=float(m_r / m_f - 1))
    rows = list(bench.rows)
    med = lambda k: float(np.median(np.abs([r[k] for r in rows])))
    bench.record(
        summary=True, seed=a.seed, objects=len(rows), duration_s=duration,
        perception=a.perception,
        median_position_diff_mm=med("position_diff_mm"),
        median_force_rel_diff=med("force_rel_diff"),
        median_mass_err_robot=med("mass_rel_err_robot"),
        median_mass_err_free=med("mass_rel_err_free"),
        median_robot_vs_free=med("robot_vs_free"))
    bench.save()
    return 0


QUICK = {"objects": [
    {"name": "block", "shape": {"type": "box", "half_extents": [0.035, 0.03, 0.025]},
     "mass": 0.8},
    {"name": "can", "shape": {"type": "cylinder", "radius": 0.033, "half_height": 0.06},
     "mass": 0.4}]}


if __name__ == "__main__":
    raise SystemExit(main())
