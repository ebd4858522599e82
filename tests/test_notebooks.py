"""Execute the notebooks in notebooks/ at tiny sizes (VTCM_NB_SMALL=1) with nbclient.

Each notebook asserts its own figures of merit (fitted exponents near the truth, the filter's
mass error, the CM-GP beating the flat prior, learning beating a mis-tuned start) and prints them
as ``FIGURE OF MERIT: <name> = <value>`` lines; this test checks that every cell ran without
error, that the notebook drew figures, and re-checks the printed figures against the same bounds.
The kernel is the ``python3`` kernel of the interpreter running the test (jupyter_client starts a
``python`` kernel spec with ``sys.executable``), so ``pip install -e '.[dev]'`` is all it needs.
"""

from __future__ import annotations

import pathlib
import re
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NB_DIR = pathlib.Path(__file__).resolve().parents[1] / "notebooks"
CELL_TIMEOUT = 300  # s per cell (small mode runs in well under a minute per notebook)

FIGURES = {"01_fit_superquadric.ipynb": 2, "02_filter_one_interaction.ipynb": 2,
           "03_lifelong_loop.ipynb": 4, "04_learn_noise.ipynb": 2}  # inline PNG outputs
# notebook -> {figure-of-merit name: (low, high)} (the bounds the notebook itself asserts)
EXPECTED = {
    "01_fit_superquadric.ipynb": {
        "max eps error": (0.0, 0.2),
        "max relative semi-axis error": (0.0, 0.1),
        "median volume error (batched)": (0.0, 0.15),
    },
    "02_filter_one_interaction.ipynb": {
        "final relative mass error": (0.0, 0.3),
        "max position error": (0.0, 5.0),  # mm
    },
    "03_lifelong_loop.ipynb": {
        "surprise CM-GP MSE / flat-prior MSE": (0.0, 0.5),
        "data used": (1e-9, 1.0),
    },
    "04_learn_noise.ipynb": {
        "held-out loss learned / mis-tuned start": (0.0, 0.8),
        "held-out loss learned / hand-tuned": (0.0, float("inf")),
    },
}
MERIT = re.compile(r"FIGURE OF MERIT: (.+?) = ([-+0-9.eE]+|nan|inf)")


def test_every_notebook_is_covered():
    assert sorted(p.name for p in NB_DIR.glob("*.ipynb")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_notebook_runs(name, tmp_path, monkeypatch):
    path = NB_DIR / name
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(not c.get("outputs") and c.get("execution_count") is None for c in code), \
        f"{name} is committed with outputs; clear them"
    monkeypatch.setenv("VTCM_NB_SMALL", "1")  # the kernel inherits this process's environment
    monkeypatch.setenv("MPLBACKEND", "Agg")
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT,
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError (with the traceback) if any cell fails
    print(f"{name}: {time.perf_counter() - t0:.1f} s")

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if o.output_type in ("display_data", "execute_result")
              and "image/png" in o.get("data", {})]
    assert len(images) == FIGURES[name], f"{name} drew {len(images)} figures, not {FIGURES[name]}"
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "small mode" in text
    found = {k: float(v) for k, v in MERIT.findall(text)}
    for key, (lo, hi) in EXPECTED[name].items():
        assert key in found, f"{name} printed no figure of merit {key!r}: {sorted(found)}"
        assert lo <= found[key] <= hi, f"{name}: {key} = {found[key]} not in [{lo}, {hi}]"
