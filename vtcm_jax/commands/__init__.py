"""Subcommands of the ``vtcm`` CLI: each module has ``register(subparsers)`` that adds its parser
and sets ``func(args) -> int``. Heavy imports (JAX) happen inside ``func`` so ``--help`` is fast."""
