"""The object sets ``--objects`` names: ``paper30`` (:func:`vtcm_jax.sim.objects.paper30`),
``household`` (:func:`vtcm_jax.sim.household.household`) or a JSON spec file
(:func:`vtcm_jax.sim.objects.parse_spec`)."""

from __future__ import annotations

import json
import os

from vtcm_jax.errors import InputError
from vtcm_jax.io.files import file_problem
from vtcm_jax.sim.household import household
from vtcm_jax.sim.objects import ObjectSpec, paper30, parse_spec

SETS = {"paper30": paper30, "household": household}  # the built-in sets by name


def load_objects(arg: str) -> list[ObjectSpec]:
    """A built-in set by name (:data:`SETS`) or the specs of the JSON file at path ``arg``."""
    if arg in SETS:
        return SETS[arg]()
    why = file_problem(arg)
    if why == "is a folder":
        raise InputError(f"--objects: {arg} is a folder, not a JSON spec file")
    if why == "no such file":
        raise InputError(f"--objects: no such file {arg!r} (use 'paper30', 'household' or a "
                         "JSON spec)")
    if why:
        raise InputError(f"--objects: {arg}: {why}")
    try:
        with open(arg, "rb") as f:
            raw = f.read()
        # utf-8-sig: a byte-order mark (what some Windows editors write) is not an error
        data = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as e:
        raise InputError(f"--objects: {arg} is not UTF-8 text (byte {e.start}); save the spec "
                         "as UTF-8 JSON") from None
    except json.JSONDecodeError as e:
        raise InputError(f"--objects: {arg} is not valid JSON (line {e.lineno})") from None
    except OSError as e:
        raise InputError(f"--objects: cannot read {arg} ({e.strerror})") from None
    return parse_spec(data, os.path.dirname(os.path.abspath(arg)))
