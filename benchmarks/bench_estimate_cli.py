"""``vtcm estimate`` as a user runs it: a fresh process on N fresh logs, cold and warm cache.

Writes ``--logs`` synthetic HDF5 logs (bench_reestimate.write_logs: 2,048-point clouds, 64 x 64
images, 50 steps; ``--unique`` distinct interactions, the rest file copies), then runs
``python -m vtcm_jax.cli estimate DIR --out FRESH.json`` as fresh processes with one fresh,
empty compile-cache folder (VTCM_CACHE_DIR):

* ``cold``: empty cache, so the process compiles the EMS and filter programs and fills the cache;
* ``warm``: the same command with a new ``--out``, loading the compiled programs from the cache.

Each wall time is process start to exit (imports, reading, fitting, filtering and the JSON
included). Writes estimate_cli-BACKEND.json outside the source tree (harness.Bench).

    python benchmarks/bench_estimate_cli.py --logs 100          # the CPU figure
    python benchmarks/bench_estimate_cli.py --logs 1000 --chunk 1024   # one GPU
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time

# this process only writes the logs: it must not hold the GPU memory (JAX takes 75 % of it at
# start) that the timed `vtcm estimate` processes, started with the user's environment, need
_USER_ENV = dict(os.environ)  # what the timed processes get
os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"

import jax  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_reestimate import write_logs  # noqa: E402
from harness import Bench  # noqa: E402

from vtcm_jax.pipelines import synthetic as S  # noqa: E402


def _run(cmd, env) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, p.returncode, p.stderr[-2000:]


def _stages(stderr: str) -> dict:
    """``vtcm estimate --timings``' line as ``{stage_s: seconds}`` (empty if absent)."""
    line = next((ln for ln in stderr.splitlines()[::-1] if ln.startswith("vtcm: timings")), "")
    out = {}
    for part in re.split(r"[,;] ", line.split(": ", 2)[-1]) if line else []:
        name, _, v = part.rpartition(" ")
        with contextlib.suppress(ValueError):
            out[name.replace(" ", "_") + "_s"] = float(v)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=100, help="logs re-estimated")
    ap.add_argument("--unique", type=int, default=50, help="distinct interactions written")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--chunk", type=int, default=None, help="--chunk of vtcm estimate")
    ap.add_argument("--tmp", default=None, help="folder for the logs (default: a temporary one)")
    ap.add_argument("--no-timings", action="store_true",
                    help="run without --timings (a vtcm_jax older than that option)")
    a = ap.parse_args(argv)
    b = Bench("estimate_cli")
    model, obs, truth = S.make_interactions(jax.random.PRNGKey(7), min(a.unique, a.logs),
                                              steps=a.steps)
    with tempfile.TemporaryDirectory(dir=a.tmp) as tmp:
        logdir = os.path.join(tmp, "logs")
        os.makedirs(logdir)
        t0 = time.perf_counter()
        write_logs(logdir, model, obs, truth, a.logs)
        b.record(kind="logs", files=a.logs, unique=len(truth.mass),
                 write_s=time.perf_counter() - t0)
        env = dict(_USER_ENV, VTCM_CACHE_DIR=os.path.join(tmp, "cache"))
        env.pop("VTCM_NO_CACHE", None)
        for run in ("cold", "warm"):
            out = os.path.join(tmp, f"{run}.json")
            cmd = [sys.executable, "-m", "vtcm_jax.cli", "estimate", logdir, "--out", out]
            cmd += [] if a.no_timings else ["--timings"]
            if a.chunk:
                cmd += ["--chunk", str(a.chunk)]
            wall, rc, err = _run(cmd, env)
            if rc != 0:
                raise SystemExit(f"{run} run failed (exit {rc}):\n{err}")
            with open(out) as f:
                doc = json.load(f)
            n = len(doc["results"])
            assert n == a.logs and not doc["errors"], doc["errors"]
            b.record(kind="estimate_cli", run=run, logs=n, wall_s=wall,
                     interactions_per_s=n / wall, chunk=a.chunk, **_stages(err))
            print(f"{run}: {n} logs in {wall:.1f} s ({n / wall:.1f} /s)", flush=True)
    b.save()


if __name__ == "__main__":
    main()
