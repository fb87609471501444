"""A* and Dijkstra on the (cell, heading) lattice with learned transition costs.

Costs are ``cost[s, a] = theta . f(s, a)`` (see :mod:`crowdpilot.irl.features`), clipped below
to a positive ``floor`` so every move costs something. The A* heuristic is
``h(s) = heuristic_weight * octile_distance(cell(s), goal)`` in metres; it is admissible when
``heuristic_weight * length(s, a) <= cost(s, a)`` for every move, e.g. ``heuristic_weight =
theta_distance`` with all weights >= 0 and the ``distance`` feature present (the default
``heuristic_weight`` of :func:`astar` is ``floor / cell_size``, always admissible). The goal is
a cell: any heading there ends the search. Replanning (each time the robot enters a new cell)
is the caller's job.

Tie-breaking: on an 8-connected lattice many paths have exactly the same cost (every octile
path between two cells in open space has the same length), and the heap order then picks one
arbitrarily, often a path that runs far from the straight line. With ``tie_break > 0``
(default ``1e-6``) every move additionally costs ``tie_break * c_min * dev / dev_max``, where
``dev`` is the distance (metres) of the entered cell's centre from the straight segment
joining the start cell and the goal cell, ``dev_max`` the grid diagonal and ``c_min`` the
smallest valid move cost. This is a lexicographic secondary criterion: among paths whose costs
differ by less than ``tie_break * c_min`` per move it prefers the one closest to the straight
line; it never makes a path's primary cost worse by more than that. The reported
:attr:`Plan.cost` is the primary cost only. ``tie_break = 0`` restores the plain search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from crowdpilot.heap import heap_pop, heap_push
from crowdpilot.irl.lattice import FloatArray, IntArray, Lattice


class UnreachableGoalError(ValueError):
    """No admissible path joins the start and the goal."""


@njit(cache=True)
def _search(
    nxt: NDArray[np.int32],
    prev: NDArray[np.int32],
    cost: FloatArray,
    sources: NDArray[np.int64],
    target: NDArray[np.bool_],
    heur: FloatArray,
    reverse: bool,
    stop_at_target: bool,
) -> tuple[FloatArray, NDArray[np.int64], int]:
    """Label-setting search; returns (dist, parent state, first target settled or -1)."""
    n_s, n_a = nxt.shape
    dist = np.full(n_s, np.inf)
    parent = np.full(n_s, -1, dtype=np.int64)
    done = np.zeros(n_s, dtype=np.bool_)
    cap = n_s * n_a + sources.shape[0] + 1
    keys = np.empty(cap)
    vals = np.empty(cap, dtype=np.int64)
    n = 0
    for s in sources:
        dist[s] = 0.0
        n = heap_push(keys, vals, n, heur[s], s)
    while n > 0:
        _, s, n = heap_pop(keys, vals, n)
        if done[s]:
            continue
        done[s] = True
        if stop_at_target and target[s]:
            return dist, parent, s
        ds = dist[s]
        for a in range(n_a):
            if reverse:
                j = prev[s, a]
                if j < 0:
                    continue
                c = cost[j, a]
            else:
                j = nxt[s, a]
                if j < 0:
                    continue
                c = cost[s, a]
            nd = ds + c
            if nd < dist[j]:
                dist[j] = nd
                parent[j] = s
                n = heap_push(keys, vals, n, nd + heur[j], j)
    return dist, parent, -1


def _check_cost(lattice: Lattice, cost: object, floor: float) -> FloatArray:
    c = np.asarray(cost, dtype=np.float64)
    if c.shape != lattice.nxt.shape:
        raise ValueError(f"cost must have shape {lattice.nxt.shape}, got {c.shape}")
    valid = lattice.nxt >= 0
    if np.any(np.isnan(c[valid])) or np.any(c[valid] < 0):
        raise ValueError("costs of valid moves must be >= 0 and not NaN")
    if not floor >= 0:
        raise ValueError(f"floor must be >= 0, got {floor}")
    return np.ascontiguousarray(np.where(valid, np.maximum(c, floor), np.inf))


def cost_to_go(lattice: Lattice, cost: object, goal: tuple[int, int]) -> FloatArray:
    """Cheapest cost from every state to the goal cell (reverse Dijkstra), ``(S,)``.

    ``+inf`` where the goal is unreachable. Raises ValueError if the goal is blocked.
    """
    c = _check_cost(lattice, cost, 0.0)
    src = lattice.goal_states(goal)
    zero = np.zeros(lattice.num_states)
    dist, _, _ = _search(
        lattice.nxt, lattice.prev, c, src, np.zeros(lattice.num_states, bool), zero, True, False
    )
    return dist


@dataclass(frozen=True)
class Plan:
    """A planned path.

    Attributes:
        states: ``(L+1,)`` lattice states from the start to a goal-cell state.
        cost: Total cost (sum of floored move costs).
        expanded: Number of states settled by the search.
    """

    states: IntArray
    cost: float
    expanded: int


def line_deviation(lattice: Lattice, start: tuple[int, int], goal: tuple[int, int]) -> FloatArray:
    """Distance (metres) of every cell centre from the segment start -> goal, ``(ny, nx)``.

    Args:
        lattice: The lattice (its shape and cell size are used).
        start: Start cell ``(iy, ix)``.
        goal: Goal cell ``(iy, ix)``.
    """
    ny, nx = lattice.shape
    iy, ix = np.meshgrid(
        np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij"
    )
    ay, ax = float(start[0]), float(start[1])
    by, bx = float(goal[0]), float(goal[1])
    dy, dx = by - ay, bx - ax
    n2 = dy * dy + dx * dx
    if n2 == 0.0:
        t = np.zeros_like(iy)
    else:
        t = np.clip(((iy - ay) * dy + (ix - ax) * dx) / n2, 0.0, 1.0)
    d = np.hypot(iy - (ay + t * dy), ix - (ax + t * dx))
    return np.asarray(d * lattice.cell_size)


def _tie_costs(
    lattice: Lattice, c: FloatArray, start_cell: tuple[int, int], goal: tuple[int, int], eps: float
) -> FloatArray:
    """Costs with the straight-line tie-break added to every valid move (see module doc)."""
    valid = np.isfinite(c)
    if eps == 0.0 or not valid.any():
        return c
    c_min = float(c[valid].min())
    if c_min <= 0.0:
        return c
    ny, nx = lattice.shape
    dev_max = math.hypot(ny, nx) * lattice.cell_size
    dev = np.repeat(line_deviation(lattice, start_cell, goal).ravel(), 8)
    extra = (eps * c_min / dev_max) * dev[np.maximum(lattice.nxt, 0)]
    return np.ascontiguousarray(np.where(valid, c + extra, np.inf))


def _plan(
    lattice: Lattice,
    cost: object,
    start: int,
    goal: tuple[int, int],
    heuristic_weight: float,
    floor: float,
    tie_break: float = 0.0,
) -> Plan:
    if not (math.isfinite(tie_break) and 0.0 <= tie_break <= 1e-2):
        raise ValueError(f"tie_break must be in [0, 0.01], got {tie_break}")
    c = _check_cost(lattice, cost, floor)
    target = lattice.goal_mask(goal)  # raises for a blocked goal
    start = int(start)
    if not 0 <= start < lattice.num_states:
        raise ValueError(f"start state {start} out of range")
    iy, ix, _ = lattice.decode(start)
    if lattice.blocked[int(iy), int(ix)]:
        raise ValueError(f"start cell ({int(iy)}, {int(ix)}) is inside an obstacle")
    if heuristic_weight < 0 or not math.isfinite(heuristic_weight):
        raise ValueError("heuristic_weight must be finite and >= 0")
    heur = heuristic_weight * lattice.octile_distance(goal)
    search_cost = _tie_costs(lattice, c, (int(iy), int(ix)), goal, float(tie_break))
    dist, parent, hit = _search(
        lattice.nxt, lattice.prev, search_cost, np.array([start]), target, heur, False, True
    )
    if hit < 0:
        raise UnreachableGoalError(f"goal cell {tuple(goal)} is unreachable from state {start}")
    path = [hit]
    while path[-1] != start:
        path.append(int(parent[path[-1]]))
    states = np.array(path[::-1], dtype=np.int64)
    if search_cost is c:
        total = float(dist[hit])
    else:
        acts = np.argmax(lattice.nxt[states[:-1]] == states[1:, None], axis=1)
        total = float(c[states[:-1], acts].sum())
    return Plan(states, total, int(np.isfinite(dist).sum()))


def astar(
    lattice: Lattice,
    cost: object,
    start: int,
    goal: tuple[int, int],
    heuristic_weight: float | None = None,
    floor: float = 1e-6,
    tie_break: float = 1e-6,
) -> Plan:
    """A* from a start state to a goal cell.

    Args:
        lattice: The lattice.
        cost: ``(S, A)`` move costs (>= 0; invalid moves are ignored).
        start: Start state index.
        goal: Goal cell ``(iy, ix)``.
        heuristic_weight: Cost per metre of the octile heuristic (e.g. ``theta_distance``);
            default ``floor / cell_size`` (admissible for any costs).
        floor: Lower bound applied to every move cost.
        tie_break: Relative weight of the straight-line tie-break (module docstring), in
            ``[0, 0.01]``; 0 disables it.

    Raises:
        ValueError: bad shapes, negative costs, goal or start in an obstacle, bad tie_break.
        UnreachableGoalError: no path exists.
    """
    if heuristic_weight is None:
        heuristic_weight = floor / lattice.cell_size
    return _plan(lattice, cost, start, goal, float(heuristic_weight), floor, tie_break)


def dijkstra(
    lattice: Lattice,
    cost: object,
    start: int,
    goal: tuple[int, int],
    floor: float = 1e-6,
    tie_break: float = 1e-6,
) -> Plan:
    """Dijkstra (A* with a zero heuristic); same arguments and errors as :func:`astar`."""
    return _plan(lattice, cost, start, goal, 0.0, floor, tie_break)
