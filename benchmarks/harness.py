"""Shared benchmark harness: times compilation and execution apart, blocks until ready, records the
device, versions and date, and writes JSON to the folder named by ``BENCH_RESULTS``, else to
``$XDG_DATA_HOME/vtcm_jax/bench/DATE-TIME`` (outside the tree); with ``BENCH_UPDATE_TABLES=1`` to
the committed ``benchmarks/results/``.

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
import os
import platform
import statistics
import sys
import time
from importlib import metadata

import jax
import jax.numpy as jnp

# A folder outside the tree by default ($XDG_DATA_HOME/vtcm_jax/bench/DATE-TIME); the folder
# named by BENCH_RESULTS (`vtcm bench`, run_gpu.sh, smoke tests); or, with BENCH_UPDATE_TABLES=1,
# results/ next to the scripts (the committed tables, written only when asked).
if os.environ.get("BENCH_RESULTS"):
    RESULTS = os.environ["BENCH_RESULTS"]
elif os.environ.get("BENCH_UPDATE_TABLES") == "1":
    RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
else:
    from vtcm_jax.io.files import bench_results_dir

    RESULTS = bench_results_dir()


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
    def time_jax(fn, *args, repeats: int = 5, output: bool = False):
        """(compile seconds, median run seconds) of a jitted ``fn``; ``fn`` is lowered and compiled
        once, then the compiled executable is timed. ``output``: also return the warm-up's
        result (calling ``fn`` again would compile it a second time: a jitted function called
        inside ``fn`` has its own cache, which lowering ``fn`` does not fill)."""
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        compile_s = time.perf_counter() - t0
        out = jax.block_until_ready(compiled(*args))  # warm-up (allocations)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            ts.append(time.perf_counter() - t0)
        return (compile_s, statistics.median(ts)) + ((out,) if output else ())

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
        """Add a row; with ``BENCH_AUTOSAVE=1`` in the environment the JSON is rewritten after
        every row, so a run cut short by a time limit keeps what it measured."""
        self.rows.append(row)
        print("  " + ", ".join(f"{k}={_fmt(v)}" for k, v in row.items()), flush=True)
        if os.environ.get("BENCH_AUTOSAVE") == "1":
            self.save(quiet=True)

    def save(self, suffix: str | None = None, *, quiet: bool = False) -> str:
        from vtcm_jax.io.files import write_json_atomic

        tag = suffix or self.env["backend"]
        path = os.path.join(RESULTS, f"{self.name}-{tag}.json")
        write_json_atomic(path, {"name": self.name, "env": self.env, "rows": self.rows})
        if not quiet:
            print(f"  -> {path}")
        return path


def device_limits(b: Bench, *, big: bool, record: bool = True) -> dict:
    """Measured memory bandwidth and int32 / float32 scatter throughput of the default device.

    * ``copy_GBps``: ``a * 2`` over ``n`` float32 (read + write ``8 n`` bytes); ``sum_GBps``: a sum
      (reads ``4 n``). ``n = 2^28`` (1 GiB) on accelerators, ``2^25`` (128 MiB) on CPUs, both far
      beyond the caches.
    * scatters of ``R`` renders' worth of 2,048 random pixel indices into 4,097 bins each (the hard
      renderer's pattern): ``scatter_{min_f32,max_i32}_Mupd_s`` vmapped (XLA's batched scatter),
      ``scatter_max_i32_flat_Mupd_s`` as one flat scatter into ``R`` concatenated images (what
      ``vtcm_jax.render.raster._binned`` lowers a vmapped render to). ``scatter_limit_Mupd_s`` is
      the
      faster of the two int32 forms: the ceiling a z-buffer render can reach on this device.
    """
    n = (1 << 28) if big else (1 << 25)
    x = jnp.ones(n, jnp.float32)
    _, t_copy = b.time_jax(lambda a: a * 2.0, x, repeats=5)
    _, t_sum = b.time_jax(jnp.sum, x, repeats=5)
    del x
    R = 20000 if big else 500  # renders per scatter call
    key = jax.random.PRNGKey(1)
    idx = jax.random.randint(key, (R, 2048), 0, 4096)
    vals = jax.random.uniform(key, (R, 2048))
    bits = lambda v: jax.lax.bitcast_convert_type(v, jnp.int32)
    smin = jax.vmap(lambda i, v: jnp.full(4097, jnp.inf).at[i].min(v))
    smax = jax.vmap(lambda i, v: jnp.zeros(4097, jnp.int32).at[i].max(bits(v)))

    def sflat(i, v):
        off = (i + 4097 * jnp.arange(R, dtype=i.dtype)[:, None]).reshape(-1)
        return jnp.zeros(R * 4097, jnp.int32).at[off].max(bits(v).reshape(-1), mode="drop")

    _, t_min = b.time_jax(smin, idx, vals, repeats=5)
    _, t_max = b.time_jax(smax, idx, vals, repeats=5)
    _, t_flat = b.time_jax(sflat, idx, vals, repeats=5)
    upd = R * 2048 / 1e6
    lim = dict(copy_GBps=2 * 4 * n / t_copy / 1e9, sum_GBps=4 * n / t_sum / 1e9,
               scatter_min_f32_Mupd_s=upd / t_min, scatter_max_i32_Mupd_s=upd / t_max,
               scatter_max_i32_flat_Mupd_s=upd / t_flat)
    lim["scatter_limit_Mupd_s"] = max(lim["scatter_max_i32_Mupd_s"],
                                      lim["scatter_max_i32_flat_Mupd_s"])
    if record:
        b.record(kind="device_limits", **lim)
    return lim


def _fmt(v):
    return f"{v:.4g}" if isinstance(v, float) else v
