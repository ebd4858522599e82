"""The skip marker of the tests that need robosuite's robot models (the ``robots`` extra)."""

from __future__ import annotations

import pytest

from vtcm_jax.errors import InputError
from vtcm_jax.sim import robots


def have_models() -> bool:
    """Whether robosuite's UR5e, Panda and Robotiq files can be found."""
    try:
        robots.asset_dir()
    except InputError:
        return False
    return True


needs_models = pytest.mark.skipif(
    not have_models(),
    reason="robosuite's robot models are absent (pip install robosuite)")
