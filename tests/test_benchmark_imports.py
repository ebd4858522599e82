"""Every benchmark script imports: a renamed or moved library name breaks a benchmark at once, not
on the GPU machine (the scripts run outside CI)."""

import importlib.util
import os
import sys

import pytest

BENCH = os.path.join(os.path.dirname(__file__), "..", "benchmarks")
SCRIPTS = sorted(f for f in os.listdir(BENCH) if f.endswith(".py"))


@pytest.mark.parametrize("name", SCRIPTS)
def test_benchmark_script_imports(name, monkeypatch):
    monkeypatch.syspath_prepend(BENCH)
    spec = importlib.util.spec_from_file_location(f"_bench_{name[:-3]}", os.path.join(BENCH, name))
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)
    spec.loader.exec_module(mod)  # top-level imports only: each script's work is under __main__
    with open(os.path.join(BENCH, name)) as f:
        src = f.read()
    if 'if __name__ == "__main__"' in src:
        assert callable(getattr(mod, "main", None)), f"{name} has no main()"
