"""JAX's persistent compilation cache for the ``vtcm`` command.

Compiling the EMS fit or the dual filter costs tens of seconds on a CPU; with the cache a second
``vtcm fit-shape`` or ``vtcm estimate`` process loads the compiled programs from disk instead.
:func:`enable` is called by the CLI entry point only (:func:`vtcm_jax.cli.main`), never when the
library is imported: a program that imports ``vtcm_jax`` keeps its own JAX configuration.

Environment:

* ``VTCM_CACHE_DIR``: the cache folder (default ``$XDG_CACHE_HOME/vtcm_jax/jax``, that is
  ``~/.cache/vtcm_jax/jax``);
* ``VTCM_NO_CACHE=1``: no persistent cache.

Every compiled program is cached (no minimum compile time or entry size). The cache is keyed by
JAX on the program, the JAX/XLA versions and the device, so a stale entry is never used; the
folder may be deleted at any time.

JAX's cache saves the compile but not the Python tracing and lowering that precede it, which
cost seconds for the EMS rounds and the filter. The hot programs are therefore made with
:func:`jit`, a drop-in for ``jax.jit``: once :func:`enable` has run, it also stores each
program as a serialized ``jax.export.Exported`` (``programs/`` in the cache folder), keyed by
the function, its static arguments, the argument shapes and dtypes, the source of this package
and the JAX version and device, and a later process calls the stored program without tracing
it. Without :func:`enable` (a library user) it is exactly ``jax.jit``.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import sys
from collections.abc import Callable, Sequence

import jax

from vtcm_jax.io.files import xdg_dir

ENV_DIR = "VTCM_CACHE_DIR"
ENV_OFF = "VTCM_NO_CACHE"
_PROGRAMS: str | None = None  # folder of the stored programs, set by enable()


def cache_dir() -> str | None:
    """The cache folder the environment asks for, or None when ``VTCM_NO_CACHE`` is set."""
    if os.environ.get(ENV_OFF, "").strip() not in ("", "0"):
        return None
    d = os.environ.get(ENV_DIR, "").strip()
    if d:
        return os.path.abspath(os.path.expanduser(d))

    return xdg_dir("cache", "jax")


def enable() -> str | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir`. Returns the folder, or
    None when the cache is off or the folder cannot be created (one warning line on stderr:
    the command still runs, it only compiles again)."""
    d = cache_dir()
    if d is None:
        return None
    try:
        os.makedirs(d, exist_ok=True)
    except OSError as e:
        src = ENV_DIR if os.environ.get(ENV_DIR, "").strip() else "the cache folder"
        sys.stderr.write(f"vtcm: warning: {src}: cannot create {d} ({e.strerror}); "
                         "compiling without the persistent cache\n")
        return None

    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # -1: no size limit
    global _PROGRAMS
    _PROGRAMS = os.path.join(d, "programs")
    return d


def disable_programs() -> None:
    """Stop storing and loading programs (tests; the compilation cache stays as it is)."""
    global _PROGRAMS
    _PROGRAMS = None


def _package_root() -> str:
    """The ``vtcm_jax`` folder (this module lives in its ``util/``)."""
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@functools.cache
def _source_digest() -> str:
    """sha256 of the whole package's Python source (every module under ``vtcm_jax/``, not this
    folder alone): a stored program is only used by the same code."""
    root = _package_root()
    h = hashlib.sha256()
    for dirpath, dirnames, files in sorted(os.walk(root)):
        dirnames.sort()
        for f in sorted(files):
            if f.endswith(".py"):
                with open(os.path.join(dirpath, f), "rb") as fh:
                    h.update(f.encode() + b"\0" + fh.read())
    return h.hexdigest()


def _environment_key() -> str:
    import jax
    import jaxlib

    dev = jax.devices()[0]
    return "|".join([_source_digest(), jax.__version__, jaxlib.__version__, dev.platform,
                     getattr(dev, "device_kind", ""), str(jax.config.jax_enable_x64)])


