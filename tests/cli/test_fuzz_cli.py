"""Bad input to every command, as a new user would give it (issue 16's 15 faults).

An explicit list of cases: truncated, renamed, NaN and physically invalid logs; duplicate names
in two folders and colliding ids; a resume with changed settings; bad --out; bad seeds; unknown
object-spec keys; a text file named .npy; forces x 1e30. Every case ends with exit code 2 (bad
arguments), or 1 (a batch in which some files failed), with exactly one ``vtcm: error:`` line
naming the file or the field, and no traceback. Mixed folders keep every good result.

Small on purpose: 4-step logs made with NumPy (tests/logfactory.py), C = 8 sigma points,
--chunk 2, so the filter compiles once for the whole module.
"""

from __future__ import annotations

import json
import os
import shutil
import stat

import h5py
import jax
import logfactory
import numpy as np
import pytest

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.cli import main
from vtcm_jax.io import logs as L
from vtcm_jax.io.files import write_json_atomic
from vtcm_jax.util import compile_cache

CACHE_AT_IMPORT = jax.config.jax_compilation_cache_dir  # before any main(argv) ran

FAST = ["--chunk", "2", "--sigma-points", "8"]


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """Four good logs, and a results file made from the first two (the resume cases)."""
    d = tmp_path_factory.mktemp("pool")
    paths = logfactory.write_logs(d, 4)
    done = tmp_path_factory.mktemp("done") / "results.json"
    assert main(["estimate", paths[0], paths[1], "--out", str(done), *FAST]) == 0
    return d, paths, done


def _run(capsys, argv):
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _error_line(err: str) -> str:
    """The one ``vtcm: error:`` line of ``err`` (asserting there is exactly one, no traceback)."""
    assert "Traceback" not in err, err
    assert err.count("vtcm: error:") == 1, err
    return err.split("vtcm: error:")[1].split("\n")[0]


# ----------------------------------------------------------------------------- bad logs
def _h5(fn):
    def mutate(path):
        with h5py.File(path, "a") as f:
            fn(f)
    return mutate


def _set(ds_path, value, index=None):
    def fn(f):
        if index is None:
            del f[ds_path]
            f[ds_path] = np.asarray(value, np.float32)
        else:
            a = f[ds_path][()]
            a[index] = value
            f[ds_path][...] = a
    return _h5(fn)


def _replace(f, ds_path, value):
    del f[ds_path]
    f[ds_path] = np.asarray(value, np.float32)


def _attr(group, key, value):
    return _h5(lambda f: f[group].attrs.__setitem__(key, value))


def _truncate(frac):
    def mutate(path):
        size = os.path.getsize(path)
        with open(path, "r+b") as f:
            f.truncate(int(size * frac))
    return mutate


def _replace_with(data: bytes):
    def mutate(path):
        with open(path, "wb") as f:
            f.write(data)
    return mutate


def _npy_bytes():
    import io

    buf = io.BytesIO()
    np.save(buf, np.zeros((20, 3)))
    return buf.getvalue()


def _zero_steps(f):
    for k, shape in (("steps/images", (0, 64, 64)), ("steps/forces", (0, 2)), ("steps/time", (0,))):
        del f[k]
        f[k] = np.zeros(shape, np.float32)
    del f["steps/pusher"], f["object/poses"]
    f["steps/pusher"] = np.zeros((1, 3), np.float32)
    f["object/poses"] = np.zeros((1, 3), np.float32)


def _few_points(f):
    del f["initial_views/cloud"]
    f["initial_views/cloud"] = np.random.default_rng(0).normal(0, 0.03, (5, 3)).astype(np.float32)


def _flat_cloud(f):
    c = f["initial_views/cloud"][()]
    c[:, 2] = 0.01
    f["initial_views/cloud"][...] = c


def _direction_group(f):
    del f["push/direction"]
    f["push"].create_group("direction")


