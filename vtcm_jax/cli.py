"""The ``vtcm`` command line: one subcommand per module in ``vtcm_jax.commands``.

Bad input never ends in a traceback: :class:`vtcm_jax.errors.InputError` (and argparse's own
usage errors) print one line ``vtcm: error: ...`` on stderr and exit with code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from vtcm_jax.errors import InputError

# subcommand modules, in the order --help lists them; each has register(subparsers)
_COMMANDS = ["demo", "fit_shape", "simulate", "estimate", "bench"]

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
    p = _Parser(
        prog="vtcm", description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--version", action="version", version=_version())
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMANDS:
        try:
            mod = importlib.import_module(f"vtcm_jax.commands.{name}")
        except ModuleNotFoundError as e:  # a command whose module is not written yet
            if e.name != f"vtcm_jax.commands.{name}":
                raise
            continue
        mod.register(sub)
    return p


def _version() -> str:
    from vtcm_jax import __version__

    return f"vtcm_jax {__version__}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        sys.stderr.write(f"vtcm: error: {str(e).splitlines()[0] if str(e) else 'bad input'}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("vtcm: interrupted\n")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
