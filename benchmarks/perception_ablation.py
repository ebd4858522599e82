"""Oracle against realistic perception, end to end (issue 13's ablation table): the shape error of
the fits and the final mass error of the filter, on paper30.

Per seed, ``vtcm demo``'s scene stage (:func:`vtcm_jax.pipelines.demo.prepare`) runs twice on
the same objects and initial yaws:

* ``realistic`` (the demo's default): whole-scene ZED 2i stereo views, fused and segmented, the
  Robotiq FT 300-S force model tared by its approach window, occluded pixels masked;
* ``oracle`` (the old pipeline): object-only views with 1 mm Gaussian depth noise, the servo
  force plus white noise of the FT 300-S's per-reading std
  (:data:`vtcm_jax.sim.sensors.FT300_STEP_NOISE_STD`, so the two differ in bias, drift,
  low-pass and quantisation, not in noise level).

Two more arms take the halves apart: realistic views with the oracle's force readings, and
oracle views with the FT 300-S model. Each FT 300-S arm is also filtered, on the same scene,
with the offline tare (``<arm>_offline``: the offset interpolated between the approach and the
retreat after the push, what ``vtcm estimate`` uses; the final estimate only exists after the
push, so the retreat is known then).

The push is chosen on each arm's own fit, so the two arms' pushes differ where the fits do. Each
arm's objects are filtered from the flat prior N(0.5, 0.25^2) (A9), so the figure measures what
perception costs, not what the CM prior adds. Shape error: tests/shapegen.py's two-sided surface
distance / size against the true mesh at the true initial pose (the shape tests' error).

    python benchmarks/perception_ablation.py --seeds 0,1,2 [--cache DIR]
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, "..", "tests"), os.path.join(HERE, "..")]

import jax  # noqa: E402
import numpy as np  # noqa: E402
import shapegen  # noqa: E402
from harness import Bench  # noqa: E402

from vtcm_jax import filter as F  # noqa: E402
from vtcm_jax.pipelines import demo as X  # noqa: E402
from vtcm_jax.sim import objects, scene, sensors  # noqa: E402
from vtcm_jax.util import compile_cache  # noqa: E402

ARMS = {
    "realistic": dict(perception="realistic", force_sensor="ft300"),
    "oracle": dict(perception="oracle", force_sensor="ideal",
                   sigma_force=sensors.FT300_STEP_NOISE_STD),
    # the two halves apart: which of views and force sensor costs what
    "realistic_views_ideal_force": dict(perception="realistic", force_sensor="ideal",
                                        sigma_force=sensors.FT300_STEP_NOISE_STD),
    "oracle_views_ft300": dict(perception="oracle", force_sensor="ft300"),
}


def prepared(arm: str, specs, seed: int, cache: str | None):
    """The arm's scene stage, cached as a pickle in ``cache`` (the realistic one is the same file
    as benchmarks/cross_modal.py's ``prep-paper30-SEED.pkl``)."""
    name = f"prep-paper30-{seed}.pkl" if arm == "realistic" else f"prep-paper30-{seed}-{arm}.pkl"
    path = os.path.join(cache, name) if cache else None
    if path and os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    prep = X.prepare(specs, seed=seed, offline_obs=True, **ARMS[arm])
    if path:
        os.makedirs(cache, exist_ok=True)
        with open(path + ".tmp", "wb") as f:
            pickle.dump(prep, f)
        os.replace(path + ".tmp", path)
    return prep


def shape_errors(prep, specs, meshes) -> list[float]:
    """Two-sided surface distance / size of every fit of ``prep`` against its true mesh."""
    fits = jax.tree.map(np.asarray, prep.fits)
    out = []
    for i, (spec, (_, mesh)) in enumerate(zip(specs, meshes, strict=True)):
        x, y, yaw = prep.true_poses[i, 0]
        posed = mesh.copy()
        T = np.eye(4)
        T[:3, :3] = shapegen._yaw(yaw)
        T[:3, 3] = [x, y, scene.bottom_height(spec)]
        posed.apply_transform(T)
        size = float(np.linalg.norm(0.5 * (mesh.bounds[1] - mesh.bounds[0])))
        out.append(shapegen.relative_error(dict(mesh=posed, size=size), fits.beta[i],
                                           fits.rotation[i], fits.translation[i], n=8000,
                                           seed=i))
    return out


def mass_errors(prep, seed: int, *, offline: bool = False) -> list[float]:
    """|final mass - true| / true of every object, filtered from the flat prior with the demo's
    filter key (``offline``: the observations with the offline tare)."""
    k_filter = jax.random.split(jax.random.PRNGKey(seed))[0]
    data = prep.data._replace(obs=prep.offline_obs) if offline else prep.data
    run = X.flat_baseline(data, k_filter, F.default_params())
    m = np.asarray(run.means[:, -1, 3], np.float64)
    gt = np.asarray(prep.data.gt_mass, np.float64)
    return list(np.abs(m - gt) / gt)


def summary(e) -> dict:
    e = np.asarray(e)
    return dict(median=float(np.median(e)), p90=float(np.quantile(e, 0.9)), max=float(e.max()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--objects", type=int, default=30, help="first N paper30 objects")
    ap.add_argument("--cache", default=None, help="folder of cached scene stages (pickles)")
    a = ap.parse_args(argv)
    compile_cache.enable()
    specs = objects.paper30()[: a.objects]
    meshes = shapegen.object_meshes()[: a.objects]
    bench = Bench("perception_ablation")
    ft = [arm for arm in ARMS if ARMS[arm]["force_sensor"] == "ft300"]
    errs = {arm: {"shape": [], "mass": []} for arm in [*ARMS, *(f + "_offline" for f in ft)]}
    for seed in (int(s) for s in a.seeds.split(",")):
        for arm in ARMS:
            t0 = time.perf_counter()
            prep = prepared(arm, specs, seed, a.cache)
            t_prep = time.perf_counter() - t0
            s, m = shape_errors(prep, specs, meshes), mass_errors(prep, seed)
            errs[arm]["shape"] += s
            errs[arm]["mass"] += m
            bench.record(seed=seed, arm=arm, prep_s=t_prep, names=prep.names, shape_rel_err=s,
                         mass_rel_err=m)
            if arm in ft:
                m = mass_errors(prep, seed, offline=True)
                errs[arm + "_offline"]["shape"] += s
                errs[arm + "_offline"]["mass"] += m
                bench.record(seed=seed, arm=arm + "_offline", names=prep.names,
                             shape_rel_err=s, mass_rel_err=m)
    table = {arm: {k: summary(v) for k, v in e.items()} for arm, e in errs.items()}
    print("| arm | shape median | shape worst | mass median | mass p90 |")
    print("|---|---|---|---|---|")
    for arm, t in table.items():
        print(f"| {arm} | {100 * t['shape']['median']:.2f} % | {100 * t['shape']['max']:.2f} % | "
              f"{100 * t['mass']['median']:.2f} % | {100 * t['mass']['p90']:.2f} % |")
    ratios = {k: table["realistic"][k]["median"] / table["oracle"][k]["median"]
              for k in ("shape", "mass")}
    ratios["mass_offline"] = (table["realistic_offline"]["mass"]["median"]
                              / table["oracle"]["mass"]["median"])
    print(f"realistic / oracle medians: shape {ratios['shape']:.2f}, mass {ratios['mass']:.2f}, "
          f"mass with the offline tare {ratios['mass_offline']:.2f}")
    bench.record(summary=table, ratio_of_medians=ratios)
    bench.save()


if __name__ == "__main__":
    main()