# (case, mutation, text the error line must contain besides the file name)
LOG_CASES = [
    ("truncated-half", _truncate(0.5), "truncated or corrupt"),
    ("truncated-90pct", _truncate(0.9), "truncated or corrupt"),
    ("empty-file", _replace_with(b""), "not an HDF5 file"),
    ("text-renamed-h5", _replace_with(b"x y z\n1 2 3\n"), "not an HDF5 file"),
    ("npy-renamed-h5", _replace_with(_npy_bytes()), "not an HDF5 file"),
    ("nan-time", _set("steps/time", np.nan, 1), "/steps/time contains NaN"),
    ("nan-contact", _set("push/contact", np.nan, 0), "/push/contact contains NaN"),
    ("nan-pusher", _set("steps/pusher", np.nan, (2, 0)), "/steps/pusher contains NaN"),
    ("nan-dt", _attr("push", "dt", np.nan), "/push.dt contains NaN"),
    ("nan-all-forces", _set("steps/forces", np.nan, slice(None)), "every reading is NaN"),
    ("inf-image", _set("steps/images", np.inf, (0, 3, 3)), "/steps/images contains infinite"),
    ("nan-cloud", _set("initial_views/cloud", np.nan, (0, 0)), "/initial_views/cloud contains"),
    ("friction-negative", _attr("object", "friction", -0.3), "/object.friction must be > 0"),
    ("friction-zero", _attr("object", "friction", 0.0), "/object.friction must be > 0"),
    ("mu_r-negative", _attr("object", "mu_r", -0.1), "/object.mu_r = -0.1 is outside [0, 3]"),
    ("direction-zero", _set("push/direction", [0.0, 0.0]), "/push/direction must be a unit"),
    ("direction-long", _set("push/direction", [2.0, 0.0]), "|d| = 2"),
    ("zero-steps", _h5(_zero_steps), "at least one step"),
    ("dt-negative", _attr("push", "dt", -0.1), "/push.dt must be > 0"),
    ("dt-zero", _attr("push", "dt", 0.0), "/push.dt must be > 0"),
    ("mass-negative", _attr("object", "mass", -0.3), "/object.mass must be > 0"),
    ("mass-zero", _attr("object", "mass", 0.0), "/object.mass must be > 0"),
    ("speed-negative", _attr("push", "speed", -0.025), "/push.speed must be > 0"),
    ("speed-not-the-paths", _attr("push", "speed", 2.0),  # 80x the logged pusher's 25 mm/s
     "/steps/pusher moves at 0.025 m/s (median), but /push.speed is 2 m/s"),
    ("forces-1e30", _h5(lambda f: f["steps/forces"].__setitem__(
        Ellipsis, f["steps/forces"][()] * 1e30)), "beyond 10000 N"),
    ("pusher-shape", _set("steps/pusher", np.zeros((3, 3))), "/steps/pusher has shape (3, 3)"),
    ("images-shape", _set("steps/images", np.zeros((4, 32, 32))), "/steps/images has shape"),
    # (the pool logs have T = 4 steps: logfactory.write_logs)
    ("forces-extra-row", _h5(lambda f: _replace(f, "steps/forces", np.r_[
        f["steps/forces"][()], f["steps/forces"][-1:]])),
     "/steps/forces has 5 rows, but /object/poses"),
    ("poses-extra-row", _h5(lambda f: _replace(f, "object/poses", np.r_[
        f["object/poses"][()], f["object/poses"][-1:]])), "/object/poses has shape (6, 3)"),
    ("missing-forces", _h5(lambda f: f["steps"].__delitem__("forces")), "missing /steps/forces"),
    ("missing-push", _h5(lambda f: f.__delitem__("push")), "missing group /push"),
    ("missing-friction", _h5(lambda f: f["object"].attrs.__delitem__("friction")),
     "missing attribute /object.friction"),
    ("schema-99", _h5(lambda f: f.attrs.__setitem__("schema_version", 99)),
     "schema_version 99 is not supported"),
    ("simulator-unknown", _h5(lambda f: f.attrs.__setitem__("simulator", "bullet")),
     "/.simulator must be one of mjx, mujoco"),
    ("robot-unknown", _h5(lambda f: f.attrs.__setitem__("robot", "kuka")),
     "/.robot must be one of"),
    ("pusher-radius", _attr("push", "pusher_radius", 0.5), "/push.pusher_radius = 0.5"),
    ("z-near-negative", _set("cameras/observation/z_near", -0.1),
     "/cameras/observation/z_near must be > 0"),
    ("z-far-below-near", _set("cameras/view1/z_far", 0.001), "/cameras/view1/z_far"),
    ("camera-K-zero", _set("cameras/observation/K", np.zeros((3, 3))),
     "/cameras/observation/K is not a pinhole"),
    ("camera-R-not-rotation", _set("cameras/view2/R_cw", 2 * np.eye(3)),
     "/cameras/view2/R_cw is not a rotation"),
    ("cloud-few-points", _h5(_few_points), "need at least 10"),
    ("cloud-flat", _h5(_flat_cloud), "plane"),
    ("direction-is-group", _h5(_direction_group), "/push/direction is a group"),
]


@pytest.mark.parametrize("case, mutate, want", LOG_CASES, ids=[c[0] for c in LOG_CASES])
def test_bad_log_is_named_once(case, mutate, want, pool, tmp_path, capsys):
    _, paths, _ = pool
    bad = tmp_path / f"{case}.h5"
    shutil.copyfile(paths[0], bad)
    mutate(str(bad))
    out = tmp_path / "r.json"
    rc, _, err = _run(capsys, ["estimate", str(bad), "--out", str(out), *FAST])
    assert rc == 1
    line = _error_line(err)
    assert str(bad) in line and want in line, line
    doc = json.loads(out.read_text())
    assert doc["results"] == {} and list(doc["errors"]) == [case]
    assert want in doc["errors"][case]


def test_collapsed_weights_are_named(pool, tmp_path, capsys):
    """A log whose forces say 300 times the mass (tens of kg under the 0.5 +- 0.25 kg prior) puts
    every weight on one sigma point: its too-small std is estimated but named on stderr."""
    _, paths, _ = pool
    heavy = tmp_path / "heavy.h5"
    shutil.copyfile(paths[0], heavy)
    _h5(lambda f: f["steps/forces"].__setitem__(Ellipsis, f["steps/forces"][()] * 300))(
        str(heavy))
    out = tmp_path / "r.json"
    rc, _, err = _run(capsys, ["estimate", str(heavy), str(paths[0]), "--out", str(out), *FAST])
    assert rc == 0, err
    doc = json.loads(out.read_text())
    h = {k.rsplit("/", 1)[-1]: r["health"]["min_ess"] for k, r in doc["results"].items()}
    assert h["heavy"] < 1.1 <= h[os.path.basename(paths[0])[:-3]], h
    warned = [ln for ln in err.splitlines() if "weights_collapsed" in ln]
    assert len(warned) == 1 and str(heavy) in warned[0] and "every weight on one" in warned[0]


