"""What every subcommand's parser shares."""

from __future__ import annotations

import argparse
import math
import sys

from vtcm_jax.errors import InputError


def add_command(subparsers, name: str, help: str, description: str) -> argparse.ArgumentParser:
    """A subcommand parser ``vtcm NAME`` whose ``--help`` prints ``description`` as written."""
    return subparsers.add_parser(name, help=help, description=description,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)


MAX_SIGMA_POINTS = 10_000  # a filter step holds C x 4,098 innovations: memory, int32 indices
MAX_FORCE_NOISE = 30.0  # N: the largest sliding force a spec may ask for (sim.objects.FORCE_MAX)
MAX_ORDERS = 1000  # vtcm demo --orders: each order is a whole vmapped loop
MAX_PUSHES = 100  # vtcm demo --max-pushes: 100 pushes of 5 s are over 8 min of robot time
MAX_DEPTH_NOISE = 0.1  # m, vtcm simulate --depth-noise: the observation camera sees 22 cm
MAX_SIM_PUSHES = 1000  # vtcm simulate --pushes: one log file per push and object
MAX_BATCH = 4096  # vtcm simulate --batch: one MJX state per push held at once
MAX_SEEDS = 1000  # vtcm study --seeds: sets per cell, all vmapped in one program
MAX_STUDY_OBJECTS = 1000  # vtcm study --objects: one lax.scan step each, a GP of that capacity
MAX_STUDY_STEPS = 600  # vtcm study --steps of 0.1 s: 60 s, vtcm simulate's longest push


def check_alpha(alpha: float, form: str) -> float:
    """A surprise threshold: finite, and >= 0 for the forms whose surprise is never negative
    (all but the NLL, which has a log-variance term)."""
    if not math.isfinite(alpha) or (alpha < 0 and form != "nll"):
        raise InputError(f"--alpha: must be a finite number >= 0 for the {form} surprise, got "
                         f"{alpha:g}")
    return alpha


LOG_INTERVAL_S = 30.0
"""s, the least time between two progress lines when stderr is not a terminal (a log file)."""


class _Lines:
    """A stream that writes each tqdm refresh (``\r`` + status) as a line of its own, so that a
    log file holds one readable line per update and messages written between never land on
    the end of a status line."""

    def __init__(self, stream):
        self._stream = stream
        self._last = None

    def write(self, s: str) -> int:
        text = s.replace("\r", "").rstrip()
        if text and text != self._last:
            self._stream.write(text + "\n")
            self._last = text
        return len(s)

    def flush(self):
        self._stream.flush()


def progress_bar(iterable=None, **kw):
    """A tqdm bar on stderr (keywords ``kw`` as ``tqdm``): live on a terminal; where stderr is
    not one (a log file, a pipe, a batch job), a plain line at most every
    :data:`LOG_INTERVAL_S` s and at the end. ``TQDM_*`` environment variables still apply
    (``TQDM_DISABLE=1`` silences it)."""
    from tqdm import tqdm

    stream = sys.stderr
    if hasattr(stream, "isatty") and stream.isatty():
        return tqdm(iterable, file=stream, **kw)

    class LogBar(tqdm):
        def close(self):
            # closing redraws the last state with a new time: in a log that is the line above
            # again, unless updates came since it was written
            if getattr(self, "last_print_n", None) == self.n:
                self.leave = False
            super().close()

    # miniters=1 turns off tqdm's dynamic miniters: with it above 1 tqdm's monitor thread
    # would redraw a finished bar with a new time, a second 100 % line in the log
    kw = {"mininterval": LOG_INTERVAL_S, "maxinterval": LOG_INTERVAL_S, "miniters": 1,
          "ncols": 120, **kw}
    return LogBar(iterable, file=_Lines(stream), **kw)
