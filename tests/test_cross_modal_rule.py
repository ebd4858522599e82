"""benchmarks/cross_modal.py's choice rule on hand-made sweep rows: the data bound applies to the
bounded set only, and the ratio is ranked over all runs."""

import importlib.util
import os

BENCH = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "cross_modal.py")


def _module():
    spec = importlib.util.spec_from_file_location("_bench_cross_modal_rule", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(set_name, used, ratio):
    return dict(set=set_name, data_used_final=used, gp_mse_surprise=ratio, gp_mse_all=1.0)


def test_household_bound_only():
    cm = _module()
    rows = {  # (form, alpha): runs on household and printed15
        ("mahalanobis", 0.25): [_run("household", 0.58, 1.2), _run("printed15", 0.9, 3.0)],
        ("mahalanobis", 0.125): [_run("household", 0.7, 1.0), _run("printed15", 0.95, 1.0)],
        ("mahalanobis", 0.5): [_run("household", 0.5, 1.3), _run("printed15", 0.3, 40.0)],
    }
    # 0.125 breaks household's 60 %; 0.25 (mean ratio 2.1) beats 0.5 (20.65) though printed15
    # uses 90 %, because printed15 is not bounded
    assert cm.choose(rows) == ("mahalanobis", 0.25)


def test_unbounded_sets_use_the_default_bound():
    cm = _module()
    rows = {("mahalanobis", 0.25): [_run("paper30", 0.65, 1.0)],
            ("bayesian", 2.0): [_run("paper30", 0.55, 1.4)]}
    assert cm.choose(rows) == ("bayesian", 2.0)
    # nothing within the bound: the library's default
    rows = {("mahalanobis", 0.25): [_run("paper30", 0.65, 1.0)]}
    assert cm.choose(rows) == (cm.S.FORM, cm.S.ALPHA)
