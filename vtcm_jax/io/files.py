"""Output files: one atomic-write helper for every file the package writes, and the checks of an
output path that commands run before any work (and :func:`file_problem`, why an input path is
not a readable file).

:func:`atomic_write` writes through a temporary file in the target folder and ``os.replace``,
so an interrupted write leaves either the old file or none, never half a file; the result gets
the mode an ordinary ``open(path, "w")`` would give (``0o666 & ~umask``), not the private
``0o600`` of :func:`tempfile.mkstemp`.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable

from vtcm_jax.errors import InputError


def file_problem(path: str) -> str | None:
    """Why ``path`` cannot be read as a file, as the end of an error line ("is a folder", "not a
    regular file (a FIFO, device or socket)", "a symbolic link that loops or leads nowhere",
    "no such file"), or None for a regular file. A FIFO is never opened: reading it may block."""
    if os.path.isfile(path):
        return None
    if os.path.isdir(path):
        return "is a folder"
    if os.path.islink(path) and not os.path.exists(path):
        return "a symbolic link that loops or leads nowhere"
    if os.path.exists(path):
        return "not a regular file (a FIFO, device or socket)"
    return "no such file"


def current_umask() -> int:
    """The process umask (read from /proc where possible: setting it is not thread-safe)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str, write: Callable[[str], None], *, suffix: str = "") -> str:
    """Create or replace ``path`` atomically: ``write(tmp)`` fills a temporary file in the same
    folder (creating the folder if needed), which is then given mode ``0o666 & ~umask`` and
    renamed onto ``path``. On any exception (KeyboardInterrupt included) the temporary file is
    removed and ``path`` is untouched. Returns ``path``."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def json_lines(doc, depth: int = 2, indent: str = "", memo: dict | None = None) -> str:
    """``doc`` as JSON with the dicts of its first ``depth`` levels one entry per line and
    everything deeper on one line each (a results file: one record per line). Deeper values go
    through the json module's C encoder, which ``indent`` would turn off (3x slower).

    ``memo``: a dict kept between calls in which each one-line value's text is stored with the
    value; a value that is the same object as last time is not encoded again (a results file
    rewritten after every chunk encodes each record once). Such values must not be changed in
    place between calls."""
    if depth <= 0 or not isinstance(doc, dict) or not doc:
        if memo is None or not isinstance(doc, dict | list):
            return json.dumps(doc)
        hit = memo.get(id(doc))
        if hit is None or hit[0] is not doc:  # the value is held, so its id is not reused
            hit = memo[id(doc)] = (doc, json.dumps(doc))
        return hit[1]
    inner = indent + " "
    items = ",\n".join(f"{inner}{json.dumps(str(k))}: {json_lines(v, depth - 1, inner, memo)}"
                        for k, v in doc.items())
    return "{\n" + items + "\n" + indent + "}"


def write_json_atomic(path: str, doc, memo: dict | None = None) -> str:
    """Write ``doc`` as JSON (:func:`json_lines`, with its ``memo``) to ``path`` with
    :func:`atomic_write`."""

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(json_lines(doc, memo=memo))
            f.write("\n")

    return atomic_write(path, write, suffix=".json")


_XDG = {"cache": ("XDG_CACHE_HOME", ".cache"), "data": ("XDG_DATA_HOME", ".local/share")}


def xdg_dir(kind: str, *parts: str) -> str:
    """``$XDG_CACHE_HOME/vtcm_jax/...`` (kind "cache", default ``~/.cache``) or
    ``$XDG_DATA_HOME/vtcm_jax/...`` (kind "data", default ``~/.local/share``). Creates nothing."""
    env, default = _XDG[kind]
    base = os.environ.get(env, "").strip() or os.path.join(os.path.expanduser("~"), default)
    return os.path.join(base, "vtcm_jax", *parts)


def bench_results_dir() -> str:
    """Where benchmark results go unless a maintainer asks for the committed tables:
    ``$XDG_DATA_HOME/vtcm_jax/bench/YYYYmmdd-HHMMSS`` (outside the source tree)."""

    return xdg_dir("data", "bench", time.strftime("%Y%m%d-%H%M%S"))


def _existing_ancestor(path: str) -> str:
    d = os.path.abspath(path)
    while not os.path.exists(d):
        d = os.path.dirname(d)
    return d


NAME_MAX = 255  # bytes in one path component on Linux, macOS and Windows file systems


def _check_path_text(path: str, flag: str) -> None:
    """An empty path or a component too long for the file system fails here, before any work,
    rather than when the first result is written."""
    if not path.strip():
        raise InputError(f"{flag}: empty path")
    for part in path.split(os.sep):
        if len(os.fsencode(part)) > NAME_MAX:
            raise InputError(f"{flag}: a path component of {len(os.fsencode(part))} bytes "
                             f"({part[:20]}...): the file system allows {NAME_MAX}")


def _check_dir_writable(d: str, flag: str, shown: str) -> None:
    if not os.path.isdir(d):
        raise InputError(f"{flag}: {shown}: {d} is not a folder")
    try:  # a real probe: os.access misses read-only mounts and some ACLs
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=d)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise InputError(f"{flag}: {shown}: cannot write in {d} ({e.strerror})") from None


def check_output_file(path: str, flag: str = "--out") -> None:
    """Check, before any work, that the file ``path`` can be written (created or replaced)
    atomically: it is not a folder, and its folder (or the nearest existing ancestor, where the
    missing folders will be created) is a writable folder. Raises :class:`InputError`."""
    _check_path_text(path, flag)
    if os.path.isdir(path):
        raise InputError(f"{flag}: {path} is a folder, expected a file name")
    _check_dir_writable(_existing_ancestor(os.path.dirname(os.path.abspath(path))), flag, path)


def check_output_dir(path: str, flag: str = "--out") -> None:
    """Check, before any work, that ``path`` is a writable folder or can be created as one.
    Creates nothing. Raises :class:`InputError`."""
    _check_path_text(path, flag)
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"{flag}: {path} exists and is not a folder")
    _check_dir_writable(_existing_ancestor(path), flag, path)
