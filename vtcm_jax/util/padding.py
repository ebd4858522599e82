"""Fixed capacities and padding: the one rule for every padded batch in the package.

Padding keeps shapes fixed so that a new size in the same bucket reuses a compiled program: a
cloud of 900 points and one of 1,000 both become 1,024 slots with a mask, and a batch of 5
interactions fills a chunk of 8 with copies of its last one. Host side (NumPy) except
:func:`pad_leading`, which works on any pytree of arrays.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

MIN_CAPACITY = 64  # smallest padded point capacity


def next_pow2(n: int) -> int:
    """The smallest power of two ``>= n`` (1 for ``n <= 1``)."""
    return 1 << max(int(n) - 1, 0).bit_length()


def capacity(n: int, *, minimum: int = MIN_CAPACITY) -> int:
    """Padded capacity for ``n`` items: the next power of two, at least ``minimum``."""
    return max(int(minimum), next_pow2(n))


def stack_rows(arrays) -> np.ndarray:
    """``np.stack(arrays)``, without a copy where they are consecutive rows of one array (a
    chunk's images, as the reader processes leave them in a slab: :mod:`vtcm_jax.io.slab`):
    that array's slice is returned instead."""
    a0 = arrays[0]
    base = getattr(a0, "base", None)
    if (isinstance(base, np.ndarray) and base.ndim == a0.ndim + 1 and base.shape[1:] == a0.shape
            and base.dtype == a0.dtype and base.strides[1:] == a0.strides
            and all(getattr(a, "base", None) is base for a in arrays)):
        step, at = base.strides[0], base.__array_interface__["data"][0]
        addr = [a.__array_interface__["data"][0] - at for a in arrays]
        i0 = addr[0] // step if step > 0 else -1
        if (step > 0 and addr == [(i0 + k) * step for k in range(len(arrays))]
                and 0 <= i0 and i0 + len(arrays) <= base.shape[0]):
            return base[i0 : i0 + len(arrays)]
    return np.stack(arrays)


def pad_leading(tree, n: int):
    """Pad the leading axis of every leaf of ``tree`` to ``n`` by repeating its last element
    (padding lanes compute a copy of real work, so they never produce NaN); ``n`` must not be
    smaller than the current length."""
    m = jax.tree.leaves(tree)[0].shape[0]
    if m == n:
        return tree
    return jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], n - m, axis=0)]), tree)


def pad_to_multiple(tree, multiple: int):
    """:func:`pad_leading` to the next multiple of ``multiple``; returns ``(tree, n_real)``
    (drop the padding with ``x[:n_real]``)."""
    n = jax.tree.leaves(tree)[0].shape[0]
    return pad_leading(tree, n + (-n) % multiple), n


def fixed_size_cloud(points, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """One cloud in exactly ``n`` slots: ``(points [n, 3], mask [n])``, a uniform random subset
    (from the NumPy generator ``rng``) when it has more points, zero padding when fewer."""
    pts = np.asarray(points, np.float32)
    if len(pts) > n:
        pts = pts[rng.choice(len(pts), n, replace=False)]
    out = np.zeros((n, 3), np.float32)
    out[: len(pts)] = pts
    return out, np.arange(n) < len(pts)