class _Stored:
    """A ``jax.jit`` whose programs a later process may load instead of tracing them."""

    def __init__(self, fn: Callable, static_argnames: Sequence[str]):
        import jax

        self.fn, self.static = fn, tuple(static_argnames)
        self.jitted = jax.jit(fn, static_argnames=self.static)
        self.name = f"{fn.__module__}.{fn.__qualname__}"
        self.loaded: dict = {}  # key -> (jitted Exported.call, output treedef)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        import jax

        if _PROGRAMS is None or jax.local_device_count() > 1 or any(
                isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            return self.jitted(*args, **kwargs)  # inside a trace it is inlined as usual
        static = {k: kwargs.pop(k) for k in self.static if k in kwargs}
        leaves, tree = jax.tree.flatten((args, kwargs))
        try:
            avals = [jax.typeof(x) for x in leaves]
        except TypeError:  # a leaf JAX cannot type: let jax.jit report it
            return self.jitted(*args, **kwargs, **static)
        if any(not hasattr(a, "shape") or jax.dtypes.issubdtype(a.dtype, jax.dtypes.extended)
               for a in avals):  # typed PRNG keys and the like: plain jit
            return self.jitted(*args, **kwargs, **static)
        key = repr((self.name, sorted(static.items()), tree,
                    [(a.shape, str(a.dtype), a.weak_type) for a in avals]))
        if key not in self.loaded:
            self.loaded[key] = self._load_or_export(key, tree, avals, static)
        call, out_tree = self.loaded[key]
        # jit keys a program also on which inputs are committed to a device: a stored
        # program's outputs are, host arrays are not. Committing every input here gives one
        # program whatever made them (a filter compiled ahead on host placeholders then serves
        # the call whose per-pixel validity comes from the device's occlusion program)
        return jax.tree.unflatten(out_tree, call(*jax.device_put(leaves, jax.devices()[0])))

    def _cache_size(self) -> int:
        """Programs compiled or loaded so far (as ``jax.jit``'s, for the recompile tests)."""
        return self.jitted._cache_size() + sum(c._cache_size() for c, _ in self.loaded.values())

    def _load_or_export(self, key, tree, avals, static):
        import jax

        from vtcm_jax.io.files import atomic_write

        digest = hashlib.sha256((key + "|" + _environment_key()).encode()).hexdigest()
        path = os.path.join(_PROGRAMS, digest[:40] + ".exp")
        try:
            with open(path, "rb") as f:
                blob, out_tree = pickle.load(f)
            return self._jit_call(jax.export.deserialize(blob)), out_tree
        except Exception:  # absent, partial or from another version: export it again
            pass

        def flat(*leaves):
            args, kwargs = jax.tree.unflatten(tree, leaves)
            out = self.fn(*args, **kwargs, **static)
            flat.out_tree = jax.tree.structure(out)
            return jax.tree.leaves(out)

        flat.__name__ = flat.__qualname__ = self.fn.__name__  # names the program in logs

        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        exp = jax.export.export(jax.jit(flat))(*specs)
        doc = pickle.dumps((bytes(exp.serialize()), flat.out_tree))

        def write(tmp):
            with open(tmp, "wb") as f:
                f.write(doc)

        try:
            atomic_write(path, write)
        except OSError:  # an unwritable cache only costs the next process a trace
            pass
        return self._jit_call(exp), flat.out_tree

    def _jit_call(self, exp):
        """``jax.jit(exp.call)`` named for ``fn`` (compile logs and profiles show which)."""
        import jax

        def call(*leaves):
            return exp.call(*leaves)

        call.__name__ = call.__qualname__ = self.fn.__name__
        return jax.jit(call)


def jit(fn: Callable | None = None, *, static_argnames: Sequence[str] = ()):
    """``jax.jit(fn, static_argnames=...)`` whose programs are also stored once :func:`enable`
    has run (see the module docstring). Static arguments must be passed by keyword. Usable as
    ``@jit`` or ``@jit(static_argnames=(...))``."""
    if fn is None:
        return lambda f: _Stored(f, static_argnames)
    return _Stored(fn, static_argnames)
