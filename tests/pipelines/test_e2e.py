"""End to end: `vtcm demo` on a 3-object set in MJX (views, EMS, CM-GP, pushes, dual filter,
surprise), then `vtcm estimate` on logs of the same scene with the demo's CM-GP as the prior.
Small on purpose (3 objects, C = 32) so that CI runs it in a couple of minutes."""

from __future__ import annotations

import contextlib
import io
import json
import os

import jax
import numpy as np
import pytest

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.cli import main
from vtcm_jax.io.logs import read_interaction
from vtcm_jax.pipelines import demo as X
from vtcm_jax.pipelines import sequential as Q
from vtcm_jax.sim import sensors
from vtcm_jax.sim.sets import load_objects

SPEC = {"objects": [
    {"name": "box_a", "shape": {"type": "box", "half_extents": [0.04, 0.03, 0.025]}, "mass": 0.3},
    {"name": "cyl_b", "shape": {"type": "cylinder", "radius": 0.035, "half_height": 0.04},
     "mass": 0.6},
    {"name": "ell_c", "shape": {"type": "ellipsoid", "semi_axes": [0.045, 0.035, 0.03]},
     "mass": 0.45},
]}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    spec = d / "three.json"
    spec.write_text(json.dumps(SPEC))
    out = d / "demo"
    rc = main(["demo", "--objects", str(spec), "--out", str(out), "--sigma-points", "32",
               "--seed", "1"])
    assert rc == 0
    return d, out


def test_demo_writes_summary_figures_and_gp(demo):
    _, out = demo
    doc = json.loads((out / "summary.json").read_text())
    objs = doc["objects"]
    assert [o["name"] for o in objs] == ["box_a", "cyl_b", "ell_c"]
    for o in objs:
        for k in ("gt_mass", "prior_mean", "prior_std", "final_mass_cm", "final_mass_flat",
                  "t_converge_cm", "t_converge_flat", "surprise", "added"):
            assert k in o
        # a 5 s push recovers the mass to within 25 % with either prior
        assert abs(o["final_mass_cm"] - o["gt_mass"]) < 0.25 * o["gt_mass"]
        assert abs(o["final_mass_flat"] - o["gt_mass"]) < 0.25 * o["gt_mass"]
        assert o["prior_std"] > 0
    assert objs[0]["added"] and objs[0]["prior_mean"] == pytest.approx(0.5)  # A9
    # the first object meets an empty GP, i.e. the flat prior, and both arms filter it with the
    # same Monte-Carlo draws (common random numbers): the two estimates must agree (up to the
    # float32 reassociation of a vmapped vs a single run)
    assert objs[0]["final_mass_cm"] == pytest.approx(objs[0]["final_mass_flat"], rel=1e-3)
    assert len(doc["gp_mse_surprise"]) == len(doc["gp_mse_all"]) == 3
    assert 0 < doc["data_used_fraction"] <= 1
    assert np.isfinite(doc["mse_final_cm"]) and np.isfinite(doc["mse_final_flat"])
    # the Fig. 5 curves (T + 1 = 51 steps, index 0 the prior) and the calibration figures
    for arm in ("cm", "flat", "set"):
        curve = np.asarray(doc[f"mass_mse_{arm}"])
        assert curve.shape == (51,) and np.all(np.isfinite(curve)) and np.all(curve >= 0)
        assert doc[f"mse_early_{arm}"] == pytest.approx(curve[:11].mean(), rel=1e-6)
    gt = np.array([o["gt_mass"] for o in objs])
    assert doc["mass_mse_flat"][0] == pytest.approx(np.mean((gt - 0.5) ** 2), rel=1e-5)
    assert doc["mass_mse_set"][0] == pytest.approx(np.var(gt), rel=1e-4)
    z2 = np.mean([(o["final_mass_cm"] - o["prior_mean"]) ** 2
                  / (o["prior_std"] ** 2 + o["final_std_cm"] ** 2) for o in objs[1:]])
    assert doc["gp_calibration_z2"] == pytest.approx(z2, rel=1e-4)
    assert doc["gp_calibration_z2_true"] >= 0 and doc["surprise_form"] in ("mahalanobis",
                                                                           "bayesian", "nll")
    for f in ("fig5_mass_mse.png", "fig6_cmgp.png", "fig7_cmgp_scale.png"):
        assert (out / f).stat().st_size > 10_000
    gp = json.loads((out / "cmgp.json").read_text())
    assert len(gp["X"]) == sum(o["added"] for o in objs) and len(gp["X"][0]) == 5
    assert gp["model"] == cmgp.DEFAULT_MODEL == "robust-mean"


