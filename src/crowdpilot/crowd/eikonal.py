"""Anisotropic fast-marching eikonal solver on a uniform grid (Continuum Crowds, Sec. 3.7).

Solves ``||grad phi|| = C`` where the unit cost ``C`` depends on the direction of travel: each
cell ``M`` has four costs ``C[M -> d]`` (cost per metre of leaving ``M`` through its face ``d``
towards the neighbour in direction ``d``). ``phi`` is 0 on goal cells and grows away from them;
``phi(x)`` is the cost (cost units x metres) of the cheapest path from ``x`` to the goal.

Conventions (shared with :mod:`crowdpilot.world.map`):

* Grids are indexed ``[iy, ix]`` with ``y`` up. Directions are ordered
  ``E, N, W, S = 0, 1, 2, 3``: ``E`` is ``+x`` (neighbour ``[iy, ix + 1]``), ``N`` is ``+y``
  (``[iy + 1, ix]``), ``W`` is ``-x`` (``[iy, ix - 1]``) and ``S`` is ``-y`` (``[iy - 1, ix]``).
* ``cost[d, iy, ix]`` is the cost per metre of moving *from* cell ``[iy, ix]`` *towards* its
  neighbour in direction ``d`` (the paper's ``C_{M -> d}``). A person at ``M`` who walks east
  pays ``cost[E, M]``; ``phi[M] = phi[E-neighbour] + h * cost[E, M]`` in one dimension.

Discretisation (upwind, first order, Treuille et al. 2006): at cell ``M`` pick per axis the
*known* neighbour ``m`` minimising ``phi_m + h C_{M->m}``, then solve
``((phi_M - phi_mx) / (h C_x))^2 + ((phi_M - phi_my) / (h C_y))^2 = 1`` for the larger root.
With one usable axis, ``phi_M = phi_m + h C_{M->m}``. If the discriminant is negative or the
root violates the upwind condition (``phi_M < max(phi_mx, phi_my)``), fall back to
``min(phi_mx + h C_x, phi_my + h C_y)``. Fast marching visits cells in increasing ``phi`` with
a binary min-heap stored in arrays (lazy deletion instead of decrease-key), ``O(M log M)``.

>>> import numpy as np
>>> cost = np.ones((4, 1, 5))
>>> goal = np.zeros((1, 5), dtype=bool); goal[0, 0] = True
>>> solve_eikonal(cost, goal, np.zeros((1, 5), dtype=bool), cell_size=0.5)
array([[0. , 0.5, 1. , 1.5, 2. ]])
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from crowdpilot.heap import heap_pop, heap_push

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Direction indices into the leading axis of ``(4, ny, nx)`` face arrays.
E, N, W, S = 0, 1, 2, 3
#: Neighbour offsets ``(dy, dx)`` per direction ``E, N, W, S``.
DIRECTION_OFFSETS: tuple[tuple[int, int], ...] = ((0, 1), (1, 0), (0, -1), (-1, 0))


@njit(cache=True)
def _axis_candidate(
    phi: FloatArray,
    known: BoolArray,
    cost: FloatArray,
    iy: int,
    ix: int,
    d0: int,
    d1: int,
    h: float,
) -> tuple[float, float, float]:
    """Best known neighbour along one axis (directions ``d0``, ``d1``).

    Returns ``(phi_m, h * C_{M->m}, phi_m + h * C_{M->m})``; all ``inf`` if none is usable.
    """
    ny, nx = phi.shape
    best_phi = np.inf
    best_c = np.inf
    best = np.inf
    for d in (d0, d1):
        if d == 0:
            jy, jx = iy, ix + 1
        elif d == 1:
            jy, jx = iy + 1, ix
        elif d == 2:
            jy, jx = iy, ix - 1
        else:
            jy, jx = iy - 1, ix
        if jy < 0 or jy >= ny or jx < 0 or jx >= nx or not known[jy, jx]:
            continue
        c = h * cost[d, iy, ix]
        v = phi[jy, jx] + c
        if v < best:
            best = v
            best_phi = phi[jy, jx]
            best_c = c
    return best_phi, best_c, best


@njit(cache=True)
def _upwind_update(
    phi: FloatArray, known: BoolArray, cost: FloatArray, iy: int, ix: int, h: float
) -> float:
    """Tentative ``phi`` at ``[iy, ix]`` from its known neighbours (paper's quadratic)."""
    px, cx, bx = _axis_candidate(phi, known, cost, iy, ix, 0, 2, h)
    py, cy, by = _axis_candidate(phi, known, cost, iy, ix, 1, 3, h)
    if not np.isfinite(bx):
        return by
    if not np.isfinite(by):
        return bx
    fallback = min(bx, by)
    if cx <= 0.0 or cy <= 0.0:
        return fallback
    # Solve ax d^2 + ay (d - delta)^2 = 1 for d = phi_M - px (stable relative form).
    ax = 1.0 / (cx * cx)
    ay = 1.0 / (cy * cy)
    a = ax + ay
    delta = py - px
    disc = a - ax * ay * delta * delta
    if disc < 0.0:
        return fallback
    root = px + (ay * delta + np.sqrt(disc)) / a
    if root < max(px, py):
        return fallback
    return root


@njit(cache=True)
def _fast_march(cost: FloatArray, goal: BoolArray, blocked: BoolArray, h: float) -> FloatArray:
    """Fast marching from the goal cells; see :func:`solve_eikonal`."""
    ny, nx = goal.shape
    n = ny * nx
    phi = np.full((ny, nx), np.inf)
    known = np.zeros((ny, nx), dtype=np.bool_)
    capacity = 5 * n + 1  # goals + at most 4 pushes per accepted cell
    keys = np.empty(capacity)
    items = np.empty(capacity, dtype=np.int64)
    size = 0
    for iy in range(ny):
        for ix in range(nx):
            if goal[iy, ix] and not blocked[iy, ix]:
                phi[iy, ix] = 0.0
                size = heap_push(keys, items, size, 0.0, iy * nx + ix)
    while size > 0:
        key, item, size = heap_pop(keys, items, size)
        iy = item // nx
        ix = item - iy * nx
        if known[iy, ix] or key > phi[iy, ix]:
            continue  # stale entry (lazy deletion)
        known[iy, ix] = True
        for d in range(4):
            if d == 0:
                jy, jx = iy, ix + 1
            elif d == 1:
                jy, jx = iy + 1, ix
            elif d == 2:
                jy, jx = iy, ix - 1
            else:
                jy, jx = iy - 1, ix
            if jy < 0 or jy >= ny or jx < 0 or jx >= nx:
                continue
            if known[jy, jx] or blocked[jy, jx]:
                continue
            v = _upwind_update(phi, known, cost, jy, jx, h)
            if v < phi[jy, jx]:
                phi[jy, jx] = v
                size = heap_push(keys, items, size, v, jy * nx + jx)
    return phi


def solve_eikonal(
    cost: FloatArray, goal_mask: BoolArray, blocked: BoolArray, cell_size: float
) -> FloatArray:
    """Potential ``phi`` with ``||grad phi|| = C`` (anisotropic), 0 on the goal cells.

    Args:
        cost: Unit costs, shape ``(4, ny, nx)``, order ``E, N, W, S``; ``cost[d, iy, ix]`` is
            the cost per metre of leaving cell ``[iy, ix]`` towards its neighbour in direction
            ``d`` (see the module docstring). Must be ``>= 0``; ``inf`` forbids that move.
        goal_mask: ``(ny, nx)`` bool, cells with ``phi = 0`` (blocked goal cells are ignored).
        blocked: ``(ny, nx)`` bool, impassable cells (``phi = inf``, never used as upwind
            neighbours). Cells outside the grid behave as blocked.
        cell_size: Cell edge ``h``, metres, > 0.

    Returns:
        ``phi``, shape ``(ny, nx)``, in cost units times metres; ``inf`` in blocked cells and
        in cells that cannot reach a goal cell (everything ``inf`` if there is no goal cell).

    Raises:
        ValueError: on wrong shapes, a non-positive ``cell_size`` or NaN / negative costs.
    """
    c = np.ascontiguousarray(cost, dtype=np.float64)
    g = np.ascontiguousarray(goal_mask, dtype=np.bool_)
    b = np.ascontiguousarray(blocked, dtype=np.bool_)
    if g.ndim != 2:
        raise ValueError(f"goal_mask must have shape (ny, nx), got {g.shape}")
    if b.shape != g.shape:
        raise ValueError(f"blocked shape {b.shape} != goal_mask shape {g.shape}")
    if c.shape != (4, *g.shape):
        raise ValueError(f"cost must have shape (4, ny, nx) = {(4, *g.shape)}, got {c.shape}")
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size must be a finite number > 0 metres, got {cell_size}")
    if np.isnan(c).any() or (c < 0).any():
        raise ValueError("cost must be >= 0 (inf allowed) and contain no NaN")
    return np.asarray(_fast_march(c, g, b, float(cell_size)))