def test_mixed_folder_keeps_every_good_result(pool, tmp_path, capsys):
    """Truncated and NaN files among good ones: one line each, and every good result (a log
    with NaN-masked image frames and force readings is good: the filter masks them)."""
    _, paths, _ = pool
    d = tmp_path / "mixed"
    d.mkdir()
    for i, p in enumerate(paths[:3]):
        shutil.copyfile(p, d / f"good-{i}.h5")
    masked = L.read_interaction(paths[3])
    img, frc = masked.images.copy(), masked.forces.copy()
    img[1], frc[2] = np.nan, np.nan
    L.write_interaction(str(d / "good-masked.h5"), masked._replace(images=img, forces=frc))
    shutil.copyfile(paths[0], d / "trunc.h5")
    _truncate(0.6)(str(d / "trunc.h5"))
    shutil.copyfile(paths[1], d / "nanfric.h5")
    _attr("object", "friction", np.nan)(str(d / "nanfric.h5"))
    os.mkfifo(d / "pipe.h5")  # named like a log: reported, neither opened nor skipped
    out = tmp_path / "r.json"
    old = os.umask(0o027)
    try:
        rc, stdout, err = _run(capsys, ["estimate", str(d), "--out", str(out), *FAST])
    finally:
        os.umask(old)
    assert rc == 1 and "Traceback" not in err
    assert err.count("vtcm: error:") == 3 and "trunc.h5" in err and "nanfric.h5" in err
    assert "pipe.h5: not a regular file" in err
    doc = json.loads(out.read_text())
    assert set(doc["results"]) == {"good-0", "good-1", "good-2", "good-masked"}
    assert set(doc["errors"]) == {"trunc", "nanfric", "pipe"}
    for r in doc["results"].values():
        assert np.all(np.isfinite(r["mass_trajectory"])) and r["health"]["nonfinite"] == 0
    assert "4 interactions estimated, 3 failed" in stdout
    assert stat.S_IMODE(os.stat(out).st_mode) == 0o640  # 0o666 & ~umask


def test_a_log_gets_its_numbers_from_its_stem_not_from_the_command_line():
    """An id is the path relative to the inputs' common folder: the same log is ``run1/a-0``
    beside another folder and ``a-0`` alone. Its key must not change with that."""
    from vtcm_jax.pipelines.reestimate import id_hash, log_key

    assert id_hash("run1/a-0") == id_hash("a-0") == id_hash("x/y/a-0")
    np.testing.assert_array_equal(np.asarray(log_key(3, "run1/a-0")),
                                  np.asarray(log_key(3, "a-0")))
    assert id_hash("a-0") != id_hash("a-1")


def test_log_keys_equal_the_single_keys():
    """The batched keys (one device call) are ``log_key`` of each id, hashes above 2^31
    included (they are uint32)."""
    from vtcm_jax.pipelines.reestimate import id_hash, log_key, log_keys

    ids = [f"box-{i}" for i in range(40)] + ["a/b/c", ""]
    assert max(id_hash(r) for r in ids) >= 2**31
    got = np.asarray(log_keys(5, ids))
    np.testing.assert_array_equal(got, np.stack([np.asarray(log_key(5, r)) for r in ids]))


def test_reader_processes_give_the_same_document(pool, tmp_path):
    """Logs read ahead in worker processes (3 chunks, a truncated file among them) give the
    document of reading them here, warnings and errors included, in the same order."""
    from vtcm_jax.pipelines.reestimate import Prior, reestimate

    _, paths, _ = pool
    d = tmp_path / "mixed"
    d.mkdir()
    for i, p in enumerate(paths):
        shutil.copyfile(p, d / f"g{i}.h5")
    shutil.copyfile(paths[0], d / "g9-trunc.h5")
    _truncate(0.6)(str(d / "g9-trunc.h5"))
    files = sorted(str(p) for p in d.iterdir())
    docs, errs = [], []
    for workers in (0, 2):
        seen = []
        docs.append(reestimate(files, prior=Prior("flat"), chunk=2, read_workers=workers,
                               options=F.FilterOptions(n_sigma=8),
                               on_error=lambda p, m, seen=seen: seen.append(m)))
        errs.append(seen)
    assert docs[0] == docs[1] and errs[0] == errs[1] and len(errs[0]) == 1
    assert set(docs[0]["results"]) == {f"g{i}" for i in range(len(paths))}


def test_result_does_not_depend_on_batch_mates(pool, tmp_path, capsys):
    d, paths, done = pool
    out = tmp_path / "r.json"
    rc, _, _ = _run(capsys, ["estimate", paths[2], paths[0], "--out", str(out), *FAST])
    assert rc == 0
    a = json.loads(done.read_text())["results"]["box-0"]  # estimated with box-1 as its mate
    b = json.loads(out.read_text())["results"]["box-0"]  # with box-2, in another order
    assert a == b