def test_simulate_then_estimate_with_the_demo_prior(demo, capsys):
    d, out = demo
    logs = d / "logs"
    # the sensor model's own noise: extra white noise on the three tare readings (0.3 N gave a
    # tare std of 0.17 N, a fifth of the light box's 0.88 N sliding force) would make the 25 %
    # check below a coin toss
    assert main(["simulate", "--objects", str(d / "three.json"), "--out", str(logs),
                 "--seed", "2"]) == 0
    files = sorted(os.listdir(logs))
    assert len(files) == 3
    # the defaults log what a real robot gets: raw whole-scene stereo views (the table fills
    # most pixels), the segmented object cloud, untared FT 300-S readings with their approach
    it = read_interaction(str(logs / files[0]))
    assert it.perception == "realistic" and (it.view_depth > 0).mean() > 0.5
    assert 100 < len(it.cloud) <= 2000
    assert np.median(np.linalg.norm(it.cloud[:, :2], axis=1)) < 0.06  # on the object
    assert it.approach_forces.shape == (sensors.approach_steps(it.dt), 2)
    assert it.retreat_forces.shape == (round(sensors.RETREAT_S / it.dt), 2)
    (logs / "broken.h5").write_text("not hdf5")  # a bad file must not stop the batch
    res = d / "results.json"
    rc = main(["estimate", str(logs), "--prior", "cm", "--gp", str(out / "cmgp.json"),
               "--out", str(res), "--sigma-points", "32"])
    assert rc == 1  # one file failed
    doc = json.loads(res.read_text())
    assert set(doc["errors"]) == {"broken"}
    assert len(doc["results"]) == 3
    for r in doc["results"].values():
        assert abs(r["mass_mean"] - r["gt_mass"]) < 0.25 * r["gt_mass"]
        assert len(r["mass_trajectory"]) == 51
    # resumable: a second run with the same settings skips the finished ids
    assert main(["estimate", str(logs / files[0]), "--out", str(res), "--prior", "cm", "--gp",
                 str(out / "cmgp.json"), "--sigma-points", "32"]) == 0
    assert json.loads(res.read_text()) == doc


# ----------------------------------------------------------------------------- several pushes
STOP = 0.05


@pytest.fixture(scope="module")
def seq_demo(demo):
    d, _ = demo
    out = d / "seq"
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        rc = main(["demo", "--objects", str(d / "three.json"), "--out", str(out),
                   "--sigma-points", "32", "--seed", "1", "--max-pushes", "2", "--stop-std",
                   str(STOP), "--push-choice", "info"])
    assert rc == 0
    return json.loads((out / "summary.json").read_text()), printed.getvalue()


def test_demo_default_is_one_push_of_5_s(demo):
    _, out = demo
    for o in json.loads((out / "summary.json").read_text())["objects"]:
        assert o["pushes"] == o["pushes_flat"] == 1
        assert o["robot_time_s"] == pytest.approx(5.0 + sensors.APPROACH_S)


