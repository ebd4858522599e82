"""The ``vtcm`` command line: :func:`main` and one module per subcommand.

Each subcommand module (``demo``, ``fit_shape``, ``simulate``, ``estimate``, ``bench``) has
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``; the work's
imports happen inside ``func``. :mod:`vtcm_jax.util.compile_cache` turns on JAX's persistent
compilation cache for the console script.
"""

from vtcm_jax.cli.main import build_parser as build_parser
from vtcm_jax.cli.main import main as main
from vtcm_jax.cli.main import silence_mjx_warp as silence_mjx_warp
from vtcm_jax.util.cpu_flags import avoid_cpu_wedge as avoid_cpu_wedge
