"""util.padding.stack_rows: np.stack, without the copy where the arrays are consecutive rows of
one array (a slab's memory map)."""

import numpy as np

from vtcm_jax.util.padding import stack_rows


def test_consecutive_rows_of_a_memory_map_are_its_slice(tmp_path):
    path = tmp_path / "slab"
    mm = np.memmap(path, dtype=np.float32, mode="w+", shape=(6, 3, 4))
    mm[:] = np.arange(mm.size, dtype=np.float32).reshape(mm.shape)
    mm.flush()
    rows = np.memmap(path, dtype=np.float32, mode="r", shape=(6, 3, 4))
    got = stack_rows([rows[i] for i in range(1, 5)])
    np.testing.assert_array_equal(got, np.stack([rows[i] for i in range(1, 5)]))
    assert np.shares_memory(got, rows)  # no copy


def test_anything_else_is_copied_as_np_stack():
    base = np.arange(60, dtype=np.float32).reshape(5, 3, 4)
    cases = [[base[0], base[2]],  # a gap
             [base[1], base[0]],  # out of order
             [base[0], base[0]],  # a repeat (a chunk padded with copies of its first log)
             [base[0], base[1].copy()],  # another array
             [base[0, :, :2], base[1, :, :2]],  # not whole rows
             [base[::2][0], base[::2][1]],  # rows of a strided view: consecutive in it
             [np.float32(1), np.float32(2)]]  # scalars
    for arrs in cases:
        got = stack_rows(arrs)
        np.testing.assert_array_equal(got, np.stack(arrs))
    assert not np.shares_memory(stack_rows(cases[0]), base)
    assert not np.shares_memory(stack_rows(cases[2]), base)
