"""Array-backed binary min-heap for numba kernels (fast marching, A*, Dijkstra).

The heap is two preallocated arrays, ``keys`` (float64) and ``items`` (int64), plus a size that
the caller threads through: ``size = heap_push(keys, items, size, key, item)`` and
``key, item, size = heap_pop(keys, items, size)``. No decrease-key: callers push duplicates and
skip stale entries when popped (lazy deletion). Capacity is the arrays' length.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True)
def heap_push(
    keys: NDArray[np.float64], items: NDArray[np.int64], size: int, key: float, item: int
) -> int:
    """Insert ``(key, item)``; returns the new size."""
    i = size
    keys[i] = key
    items[i] = item
    while i > 0:
        parent = (i - 1) // 2
        if keys[parent] <= keys[i]:
            break
        keys[parent], keys[i] = keys[i], keys[parent]
        items[parent], items[i] = items[i], items[parent]
        i = parent
    return size + 1


@njit(cache=True)
def heap_pop(
    keys: NDArray[np.float64], items: NDArray[np.int64], size: int
) -> tuple[float, int, int]:
    """Remove the smallest entry; returns ``(key, item, new_size)``."""
    key = keys[0]
    item = items[0]
    size -= 1
    keys[0] = keys[size]
    items[0] = items[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        child = left
        if left + 1 < size and keys[left + 1] < keys[left]:
            child = left + 1
        if keys[i] <= keys[child]:
            break
        keys[child], keys[i] = keys[i], keys[child]
        items[child], items[i] = items[i], items[child]
        i = child
    return key, item, size
