"""vtcm_jax.io.slab and the re-estimation readers that write into it."""

import os
import subprocess
import sys

import numpy as np
import pytest

from vtcm_jax.io import slab


def test_rows_written_by_another_process_read_back_and_the_file_goes(tmp_path, monkeypatch):
    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path))
    s = slab.create_slab((3, 2, 4))
    rows = np.arange(24, dtype=np.float32).reshape(3, 2, 4)
    code = ("import sys, numpy as np; from vtcm_jax.io import slab; "
            f"s = slab.Slab({s.path!r}, (3, 2, 4), 'float32'); "
            "rows = np.arange(24, dtype=np.float32).reshape(3, 2, 4); "
            "assert slab.write_slab_row(s, 2, rows[2]) and slab.write_slab_row(s, 0, rows[0]); "
            "assert not slab.write_slab_row(s, 1, rows[1].astype(np.float64))")  # wrong dtype
    subprocess.run([sys.executable, "-c", code], check=True)
    out = slab.read_slab(s)
    np.testing.assert_array_equal(out[[0, 2]], rows[[0, 2]])
    np.testing.assert_array_equal(out[1], 0)  # never written
    assert not os.path.exists(s.path)  # removed once mapped
    assert not slab.write_slab_row(s, 1, rows[1])  # the parent gave up on it: nothing written


def test_no_ram_disk_or_empty_shape_means_no_slab(tmp_path, monkeypatch):
    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path / "missing"))
    assert slab.create_slab((2, 3)) is None
    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path))
    assert slab.create_slab((0, 3)) is None and slab.create_slab(()) is None


def test_a_ram_disk_without_room_means_no_slab_and_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path))

    def full(fd, offset, length):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    assert slab.create_slab((256, 50, 4096)) is None
    assert os.listdir(tmp_path) == []


def test_stale_slabs_of_dead_processes_are_removed(tmp_path, monkeypatch):
    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{slab.SLAB_PREFIX}{dead.pid}-x"
    live = tmp_path / f"{slab.SLAB_PREFIX}{os.getpid()}-y"
    other = tmp_path / "someone-else"
    for p in (stale, live, other):
        p.write_bytes(b"0")
    slab.remove_stale_slabs()
    assert not stale.exists() and live.exists() and other.exists()


@pytest.mark.parametrize("ram", [True, False])
def test_reader_processes_give_what_this_process_reads(tmp_path, monkeypatch, ram):
    from tests.logfactory import make_log
    from vtcm_jax.io import logs as L
    from vtcm_jax.pipelines import reestimate as R

    monkeypatch.setattr(slab, "SLAB_DIR", str(tmp_path) if ram else str(tmp_path / "none"))
    rng = np.random.default_rng(0)
    paths = []
    for i, steps in enumerate((4, 4, 6)):  # the third does not fit the slab's rows
        it = make_log(i, steps=steps)
        it = it._replace(images=rng.random(it.images.shape).astype(np.float32))
        paths.append(L.write_interaction(str(tmp_path / f"l{i}.h5"), it))
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    items = [(str(i), str(p)) for i, p in enumerate([*paths, bad])]
    here = [R._read_checked(p) for _, p in items]
    reads, read = [], slab.read_slab
    monkeypatch.setattr(slab, "read_slab", lambda s: reads.append(s) or read(s))
    with R._Reader(1, 2, len(items)) as reader:
        there = reader.submit(items).result()
    assert len(reads) == int(ram)  # the slab was used where there is a RAM disk
    for (it0, o0, n0, e0), (it1, o1, n1, e1) in zip(here, there, strict=True):
        assert (n0, e0) == (n1, e1)
        assert (it0 is None) == (it1 is None)
        if o0 is None:
            assert o1 is None and e1 and "bad.h5" in e1
            continue
        for a, b in zip(o0, o1, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not [f for f in os.listdir(tmp_path) if f.startswith(slab.SLAB_PREFIX)]
