"""Errors raised at the library's boundary.

Every check of user input raises :class:`InputError` (a ``ValueError``) with a one-line message
that names the offending argument, field or file. The CLI turns it into one line on stderr and
exit code 2. Inside jitted code nothing raises: masks and sentinels are used instead.
"""

from __future__ import annotations

import math

import numpy as np


class InputError(ValueError):
    """Bad input given by the user. The message is one line and names the problem."""


def as_finite_array(x, name: str, *, shape: tuple | None = None, dtype=np.float64) -> np.ndarray:
    """Convert ``x`` to a NumPy array and check it is finite and (optionally) of ``shape``.

    ``shape`` may contain ``None`` for a free dimension. Raises :class:`InputError`.
    """
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None
    if shape is not None:
        if a.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, a.shape, strict=True)
        ):
            want = "x".join("N" if s is None else str(s) for s in shape) or "scalar"
            raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: contains NaN or infinite values")
    return a


def check_positive(x, name: str, *, allow_zero: bool = False) -> np.ndarray:
    """Check that every entry of ``x`` is finite and > 0 (or >= 0). Raises :class:`InputError`."""
    a = as_finite_array(x, name)
    bad = a < 0 if allow_zero else a <= 0
    if np.any(bad):
        rel = ">= 0" if allow_zero else "> 0"
        raise InputError(f"{name}: must be {rel}, got {a.ravel()[np.argmax(bad.ravel())]!r}")
    return a


MAX_SEED = 2**32 - 1  # NumPy and JAX both take seeds in [0, 2^32)


def check_seed(seed, flag: str = "--seed") -> int:
    """Check a user seed: an integer in ``[0, 2^32)`` (bools, floats such as 1.5 and negative
    numbers are refused). Returns it as ``int``; raises :class:`InputError` naming ``flag``."""
    ok = isinstance(seed, int | np.integer) and not isinstance(seed, bool | np.bool_)
    if isinstance(seed, str):
        try:
            seed, ok = int(seed.strip()), True
        except ValueError:
            ok = False
    if not ok or not 0 <= int(seed) <= MAX_SEED:
        raise InputError(f"{flag}: must be an integer in [0, {MAX_SEED}], got {seed!r}")
    return int(seed)


def check_range(flag: str, value, lo: float, hi: float, unit: str = ""):
    """Refuse a non-finite ``value`` or one outside ``[lo, hi]`` with one line naming ``flag``
    (``unit`` for the message). Returns ``value``."""
    u = f" {unit}" if unit else ""
    if not (math.isfinite(value) and lo <= value <= hi):
        raise InputError(f"{flag}: must be in [{lo:g}, {hi:g}]{u}, got {value:g}")
    return value
