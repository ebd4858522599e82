"""The ``vtcm`` command line: one subcommand per module of ``vtcm_jax.cli``.

Bad input never ends in a traceback: :class:`vtcm_jax.errors.InputError` (and argparse's own
usage errors) print one line ``vtcm: error: ...`` on stderr and exit with code 2. Exit codes:
0 success, 1 a batch in which some files failed (each named on stderr) or an I/O failure while
writing, 2 bad arguments or input, 130 interrupted (Ctrl-C), 143 terminated (SIGTERM).

The console script (``main()`` without arguments) also turns on JAX's persistent compilation
cache (:mod:`vtcm_jax.util.compile_cache`), and every call keeps MuJoCo MJX's "Failed to import
warp" lines (the optional GPU backend, absent on a CPU install) off stdout. Every call made
before JAX has started its backend turns off the XLA CPU scheduling that wedges jaxlib 0.10's
batched LAPACK calls (:func:`vtcm_jax.util.cpu_flags.avoid_cpu_wedge`).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.abc
import importlib.machinery
import io
import re
import signal
import sys
import threading

from vtcm_jax.errors import InputError
from vtcm_jax.util import compile_cache as cache
from vtcm_jax.util.cpu_flags import avoid_cpu_wedge
from vtcm_jax.version import __version__

# subcommand modules, in the order --help lists them; each has register(subparsers)
_COMMANDS = ["demo", "fit_shape", "simulate", "estimate", "study", "bench"]

_DESCRIPTION = """\
Visuo-tactile predictive cross-modal perception (Dutta, Burdet & Kaboli 2024) in JAX.

Units and conventions used by every subcommand:
  lengths in metres, masses in kg, forces in N, times in s, angles in rad;
  world frame W: table plane z = 0, z up; object pose (x, y, theta) is the planar position of
  the superquadric centre (= centre of mass) and its yaw; superquadric parameters are
  (eps1, eps2, ax, ay, az) with semi-axes ax >= ay (canonical); a fitted pose maps
  world point = rotation @ canonical point + translation.
"""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage too by default)
        sys.stderr.write(f"vtcm: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    """The ``vtcm`` argument parser with every subcommand registered."""
    p = _Parser(
        prog="vtcm", description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMANDS:
        try:
            mod = importlib.import_module(f"vtcm_jax.cli.{name}")
        except ModuleNotFoundError as e:  # a command whose module is not written yet
            if e.name != f"vtcm_jax.cli.{name}":
                raise
            continue
        mod.register(sub)
    return p


def _version() -> str:
    return f"vtcm_jax {__version__}"


# MuJoCo's mujoco/mjx/warp/__init__.py print()s these on stdout when the optional warp package
# is missing; that is the normal state of a CPU install, not an error
_WARP_MISSING = re.compile(
    r"^Failed to import (mujoco_)?warp: No module named '(warp|mujoco_warp)'")


class _QuietWarpFinder(importlib.abc.MetaPathFinder):
    """Imports ``mujoco.mjx.warp`` with stdout captured: the known "warp is not installed"
    lines are dropped, anything else it prints (a real failure) goes on to stderr."""

    NAME = "mujoco.mjx.warp"

    def find_spec(self, fullname, path, target=None):
        if fullname != self.NAME:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def quiet_exec(module):
            buf = io.StringIO()
            try:
                with contextlib.redirect_stdout(buf):
                    exec_module(module)
            finally:
                for line in buf.getvalue().splitlines():
                    if not _WARP_MISSING.match(line):
                        sys.stderr.write(line + "\n")

        spec.loader.exec_module = quiet_exec
        return spec


def silence_mjx_warp() -> None:
    """Install the import hook that keeps MJX's "Failed to import warp" lines off stdout
    (idempotent; a no-op once ``mujoco.mjx`` has been imported)."""
    if not any(isinstance(f, _QuietWarpFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietWarpFinder())


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that it unwinds as after Ctrl-C: shared-memory
    slabs removed, reader processes stopped, no partial output."""


def _on_sigterm(signum, frame):
    raise Terminated


def main(argv: list[str] | None = None, *, compile_cache: bool | None = None) -> int:
    """Run the ``vtcm`` command line on ``argv`` (default ``sys.argv[1:]``); returns the exit
    code. ``compile_cache`` (default: on when ``argv`` is None, i.e. for the console script and
    ``python -m vtcm_jax.cli``) turns on the persistent compilation cache."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    silence_mjx_warp()
    avoid_cpu_wedge()
    if compile_cache if compile_cache is not None else argv is None:
        cache.enable()
    if argv is None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)  # the console script only, not a library
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        sys.stderr.write(f"vtcm: error: {str(e).splitlines()[0] if str(e) else 'bad input'}\n")
        return 2
    except OSError as e:  # e.g. the disk filled up while writing results
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        sys.stderr.write(f"vtcm: error: {where}{e.strerror or e}\n")
        return 1
    except KeyboardInterrupt as e:
        term = isinstance(e, Terminated)
        sys.stderr.write("vtcm: terminated\n" if term else "vtcm: interrupted\n")
        return 143 if term else 130
    except RuntimeError as e:  # jax.errors.JaxRuntimeError: the device ran out of memory
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        sys.stderr.write("vtcm: error: out of device memory (another process may hold it; "
                         "JAX takes 75 % of a GPU's memory at start): try a smaller --chunk, "
                         "or XLA_PYTHON_CLIENT_PREALLOCATE=false in the other process\n")
        return 1
