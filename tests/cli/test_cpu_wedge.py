"""The XLA flag set by ``import vtcm_jax`` keeps jaxlib 0.10's batched LAPACK calls from
wedging the CPU pool.

Without the flag, this program (two batched Choleskys and a batched eigh in one jitted call)
hangs within its first few hundred calls on the 2-core CPU: every pool worker waits in
``jax::ParallelBatchMap`` for chunks queued on its own pool (vtcm_jax.util.cpu_flags).
The child runs in a fresh process, since XLA reads its flags once per process.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

CHILD = """
import os
os.environ.pop("XLA_FLAGS", None)
import vtcm_jax  # sets the flag: no module computes at import, so the backend reads it
from jax._src import xla_bridge
assert not xla_bridge.backends_are_initialized()
import jax, jax.numpy as jnp
n = 16
def f(a, b, c):
    return (jnp.linalg.cholesky(a).sum() + jnp.linalg.cholesky(b).sum()
            + jnp.linalg.eigh(c)[0].sum())
g = jax.jit(f)
k = jax.random.split(jax.random.PRNGKey(0), 3)
spd = lambda x: x @ jnp.swapaxes(x, -1, -2) + n * jnp.eye(n)
a, b, c = (spd(jax.random.normal(kk, (256, n, n))) for kk in k)
for i in range(600):
    g(a + i * 1e-6, b, c).block_until_ready()
print("done", os.environ["XLA_FLAGS"])
"""


def test_batched_lapack_calls_do_not_wedge():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    try:
        p = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                           text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("batched LAPACK calls wedged the XLA CPU pool despite the flag")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "done" in p.stdout and "concurrency_optimized_scheduler=false" in p.stdout
