"""util.ahead: programs compiled ahead of need in background threads change no result, run each
placeholder once per process, and are off below MIN_CPUS unless asked for."""

from __future__ import annotations

import numpy as np
import pytest
from logfactory import write_logs

from vtcm_jax.filter import estimator
from vtcm_jax.io.priors import Prior
from vtcm_jax.pipelines import reestimate
from vtcm_jax.util import ahead


@pytest.fixture
def fresh(monkeypatch):
    """Compiling ahead on, with this process's record of placeholder runs emptied."""
    monkeypatch.setenv(ahead.ENV_AHEAD, "1")
    monkeypatch.setattr(ahead, "_DONE", {})
    monkeypatch.setattr(reestimate, "_EARLY", set())
    return ahead._DONE


def test_switch(monkeypatch):
    monkeypatch.setenv(ahead.ENV_AHEAD, "0")
    assert not ahead.ahead_enabled() and ahead.compile_ahead("k", lambda: 1) is None
    monkeypatch.setenv(ahead.ENV_AHEAD, "1")
    assert ahead.ahead_enabled()
    monkeypatch.delenv(ahead.ENV_AHEAD)
    monkeypatch.setattr(ahead, "_cpus", lambda: ahead.MIN_CPUS_AHEAD - 1)
    assert not ahead.ahead_enabled()
    monkeypatch.setattr(ahead, "_cpus", lambda: ahead.MIN_CPUS_AHEAD)
    assert ahead.ahead_enabled()


def test_once_per_key_and_failures_ignored(fresh):
    import jax.numpy as jnp

    calls = []
    f = ahead.compile_ahead("a", lambda: calls.append(1) or jnp.zeros(3))
    assert ahead.compile_ahead("a", lambda: calls.append(2)) is f  # queued: the same run
    ahead.wait_ahead(f)
    assert calls == [1] and not ahead.ahead_wanted("a") and ahead.ahead_wanted("b")
    assert f.result() is None  # the placeholder's outputs are not kept
    bad = ahead.compile_ahead("b", lambda: 1 / 0)
    ahead.wait_ahead(bad)  # a failed placeholder run is the real call's business, not an error here
    ahead.wait_ahead(None)


def test_reestimation_is_unchanged_by_compiling_ahead(tmp_path, monkeypatch, fresh):
    before = estimator.estimate_batch._cache_size()
    paths = write_logs(tmp_path, 6)
    run = lambda: reestimate.reestimate(paths, prior=Prior("flat"), chunk=4, seed=3,
                                        read_workers=0)
    queued = []  # what was queued when the first chunk's group started
    group = reestimate._run_group
    monkeypatch.setattr(reestimate, "_run_group",
                        lambda *a, **k: queued.append(set(fresh)) or group(*a, **k))
    with_ahead = run()
    # the EMS rounds below the batch bucket, the finish, the filter and the packing were
    # warmed once each, the filter and the packing from the first log before the first chunk
    # was read
    kinds = sorted(k[0] for k in fresh)
    assert kinds[-3:] == ["estimate_batch", "observations", "polish_finish"], fresh
    assert set(kinds) == {"em_round", "estimate_batch", "observations", "polish_finish"}, fresh
    assert sorted(k[0] for k in queued[0]) == ["estimate_batch", "observations"]
    # the placeholder's filter served both chunks (none here before, unless another test's)
    assert estimator.estimate_batch._cache_size() <= before + 1
    key = next(iter(fresh))
    assert ahead.compile_ahead(key, lambda: 1) is fresh[key]
    monkeypatch.setenv(ahead.ENV_AHEAD, "0")
    without = run()
    for rid, rec in without["results"].items():
        got = with_ahead["results"][rid]
        np.testing.assert_array_equal(got["mass_trajectory"], rec["mass_trajectory"])
        np.testing.assert_array_equal(got["shape"], rec["shape"])
