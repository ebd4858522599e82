"""Shared test settings and helpers.

JAX compile time dominates the suite, so tests use small sizes and share compiled functions via
module-level jitted callables and session-scoped fixtures.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
os.environ.setdefault("MUJOCO_GL", "disable")

from vtcm_jax.util.cpu_flags import avoid_cpu_wedge  # noqa: E402

avoid_cpu_wedge()  # before any test computes (import vtcm_jax does the same)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402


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
