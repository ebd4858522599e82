"""compile_cache.jit: the stored programs give jax.jit's results and skip tracing in a new
process (simulated by a fresh wrapper of the same function over the same folder)."""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtcm_jax.util import compile_cache


class Pair(NamedTuple):
    a: jax.Array
    b: jax.Array


TRACES = []


def step(p: Pair, w, n_iter, *, scale: float):
    TRACES.append(1)  # runs once per trace
    out = jax.lax.fori_loop(0, n_iter, lambda i, x: x * w + 1.0, p.a)
    return Pair(out * scale, jnp.sin(p.b).astype(jnp.int32)), jnp.sum(p.b)


@pytest.fixture
def programs(tmp_path, monkeypatch):
    monkeypatch.setenv("VTCM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("VTCM_NO_CACHE", raising=False)
    old = jax.config.jax_compilation_cache_dir
    assert compile_cache.enable() == str(tmp_path)
    yield tmp_path / "programs"
    compile_cache.disable_programs()
    jax.config.update("jax_compilation_cache_dir", old)


def _args():
    p = Pair(np.linspace(0, 1, 5, dtype=np.float32), jnp.arange(6.0).reshape(2, 3))
    return p, 0.5, 3


def test_same_results_as_jax_jit_and_no_trace_in_a_new_process(programs):
    want = jax.jit(step, static_argnames=("scale",))(*_args(), scale=2.0)
    TRACES.clear()
    got = compile_cache.jit(step, static_argnames=("scale",))(*_args(), scale=2.0)
    assert len(TRACES) == 1 and len(os.listdir(programs)) == 1
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)),
                 want, got)
    assert type(got[0]) is Pair and got[0].b.dtype == jnp.int32
    fresh = compile_cache.jit(step, static_argnames=("scale",))  # a later process
    TRACES.clear()
    again = fresh(*_args(), scale=2.0)
    again = fresh(*_args(), scale=2.0)
    assert TRACES == [] and len(fresh.loaded) == 1  # loaded, not traced
    jax.tree.map(lambda x, y: np.testing.assert_array_equal(np.asarray(x), np.asarray(y)),
                 want, again)
    # new values of the same shapes reuse the program; a new shape or static value does not
    other = Pair(np.ones(5, np.float32), jnp.ones((2, 3)))
    np.testing.assert_allclose(np.asarray(fresh(other, 2.0, 1, scale=2.0)[0].a), 6.0)
    assert TRACES == []
    fresh(Pair(np.ones(4, np.float32), jnp.ones((2, 3))), 2.0, 1, scale=2.0)
    fresh(other, 2.0, 1, scale=3.0)
    assert len(TRACES) == 2 and len(os.listdir(programs)) == 3


def test_one_program_whether_inputs_come_from_the_host_or_a_program(programs):
    # a stored program's outputs are committed to the device, host arrays are not; jit keys
    # its programs on that too, so both kinds of input must reach one program
    f = compile_cache.jit(step, static_argnames=("scale",))
    p, w, n = _args()
    host = f(Pair(np.asarray(p.a), np.asarray(p.b)), w, n, scale=2.0)
    made = f(Pair(host[0].a, jnp.asarray(p.b)), w, n, scale=2.0)  # a program's output
    ((call, _),) = f.loaded.values()
    assert call._cache_size() == 1
    np.testing.assert_allclose(np.asarray(made[0].a), (np.asarray(host[0].a) * 0.5 ** 3
                                                       + 0.5 ** 2 + 0.5 + 1) * 2.0, rtol=1e-6)


def test_other_source_or_a_corrupt_file_exports_again(programs, monkeypatch):
    compile_cache.jit(step, static_argnames=("scale",))(*_args(), scale=1.0)
    (path,) = programs.iterdir()
    path.write_bytes(b"not a program")
    TRACES.clear()
    got = compile_cache.jit(step, static_argnames=("scale",))(*_args(), scale=1.0)
    assert len(TRACES) == 1 and np.isfinite(np.asarray(got[1]))
    monkeypatch.setattr(compile_cache, "_source_digest", lambda: "edited source")
    TRACES.clear()
    compile_cache.jit(step, static_argnames=("scale",))(*_args(), scale=1.0)
    assert len(TRACES) == 1 and len(os.listdir(programs)) == 2


def test_without_enable_it_is_jax_jit():
    compile_cache.disable_programs()

    def local(p, w, n_iter, *, scale):  # a function jax has not traced yet
        return step(p, w, n_iter, scale=scale)

    f = compile_cache.jit(local, static_argnames=("scale",))
    TRACES.clear()
    f(*_args(), scale=2.0)
    f(*_args(), scale=2.0)
    assert len(TRACES) == 1 and isinstance(f.jitted, type(jax.jit(local)))


def test_source_digest_covers_every_module_of_the_package(tmp_path, monkeypatch):
    """A stored program must not outlive an edit anywhere in the package (a stale loop program
    once ran after an edit outside util/): editing a module of another subpackage, or adding
    one, changes the digest; editing a non-Python file does not."""
    import shutil

    import vtcm_jax

    copy = tmp_path / "vtcm_jax"
    shutil.copytree(os.path.dirname(vtcm_jax.__file__), copy,
                    ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(compile_cache, "_package_root", lambda: str(copy))
    digest = compile_cache._source_digest.__wrapped__  # uncached
    seen = {digest()}
    (copy / "py.typed").write_text("edited")
    assert digest() in seen
    lifelong = copy / "loop" / "lifelong.py"
    lifelong.write_text(lifelong.read_text() + "\n# an edit\n")
    seen.add(digest())
    (copy / "render" / "new_module.py").write_text("X = 1\n")
    seen.add(digest())
    assert len(seen) == 3