def test_duplicate_names_in_two_folders(pool, tmp_path, capsys):
    _, paths, _ = pool
    for sub, src in (("a", paths[0]), ("b", paths[1])):
        (tmp_path / sub).mkdir()
        shutil.copyfile(src, tmp_path / sub / "x-0.h5")
    out = tmp_path / "r.json"
    rc, stdout, err = _run(capsys, ["estimate", str(tmp_path / "a"), str(tmp_path / "b"),
                                    "--out", str(out), *FAST])
    assert rc == 0, err
    doc = json.loads(out.read_text())
    assert set(doc["results"]) == {"a/x-0", "b/x-0"}
    assert doc["results"]["a/x-0"]["mass_mean"] != doc["results"]["b/x-0"]["mass_mean"]
    assert "2 interactions estimated, 0 failed" in stdout


def test_colliding_ids_are_reported(pool, tmp_path, capsys):
    _, paths, _ = pool
    shutil.copyfile(paths[0], tmp_path / "x.h5")
    shutil.copyfile(paths[1], tmp_path / "x.hdf5")
    out = tmp_path / "r.json"
    rc, _, err = _run(capsys, ["estimate", str(tmp_path), "--out", str(out), *FAST])
    assert rc == 1
    line = _error_line(err)
    assert "x.hdf5" in line and "id 'x'" in line
    doc = json.loads(out.read_text())
    assert list(doc["results"]) == ["x"] and list(doc["errors"]) == ["x.hdf5"]


# ----------------------------------------------------------------------------- resume
def _copy_done(pool, tmp_path):
    out = tmp_path / "r.json"
    shutil.copyfile(pool[2], out)
    return out


@pytest.mark.parametrize("flags, want", [
    (["--seed", "1"], "seed 0 -> 1"),
    (["--sigma-points", "16"], "sigma_points 8 -> 16"),
    (["--prior", "FIXED"], "prior.kind flat -> fixed"),
], ids=["seed", "sigma-points", "prior"])
def test_resume_with_changed_settings_is_refused(flags, want, pool, tmp_path, capsys):
    _, paths, _ = pool
    out = _copy_done(pool, tmp_path)
    before = out.read_text()
    fixed = tmp_path / "prior.json"
    fixed.write_text(json.dumps({"mass_mean": 0.4, "mass_std": 0.1}))
    flags = [str(fixed) if f == "FIXED" else f for f in flags]
    fast = [f for f in FAST if f not in ("--sigma-points", "8")] if "--sigma-points" in flags \
        else FAST
    rc, _, err = _run(capsys, ["estimate", *paths[:2], "--out", str(out), *fast, *flags])
    assert rc == 2
    line = _error_line(err)
    assert "--out" in line and want in line and "--force" in line, line
    assert out.read_text() == before  # nothing touched


def test_resume_with_inputs_outside_the_root_is_refused(pool, tmp_path, capsys):
    _, paths, _ = pool
    out = _copy_done(pool, tmp_path)
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copyfile(paths[0], other / "box-0.h5")
    rc, _, err = _run(capsys, ["estimate", str(other), "--out", str(out), *FAST])
    assert rc == 2 and "are not all under it" in _error_line(err)


def test_resume_same_settings_skips_and_force_recomputes(pool, tmp_path, capsys):
    _, paths, _ = pool
    out = _copy_done(pool, tmp_path)
    rc, stdout, _ = _run(capsys, ["estimate", *paths[:2], "--out", str(out), *FAST])
    assert rc == 0 and "2 interactions estimated, 0 failed" in stdout
    assert "(2 kept from the earlier run in it)" in stdout  # nothing recomputed, and it says so
    assert out.read_text() == pool[2].read_text()
    rc, stdout, err = _run(capsys, ["estimate", *paths[:2], "--out", str(out), *FAST, "--seed", "3",
                               "--force"])
    assert rc == 0, err
    doc = json.loads(out.read_text())
    assert doc["settings"]["seed"] == 3 and set(doc["results"]) == {"box-0", "box-1"}
    assert "kept" not in stdout
    old = json.loads(pool[2].read_text())["results"]["box-0"]["mass_trajectory"]
    assert doc["results"]["box-0"]["mass_trajectory"] != old  # other seed, other draws


# ----------------------------------------------------------------------------- arguments
def _write(path, text):
    path.write_text(text)
    return str(path)


SPEC_OK = {"name": "a", "shape": {"type": "box", "half_extents": [0.03, 0.03, 0.03]},
           "mass": 0.3}


def _spec(tmp_path, **change):
    o = json.loads(json.dumps(SPEC_OK))
    top = change.pop("_top", {})
    shape = change.pop("_shape", {})
    o.update(change)
    o["shape"].update(shape)
    return _write(tmp_path / "spec.json", json.dumps({"objects": [o], **top}))


def _with_spec(command, out, *flags):
    """argv builder: ``command`` on a one-object spec, ``--out`` tmp/``out``, then ``flags``."""
    return lambda t, p: [command, "--objects", _spec(t), "--out", str(t / out), *flags]


