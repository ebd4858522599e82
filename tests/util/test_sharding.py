"""Sharded batch re-estimation equals the unsharded one, on 4 forced CPU devices.

XLA_FLAGS gains --xla_force_host_platform_device_count=4 for a child process alone, so the
rest of the suite keeps its single device."""

import os
import subprocess
import sys


def test_sharded_equals_unsharded_on_4_cpu_devices():
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    script = os.path.join(os.path.dirname(__file__), "..", "scripts", "sharded_filter.py")
    out = subprocess.run([sys.executable, script], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "SHARDED_OK 6 4" in out.stdout
