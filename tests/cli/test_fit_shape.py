"""``vtcm fit-shape``: single file, --batch with a bad file inside, and bad inputs (exit 2, one
stderr line)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import shapegen

from vtcm_jax.cli import main

FIELDS = {"eps1", "eps2", "scale", "rotation", "translation", "sigma2", "inlier_fraction",
          "iterations", "switches"}


@pytest.fixture(scope="module")
def clouds(tmp_path_factory):
    d = tmp_path_factory.mktemp("clouds")
    shapes, pts = shapegen.make_dataset(2, seed=7, n_points=1000)
    np.save(d / "a.npy", pts[0])
    np.savetxt(d / "b.xyz", pts[1])
    return d, shapes, pts


def _check_fit(entry, s):
    assert FIELDS <= set(entry)
    R, t, a = np.array(entry["rotation"]), np.array(entry["translation"]), np.array(entry["scale"])
    assert R.shape == (3, 3) and a[0] >= a[1]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(t, s["translation"], atol=3e-3)
    np.testing.assert_allclose(a[2], s["beta"][4], rtol=0.05)
    np.testing.assert_allclose(np.sort(a[:2]), np.sort(s["beta"][2:4]), rtol=0.05)


def test_single_file_json_and_summary(clouds, capsys):
    d, shapes, _ = clouds
    assert main(["fit-shape", str(d / "a.npy"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["file"] == str(d / "a.npy")
    _check_fit(out, shapes[0])
    assert main(["fit-shape", str(d / "a.npy")]) == 0
    text = capsys.readouterr().out
    assert "eps1=" in text and "scale=" in text and " m " in text


def test_batch_survives_a_bad_file(clouds, tmp_path, capsys):
    d, shapes, pts = clouds
    for name in ("a.npy", "b.xyz"):
        (tmp_path / name).write_bytes((d / name).read_bytes())
    (tmp_path / "c_bad.txt").write_text("not a cloud\n")
    (tmp_path / "notes.md").write_text("ignored: not a cloud suffix\n")
    os.mkfifo(tmp_path / "d_pipe.npy")  # named like a cloud: reported, neither opened nor skipped
    assert main(["fit-shape", "--batch", str(tmp_path), "--json"]) == 1  # some files failed
    cap = capsys.readouterr()
    entries = json.loads(cap.out)
    assert [e["file"].split("/")[-1] for e in entries] == ["a.npy", "b.xyz", "c_bad.txt",
                                                           "d_pipe.npy"]
    _check_fit(entries[0], shapes[0])
    _check_fit(entries[1], shapes[1])
    assert "c_bad.txt" in entries[2]["error"] and "eps1" not in entries[2]
    assert "d_pipe.npy: not a regular file" in entries[3]["error"]
    assert cap.err.count("vtcm: error:") == 2 and cap.err.count("c_bad.txt") == 1, cap.err
    # stderr is not a terminal here (a log file): whole lines, the error on one of its own
    lines = cap.err.splitlines()
    assert "\r" not in cap.err and any(ln.startswith("vtcm: error:") for ln in lines), cap.err
    assert any(ln.startswith("fit") and "100%" in ln for ln in lines), cap.err
    # the text summary names each failure once (on stderr), the fits on stdout
    assert main(["fit-shape", "--batch", str(tmp_path)]) == 1
    cap = capsys.readouterr()
    assert cap.out.count("eps1=") == 2 and "c_bad" not in cap.out
    assert cap.err.count("c_bad.txt") == 1 and "2 of 4 files failed" in cap.err


def test_a_non_finite_fit_is_an_error_not_a_result(clouds, tmp_path, capsys, monkeypatch):
    """A fit with a NaN parameter (the guard behind the input checks) is reported, alone and
    as one file of a batch whose other fit stands, and never printed as a result."""
    from vtcm_jax import shape

    d, shapes, _ = clouds
    real = shape.fit_to_dict
    monkeypatch.setattr(shape, "fit_to_dict", lambda f: {**real(f), "sigma2": float("nan")})
    assert main(["fit-shape", str(d / "a.npy"), "--json"]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "a.npy: the fit did not converge (non-finite sigma2)" in cap.err
    for name in ("a.npy", "b.xyz"):
        (tmp_path / name).write_bytes((d / name).read_bytes())
    calls = iter(range(2))
    monkeypatch.setattr(shape, "fit_to_dict", lambda f: {**real(f), **(
        {"scale": [float("nan")] * 3} if next(calls) == 1 else {})})
    assert main(["fit-shape", "--batch", str(tmp_path), "--json"]) == 1
    cap = capsys.readouterr()
    entries = json.loads(cap.out)
    _check_fit(entries[0], shapes[0])
    assert entries[1] == {"file": str(tmp_path / "b.xyz"), "error": str(tmp_path / "b.xyz")
                          + ": the fit did not converge (non-finite scale)"}
    assert "1 of 2 files failed" in cap.err and "NaN" not in cap.out


def test_far_from_the_origin_fits_as_near_it(clouds, tmp_path, capsys):
    """A cloud 1e5 m off in x and y fits as it does at the origin, alone and in a batch (float32
    lost its shape: ax 0.0244 for 0.030 m, at 1e6 m "all points lie on a line"); one 1e6 m
    above the table fits as the original does without the table prior (auto finds it off)."""
    _, _, pts = clouds
    p, off = pts[0].astype(np.float64), np.array([1e5, -1e5, 0.0])
    # the batch has the shapes of test_batch_survives_a_bad_file's (its program is reused)
    (tmp_path / "batch").mkdir()
    np.save(tmp_path / "batch" / "a_near.npy", p)
    np.save(tmp_path / "batch" / "b_far.npy", p + off)
    np.save(tmp_path / "a_near.npy", p)
    np.save(tmp_path / "lifted.npy", p + [0.0, 0.0, 1e6])

    def fit(*args):
        assert main(["fit-shape", *args, "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    def same(far, near, shift):
        np.testing.assert_allclose(far["scale"], near["scale"], rtol=1e-3)
        np.testing.assert_allclose(far["translation"], np.add(near["translation"], shift),
                                   rtol=1e-6)
        np.testing.assert_allclose(np.subtract(far["translation"], shift), near["translation"],
                                   atol=1e-5)  # m: what rtol=1e-6 of 1e5 m cannot see
        np.testing.assert_allclose([far["eps1"], far["eps2"]], [near["eps1"], near["eps2"]],
                                   atol=1e-3)

    batch = fit("--batch", str(tmp_path / "batch"))
    same(batch[1], batch[0], off)
    same(fit(str(tmp_path / "lifted.npy")), fit(str(tmp_path / "a_near.npy"), "--table", "off"),
         [0.0, 0.0, 1e6])


def _write(path, arr):
    if isinstance(arr, str):
        path.write_text(arr)
    else:
        np.savetxt(path, arr)
    return str(path)


@pytest.mark.parametrize("case", ["missing", "empty", "few", "nan", "plane", "line", "text",
                                  "ratio", "both", "neither", "nodir", "folder", "fifo"])
def test_bad_inputs_exit_2_with_one_line(case, tmp_path, capsys, clouds):
    d, _, _ = clouds
    rng = np.random.default_rng(0)
    z50 = np.zeros(50)
    args = {
        "missing": lambda: [str(tmp_path / "nope.npy")],
        "empty": lambda: [_write(tmp_path / "e.xyz", "")],
        "few": lambda: [_write(tmp_path / "f.xyz", rng.normal(size=(5, 3)))],
        "nan": lambda: [_write(tmp_path / "n.xyz", np.full((20, 3), np.nan))],
        "plane": lambda: [_write(tmp_path / "p.xyz", np.c_[rng.normal(size=(50, 2)), z50])],
        "line": lambda: [_write(tmp_path / "l.xyz", np.linspace(0, 1, 50)[:, None] * [1, 2, 3])],
        "text": lambda: [_write(tmp_path / "t.ply", "hello")],
        "ratio": lambda: [str(d / "a.npy"), "--outlier-ratio", "1.2"],
        "both": lambda: [str(d / "a.npy"), "--batch", str(d)],
        "neither": lambda: [],
        "nodir": lambda: ["--batch", str(tmp_path / "nodir")],
        "folder": lambda: [str(d)],
        "fifo": lambda: [os.mkfifo(tmp_path / "pipe.npy") or str(tmp_path / "pipe.npy")],
    }[case]()
    capsys.readouterr()
    assert main(["fit-shape", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vtcm: error:"), err
    want = {"missing": "no such file", "empty": "empty", "few": "need at least 10",
            "nan": "finite", "plane": "plane", "line": "line", "text": "t.ply",
            "ratio": "--outlier-ratio: must be in (0, 1)", "both": "exactly one",
            "neither": "exactly one",
            "nodir": "not a directory", "folder": f"is a folder, not a cloud file; fit every "
            f"cloud in it with --batch {d}", "fifo": "pipe.npy: not a regular file"}[case]
    assert want in err, err