def _results_with(tmp_path, text):
    return _write(tmp_path / "old.json", text)


# (case, argv builder (tmp_path, pool) -> argv, exit code, text in the error line,
#  a path that must not exist afterwards or None)
ARG_CASES = [
    ("estimate-seed-negative", lambda t, p: ["estimate", p[1][0], "--seed", "-1",
                                             "--out", str(t / "r.json")], 2, "--seed", "r.json"),
    ("estimate-seed-float", lambda t, p: ["estimate", p[1][0], "--seed", "1.5"], 2,
     "--seed", None),
    ("estimate-seed-huge", lambda t, p: ["estimate", p[1][0], "--seed", str(2**40)], 2,
     "--seed", None),
    ("simulate-seed-negative", lambda t, p: ["simulate", "--objects", _spec(t), "--out",
                                             str(t / "sim"), "--seed", "-1"], 2, "--seed", "sim"),
    ("simulate-seed-text", lambda t, p: ["simulate", "--objects", _spec(t), "--out",
                                         str(t / "sim"), "--seed", "abc"], 2, "--seed", "sim"),
    ("demo-seed-negative", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                         str(t / "demo"), "--seed", "-1"], 2, "--seed", "demo"),
    ("demo-max-pushes-zero", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                           str(t / "demo"), "--max-pushes", "0"], 2,
     "--max-pushes", "demo"),
    ("demo-stop-std-above-one", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                              str(t / "demo"), "--stop-std", "1.5"], 2,
     "--stop-std", "demo"),
    ("demo-stop-std-nan", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                        str(t / "demo"), "--stop-std", "nan"], 2,
     "--stop-std", "demo"),
    ("demo-orders-with-sequences", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                                 str(t / "demo"), "--orders", "2",
                                                 "--max-pushes", "2"], 2, "--orders", "demo"),
    ("estimate-out-is-folder", lambda t, p: ["estimate", p[1][0], "--out", str(t)], 2,
     "is a folder", None),
    ("estimate-out-under-file", lambda t, p: ["estimate", p[1][0], "--out",
                                              _write(t / "f.txt", "x") + "/r.json"], 2,
     "not a folder", None),
    ("estimate-out-unwritable", lambda t, p: ["estimate", p[1][0], "--out",
                                              "/proc/vtcm-results.json"], 2, "cannot write",
     None),
    ("estimate-out-list", lambda t, p: ["estimate", p[1][0], "--out",
                                        _results_with(t, "[1, 2]")], 2, "not a results file",
     None),
    ("estimate-out-results-list", lambda t, p: ["estimate", p[1][0], "--out", _results_with(
        t, '{"results": [], "errors": {}}')], 2, "not a results file", None),
    ("estimate-out-not-json", lambda t, p: ["estimate", p[1][0], "--out",
                                            _results_with(t, "{oops")], 2,
     "not a JSON results file", None),
    ("estimate-out-other-json", lambda t, p: ["estimate", p[1][0], "--out", _results_with(
        t, '{"name": "my notes"}')], 2, "not a results file", None),
    ("estimate-out-no-settings", lambda t, p: ["estimate", p[1][0], "--out", _results_with(
        t, '{"results": {"box-0": {"mass_mean": 0.3}}, "errors": {}}')], 2,
     "without recorded settings", None),
    ("estimate-chunk-zero", lambda t, p: ["estimate", p[1][0], "--chunk", "0"], 2, "--chunk",
     None),
    ("estimate-missing-input", lambda t, p: ["estimate", str(t / "nope")], 2, "nope", None),
    ("estimate-prior-bad", lambda t, p: ["estimate", p[1][0], "--prior",
                                         _write(t / "pr.json", '{"X": [[1, 2]], "y": [1]}'),
                                         "--out", str(t / "r.json")], 2, "X [n, 5]", "r.json"),
    ("estimate-prior-bad-model", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"X": [[1, 1, 0.03, 0.03, 0.03]], '
                                               '"y": [0.3], "model": "linear"}'),
        "--out", str(t / "r.json")], 2,
     f"model must be one of {', '.join(cmgp.MODELS)}, got 'linear'", "r.json"),
    ("simulate-out-is-file", lambda t, p: ["simulate", "--objects", _spec(t), "--out",
                                           _write(t / "f.txt", "x")], 2, "not a folder", None),
    ("demo-out-under-file", lambda t, p: ["demo", "--objects", _spec(t), "--out",
                                          _write(t / "f.txt", "x") + "/d"], 2, "not a folder",
     None),
    ("simulate-unknown-key", lambda t, p: ["simulate", "--objects", _spec(t, fricton=0.3),
                                           "--out", str(t / "sim")], 2,
     "objects[0].fricton: unknown key; did you mean 'friction'", "sim"),
    ("simulate-unknown-shape-key", lambda t, p: [
        "simulate", "--objects", _spec(t, _shape={"half_extent": [0.03, 0.03, 0.03]}), "--out",
        str(t / "sim")], 2, "objects[0].shape.half_extent: unknown key", "sim"),
    ("simulate-unknown-top-key", lambda t, p: [
        "simulate", "--objects", _spec(t, _top={"objets": []}), "--out", str(t / "sim")], 2,
     "objets: unknown key", "sim"),
    ("demo-unknown-key", lambda t, p: ["demo", "--objects", _spec(t, colour="red"), "--out",
                                       str(t / "demo")], 2, "objects[0].colour: unknown key",
     "demo"),
    ("fit-shape-text-as-npy", lambda t, p: ["fit-shape", _write(t / "c.npy", "1 2 3\n")], 2,
     "not a NumPy .npy file", None),
    ("fit-shape-object-npy", lambda t, p: ["fit-shape", _object_npy(t)], 2,
     "holds Python objects", None),
    ("fit-shape-batch-all-bad", lambda t, p: ["fit-shape", "--batch", _bad_clouds(t)], 1,
     "c.npy", None),
    ("bench-unknown", lambda t, p: ["bench", "--only", "nosuch", "--out", str(t / "b")], 2,
     "unknown benchmark", "b"),
    ("fit-shape-outlier-ratio-one", lambda t, p: ["fit-shape", "x.npy", "--outlier-ratio", "1"],
     2, "--outlier-ratio: must be in (0, 1), got 1", None),
    ("bench-only-empty", lambda t, p: ["bench", "--only", "", "--out", str(t / "b")], 2,
     "--only: no benchmark named", "b"),
    # shorter than the 0.1 s control step (ray casting had no frame), or not a multiple of it
    ("simulate-duration-below-step", lambda t, p: ["simulate", "--objects", _spec(t), "--out",
                                                   str(t / "sim"), "--duration", "0.05"], 2,
     "--duration: must be a multiple of the 0.1 s control step", "sim"),
    ("simulate-duration-off-step", lambda t, p: ["simulate", "--objects", _spec(t), "--out",
                                                 str(t / "sim"), "--duration", "0.15"], 2,
     "--duration", "sim"),
    ("simulate-spec-utf16", lambda t, p: ["simulate", "--objects", _write_bytes(
        t / "s.json", '{"objects": []}'.encode("utf-16")), "--out", str(t / "sim")], 2,
     "is not UTF-8 text", "sim"),
    ("estimate-prior-negative-mass", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"X": [[1, 1, 0.03, 0.03, 0.03]], '
                                               '"y": [-0.3]}'), "--out", str(t / "r.json")], 2,
     "y (masses, kg) must be > 0, got -0.3", "r.json"),
    ("estimate-prior-millimetres", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"X": [[1, 1, 30, 30, 30]], '
                                               '"y": [0.3]}'), "--out", str(t / "r.json")], 2,
     "is the dataset in millimetres?", "r.json"),
    # implausible values: refused before any work, one line each, never a traceback
    ("estimate-prior-huge", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"mass_mean": 1e308, '
                                               '"mass_std": 1e308}'), "--out", str(t / "r.json")],
     2, "mass_mean = 1e+308 kg is outside [0.001, 100] kg", "r.json"),
    ("estimate-prior-nanograms", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"mass_mean": 1e-12, '
                                               '"mass_std": 1e-13}'), "--out", str(t / "r.json")],
     2, "mass_mean = 1e-12 kg is outside", "r.json"),
    ("estimate-prior-gp-eps", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"X": [[-5, 1e9, 0.03, 0.03, '
                                               '0.03]], "y": [0.3]}'), "--out", str(t / "r.json")],
     2, "X's exponents (columns 1-2) must be in [0.1, 2], got -5", "r.json"),
    ("estimate-sigma-points-huge", lambda t, p: ["estimate", p[1][0], "--sigma-points",
                                                 "100000000", "--out", str(t / "r.json")], 2,
     "--sigma-points: must be in [8, 10000]", "r.json"),
    ("demo-sigma-points-huge", _with_spec("demo", "demo", "--sigma-points", "100000000"), 2,
     "--sigma-points: must be in [8, 10000]", "demo"),
    ("demo-force-noise-inf", _with_spec("demo", "demo", "--force-noise", "inf"), 2,
     "--force-noise: must be in [0, 30] N, got inf", "demo"),
    ("demo-orders-huge", _with_spec("demo", "demo", "--orders", "1000000000"), 2,
     "--orders: must be in [0, 1000]", "demo"),
    ("demo-max-pushes-huge", _with_spec("demo", "demo", "--max-pushes", "1000000"), 2,
     "--max-pushes: must be in [1, 100]", "demo"),
    ("demo-alpha-negative", _with_spec("demo", "demo", "--alpha", "-1"), 2,
     "--alpha: must be a finite number >= 0 for the mahalanobis surprise", "demo"),
    ("simulate-force-noise-inf", _with_spec("simulate", "sim", "--force-noise", "inf"), 2,
     "--force-noise: must be in [0, 30] N, got inf", "sim"),
    ("simulate-depth-noise-inf", _with_spec("simulate", "sim", "--depth-noise", "inf"), 2,
     "--depth-noise: must be in [0, 0.1] m, got inf", "sim"),
    ("simulate-hidden-name", lambda t, p: ["simulate", "--objects", _spec(t, name=".b"), "--out",
                                           str(t / "sim")], 2,
     "objects[0].name: missing or not a simple name", "sim"),
    ("estimate-prior-string-mean", lambda t, p: [
        "estimate", p[1][0], "--prior", _write(t / "pr.json", '{"mass_mean": "0.5", '
                                               '"mass_std": 0.1}'), "--out", str(t / "r.json")],
     2, "needs numeric mass_mean and mass_std", "r.json"),
    # output paths that cannot name a file: refused before any work
    ("estimate-out-empty", lambda t, p: ["estimate", p[1][0], "--out", ""], 2,
     "--out: empty path", None),
    ("simulate-out-empty", lambda t, p: ["simulate", "--objects", _spec(t), "--out", ""], 2,
     "--out: empty path", None),
    ("demo-out-empty", lambda t, p: ["demo", "--objects", _spec(t), "--out", " "], 2,
     "--out: empty path", None),
    ("study-out-empty", lambda t, p: ["study", "--out", ""], 2, "--out: empty path", None),
    ("estimate-out-name-too-long", lambda t, p: ["estimate", p[1][0], "--out",
                                                 str(t / ("r" * 300 + ".json"))], 2,
     "a path component of 305 bytes", None),
    ("simulate-name-too-long", lambda t, p: ["simulate", "--objects", _spec(t, name="a" * 300),
                                             "--out", str(t / "sim")], 2,
     "objects[0].name: 300 characters, at most 200", "sim"),
    # sizes beyond what one program holds (int32 indices): one line, not an OverflowError
    ("study-steps-huge", lambda t, p: ["study", "--out", str(t / "st"), "--steps", "100000000"],
     2, "--steps: must be in [2, 600]", "st"),
    ("study-seeds-huge", lambda t, p: ["study", "--out", str(t / "st"), "--seeds", "100000000"],
     2, "--seeds: must be in [2, 1000]", "st"),
    ("study-predictability-empty-item", lambda t, p: ["study", "--out", str(t / "st"),
                                                      "--predictability", "0,,1"], 2,
     "--predictability: expected comma-separated numbers", "st"),
    ("simulate-pushes-huge", _with_spec("simulate", "sim", "--pushes", "100000000"), 2,
     "--pushes: must be in [1, 1000]", "sim"),
    ("simulate-batch-huge", _with_spec("simulate", "sim", "--batch", "100000000"), 2,
     "--batch: must be in [1, 4096]", "sim"),
    # inputs that exist but are not files: named as what they are, not "no such file"
    ("estimate-prior-folder", lambda t, p: ["estimate", p[1][0], "--prior", str(t), "--out",
                                            str(t / "r.json")], 2, "is a folder", "r.json"),
    ("simulate-objects-fifo", lambda t, p: ["simulate", "--objects", _fifo(t / "s.json"),
                                            "--out", str(t / "sim")], 2,
     "s.json: not a regular file", "sim"),
    ("fit-shape-symlink-loop", lambda t, p: ["fit-shape", _link_loop(t / "loop.npy")], 2,
     "loop.npy: a symbolic link that loops", None),
    ("fit-shape-truncated-npy", lambda t, p: ["fit-shape", _truncated_npy(t)], 2,
     "truncated or corrupt .npy file", None),
    ("fit-shape-beyond-any-scene", lambda t, p: ["fit-shape", _far_cloud(t)], 2,
     "e+37 m, beyond the 1e+09 m of any scene", None),
]


