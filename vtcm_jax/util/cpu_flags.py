"""An XLA flag that keeps jaxlib 0.10's CPU runtime from wedging (:func:`avoid_cpu_wedge`).

Set from ``import vtcm_jax`` (before any JAX computation of the package) and from the ``vtcm``
command; it changes only the order in which XLA's CPU scheduler places independent operations.
"""

from __future__ import annotations

import os

NO_WEDGE_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def avoid_cpu_wedge() -> None:
    """Add ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` to ``XLA_FLAGS`` unless
    the user set that flag.

    With jax/jaxlib 0.10.2 XLA's CPU runtime wedges when two batched LAPACK calls (Cholesky,
    eigh, solve: ``jax::ParallelBatchMap``) run at once: each pool worker waits for chunks it
    queued on its own pool, nothing runs, the result is never ready and no CPU is used. A jitted
    pair of batched Choleskys hangs within a second on the 2-core CPU; the lifelong loop's
    vmapped GP refits and `vtcm study` hung so (2026-12-17/18). XLA's concurrency-optimised
    scheduler is what places independent LAPACK calls side by side; without it the same program
    ran 2,000 times in each of four runs (``tests/cli/test_cpu_wedge.py``). jaxlib 0.11 runs the
    fan-out inline. Only effective before the first computation (JAX reads the flags when it
    starts its backend; ``import vtcm_jax`` calls it, so it holds unless JAX computed
    before that import); no effect on GPUs.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
        os.environ["XLA_FLAGS"] = (flags + " " + NO_WEDGE_FLAG).strip()
