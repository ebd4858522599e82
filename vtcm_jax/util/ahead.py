"""Programs compiled ahead of need.

A cold process spends most of its time compiling (the EMS rounds of every batch bucket, the
filter), one program after the other, though each is known before it is needed.
:func:`compile_ahead` runs a program on placeholder inputs of the right shapes in a background
thread, the first time this process meets those shapes, so that its compile (XLA compiles
without holding the GIL) overlaps the work before its first real call; the caller waits for it
(:func:`wait_ahead`) just before that call, which then finds the program compiled. The
placeholder run itself is cheap (done lanes, one filter pass) and its result is dropped.

Only worth it with cores to spare: on by default on hosts of 4 or more CPUs. ``VTCM_COMPILE_AHEAD``
= ``1`` / ``0`` forces it on or off.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable
from concurrent.futures import Future, ThreadPoolExecutor

import jax

ENV_AHEAD = "VTCM_COMPILE_AHEAD"
MIN_CPUS_AHEAD = 4  # below this the compiles would only compete with the work they should overlap

_POOL: ThreadPoolExecutor | None = None
_LOCK = threading.Lock()
_DONE: dict = {}  # key -> the Future of its run (queued, running or done) in this process


def ahead_enabled() -> bool:
    """Whether :func:`compile_ahead` runs (``VTCM_COMPILE_AHEAD``, else ``MIN_CPUS_AHEAD`` CPUs)."""
    v = os.environ.get(ENV_AHEAD, "").strip()
    if v in ("0", "1"):
        return v == "1"
    return _cpus() >= MIN_CPUS_AHEAD


def _cpus() -> int:
    """CPUs this process may run on (its affinity, where the OS tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _LOCK:
        if _POOL is None:
            n = max(1, min(8, _cpus() - 1))
            _POOL = ThreadPoolExecutor(n, thread_name_prefix="vtcm-ahead")
        return _POOL


def ahead_wanted(key: Hashable) -> bool:
    """Whether :func:`compile_ahead` would run ``key`` (its placeholder inputs worth making)."""
    return ahead_enabled() and key not in _DONE


def compile_ahead(key: Hashable, fn: Callable[[], object]) -> Future | None:
    """Run ``fn()`` (which calls a jitted program on placeholder inputs) in a background thread
    and wait there for its arrays (then dropped; the future's result is None). A ``key`` queued
    before in this process is not run again: its first run's future is returned, so a later
    caller waits for the same compile. None when compiling ahead is off."""
    if not ahead_enabled():
        return None
    pool = _pool()  # (takes the lock itself)
    with _LOCK:
        if key not in _DONE:
            _DONE[key] = pool.submit(_run, fn)
        return _DONE[key]


def _run(fn: Callable[[], object]) -> None:
    jax.block_until_ready(fn())  # its outputs are dropped: only the compile is wanted


def wait_ahead(fut: Future | None) -> None:
    """Wait for a :func:`compile_ahead` run; one that has not started yet is cancelled instead (the
    caller compiles the program now rather than queue behind the others). A placeholder run
    that failed is ignored: the real call compiles the program itself and reports its own
    errors."""
    if fut is None or fut.cancel():
        return
    try:
        fut.result()
    except Exception:  # noqa: BLE001 - see the docstring
        pass


def wait_for(key: Hashable) -> None:
    """:func:`wait_ahead` for the run of ``key``, if one was queued in this process."""
    with _LOCK:
        fut = _DONE.get(key)
    wait_ahead(fut)


def drop_ahead(futs) -> None:
    """Cancel the runs that have not started (a fit that ended before needing them)."""
    for f in futs:
        if f is not None:
            f.cancel()