def _fifo(path):
    os.mkfifo(path)
    return str(path)


def _link_loop(path):
    os.symlink(path.name, path)  # points at itself
    return str(path)


def _truncated_npy(t):
    np.save(t / "tr.npy", logfactory.box_cloud(np.random.default_rng(0)).astype(np.float64))
    data = (t / "tr.npy").read_bytes()
    (t / "tr.npy").write_bytes(data[:-50])
    return str(t / "tr.npy")


def _far_cloud(t):
    np.save(t / "far.npy", logfactory.box_cloud(np.random.default_rng(0)) * 1e37 / 0.03)
    return str(t / "far.npy")


def _write_bytes(path, data: bytes):
    path.write_bytes(data)
    return str(path)


def _object_npy(t):
    np.save(t / "o.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return str(t / "o.npy")


def _bad_clouds(t):
    d = t / "clouds"
    d.mkdir()
    _write(d / "c.npy", "not numpy")
    return str(d)


@pytest.mark.parametrize("case, argv, rc, want, absent", ARG_CASES,
                         ids=[c[0] for c in ARG_CASES])
def test_bad_arguments(case, argv, rc, want, absent, pool, tmp_path, capsys):
    got, stdout, err = _run(capsys, argv(tmp_path, pool))
    assert got == rc, err
    line = _error_line(err)
    assert want in line, line
    assert "allow_pickle" not in err + stdout
    if absent:
        assert not (tmp_path / absent).exists()  # nothing created before the check


def test_argument_cases_cover_the_faults():
    assert len(LOG_CASES) + len(ARG_CASES) + 3 >= 40


def test_main_argv_leaves_the_jax_config_alone(tmp_path, monkeypatch, capsys):
    """Only the console script turns the persistent cache on, never main(argv) in a program."""
    monkeypatch.setenv("VTCM_CACHE_DIR", str(tmp_path / "cache"))
    assert main(["fit-shape", str(tmp_path / "missing.ply")]) == 2
    assert "missing.ply" in capsys.readouterr().err
    assert jax.config.jax_compilation_cache_dir == CACHE_AT_IMPORT  # conftest's, via the env
    assert not (tmp_path / "cache").exists()


# ----------------------------------------------------------------------------- small pieces
def test_cloud_unit_warning_names_the_unit(tmp_path, capsys):
    from vtcm_jax.io.clouds import load_cloud

    pts = logfactory.box_cloud(np.random.default_rng(0)) * 1000.0  # a box in mm
    np.save(tmp_path / "mm.npy", pts)
    with pytest.warns(UserWarning, match="look like mm"):
        load_cloud(str(tmp_path / "mm.npy"))
    np.save(tmp_path / "m.npy", pts / 1000.0)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_cloud(str(tmp_path / "m.npy"))


def test_atomic_writes_honour_the_umask(tmp_path):
    old = os.umask(0o002)
    try:
        write_json_atomic(str(tmp_path / "a.json"), {"x": 1})
        L.write_interaction(str(tmp_path / "a.h5"), logfactory.make_log())
    finally:
        os.umask(old)
    for n in ("a.json", "a.h5"):
        assert stat.S_IMODE(os.stat(tmp_path / n).st_mode) == 0o664
    assert sorted(os.listdir(tmp_path)) == ["a.h5", "a.json"]


def test_compile_cache_folder_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("VTCM_NO_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("VTCM_CACHE_DIR", raising=False)
    assert compile_cache.cache_dir() == str(tmp_path / "vtcm_jax" / "jax")
    monkeypatch.setenv("VTCM_CACHE_DIR", str(tmp_path / "c"))
    assert compile_cache.cache_dir() == str(tmp_path / "c")
    monkeypatch.setenv("VTCM_NO_CACHE", "1")
    assert compile_cache.cache_dir() is None and compile_cache.enable() is None


def test_bench_writes_outside_the_tree_unless_update_tables(monkeypatch, tmp_path, capsys):
    from vtcm_jax.cli import bench

    seen = []
    monkeypatch.setattr(bench.subprocess, "call",
                        lambda cmd, cwd, env: seen.append((cmd, env["BENCH_RESULTS"])) or 0)
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert main(["bench", "--quick", "--only", "push"]) == 0
    assert seen[-1][1].startswith(str(tmp_path / "vtcm_jax" / "bench"))
    assert main(["bench", "--quick", "--only", "push", "--out", str(tmp_path / "b")]) == 0
    assert seen[-1][1] == str(tmp_path / "b")
    assert main(["bench", "--quick", "--only", "push", "--update-tables"]) == 0
    assert seen[-1][1].endswith(os.path.join("benchmarks", "results"))
    assert str(tmp_path) in capsys.readouterr().out  # the folder is printed


def test_avoid_cpu_wedge_keeps_the_users_flag(monkeypatch):
    from vtcm_jax.cli import avoid_cpu_wedge
    from vtcm_jax.util.cpu_flags import NO_WEDGE_FLAG

    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    avoid_cpu_wedge()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2",
                                               NO_WEDGE_FLAG]
    mine = "--xla_cpu_enable_concurrency_optimized_scheduler=true"
    monkeypatch.setenv("XLA_FLAGS", mine)
    avoid_cpu_wedge()
    assert os.environ["XLA_FLAGS"] == mine
    monkeypatch.delenv("XLA_FLAGS")
    avoid_cpu_wedge()
    assert os.environ["XLA_FLAGS"] == NO_WEDGE_FLAG


def test_device_out_of_memory_is_one_line_and_other_runtime_errors_propagate(pool, capsys,
                                                                             monkeypatch):
    """XLA's RESOURCE_EXHAUSTED (e.g. another process holds the GPU) ends ``vtcm estimate``
    with one error line and exit code 1; any other RuntimeError is a bug and propagates."""
    from vtcm_jax.cli import estimate as est_cli

    _, paths, _ = pool

    def oom(*a, **k):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: : CUDA_ERROR_OUT_OF_MEMORY")

    monkeypatch.setattr(est_cli, "reestimate", oom)
    rc, _, err = _run(capsys, ["estimate", paths[0], *FAST])
    assert rc == 1 and "out of device memory" in _error_line(err)

    def other(*a, **k):
        raise RuntimeError("not a memory error")

    monkeypatch.setattr(est_cli, "reestimate", other)
    with pytest.raises(RuntimeError, match="not a memory error"):
        main(["estimate", paths[0], *FAST])


def test_sigterm_ends_the_console_script_as_an_interrupt(monkeypatch, capsys):
    """SIGTERM unwinds like Ctrl-C (clean-ups run), one line and exit code 143."""
    import importlib
    import signal
    import sys
    import time

    from vtcm_jax.cli import fit_shape

    cli_main = importlib.import_module("vtcm_jax.cli.main")

    cleaned = []

    def run(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises inside this sleep
        finally:
            cleaned.append(True)
        return 0

    old = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(fit_shape, "run", run)
    monkeypatch.setattr(sys, "argv", ["vtcm", "fit-shape", "x.npy"])
    try:
        rc = cli_main.main(None, compile_cache=False)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert rc == 143 and cleaned == [True]
    assert capsys.readouterr().err == "vtcm: terminated\n"