def test_demo_pushes_again_until_sure(seq_demo):
    doc, printed = seq_demo
    mean = lambda k: np.mean([o[k] for o in doc["objects"]])
    assert doc["mean_robot_time_s_cm"] == pytest.approx(mean("robot_time_s"))
    assert f"robot time per object: with CM {mean('robot_time_s'):.1f} s" in printed
    assert len(doc["mass_mse_cm"]) == 2 * 50 + 1  # two 5 s pushes at 0.1 s, held after a stop
    for o in doc["objects"]:
        for arm in ("", "_flat"):
            p, t = o["pushes" + arm], o["robot_time_s" + arm]
            assert p in (1, 2)
            # approach and contact per push, repositioning before the second
            contact = t - p * sensors.APPROACH_S - (p - 1) * Q.REPOSITION_S
            assert (p - 1) * Q.SEGMENT_S < contact + 1e-6 <= p * Q.SEGMENT_S + 1e-6
        rel = o["final_std_cm"] / o["final_mass_cm"]
        # stopped by the rule, or ran out of pushes unsure
        assert rel <= STOP + 1e-6 or (o["pushes"] == 2 and o["robot_time_s"] == pytest.approx(
            2 * (Q.SEGMENT_S + sensors.APPROACH_S) + Q.REPOSITION_S))
        assert abs(o["final_mass_cm"] - o["gt_mass"]) < 0.25 * o["gt_mass"]
    # the loop's learn step compiled once for all objects
    assert Q._learn._cache_size() == 1


@pytest.fixture(scope="module")
def rounds(demo, seq_demo):  # after the demo, whose programs it reuses
    """Rounds of the library call, with the demo's shapes (its compiled programs)."""
    d, _ = demo
    specs = load_objects(str(d / "three.json"))
    seen = X.look(specs, seed=3)
    n = len(specs)
    kw = dict(key=jax.random.PRNGKey(5), params=F.default_params(),
              options=F.FilterOptions(n_sigma=32), push_choice="info")
    prior = (np.full(n, cmgp.PRIOR_MEAN), np.full(n, cmgp.PRIOR_VAR))
    full = Q.run_rounds(specs, seen, *prior, rounds=2, **kw)
    sure = Q.run_rounds(specs, seen, *prior, rounds=2, stop_std=0.99, **kw)
    return specs, seen, full, sure


def test_each_push_continues_from_the_last(rounds):
    specs, seen, r, _ = rounds
    assert r.mass_mean.shape == (3, 2, 51) and r.true_pose.shape == (3, 2, 51, 3)
    # the filter continues its posterior, the scene the object's pose where the push left it
    np.testing.assert_array_equal(r.mass_mean[:, 1, 0], r.mass_mean[:, 0, -1])
    np.testing.assert_array_equal(r.mass_var[:, 1, 0], r.mass_var[:, 0, -1])
    # (up to the tenth of a millimetre the pad, touching from the start, moves it by the first
    # logged sample)
    np.testing.assert_allclose(r.true_pose[:, 1, 0], r.true_pose[:, 0, -1], atol=3e-4)
    np.testing.assert_allclose(r.true_pose[:, 0, 0], seen.true_pose0, atol=3e-4)
    moved = np.linalg.norm(r.true_pose[:, 0, -1, :2] - r.true_pose[:, 0, 0, :2], axis=1)
    assert (moved > 0.05).all()  # 5 s at 25 mm/s pushes every object on
    # the second push is chosen at the tracked pose (within 1 cm), from a surer mass belief
    err = np.linalg.norm(r.est_pose[:, 1, :2] - r.true_pose[:, 0, -1, :2], axis=1)
    assert (err < 0.01).all()
    assert (r.information[:, 1] < r.information[:, 0]).all()
    assert (r.mass_var[:, -1, -1] < r.mass_var[:, 0, 0] / 10).all()
    gt = np.array([s.mass for s in specs])
    assert (np.abs(r.mass_mean[:, -1, -1] - gt) < 0.25 * gt).all()


def test_rounds_end_once_every_object_is_sure(rounds):
    _, _, full, sure = rounds
    assert sure.mass_mean.shape[1] == 1  # a loose threshold: all stop in the first push
    np.testing.assert_array_equal(sure.mass_mean[:, 0], full.mass_mean[:, 0])
    seq = Q.apply_stop(sure, 0.99)
    assert seq.stopped.all() and (seq.pushes == 1).all()
