"""Checks of values from flags, function arguments and files, with messages that name them.

Every check raises ``ValueError`` with a one-line message ``"<name> must be ..., got <value>"``;
``name`` says where the value came from: a flag (``"--lr"``), an argument (``"lr"``) or a
file and field (``"RUN/config.json: cell_size"``). Values are never clamped: a value out of
range is an error. JSON booleans are not numbers here (``true`` is no cell size).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from crowdpilot.values import is_int, is_real

#: Largest lattice grid (``ny * nx`` cells) the IRL commands build. The lattice holds
#: ``8 ny nx`` states with sparse tables and per-state features (about 1 kB per cell), so
#: this is a few hundred MB; a finer grid is refused rather than exhausting memory.
MAX_GRID_CELLS = 250_000

#: Largest sensing radius, cells (any radius past the grid's diagonal already sees it all).
MAX_RADIUS = 1e6

#: Turns a lattice accepts (units of 45 degrees, see :class:`~crowdpilot.irl.lattice.Lattice`).
TURN_RANGE = (-3, 4)


def check_int(value: Any, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int if it is an integer in ``[lo, hi]`` (a bound None is open).

    Raises:
        ValueError: ``"<name> must be an integer, got ..."`` or ``"<name> must be >= lo ..."``.
    """
    if not is_int(value):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    v = int(value)
    if lo is not None and hi is not None and not lo <= v <= hi:
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v}")
    return v


def check_real(
    value: Any,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a float if it is a finite number in the interval ``lo .. hi``.

    ``lo_open`` / ``hi_open`` exclude the bound (``lo_open=True``: ``value > lo``); ``unit``
    (e.g. ``"m"``) is only added to the message.

    Raises:
        ValueError: naming ``name``, the interval and the value (NaN and infinities included).
    """
    if not is_real(value):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    ok = math.isfinite(v)
    if lo is not None:
        ok = ok and (v > lo if lo_open else v >= lo)
    if hi is not None:
        ok = ok and (v < hi if hi_open else v <= hi)
    if not ok:
        if lo is not None and hi is not None:
            what = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        elif lo is not None:
            what = f"{'>' if lo_open else '>='} {lo:g}"
        elif hi is not None:
            what = f"{'<' if hi_open else '<='} {hi:g}"
        else:
            what = ""
        suffix = f" ({unit})" if unit else ""
        raise ValueError(f"{name} must be a finite number {what}{suffix}".rstrip() + f", got {v}")
    return v


def check_int_list(
    value: Any, name: str, lo: int | None = None, length: int | None = None
) -> list[int]:
    """``value`` as a list of ints if it is a list of integers ``>= lo`` (of ``length``).

    Raises:
        ValueError: not a list, a member not an integer or below ``lo``, or the wrong length.
    """
    if not isinstance(value, list | tuple) or not all(is_int(v) for v in value):
        raise ValueError(f"{name} must be a list of integers, got {value!r}")
    if length is not None and len(value) != length:
        raise ValueError(f"{name} must have {length} members, got {len(value)}: {list(value)!r}")
    if lo is not None and any(int(v) < lo for v in value):
        raise ValueError(f"{name} must hold integers >= {lo}, got {list(value)!r}")
    return [int(v) for v in value]


def check_turns(value: Any, name: str) -> tuple[int, ...]:
    """Lattice turns: distinct integers in ``-3..4`` (at least one)."""
    turns = check_int_list(value, name)
    lo, hi = TURN_RANGE
    if not turns or len(set(turns)) != len(turns) or any(not lo <= t <= hi for t in turns):
        raise ValueError(f"{name} must be distinct integers in {lo}..{hi}, got {value!r}")
    return tuple(turns)


def check_names(value: Any, name: str) -> tuple[str, ...]:
    """A non-empty list of strings (a single string is refused, not split into characters)."""
    if (
        isinstance(value, str)
        or not isinstance(value, Sequence)
        or not value
        or not all(isinstance(v, str) for v in value)
    ):
        raise ValueError(f"{name} must be a non-empty list of names, got {value!r}")
    return tuple(value)


def check_grid(width: float, height: float, cell_size: Any, name: str) -> tuple[int, int]:
    """The grid shape ``(ny, nx)`` of a ``width`` x ``height`` m map with cells of ``cell_size``.

    The shape is the one :meth:`crowdpilot.world.map.Map.rasterize` makes
    (``ceil(width / h)`` by ``ceil(height / h)``).

    Raises:
        ValueError: naming ``name``: ``cell_size`` not a finite number > 0 (metres), the
            grid empty (a cell larger than the map) or above :data:`MAX_GRID_CELLS` cells.
    """
    h = check_real(cell_size, name, lo=0.0, lo_open=True, unit="m")
    fx, fy = width / h, height / h
    if not (fx < 1e15 and fy < 1e15):  # too fine for an exact count (and far too large)
        raise ValueError(
            f"{name} {h:g} m makes a grid of about {fy:.3g}x{fx:.3g} cells on the {width:g} x "
            f"{height:g} m map; at most {MAX_GRID_CELLS} cells are supported "
            "(use a larger cell size)"
        )
    nx = math.ceil(fx - 1e-9)
    ny = math.ceil(fy - 1e-9)
    if ny < 1 or nx < 1:
        raise ValueError(
            f"{name} {h:g} m makes an empty {ny}x{nx} grid on the {width:g} x {height:g} m map"
        )
    if ny * nx > MAX_GRID_CELLS:
        raise ValueError(
            f"{name} {h:g} m makes a {ny}x{nx} grid ({ny * nx} cells) on the {width:g} x "
            f"{height:g} m map; at most {MAX_GRID_CELLS} cells are supported "
            "(use a larger cell size)"
        )
    return ny, nx
