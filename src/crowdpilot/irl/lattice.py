"""State lattice for navigation IRL: grid cell x 8 headings, sparse deterministic moves.

Conventions (shared with :class:`crowdpilot.world.map.Grid`):

* The blocked mask has shape ``(ny, nx)`` and is indexed ``[iy, ix]``; ``iy`` grows with y (north).
* Heading ``o`` in ``0..7`` points at angle ``o * 45`` degrees from +x (counter-clockwise):
  0 = east, 1 = north-east, 2 = north, ..., 7 = south-east. Offsets are :data:`HEADING_DX`,
  :data:`HEADING_DY` (cells).
* State index ``s = (iy * nx + ix) * 8 + o``; ``S = ny * nx * 8``.
* Action ``a`` turns by ``turns[a] * 45`` degrees and then moves one cell along the *new* heading,
  so the entered state's heading is the direction of the move. Default turns: straight, +-45 and
  +-90 degrees (reversals and 135-degree turns are forbidden to suppress zig-zags).
* A move is invalid (``nxt == -1``) if it leaves the grid, enters a blocked cell, starts from a
  blocked cell or (unless ``corner_cutting``) is diagonal past a blocked orthogonal neighbour.

Only the sparse successor table ``nxt: int32[S, A]`` and its inverse ``prev: int32[S, A]``
(``prev[s', a]`` is the unique ``s`` with ``nxt[s, a] == s'``) are stored; there is never a dense
``S x S`` transition tensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import NDArray

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

NUM_HEADINGS = 8
HEADING_DX = np.array([1, 1, 0, -1, -1, -1, 0, 1], dtype=np.int64)
HEADING_DY = np.array([0, 1, 1, 1, 0, -1, -1, -1], dtype=np.int64)
#: Unit vector of every heading, shape ``(8, 2)`` as ``(x, y)``.
HEADING_UNIT = np.stack(
    [np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], axis=-1
)
DEFAULT_TURNS: tuple[int, ...] = (0, 1, -1, 2, -2)


@njit(cache=True)
def _build_tables(
    blocked: NDArray[np.bool_], turns: NDArray[np.int64], corner_cutting: bool
) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    ny, nx = blocked.shape
    na = turns.shape[0]
    n_states = ny * nx * 8
    nxt = np.full((n_states, na), -1, dtype=np.int32)
    prev = np.full((n_states, na), -1, dtype=np.int32)
    dxs = np.array([1, 1, 0, -1, -1, -1, 0, 1])
    dys = np.array([0, 1, 1, 1, 0, -1, -1, -1])
    for iy in range(ny):
        for ix in range(nx):
            if blocked[iy, ix]:
                continue
            for o in range(8):
                s = (iy * nx + ix) * 8 + o
                for a in range(na):
                    o2 = (o + turns[a]) % 8
                    jy = iy + dys[o2]
                    jx = ix + dxs[o2]
                    if jy < 0 or jy >= ny or jx < 0 or jx >= nx or blocked[jy, jx]:
                        continue
                    diagonal = o2 % 2 == 1
                    if diagonal and not corner_cutting and (blocked[jy, ix] or blocked[iy, jx]):
                        continue
                    t = (jy * nx + jx) * 8 + o2
                    nxt[s, a] = t
                    prev[t, a] = s
    return nxt, prev


@njit(cache=True)
def _path_actions(nxt: NDArray[np.int32], s: NDArray[np.int64]) -> tuple[NDArray[np.int64], int]:
    """First action joining each pair of consecutive states; (actions, first bad step or -1)."""
    n = s.shape[0] - 1
    acts = np.zeros(max(n, 0), dtype=np.int64)
    for k in range(n):
        found = False
        for a in range(nxt.shape[1]):
            if nxt[s[k], a] == s[k + 1]:
                acts[k] = a
                found = True
                break
        if not found:
            return acts, k
    return acts, -1


@dataclass(frozen=True, eq=False)
class Lattice:
    """Deterministic (cell, heading) lattice built from a blocked mask.

    Attributes:
        blocked: ``(ny, nx)`` bool, True for obstacle cells.
        cell_size: Cell edge ``h`` in metres (> 0).
        turns: Allowed turns per action in units of 45 degrees, values in ``-3..4``, distinct.
        corner_cutting: Allow diagonal moves that squeeze past a blocked orthogonal neighbour.
        nxt: ``int32[S, A]`` successor state, -1 when the move is invalid.
        prev: ``int32[S, A]`` predecessor: ``prev[t, a] = s`` iff ``nxt[s, a] = t``, else -1.
        length: ``float64[S, A]`` move length in metres (``h`` or ``sqrt(2) h``), 0 if invalid.
    """

    blocked: BoolArray
    cell_size: float = 0.5
    turns: tuple[int, ...] = DEFAULT_TURNS
    corner_cutting: bool = False
    nxt: NDArray[np.int32] = field(init=False, repr=False)
    prev: NDArray[np.int32] = field(init=False, repr=False)
    length: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        """Validate the parameters and build the sparse tables."""
        blocked = np.ascontiguousarray(np.asarray(self.blocked, dtype=bool))
        if blocked.ndim != 2 or blocked.size == 0:
            raise ValueError(f"blocked must be a non-empty (ny, nx) mask, got {blocked.shape}")
        if not (math.isfinite(self.cell_size) and self.cell_size > 0):
            raise ValueError(f"cell_size must be a finite number > 0, got {self.cell_size}")
        turns = tuple(int(t) for t in self.turns)
        if not turns or len(set(turns)) != len(turns) or any(t < -3 or t > 4 for t in turns):
            raise ValueError(f"turns must be distinct integers in -3..4, got {self.turns}")
        object.__setattr__(self, "blocked", blocked)
        object.__setattr__(self, "turns", turns)
        nxt, prev = _build_tables(blocked, np.array(turns, dtype=np.int64), self.corner_cutting)
        heading = (np.arange(8)[:, None] + np.array(turns)[None, :]) % 8  # (8, A)
        step = np.where(heading % 2 == 1, math.sqrt(2.0), 1.0) * self.cell_size
        length = np.tile(step, (self.blocked.shape[0] * self.blocked.shape[1], 1))
        length = np.where(nxt >= 0, length, 0.0)
        object.__setattr__(self, "nxt", nxt)
        object.__setattr__(self, "prev", prev)
        object.__setattr__(self, "length", length)

    @classmethod
    def from_grid(cls, grid: object, **kwargs: object) -> Lattice:
        """Build from a :class:`crowdpilot.world.map.Grid` (uses its mask and cell size)."""
        return cls(np.asarray(grid.blocked), float(grid.cell_size), **kwargs)  # type: ignore[attr-defined,arg-type]

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(ny, nx)``."""
        return (int(self.blocked.shape[0]), int(self.blocked.shape[1]))

    @property
    def num_states(self) -> int:
        """``S = ny * nx * 8``."""
        return int(self.nxt.shape[0])

    @property
    def num_actions(self) -> int:
        """``A = len(turns)``."""
        return int(self.nxt.shape[1])

    def state_index(self, iy: object, ix: object, heading: object) -> IntArray:
        """State index of cell ``(iy, ix)`` with ``heading`` (broadcasting integer arrays)."""
        ny, nx = self.shape
        iy_, ix_, o_ = (np.asarray(v, dtype=np.int64) for v in (iy, ix, heading))
        if np.any((iy_ < 0) | (iy_ >= ny) | (ix_ < 0) | (ix_ >= nx) | (o_ < 0) | (o_ > 7)):
            raise ValueError("cell or heading out of range")
        return np.asarray((iy_ * nx + ix_) * 8 + o_)

    def decode(self, states: object) -> tuple[IntArray, IntArray, IntArray]:
        """Inverse of :meth:`state_index`: ``(iy, ix, heading)`` arrays."""
        s = np.asarray(states, dtype=np.int64)
        nx = self.shape[1]
        cell = s // 8
        return cell // nx, cell % nx, s % 8

    def goal_states(self, goal: tuple[int, int]) -> IntArray:
        """The 8 states of goal cell ``(iy, ix)``; raises ValueError if it is blocked/outside."""
        iy, ix = (int(goal[0]), int(goal[1]))
        ny, nx = self.shape
        if not (0 <= iy < ny and 0 <= ix < nx):
            raise ValueError(f"goal cell {goal} is outside the {ny}x{nx} grid")
        if self.blocked[iy, ix]:
            raise ValueError(f"goal cell {goal} is inside an obstacle")
        return np.asarray((iy * nx + ix) * 8 + np.arange(8), dtype=np.int64)

    def goal_mask(self, goal: tuple[int, int]) -> BoolArray:
        """``(S,)`` bool, True on the 8 states of the goal cell."""
        mask = np.zeros(self.num_states, dtype=bool)
        mask[self.goal_states(goal)] = True
        return mask

    def actions_of(self, states: object) -> IntArray:
        """Action indices of a state path, shape ``(L,)`` for ``L + 1`` states.

        Raises:
            ValueError: if two consecutive states are not joined by a valid action.
        """
        s = np.asarray(states, dtype=np.int64)
        if s.ndim != 1 or s.size < 1:
            raise ValueError("a path needs at least one state")
        if s.min() < 0 or s.max() >= self.num_states:
            raise ValueError("path state index out of range")
        acts, k = _path_actions(self.nxt, np.ascontiguousarray(s))
        if k >= 0:
            raise ValueError(
                f"path step {k} -> {k + 1} (states {s[k]} -> {s[k + 1]}) is not a valid move "
                f"(non-adjacent cells, blocked cell, or a turn outside {self.turns})"
            )
        return acts

    def path_from_cells(self, cells: object, initial_heading: int | None = None) -> IntArray:
        """Convert a cell sequence ``(L+1, 2)`` of 8-adjacent ``(iy, ix)`` into states.

        Each state's heading is the direction of the move that entered it; the first state's
        heading is ``initial_heading`` or, by default, the direction of the first move.
        Consecutive duplicates are dropped.

        Raises:
            ValueError: if consecutive cells are not 8-adjacent.
        """
        c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        if len(c) == 0:
            raise ValueError("empty cell sequence")
        keep = np.ones(len(c), dtype=bool)
        keep[1:] = np.any(c[1:] != c[:-1], axis=1)
        c = c[keep]
        d = c[1:] - c[:-1]
        if np.any(np.abs(d) > 1):
            raise ValueError("consecutive cells must be 8-adjacent")
        code = (d[:, 1] + 1) * 3 + (d[:, 0] + 1)  # from (dx, dy)
        lut = np.full(9, -1, dtype=np.int64)
        lut[(HEADING_DX + 1) * 3 + (HEADING_DY + 1)] = np.arange(8)
        heads = lut[code]
        if initial_heading is None:
            initial_heading = int(heads[0]) if len(heads) else 0
        headings = np.concatenate([[int(initial_heading)], heads])
        return self.state_index(c[:, 0], c[:, 1], headings)

    def octile_distance(self, goal: tuple[int, int]) -> FloatArray:
        """Octile distance in metres from every state's cell to the goal cell, shape ``(S,)``."""
        ny, nx = self.shape
        iy, ix = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
        dy = np.abs(iy - int(goal[0]))
        dx = np.abs(ix - int(goal[1]))
        d = (np.maximum(dx, dy) + (math.sqrt(2.0) - 1.0) * np.minimum(dx, dy)) * self.cell_size
        return np.repeat(d.ravel(), 8)
