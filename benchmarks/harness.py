"""Shared benchmark harness: times compilation and execution apart, blocks until ready, records the
device, versions and date, and writes JSON next to the scripts (benchmarks/results/).

Usage inside a script::

    from harness import Bench
    b = Bench("render")                      # name of the JSON file
    compile_s, run_s = b.time_jax(fn, *args, repeats=5)
    ref_s = b.time_host(ref_fn, *args, repeats=1)
    b.record(batch=100, compile_s=compile_s, run_s=run_s, ref_s=ref_s, per_s=100 / run_s)
    b.save()
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import sys
import time
from importlib import metadata

import jax

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def environment() -> dict:
    """Machine, device and versions for the record."""
    dev = jax.devices()[0]
    vers = {}
    for pkg in (
        "jax",
        "jaxlib",
        "numpy",
        "scipy",
        "optax",
        "tinygp",
        "mujoco",
        "mujoco-mjx",
        "scikit-learn",
        "filterpy",
    ):
        try:
            vers[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return {
        "date": datetime.date.today().isoformat(),
        "machine": platform.node(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "versions": vers,
    }


class Bench:
    def __init__(self, name: str):
        self.name = name
        self.env = environment()
        self.rows: list[dict] = []
        print(
            f"# {name} on {self.env['backend']}:{self.env['device']} "
            f"({self.env['cpu_count']} CPUs), jax {self.env['versions'].get('jax')}",
            flush=True,
        )

    @staticmethod
    def time_jax(fn, *args, repeats: int = 5) -> tuple[float, float]:
        """(compile seconds, median run seconds) of a jitted ``fn``; ``fn`` is lowered and compiled
        once, then the compiled executable is timed."""
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(*args))  # warm-up (allocations)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - t0)
        return compile_s, statistics.median(ts)

    @staticmethod
    def time_host(fn, *args, repeats: int = 1) -> float:
        """Median seconds of a host (NumPy/SciPy) reference call."""
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(*args)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    def record(self, **row):
        self.rows.append(row)
        print("  " + ", ".join(f"{k}={_fmt(v)}" for k, v in row.items()), flush=True)

    def save(self, suffix: str | None = None) -> str:
        os.makedirs(RESULTS, exist_ok=True)
        tag = suffix or self.env["backend"]
        path = os.path.join(RESULTS, f"{self.name}-{tag}.json")
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"name": self.name, "env": self.env, "rows": self.rows}, f, indent=1)
        os.replace(tmp, path)
        print(f"  -> {path}")
        return path


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else v
