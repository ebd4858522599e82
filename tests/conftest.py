"""Shared test settings and helpers.

JAX compile time dominates the suite, so tests use small sizes and share compiled functions via
module-level jitted callables and session-scoped fixtures.
"""

from __future__ import annotations

import os
import shutil
import tempfile

# Most of the suite's programs are tiny and compile-bound: LLVM's optimisation of the CPU code is
# turned off, which changes no IEEE semantics (XLA's own passes still run). On the 2-core CPU
# (2026-12-21, each run pinned to one core beside the other) the small study cell went from 171
# to 104 s and the e2e demo fixture from 234 to 196 s; the whole suite from 1,800 to 1,565 s.
# Users and benchmarks keep XLA's defaults. The CLI subprocesses of the tests inherit them.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true "
                                   "--xla_backend_optimization_level=0 "
                                   "--xla_llvm_disable_expensive_passes=true")
os.environ.setdefault("MUJOCO_GL", "disable")
# One compilation cache for the whole session, never the user's (~/.cache/vtcm_jax): made by the
# first process (pytest itself), inherited by the xdist workers and the CLI subprocesses, so a
# program that several of them compile is compiled once; removed at the end (a cold cache each
# run, as on a fresh machine).
if "_VTCM_TEST_CACHE" not in os.environ:
    os.environ["_VTCM_TEST_CACHE"] = tempfile.mkdtemp(prefix="vtcm-test-cache-")
    _OWN_CACHE = os.environ["_VTCM_TEST_CACHE"]
else:
    _OWN_CACHE = None
os.environ["VTCM_CACHE_DIR"] = os.environ["_VTCM_TEST_CACHE"]
# JAX's own settings for that cache, so that every process uses it from its first compile (the
# workers and the notebook kernels too, where main(argv) never turns it on): e.g. notebook 04
# runs the programs of tests/filter/test_learn.py, at the same sizes.
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["_VTCM_TEST_CACHE"]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"

from vtcm_jax.util.cpu_flags import avoid_cpu_wedge  # noqa: E402

avoid_cpu_wedge()  # before any test computes (import vtcm_jax does the same)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# The slowest files first (seconds on the 2-core CPU, `pytest --durations`, 2026-12-24: e2e 344,
# EMS 208, notebooks 177, robot MJX 174, CM-GP 117, sim 89, ...), with `--no-loadscope-reorder`
# (pyproject), so xdist hands them out first and the two workers end together; the rest keep
# their order.
SLOW_FILES = ("pipelines/test_e2e.py", "shape/test_ems.py", "test_notebooks.py",
              "sim/test_robot_mjx.py", "cmgp/test_cmgp.py", "sim/test_sim.py",
              "test_entry_points.py", "pipelines/test_study.py", "sim/test_robots.py",
              "filter/test_estimator.py", "filter/test_mass_update.py",
              "pipelines/test_resume_kill.py", "filter/test_properties.py", "filter/test_learn.py")


def pytest_collection_modifyitems(items):
    rank = {"tests/" + f: i for i, f in enumerate(SLOW_FILES)}
    items.sort(key=lambda it: rank.get(it.nodeid.split("::")[0], len(SLOW_FILES)))


def pytest_unconfigure(config):
    if _OWN_CACHE is not None and not hasattr(config, "workerinput"):
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def tol(dtype) -> float:
    """Dtype-aware tolerance (tinygp test_utils style)."""
    return 1e-5 if np.dtype(dtype) == np.float32 else 1e-10


def assert_no_recompile(jitted, *calls):
    """Call ``jitted`` on each argument tuple in ``calls`` and assert it compiled only once.

    Uses the jitted function's cache size, as optax's alias tests do.
    """
    jitted(*calls[0])
    n0 = jitted._cache_size()
    for args in calls[1:]:
        jax.block_until_ready(jitted(*args))
    assert jitted._cache_size() == n0, "second call with new values recompiled"


@pytest.fixture(autouse=True)
def rank_promotion(request):
    """``jax_numpy_rank_promotion`` for the test: ``"raise"`` in the modules that set
    ``RANK_PROMOTION = "raise"`` (tests of our own numerics written without implicit rank
    promotion), else JAX's default ``"allow"`` (MJX internals and the models that still
    broadcast implicitly)."""
    mode = getattr(request.module, "RANK_PROMOTION", "allow")
    with jax.numpy_rank_promotion(mode):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)
