"""vtcm_jax.io.files: the results JSON layout."""

import json

import numpy as np

from vtcm_jax.io.files import json_lines, write_json_atomic


def test_json_lines_reads_back_as_json_dumps_and_puts_one_record_per_line(tmp_path):
    rng = np.random.default_rng(0)
    rec = lambda i: {"mass_mean": float(rng.random()), "traj": rng.random(5).tolist(),
                     "health": {"min_ess": 3.0, "n": i}, "tags": [], "none": None}
    doc = {"settings": {"seed": 1, "noise": {"a": [1.5, 2]}}, "root": None,
           "results": {f"r{i}": rec(i) for i in range(4)}, "errors": {}, 7: "seven"}
    path = str(tmp_path / "out.json")
    write_json_atomic(path, doc)
    with open(path) as f:
        text = f.read()
    assert json.loads(text) == json.loads(json.dumps(doc))  # int keys become strings in both
    lines = text.splitlines()
    for i in range(4):  # each record on a line of its own, whole
        line = next(ln for ln in lines if ln.lstrip().startswith(f'"r{i}"'))
        assert json.loads("{" + line.strip().rstrip(",") + "}")[f"r{i}"] == doc["results"][f"r{i}"]
    assert json_lines([1, {"a": 2}]) == json.dumps([1, {"a": 2}])
    assert json_lines({}) == "{}"


def test_json_lines_memo_gives_the_same_text_and_encodes_each_record_once(monkeypatch):
    import vtcm_jax.io.files as files

    doc = {"settings": {"seed": 1}, "results": {f"r{i}": {"m": i / 3, "t": [i, 2.5]}
                                                for i in range(3)}, "errors": {"x": "bad"}}
    memo: dict = {}
    first = json_lines(doc, memo=memo)
    assert first == json_lines(doc)
    calls = []
    real = json.dumps
    monkeypatch.setattr(files.json, "dumps", lambda v, *a, **k: calls.append(v) or real(v))
    doc["results"]["r3"] = {"m": 9.0, "t": []}  # a new record: the only one encoded again
    again = json_lines({**doc, "results": dict(doc["results"])}, memo=memo)
    monkeypatch.undo()
    assert again == json_lines(doc)
    assert {"m": 9.0, "t": []} in calls
    assert not any(isinstance(c, dict) and c.get("m") in (0.0, 1 / 3, 2 / 3) for c in calls)
