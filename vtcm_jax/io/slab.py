"""Rows that worker processes hand to their parent through a file on a RAM disk (``/dev/shm``).

A reader process writes a log's observation images into its row of a chunk's slab
(:func:`write_slab_row`) and returns only the small rest; the parent maps the file
(:func:`read_slab`) instead of receiving the rows through a pipe. Pickling, sending and
unpickling about 200 MB of images a chunk of 256 logs cost the parent more than the reading
itself. Where there is no RAM disk with room, :func:`create_slab` returns None and callers send
the rows as before. A slab file is named for the process that made it, so a later run removes
the files of a process that died before it could (:func:`remove_stale_slabs`).
"""

from __future__ import annotations

import glob
import os
import uuid
from typing import NamedTuple

import numpy as np

SLAB_DIR = "/dev/shm"
SLAB_PREFIX = "vtcm-slab-"


class Slab(NamedTuple):
    """A slab file: ``shape`` ``(rows, *row shape)`` of ``dtype``."""

    path: str
    shape: tuple
    dtype: str


def create_slab(shape, dtype: str = "float32") -> Slab | None:
    """A new slab of ``shape``, its memory reserved now, or None when there is no writable RAM
    disk with room for it (a container's ``/dev/shm`` is often 64 MB) or the shape is empty.
    Reserving up front matters: a sparse file on a full RAM disk would kill the writer with
    SIGBUS on the first page that does not fit."""
    shape = tuple(int(n) for n in shape)
    if not shape or min(shape) <= 0 or not (os.path.isdir(SLAB_DIR)
                                            and os.access(SLAB_DIR, os.W_OK)):
        return None
    remove_stale_slabs()
    name = f"{SLAB_PREFIX}{os.getpid()}-{uuid.uuid4().hex}"
    slab = Slab(os.path.join(SLAB_DIR, name), shape, dtype)
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    try:
        fd = os.open(slab.path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        try:
            os.posix_fallocate(fd, 0, nbytes)
        finally:
            os.close(fd)
    except (OSError, AttributeError):  # no room (or no fallocate): the caller sends the rows
        remove_slab(slab)
        return None
    return slab


def write_slab_row(slab: Slab, i: int, value) -> bool:
    """Write row ``i``; False (nothing written) if ``value`` does not fit the row or the file is
    gone (the parent gave up on the chunk)."""
    value = np.asarray(value)
    if value.shape != slab.shape[1:] or value.dtype != np.dtype(slab.dtype):
        return False
    try:
        mm = np.memmap(slab.path, dtype=slab.dtype, mode="r+", shape=slab.shape)
    except OSError:
        return False
    mm[i] = value
    del mm  # a shared mapping: the parent sees the row without a flush
    return True


def read_slab(slab: Slab) -> np.ndarray:
    """The slab's rows, mapped read-only; the file is removed (the mapping stays valid)."""
    mm = np.memmap(slab.path, dtype=slab.dtype, mode="r", shape=slab.shape)
    remove_slab(slab)
    return mm


def remove_slab(slab: Slab | None) -> None:
    """Remove the slab's file (if any; a mapping of it stays valid)."""
    if slab is not None:
        try:
            os.unlink(slab.path)
        except FileNotFoundError:
            pass


def remove_stale_slabs() -> None:
    """Remove the slab files of processes that no longer run."""
    for path in glob.glob(os.path.join(SLAB_DIR, SLAB_PREFIX + "*")):
        try:
            pid = int(os.path.basename(path)[len(SLAB_PREFIX):].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            try:
                os.unlink(path)
            except OSError:
                pass
        except (ValueError, OSError):  # not ours, or another user's live process
            pass
