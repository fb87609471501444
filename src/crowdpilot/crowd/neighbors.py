"""Uniform-grid cell lists for fixed-radius neighbour search, batched over worlds.

Agents are binned into square cells of edge ``h`` (metres) on a grid anchored at ``origin``
with ``nx x ny`` cells. Cells are numbered row-major, ``c = iy * nx + ix``; points outside the
grid are clamped into the border cells (clamping is monotone and moves no two points more than
one cell apart, so the 3 x 3 stencil stays exact). With ``h`` larger than the interaction
cut-off, every pair closer than the cut-off lies in the same or adjacent cells, so a query
visits the 3 x 3 block around an agent's cell: cost ``O(N)`` at fixed density.

The list of one world is a counting sort (CSR layout):

* ``cell_start`` shape ``(nx * ny + 1,)``: agents of cell ``c`` are
  ``items[cell_start[c]:cell_start[c + 1]]`` (ascending slot index inside a cell);
* ``items`` shape ``(N,)``: slot indices sorted by cell (only the first ``n_active`` are used);
* ``cell_id`` shape ``(N,)``: the cell of each slot, -1 for inactive slots.

Pattern for a numba kernel that visits all neighbours ``j`` of ``i`` (see
:mod:`crowdpilot.crowd.social_force`)::

    build_world_cells(pos, active, x0, y0, h, nx, ny, cell_start, items, cell_id)
    ix, iy = cell_id[i] % nx, cell_id[i] // nx
    for gy in range(max(iy - 1, 0), min(iy + 2, ny)):
        for gx in range(max(ix - 1, 0), min(ix + 2, nx)):
            c = gy * nx + gx
            for k in range(cell_start[c], cell_start[c + 1]):
                j = items[k]  # test the distance, skip j == i

:func:`neighbor_pairs` is the plain NumPy-facing query (one world, all pairs ``i < j``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Relative amount by which grid cells are made larger than the cut-off so rounding in the
#: cell index computation can never put two points within the cut-off two cells apart.
CELL_SLACK = 1e-6


@njit(cache=True)
def cell_index(x: float, y: float, x0: float, y0: float, h: float, nx: int, ny: int) -> int:
    """Row-major cell number of point ``(x, y)`` (metres), clamped into the grid."""
    fx = (x - x0) / h
    fy = (y - y0) / h
    if fx < 0.0:
        ix = 0
    elif fx >= nx:
        ix = nx - 1
    else:
        ix = int(fx)
    if fy < 0.0:
        iy = 0
    elif fy >= ny:
        iy = ny - 1
    else:
        iy = int(fy)
    return iy * nx + ix


@njit(cache=True)
def build_world_cells(
    pos: FloatArray,
    active: BoolArray,
    x0: float,
    y0: float,
    h: float,
    nx: int,
    ny: int,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
) -> int:
    """Fill the cell list of one world in place (counting sort); returns the active count.

    Args:
        pos: Agent centres, shape ``(N, 2)``, metres.
        active: Slot mask, shape ``(N,)``.
        x0: Grid origin x, metres.
        y0: Grid origin y, metres.
        h: Cell edge, metres (> interaction cut-off).
        nx: Cells along x.
        ny: Cells along y.
        cell_start: Output, shape ``(nx * ny + 1,)``.
        items: Output, shape ``(N,)``.
        cell_id: Output, shape ``(N,)``; -1 for inactive slots.
    """
    n = pos.shape[0]
    ncell = nx * ny
    for c in range(ncell + 1):
        cell_start[c] = 0
    count = 0
    for i in range(n):
        if active[i]:
            c = cell_index(pos[i, 0], pos[i, 1], x0, y0, h, nx, ny)
            cell_id[i] = c
            cell_start[c] += 1
            count += 1
        else:
            cell_id[i] = -1
    # Inclusive prefix sums: cell_start[c] = end of cell c.
    acc = 0
    for c in range(ncell):
        acc += cell_start[c]
        cell_start[c] = acc
    cell_start[ncell] = acc
    # Reverse fill turns ends into starts and keeps slots ascending within a cell.
    for i in range(n - 1, -1, -1):
        c = cell_id[i]
        if c >= 0:
            cell_start[c] -= 1
            items[cell_start[c]] = i
    return count


@njit(cache=True)
def _build_batch(
    pos: FloatArray,
    active: BoolArray,
    x0: float,
    y0: float,
    h: float,
    nx: int,
    ny: int,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
) -> None:
    for b in range(pos.shape[0]):
        build_world_cells(pos[b], active[b], x0, y0, h, nx, ny, cell_start[b], items[b], cell_id[b])


def grid_shape(width: float, height: float, cutoff: float) -> tuple[float, int, int]:
    """Cell edge and grid size covering a ``width x height`` metre box for a cut-off.

    Returns:
        ``(h, nx, ny)`` with ``h = cutoff * (1 + CELL_SLACK)`` metres and at least one cell.
    """
    if not (math.isfinite(cutoff) and cutoff > 0):
        raise ValueError(f"cutoff must be a finite number > 0 metres, got {cutoff}")
    h = float(cutoff) * (1.0 + CELL_SLACK)
    nx = max(1, math.ceil(width / h))
    ny = max(1, math.ceil(height / h))
    return h, nx, ny


def build_cell_lists(
    positions: FloatArray,
    active: BoolArray,
    origin: tuple[float, float],
    cell_size: float,
    nx: int,
    ny: int,
) -> tuple[IntArray, IntArray, IntArray]:
    """Per-world cell lists for a batch of worlds.

    Args:
        positions: Agent centres, shape ``(B, N, 2)``, metres.
        active: Slot mask, shape ``(B, N)``.
        origin: Grid lower-left corner ``(x0, y0)``, metres.
        cell_size: Cell edge ``h``, metres; must exceed the cut-off used with the lists.
        nx: Cells along x (>= 1).
        ny: Cells along y (>= 1).

    Returns:
        ``(cell_start, items, cell_id)`` of shapes ``(B, nx*ny + 1)``, ``(B, N)``, ``(B, N)``
        (see the module docstring).
    """
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    act = np.ascontiguousarray(active, dtype=np.bool_)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (B, N, 2), got {pos.shape}")
    if act.shape != pos.shape[:2]:
        raise ValueError(f"active shape {act.shape} != {pos.shape[:2]}")
    if nx < 1 or ny < 1:
        raise ValueError(f"grid needs nx, ny >= 1, got {nx} x {ny}")
    if not cell_size > 0:
        raise ValueError(f"cell_size must be > 0 metres, got {cell_size}")
    b, n = act.shape
    cell_start = np.zeros((b, nx * ny + 1), dtype=np.int64)
    items = np.full((b, n), -1, dtype=np.int64)
    cell_id = np.full((b, n), -1, dtype=np.int64)
    _build_batch(
        pos,
        act,
        float(origin[0]),
        float(origin[1]),
        float(cell_size),
        int(nx),
        int(ny),
        cell_start,
        items,
        cell_id,
    )
    return cell_start, items, cell_id


@njit(cache=True)
def _pairs_world(
    pos: FloatArray,
    x0: float,
    y0: float,
    h: float,
    nx: int,
    ny: int,
    cutoff: float,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
    out: IntArray,
) -> int:
    """Write pairs ``i < j`` closer than ``cutoff`` into ``out`` (or count them if too small)."""
    c2 = cutoff * cutoff
    m = 0
    cap = out.shape[0]
    for i in range(pos.shape[0]):
        ci = cell_id[i]
        if ci < 0:
            continue
        ix = ci % nx
        iy = ci // nx
        for gy in range(max(iy - 1, 0), min(iy + 2, ny)):
            for gx in range(max(ix - 1, 0), min(ix + 2, nx)):
                c = gy * nx + gx
                for k in range(cell_start[c], cell_start[c + 1]):
                    j = items[k]
                    if j <= i:
                        continue
                    dx = pos[i, 0] - pos[j, 0]
                    dy = pos[i, 1] - pos[j, 1]
                    if dx * dx + dy * dy < c2:
                        if m < cap:
                            out[m, 0] = i
                            out[m, 1] = j
                        m += 1
    return m


def neighbor_pairs(positions: FloatArray, active: BoolArray, cutoff: float) -> IntArray:
    """All pairs of active agents whose centres are closer than ``cutoff`` (one world).

    Args:
        positions: Agent centres, shape ``(N, 2)``, metres.
        active: Slot mask, shape ``(N,)``.
        cutoff: Distance threshold, metres (> 0); a pair is returned when
            ``dx*dx + dy*dy < cutoff*cutoff``.

    Returns:
        ``(P, 2)`` int64 array of slot indices with ``i < j``, sorted by ``(i, j)``.

    >>> p = np.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0]])
    >>> neighbor_pairs(p, np.ones(3, bool), 1.0).tolist()
    [[0, 1]]
    """
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    act = np.ascontiguousarray(active, dtype=np.bool_)
    if pos.ndim != 2 or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (N, 2), got {pos.shape}")
    if act.shape != pos.shape[:1]:
        raise ValueError(f"active shape {act.shape} != ({pos.shape[0]},)")
    if not (math.isfinite(cutoff) and cutoff > 0):
        raise ValueError(f"cutoff must be a finite number > 0 metres, got {cutoff}")
    empty = np.zeros((0, 2), dtype=np.int64)
    n_active = int(act.sum())
    if n_active < 2:
        return empty
    if not np.all(np.isfinite(pos[act])):
        raise ValueError("positions of active agents contain NaN or inf")
    lo = pos[act].min(axis=0)
    hi = pos[act].max(axis=0)
    width, height = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    h, nx, ny = grid_shape(width, height, cutoff)
    # Sparse point sets: grow the cells so the grid stays O(N) in memory.
    max_cells = 4 * n_active + 16
    while nx * ny > max_cells:
        h *= 2.0
        nx = max(1, math.ceil(width / h))
        ny = max(1, math.ceil(height / h))
    cell_start, items, cell_id = build_cell_lists(
        pos[None], act[None], (float(lo[0]), float(lo[1])), h, nx, ny
    )
    args = (
        pos,
        float(lo[0]),
        float(lo[1]),
        h,
        nx,
        ny,
        float(cutoff),
        cell_start[0],
        items[0],
        cell_id[0],
    )
    out = np.empty((8 * n_active, 2), dtype=np.int64)
    m = _pairs_world(*args, out)
    if m > out.shape[0]:
        out = np.empty((m, 2), dtype=np.int64)
        _pairs_world(*args, out)
    pairs = out[:m]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return np.ascontiguousarray(pairs[order])
