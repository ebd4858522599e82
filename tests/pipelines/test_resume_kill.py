"""``vtcm estimate`` killed with SIGKILL mid-run and resumed gives, bit for bit, the results of an
uninterrupted run with the same seed (CPU); the runs are fresh processes of the console entry
point, so they also exercise the persistent compilation cache (VTCM_CACHE_DIR) and stdout
carries no MJX "warp" lines.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import logfactory
import pytest

import vtcm_jax

N_LOGS = 8
ARGS = ["--chunk", "2", "--sigma-points", "8", "--seed", "5"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(vtcm_jax.__file__)))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("kill")
    logs = d / "logs"
    logs.mkdir()
    logfactory.write_logs(logs, N_LOGS)
    env = dict(os.environ, VTCM_CACHE_DIR=str(d / "cache"), JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    env.pop("VTCM_NO_CACHE", None)
    return d, logs, env


def _cmd(logs, out):
    return [sys.executable, "-m", "vtcm_jax.cli", "estimate", str(logs), "--out", str(out), *ARGS]


def _results(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError):
        return None


def _children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (Linux /proc; [] elsewhere)."""
    out = []
    for d in os.listdir("/proc") if os.path.isdir("/proc") else []:
        try:
            with open(f"/proc/{d}/stat") as f:
                if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, ended but not yet reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def test_sigkill_then_resume_is_bit_for_bit(setup):
    d, logs, env = setup
    ref = d / "ref.json"
    r = subprocess.run(_cmd(logs, ref), env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warp" not in r.stdout.lower()
    assert len(os.listdir(d / "cache")) > 0  # the console script filled the compilation cache
    # a second process: killed as soon as the first chunk is on disk
    part = d / "part.json"
    p = subprocess.Popen(_cmd(logs, part), env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < 300:
        doc = _results(part)
        if doc and doc["results"]:
            workers = _children(p.pid)  # the log readers
            os.kill(p.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert workers, "the killed run had started no reader process, so orphans go untested"
    t0 = time.time()  # the readers notice their parent is gone and end
    while any(_alive(w) for w in workers) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)], "orphaned reader processes"
    n_part = len(_results(part)["results"])
    assert 0 < n_part < N_LOGS
    r = subprocess.run(_cmd(logs, part), env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"{N_LOGS}/{N_LOGS}" in r.stderr  # the resumed bar counts the finished logs too
    a, b = _results(ref), _results(part)
    assert a["settings"] == b["settings"] and a["root"] == b["root"]
    assert a["results"] == b["results"]  # bit for bit: floats round-trip exactly through JSON


def test_stdout_has_no_warp_lines(setup):
    _, _, env = setup
    code = ("from vtcm_jax.cli import silence_mjx_warp; silence_mjx_warp(); "
            "import mujoco.mjx; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "ok\n"
    assert "Failed to import" not in r.stderr  # the known lines are dropped, not moved
