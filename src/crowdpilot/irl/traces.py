"""Pedestrian traces on the lattice, recorded from a crowd simulation, and their file format.

:func:`record_traces` runs a crowd model (Continuum Crowds by default) on a scenario for
``episodes`` seeded episodes (seeds ``seed, seed + 1, ...``) and records, for every pedestrian
that enters and then leaves through its goal region within the episode, its path on the
lattice and the crowd it saw:

* The centre's cell is taken at every frame; consecutive repeats are dropped, blocked cells
  (a centre can sit in a cell whose centre is inside an obstacle) are skipped, and loops are
  cut (when a cell is revisited, the path returns to its first visit), so every cell appears
  once and the goal cell only at the end. Staircase corners are replaced by diagonal moves
  (a continuous path at an angle visits 4-adjacent cells; its 8-connected discretisation
  drops the corner cell when ``c_{k-1}`` and ``c_{k+1}`` are diagonal neighbours and both
  cells beside the diagonal are free). Consecutive cells that are not joined by a valid
  lattice move (not 8-adjacent, diagonal past an obstacle corner, or a turn the lattice does
  not allow) are joined by the shortest valid lattice path between them (A*, distance cost).
  The heading of a state is the direction of the move that entered it (the first state: the
  direction of the first move).
* ``frames[k]`` is the frame at which the walker entered cell ``k`` (inserted cells take the
  frame of the next recorded cell). The crowd it saw there is every *other* active
  pedestrian at that frame (positions and last-step velocities); the fields are rebuilt on
  demand by :meth:`TraceSet.fields` with
  :func:`~crowdpilot.crowd.continuum.splat_density_velocity` (the walker itself excluded),
  the same splatting the crowd model and the planner use.
* The goal is the last cell of the path (the first cell inside the goal region).

File format (``DIR/traces.npz``, schema version 1, written atomically; ``DIR/traces.json``
holds the ``meta`` object for humans). ``W`` walkers, ``C`` path cells in total, ``R`` crowd
rows (one per active pedestrian per frame), ``E`` episodes, ``F`` frames per episode:

====================  ==========  ====  ===================================================
key                   shape       unit  meaning
====================  ==========  ====  ===================================================
walker_offsets        (W+1,)      -     walker ``i`` owns cells ``[off[i], off[i+1])``
walker_episode        (W,)        -     episode index (seed = ``meta.seeds[episode]``)
walker_agent_id       (W,)        -     agent id in the crowd rows
walker_group          (W,)        -     group index of the scenario
walker_speed          (W,)        m/s   preferred speed
walker_radius         (W,)        m     body radius
walker_goal           (W, 2)      -     goal cell ``(iy, ix)`` (= last path cell)
walker_start_xy       (W, 2)      m     position at the first frame
cells                 (C, 2)      -     path cells ``(iy, ix)``
headings              (C,)        -     lattice heading 0..7 (45-degree steps from +x)
frames                (C,)        -     frame index at which the cell was entered
crowd_offsets         (E, F+1)    -     rows of episode ``e`` frame ``f``:
                                        ``[off[e, f], off[e, f+1])``
crowd_agent_id        (R,)        -     agent id
crowd_xy              (R, 2)      m     position
crowd_v               (R, 2)      m/s   velocity over the step that ended at the frame
blocked               (ny, nx)    -     lattice mask (``True`` = obstacle)
meta                  ()          -     JSON: schema_version, scenario, scenario_source,
                                        model, seeds (E), steps (F = steps + 1), dt (s),
                                        cell_size (m), origin (m), shape, rho_bar, turns,
                                        groups (scenario group names), min_cells, walkers
                                        (W), cells (C)
====================  ==========  ====  ===================================================

:func:`load_traces` validates all of it (the checks are listed there) and raises
:class:`TraceFileError` naming the file and the field. ``meta.groups`` is not in files
written before it was recorded; their ``walker_group`` is checked against the built-in
scenario of ``meta.scenario_source`` when there is one.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdpilot.crowd.continuum import splat_density_velocity
from crowdpilot.crowd.state import CrowdState
from crowdpilot.files import write_atomic, write_json_atomic
from crowdpilot.irl.astar import UnreachableGoalError, astar
from crowdpilot.irl.checks import (
    MAX_GRID_CELLS,
    check_grid,
    check_int,
    check_int_list,
    check_real,
    check_turns,
)
from crowdpilot.irl.lattice import DEFAULT_TURNS, FloatArray, IntArray, Lattice
from crowdpilot.irl.local import Demonstration
from crowdpilot.world.scenario import Scenario

SCHEMA_VERSION = 1
TRACE_FILE = "traces.npz"
_INT_KEYS = (
    "walker_offsets",
    "walker_episode",
    "walker_agent_id",
    "walker_group",
    "walker_goal",
    "cells",
    "headings",
    "frames",
    "crowd_offsets",
    "crowd_agent_id",
)
_FLOAT_KEYS = ("walker_speed", "walker_radius", "walker_start_xy", "crowd_xy", "crowd_v")


class TraceFileError(ValueError):
    """A trace file is missing, corrupt, or of an unknown schema."""


# --------------------------------------------------------------------------------------------
# Cell sequences -> valid lattice paths
# --------------------------------------------------------------------------------------------


def _cut_loops(cells: IntArray, frames: IntArray) -> tuple[IntArray, IntArray]:
    """Drop consecutive repeats and cut loops (a revisited cell returns to its first visit)."""
    out_c: list[tuple[int, int]] = []
    out_f: list[int] = []
    index: dict[tuple[int, int], int] = {}
    for c, f in zip(cells.tolist(), frames.tolist(), strict=True):
        key = (int(c[0]), int(c[1]))
        if key in index:
            k = index[key]
            for dropped in out_c[k + 1 :]:
                del index[dropped]
            del out_c[k + 1 :]
            del out_f[k + 1 :]
            continue
        index[key] = len(out_c)
        out_c.append(key)
        out_f.append(int(f))
    return np.array(out_c, dtype=np.int64).reshape(-1, 2), np.array(out_f, dtype=np.int64)


def _cut_corners(
    blocked: NDArray[np.bool_], cells: IntArray, frames: IntArray
) -> tuple[IntArray, IntArray]:
    """Replace staircase corners by diagonal moves (one left-to-right pass).

    A continuous path crossing the grid at an angle visits 4-adjacent cells (E, N, E, N ...);
    its 8-connected (Bresenham-like) discretisation drops the corner cell ``c_k`` whenever
    ``c_{k-1}`` and ``c_{k+1}`` are diagonal neighbours and both cells beside the diagonal
    are free.
    """
    if len(cells) < 3:
        return cells, frames
    keep_c = [cells[0]]
    keep_f = [frames[0]]
    for k in range(1, len(cells) - 1):
        a, b = keep_c[-1], cells[k + 1]
        d = b - a
        if (
            abs(int(d[0])) == 1
            and abs(int(d[1])) == 1
            and not blocked[a[0], b[1]]
            and not blocked[b[0], a[1]]
        ):
            continue
        keep_c.append(cells[k])
        keep_f.append(frames[k])
    keep_c.append(cells[-1])
    keep_f.append(frames[-1])
    return np.asarray(keep_c, dtype=np.int64), np.asarray(keep_f, dtype=np.int64)


def _heading_to(dy: int, dx: int) -> int:
    """Nearest lattice heading (0..7) of a displacement in cells."""
    if dx == 0 and dy == 0:
        return 0
    return int(np.round(np.arctan2(dy, dx) / (np.pi / 4))) % 8


def cells_to_path(
    lattice: Lattice, cells: object, frames: object | None = None, cut_corners: bool = True
) -> tuple[IntArray, IntArray]:
    """Turn a recorded cell sequence into a valid lattice state path (see the module doc).

    Args:
        lattice: The lattice.
        cells: ``(n, 2)`` cells ``(iy, ix)`` in visiting order (repeats allowed).
        frames: ``(n,)`` frame of each entry (default ``0..n-1``).
        cut_corners: Replace staircase corners by diagonal moves (see :func:`_cut_corners`).

    Returns:
        ``(states, frames)``: ``(L+1,)`` lattice states whose consecutive pairs are valid
        moves, each cell at most once, and the entry frame of each state.

    Raises:
        ValueError: no free cell in the sequence.
    """
    c = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    f = np.arange(len(c)) if frames is None else np.asarray(frames, dtype=np.int64).reshape(-1)
    if f.shape[0] != c.shape[0]:
        raise ValueError("cells and frames must have the same length")
    ny, nx = lattice.shape
    inside = (c[:, 0] >= 0) & (c[:, 0] < ny) & (c[:, 1] >= 0) & (c[:, 1] < nx)
    c, f = c[inside], f[inside]
    free = ~lattice.blocked[c[:, 0], c[:, 1]]
    c, f = c[free], f[free]
    if len(c) == 0:
        raise ValueError("the cell sequence has no free cell")
    length_cost = np.where(lattice.nxt >= 0, lattice.length, np.inf)
    for _ in range(10):
        c, f = _cut_loops(c, f)
        if cut_corners:
            c, f = _cut_corners(lattice.blocked, c, f)
        if len(c) == 1:
            return lattice.state_index(c[0, 0], c[0, 1], 0).reshape(1), f
        head0 = _heading_to(int(c[1, 0] - c[0, 0]), int(c[1, 1] - c[0, 1]))
        states = [int(lattice.state_index(c[0, 0], c[0, 1], head0))]
        out_f = [int(f[0])]
        for k in range(1, len(c)):
            s = states[-1]
            target_cell = int(c[k, 0]) * nx + int(c[k, 1])
            succ = lattice.nxt[s]
            hit = np.flatnonzero((succ >= 0) & (succ // 8 == target_cell))
            if hit.size:
                states.append(int(succ[hit[0]]))
                out_f.append(int(f[k]))
                continue
            try:
                plan = astar(lattice, length_cost, s, (int(c[k, 0]), int(c[k, 1])), 1.0, floor=1e-9)
            except UnreachableGoalError:
                continue
            states.extend(int(x) for x in plan.states[1:])
            out_f.extend([int(f[k])] * (len(plan.states) - 1))
        st = np.asarray(states, dtype=np.int64)
        fr = np.asarray(out_f, dtype=np.int64)
        iy, ix, _ = lattice.decode(st)
        cell_ids = iy * nx + ix
        if np.unique(cell_ids).size == cell_ids.size:
            return st, fr
        c = np.stack([iy, ix], axis=-1)
        f = fr
    raise ValueError("could not turn the cell sequence into a loop-free lattice path")


# --------------------------------------------------------------------------------------------
# Trace set
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trace:
    """One walker's lattice path.

    Attributes:
        index: Walker index in its :class:`TraceSet`.
        episode: Episode index.
        agent_id: Agent id in the crowd.
        group: Scenario group index.
        speed: Preferred speed, m/s.
        radius: Body radius, m.
        states: ``(L+1,)`` lattice states.
        cells: ``(L+1, 2)`` cells ``(iy, ix)``.
        frames: ``(L+1,)`` entry frames.
        goal: Goal cell ``(iy, ix)``.
        start_xy: Position at the first frame, metres.
    """

    index: int
    episode: int
    agent_id: int
    group: int
    speed: float
    radius: float
    states: IntArray
    cells: IntArray
    frames: IntArray
    goal: tuple[int, int]
    start_xy: tuple[float, float]


class TraceSet:
    """Recorded traces plus the crowd rows needed to rebuild the fields each walker saw."""

    def __init__(self, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
        self.arrays = arrays
        self.meta = meta
        self.lattice = Lattice(
            np.asarray(arrays["blocked"], dtype=bool),
            float(meta["cell_size"]),
            tuple(int(t) for t in meta.get("turns", DEFAULT_TURNS)),
        )

    def __len__(self) -> int:
        """Number of walkers ``W``."""
        return int(self.arrays["walker_offsets"].shape[0] - 1)

    @property
    def seeds(self) -> list[int]:
        """Episode seeds."""
        return [int(s) for s in self.meta["seeds"]]

    def trace(self, i: int) -> Trace:
        """Walker ``i``."""
        a = self.arrays
        lo, hi = int(a["walker_offsets"][i]), int(a["walker_offsets"][i + 1])
        cells = a["cells"][lo:hi]
        states = self.lattice.state_index(cells[:, 0], cells[:, 1], a["headings"][lo:hi])
        g = a["walker_goal"][i]
        sxy = a["walker_start_xy"][i]
        return Trace(
            index=i,
            episode=int(a["walker_episode"][i]),
            agent_id=int(a["walker_agent_id"][i]),
            group=int(a["walker_group"][i]),
            speed=float(a["walker_speed"][i]),
            radius=float(a["walker_radius"][i]),
            states=np.asarray(states, dtype=np.int64),
            cells=np.asarray(cells, dtype=np.int64),
            frames=np.asarray(a["frames"][lo:hi], dtype=np.int64),
            goal=(int(g[0]), int(g[1])),
            start_xy=(float(sxy[0]), float(sxy[1])),
        )

    def crowd_at(self, episode: int, frame: int) -> tuple[IntArray, FloatArray, FloatArray]:
        """``(agent_ids (n,), positions (n, 2) m, velocities (n, 2) m/s)`` at a frame."""
        off = self.arrays["crowd_offsets"]
        if not (0 <= episode < off.shape[0] and 0 <= frame < off.shape[1] - 1):
            raise ValueError(f"no crowd rows for episode {episode} frame {frame}")
        lo, hi = int(off[episode, frame]), int(off[episode, frame + 1])
        a = self.arrays
        return a["crowd_agent_id"][lo:hi], a["crowd_xy"][lo:hi], a["crowd_v"][lo:hi]

    def fields(
        self, episode: int, frame: int, exclude_agent: int | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Density ``(ny, nx)`` and mean velocity ``(ny, nx, 2)`` at a frame, one agent excluded."""
        ids, xy, v = self.crowd_at(episode, frame)
        mask = None if exclude_agent is None else ids != exclude_agent
        return splat_density_velocity(
            xy,
            v,
            mask,
            tuple(self.meta["origin"]),
            float(self.meta["cell_size"]),
            self.lattice.shape,
            float(self.meta.get("rho_bar", 0.5)),
        )

    def mean_fields(self, every: int = 1) -> tuple[FloatArray, FloatArray]:
        """The crowd's average over every ``every``-th frame of every episode.

        Density ``(ny, nx)`` is the mean people per cell; velocity ``(ny, nx, 2)`` m/s is the
        density-weighted mean (the average flow where people walk, 0 where nobody ever was).
        A static map of the usual crowd (for example the lanes that form around an obstacle),
        usable as the prior beyond the sensing radius.
        """
        if int(every) < 1:
            raise ValueError(f"every must be >= 1, got {every!r}")
        off = self.arrays["crowd_offsets"]
        ny, nx = self.lattice.shape
        dens = np.zeros((ny, nx))
        mom = np.zeros((ny, nx, 2))
        n = 0
        for e in range(off.shape[0]):
            for f in range(0, off.shape[1] - 1, int(every)):
                d, v = self.fields(e, f)
                dens += d
                mom += d[..., None] * v
                n += 1
        if n == 0:
            raise ValueError("the trace set holds no crowd frames")
        vel = np.where(dens[..., None] > 0, mom / np.maximum(dens, 1e-12)[..., None], 0.0)
        return dens / n, vel

    def demonstration(self, i: int) -> Demonstration:
        """Walker ``i`` as a :class:`~crowdpilot.irl.local.Demonstration` with lazy fields."""
        tr = self.trace(i)
        if tr.states.size < 2:
            raise ValueError(f"trace {i} has a single cell (no move)")

        def source(t: int) -> tuple[FloatArray, FloatArray]:
            return self.fields(tr.episode, int(tr.frames[t]), tr.agent_id)

        return Demonstration(tr.states, None, None, tr.goal, source)

    def demonstrations(self, indices: Sequence[int] | None = None) -> list[Demonstration]:
        """Demonstrations of the given walkers (default: all with at least one move)."""
        idx = range(len(self)) if indices is None else indices
        out = []
        for i in idx:
            lo, hi = self.arrays["walker_offsets"][i], self.arrays["walker_offsets"][i + 1]
            if hi - lo >= 2:
                out.append(self.demonstration(int(i)))
        return out


# --------------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------------


@dataclass
class _Rows:
    """Per-episode crowd rows being accumulated."""

    ids: list[IntArray]
    xy: list[FloatArray]
    v: list[FloatArray]
    counts: list[int]


def run_episode(
    scenario: Scenario,
    model: Any,
    seed: int,
    steps: int,
    dt: float,
    on_frame: Callable[[int, CrowdState], None] | None = None,
) -> list[CrowdState]:
    """Run one seeded episode; returns the states of frames ``0..steps`` (copies).

    Args:
        scenario: The scenario.
        model: A crowd model (``reset``/``step``).
        seed: Seed of ``np.random.default_rng``.
        steps: Number of steps.
        dt: Time step, seconds.
        on_frame: Called as ``on_frame(frame, state)`` for every frame.
    """
    rng = np.random.default_rng(seed)
    state = model.reset(scenario, rng)
    states = [state.copy()]
    if on_frame is not None:
        on_frame(0, state)
    for k in range(1, steps + 1):
        state = model.step(state, dt)
        states.append(state)
        if on_frame is not None:
            on_frame(k, state)
    return states


def walker_paths(
    states: Sequence[CrowdState],
    grid_origin: tuple[float, float],
    cell_size: float,
    shape: tuple[int, int],
) -> dict[int, dict[str, Any]]:
    """Per agent id: raw cells, frames, slot and whether it exited before the last frame."""
    ny, nx = shape
    out: dict[int, dict[str, Any]] = {}
    last = len(states) - 1
    for k, st in enumerate(states):
        slots = np.flatnonzero(st.active)
        ids = st.ids[slots]
        p = st.positions[slots]
        ix = np.clip(np.floor((p[:, 0] - grid_origin[0]) / cell_size), 0, nx - 1).astype(np.int64)
        iy = np.clip(np.floor((p[:, 1] - grid_origin[1]) / cell_size), 0, ny - 1).astype(np.int64)
        for j, aid in enumerate(ids.tolist()):
            rec = out.get(aid)
            if rec is None:
                rec = {
                    "cells": [],
                    "frames": [],
                    "slot": int(slots[j]),
                    "first": k,
                    "last": k,
                    "start_xy": (float(p[j, 0]), float(p[j, 1])),
                    "speed": float(st.preferred_speeds[slots[j]]),
                    "radius": float(st.radii[slots[j]]),
                    "group": int(st.groups[slots[j]]),
                }
                out[aid] = rec
            rec["last"] = k
            c = (int(iy[j]), int(ix[j]))
            if not rec["cells"] or rec["cells"][-1] != c:
                rec["cells"].append(c)
                rec["frames"].append(k)
    for rec in out.values():
        rec["complete"] = rec["last"] < last
    return out


def record_traces(
    scenario: Scenario,
    episodes: int,
    seed: int,
    steps: int = 600,
    cell_size: float = 0.5,
    model_name: str = "continuum",
    dt: float | None = None,
    min_cells: int = 4,
    turns: Sequence[int] = DEFAULT_TURNS,
) -> TraceSet:
    """Run the crowd and record every complete pedestrian path (see the module docstring).

    Args:
        scenario: The scenario.
        episodes: Number of episodes (>= 1), seeds ``seed .. seed + episodes - 1``.
        seed: First seed.
        steps: Steps per episode (>= 1).
        cell_size: Lattice cell size, metres (the grid at most
            :data:`~crowdpilot.irl.checks.MAX_GRID_CELLS` cells).
        model_name: Crowd model name (see :mod:`crowdpilot.crowd.registry`).
        dt: Time step in seconds (default: the scenario's ``time_step``), in
            ``(0, crowdpilot.simulation.max_time_step(scenario)]`` as for ``simulate``.
        min_cells: Walkers with fewer lattice cells are skipped (>= 2).
        turns: Lattice turns.

    Raises:
        ValueError: naming the argument: ``episodes`` or ``steps`` < 1, ``min_cells`` < 2,
            ``cell_size`` not finite > 0 or making a grid above
            :data:`~crowdpilot.irl.checks.MAX_GRID_CELLS` cells, bad ``turns``, or the time
            step out of range (:func:`crowdpilot.simulation.check_time_step`).
    """
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.simulation import check_time_step

    episodes = check_int(episodes, "episodes", lo=1)
    seed = check_int(seed, "seed", lo=0)
    steps = check_int(steps, "steps", lo=1)
    min_cells = check_int(min_cells, "min_cells", lo=2)
    check_grid(scenario.map.width, scenario.map.height, cell_size, "cell_size")
    turns = check_turns(list(turns), "turns")
    # The same bound as `crowdpilot simulate`: no agent moves more than its radius per step.
    if dt is None:
        dt = check_time_step(scenario, scenario.time_step, f"{scenario.source}: time_step")
    else:
        dt = check_time_step(scenario, dt, "dt")
    grid = scenario.map.rasterize(float(cell_size))
    lattice = Lattice(grid.blocked, float(cell_size), tuple(turns))
    model = make_model(model_name)
    rho_bar = float(getattr(getattr(model, "config", None), "rho_bar", 0.5))
    walkers: dict[str, list[Any]] = {
        k: []
        for k in (
            "episode",
            "agent_id",
            "group",
            "speed",
            "radius",
            "goal",
            "start_xy",
            "cells",
            "headings",
            "frames",
            "lengths",
        )
    }
    rows = _Rows([], [], [], [])
    crowd_offsets = np.zeros((episodes, steps + 2), dtype=np.int64)
    total = 0
    for e in range(episodes):
        counts: list[int] = []

        def on_frame(k: int, st: CrowdState, counts: list[int] = counts) -> None:
            a = st.active
            rows.ids.append(st.ids[a].astype(np.int64))
            rows.xy.append(st.positions[a].copy())
            rows.v.append(st.velocities[a].copy())
            counts.append(int(a.sum()))

        states = run_episode(scenario, model, seed + e, steps, dt, on_frame)
        crowd_offsets[e, 0] = total
        crowd_offsets[e, 1:] = total + np.cumsum(counts)
        total = int(crowd_offsets[e, -1])
        paths = walker_paths(states, grid.origin, float(cell_size), grid.shape)
        for aid in sorted(paths):
            rec = paths[aid]
            if not rec["complete"]:
                continue
            try:
                st, fr = cells_to_path(lattice, np.array(rec["cells"]), np.array(rec["frames"]))
            except ValueError:
                continue
            if st.size < min_cells:
                continue
            iy, ix, o = lattice.decode(st)
            walkers["episode"].append(e)
            walkers["agent_id"].append(aid)
            walkers["group"].append(rec["group"])
            walkers["speed"].append(rec["speed"])
            walkers["radius"].append(rec["radius"])
            walkers["goal"].append((int(iy[-1]), int(ix[-1])))
            walkers["start_xy"].append(rec["start_xy"])
            walkers["cells"].append(np.stack([iy, ix], axis=-1))
            walkers["headings"].append(o)
            walkers["frames"].append(fr)
            walkers["lengths"].append(st.size)
    n_w = len(walkers["episode"])
    offsets = np.concatenate([[0], np.cumsum(walkers["lengths"], dtype=np.int64)])
    arrays: dict[str, NDArray[Any]] = {
        "walker_offsets": offsets.astype(np.int64),
        "walker_episode": np.asarray(walkers["episode"], dtype=np.int64),
        "walker_agent_id": np.asarray(walkers["agent_id"], dtype=np.int64),
        "walker_group": np.asarray(walkers["group"], dtype=np.int64),
        "walker_speed": np.asarray(walkers["speed"], dtype=np.float64),
        "walker_radius": np.asarray(walkers["radius"], dtype=np.float64),
        "walker_goal": np.asarray(walkers["goal"], dtype=np.int64).reshape(n_w, 2),
        "walker_start_xy": np.asarray(walkers["start_xy"], dtype=np.float64).reshape(n_w, 2),
        "cells": (
            np.concatenate(walkers["cells"]).astype(np.int64) if n_w else np.zeros((0, 2), np.int64)
        ),
        "headings": (
            np.concatenate(walkers["headings"]).astype(np.int64) if n_w else np.zeros(0, np.int64)
        ),
        "frames": (
            np.concatenate(walkers["frames"]).astype(np.int64) if n_w else np.zeros(0, np.int64)
        ),
        "crowd_offsets": crowd_offsets,
        "crowd_agent_id": (
            np.concatenate(rows.ids).astype(np.int64) if rows.ids else np.zeros(0, np.int64)
        ),
        "crowd_xy": np.concatenate(rows.xy).reshape(-1, 2),
        "crowd_v": np.concatenate(rows.v).reshape(-1, 2),
        "blocked": np.asarray(grid.blocked, dtype=bool),
    }
    meta = {
        "schema_version": SCHEMA_VERSION,
        "scenario": scenario.name,
        "scenario_source": scenario.source,
        "model": model_name,
        "seeds": [seed + e for e in range(episodes)],
        "steps": int(steps),
        "dt": dt,
        "cell_size": float(cell_size),
        "origin": [float(grid.origin[0]), float(grid.origin[1])],
        "shape": [int(grid.shape[0]), int(grid.shape[1])],
        "rho_bar": rho_bar,
        "turns": [int(t) for t in turns],
        "groups": [g.name for g in scenario.groups],
        "min_cells": int(min_cells),
        "walkers": n_w,
        "cells": int(offsets[-1]),
    }
    return TraceSet(arrays, meta)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def save_traces(traces: TraceSet, out_dir: str | Path) -> Path:
    """Write ``DIR/traces.npz`` and ``DIR/traces.json`` atomically; returns the npz path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / TRACE_FILE
    meta = json.dumps(traces.meta)
    arrays = {**traces.arrays, "meta": np.asarray(meta)}
    write_atomic(path, lambda f: np.savez_compressed(f, **arrays), "wb")  # type: ignore[arg-type]
    write_json_atomic(out / "traces.json", traces.meta)
    return path


def _meta_checks(p: Path, meta: dict[str, Any]) -> None:
    """Check the types and ranges of the ``meta`` fields (those the arrays do not decide)."""

    def name(key: str) -> str:
        return f"{p}: meta.{key}"

    missing = [k for k in ("cell_size", "origin", "shape", "seeds") if k not in meta]
    if missing:
        raise TraceFileError(f"{p}: meta lacks {', '.join(repr(k) for k in missing)}")
    check_real(meta["cell_size"], name("cell_size"), lo=0.0, lo_open=True, unit="m")
    origin = meta["origin"]
    if not (
        isinstance(origin, list)
        and len(origin) == 2
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in origin)
        and all(np.isfinite(origin))
    ):
        raise TraceFileError(
            f"{name('origin')} must be [x, y], 2 finite numbers (m), got {origin!r}"
        )
    ny, nx = check_int_list(meta["shape"], name("shape"), lo=1, length=2)
    if ny * nx > MAX_GRID_CELLS:
        raise TraceFileError(
            f"{name('shape')} {ny}x{nx} is above the {MAX_GRID_CELLS} cells supported"
        )
    check_int_list(meta["seeds"], name("seeds"), lo=0)
    if "turns" in meta:
        check_turns(meta["turns"], name("turns"))
    for key, lo in (("steps", 1), ("min_cells", 2), ("walkers", 0), ("cells", 0)):
        if key in meta:
            check_int(meta[key], name(key), lo=lo)
    for key, unit in (("rho_bar", "people per cell"), ("dt", "s")):
        if key in meta:
            check_real(meta[key], name(key), lo=0.0, lo_open=True, unit=unit)
    for key in ("scenario", "scenario_source", "model"):
        if key in meta and not isinstance(meta[key], str):
            raise TraceFileError(f"{name(key)} must be a string, got {meta[key]!r}")
    groups = meta.get("groups", [])
    if not isinstance(groups, list) or not all(isinstance(g, str) for g in groups):
        raise TraceFileError(f"{name('groups')} must be a list of group names, got {groups!r}")


def _dtype_checks(p: Path, data: dict[str, NDArray[Any]]) -> None:
    """Every array present, with its dtype; float arrays finite."""
    missing = [k for k in (*_INT_KEYS, *_FLOAT_KEYS, "blocked") if k not in data]
    if missing:
        raise TraceFileError(f"{p}: missing array(s) {', '.join(missing)}")
    for k in _INT_KEYS:
        if data[k].dtype != np.int64:
            raise TraceFileError(f"{p}: {k} has dtype {data[k].dtype}, expected int64")
    for k in _FLOAT_KEYS:
        if data[k].dtype != np.float64 or not np.all(np.isfinite(data[k])):
            raise TraceFileError(f"{p}: {k} must be finite float64")


def _shape_checks(p: Path, data: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    """The shape of every array (``W``, ``C``, ``R``, ``E`` agree, the mask is ``meta.shape``)."""
    shape = tuple(meta["shape"])
    if data["blocked"].dtype != bool or data["blocked"].shape != shape:
        raise TraceFileError(
            f"{p}: blocked must be a bool mask of shape {shape} (meta.shape), got "
            f"{data['blocked'].dtype} {data['blocked'].shape}"
        )
    off, coff = data["walker_offsets"], data["crowd_offsets"]
    if off.ndim != 1 or off.shape[0] < 1:
        raise TraceFileError(f"{p}: walker_offsets must have shape (W+1,), got {off.shape}")
    if coff.ndim != 2 or coff.shape[0] < 1 or coff.shape[1] < 2:
        raise TraceFileError(f"{p}: crowd_offsets must have shape (E, F+1), got {coff.shape}")
    for k in ("cells", "crowd_xy", "crowd_v"):
        if data[k].ndim != 2 or data[k].shape[1] != 2:
            raise TraceFileError(f"{p}: {k} must have shape (n, 2), got {data[k].shape}")
    n_w, n_c, n_r = off.shape[0] - 1, data["cells"].shape[0], data["crowd_xy"].shape[0]
    per_walker = f"one per walker of walker_offsets, W = {n_w}"
    per_cell = f"one per path cell, C = {n_c}"
    per_row = f"one per crowd row, R = {n_r}"
    want: dict[str, tuple[tuple[int, ...], str]] = {
        "walker_episode": ((n_w,), per_walker),
        "walker_agent_id": ((n_w,), per_walker),
        "walker_group": ((n_w,), per_walker),
        "walker_speed": ((n_w,), per_walker),
        "walker_radius": ((n_w,), per_walker),
        "walker_goal": ((n_w, 2), per_walker),
        "walker_start_xy": ((n_w, 2), per_walker),
        "headings": ((n_c,), per_cell),
        "frames": ((n_c,), per_cell),
        "crowd_agent_id": ((n_r,), per_row),
        "crowd_v": ((n_r, 2), per_row),
    }
    for k, (shp, why) in want.items():
        if data[k].shape != shp:
            raise TraceFileError(f"{p}: {k} must have shape {shp} ({why}), got {data[k].shape}")
    n_e = coff.shape[0]
    if len(meta["seeds"]) != n_e:
        raise TraceFileError(
            f"{p}: meta.seeds has {len(meta['seeds'])} seed(s) for the {n_e} episode(s) of "
            f"crowd_offsets, got {meta['seeds']!r}"
        )
    if "steps" in meta and coff.shape[1] != meta["steps"] + 2:
        raise TraceFileError(
            f"{p}: crowd_offsets has shape {coff.shape}, expected ({n_e}, {meta['steps'] + 2}) "
            f"for meta.steps {meta['steps']} (frames 0..steps)"
        )
    for key, n in (("walkers", n_w), ("cells", n_c)):
        if key in meta and meta[key] != n:
            raise TraceFileError(f"{p}: meta.{key} is {meta[key]}, the arrays hold {n}")


def _group_count(meta: dict[str, Any]) -> tuple[int | None, str]:
    """Number of scenario groups and where it comes from.

    From ``meta.groups`` or, in files written before it was recorded, the built-in scenario
    named by ``meta.scenario_source``; ``(None, "")`` when neither is there.
    """
    if "groups" in meta:
        return len(meta["groups"]), "meta.groups"
    source = meta.get("scenario_source")
    if isinstance(source, str) and source.startswith("builtin:"):
        from crowdpilot.world.scenario import ScenarioError, load_scenario

        try:
            return len(load_scenario(source.removeprefix("builtin:")).groups), source
        except (ScenarioError, ValueError, OSError):
            return None, ""
    return None, ""


def _value_checks(p: Path, data: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    """Offsets, index ranges, positive speeds and radii, goals, and the walkers' crowd rows."""
    off, coff = data["walker_offsets"], data["crowd_offsets"]
    n_w, n_c, n_r = off.shape[0] - 1, data["cells"].shape[0], data["crowd_agent_id"].shape[0]
    n_e, n_f = coff.shape[0], coff.shape[1] - 1
    if off[0] != 0 or off[-1] != n_c or np.any(np.diff(off) < 1):
        raise TraceFileError(
            f"{p}: walker_offsets must start at 0, grow by >= 1 per walker and end at the "
            f"{n_c} path cells, got {off[:3].tolist()}...{off[-2:].tolist()}"
        )
    rows = coff.reshape(-1)
    if (
        coff[0, 0] != 0
        or coff[-1, -1] != n_r
        or np.any(np.diff(coff, axis=1) < 0)
        or np.any(coff[1:, 0] != coff[:-1, -1])
    ):
        raise TraceFileError(
            f"{p}: crowd_offsets must run from 0 to the {n_r} crowd rows without decreasing "
            f"(episode after episode), got {rows[:3].tolist()}...{rows[-2:].tolist()}"
        )

    def bad(key: str, mask: NDArray[np.bool_], what: str) -> None:
        if np.any(mask):
            j = int(np.flatnonzero(mask.reshape(mask.shape[0], -1).any(axis=1))[0])
            raise TraceFileError(f"{p}: {key} must be {what}, got {data[key][j].tolist()} at [{j}]")

    ny, nx = meta["shape"]
    c = data["cells"]
    bad("cells", (c < 0) | (c >= np.array([ny, nx])), f"inside the {ny}x{nx} grid (iy, ix)")
    bad("cells", data["blocked"][np.clip(c[:, 0], 0, ny - 1), np.clip(c[:, 1], 0, nx - 1)],
        "free cells (not blocked)")  # fmt: skip
    bad("headings", (data["headings"] < 0) | (data["headings"] > 7), "in 0..7")
    bad("frames", (data["frames"] < 0) | (data["frames"] >= n_f),
        f"in [0, {n_f}) (the frames of crowd_offsets)")  # fmt: skip
    owner = np.repeat(np.arange(n_w), np.diff(off))
    back = np.flatnonzero((np.diff(data["frames"]) < 0) & (owner[1:] == owner[:-1]))
    if back.size:
        k = int(back[0]) + 1
        raise TraceFileError(
            f"{p}: frames must not decrease along a walker's path, got {data['frames'][k - 1]} "
            f"then {data['frames'][k]} at [{k}] (walker {owner[k]})"
        )
    bad("walker_episode", (data["walker_episode"] < 0) | (data["walker_episode"] >= n_e),
        f"in [0, {n_e}) (the episodes of crowd_offsets)")  # fmt: skip
    bad("walker_speed", ~(data["walker_speed"] > 0), "> 0 m/s")
    bad("walker_radius", ~(data["walker_radius"] > 0), "> 0 m")
    n_g, of = _group_count(meta)
    if n_g is not None:
        bad("walker_group", (data["walker_group"] < 0) | (data["walker_group"] >= n_g),
            f"in [0, {n_g}) (the groups of {of})")  # fmt: skip
    else:
        bad("walker_group", data["walker_group"] < 0, ">= 0")
    if n_w:
        last = c[off[1:] - 1]
        bad("walker_goal", np.any(data["walker_goal"] != last, axis=1),
            "the walker's last path cell (iy, ix)")  # fmt: skip
    id_limit = 2**31
    for key in ("walker_agent_id", "crowd_agent_id"):
        bad(key, (data[key] < 0) | (data[key] >= id_limit), f"in [0, {id_limit})")
    if n_w:
        # Every cell of a walker's path was entered at a frame where the walker is a crowd row.
        frame_of_row = np.repeat(np.arange(n_e * n_f), np.diff(coff, axis=1).reshape(-1))
        row_keys = frame_of_row * id_limit + data["crowd_agent_id"]
        ep = data["walker_episode"][owner]
        aid = data["walker_agent_id"][owner]
        keys = (ep * n_f + data["frames"]) * id_limit + aid
        missing = np.flatnonzero(~np.isin(keys, row_keys))
        if missing.size:
            k = int(missing[0])
            raise TraceFileError(
                f"{p}: walker_agent_id {int(aid[k])} of walker {int(owner[k])} has no crowd row "
                f"at episode {int(ep[k])} frame {int(data['frames'][k])} (the frame of its "
                f"path cell {k})"
            )


def load_traces(path: str | Path) -> TraceSet:
    """Read and validate a trace file (a directory holding ``traces.npz``, or the file).

    Checked: the ``meta`` fields (types, ranges; ``seeds`` one integer per episode), every
    array's dtype and shape (the table in the module docstring), finite floats, offsets that
    partition the path cells and the crowd rows, cells free and inside the grid, headings in
    ``0..7``, frames inside the episode and not decreasing along a path, episode and group
    indices in range (groups: when ``meta.groups`` is there), speeds and radii > 0, each goal
    equal to its path's last cell, each walker a crowd row at every frame of its path, and
    every path a chain of valid lattice moves.

    Raises:
        TraceFileError: naming the file and the field: missing, unreadable, wrong schema, or
            any check above failed.
    """
    p = Path(path)
    if p.is_dir():
        p = p / TRACE_FILE
    if not p.is_file():
        raise TraceFileError(f"{p}: trace file not found (run `crowdpilot irl traces` first)")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise TraceFileError(f"{p}: not a readable .npz trace file ({exc})") from exc
    try:
        meta = json.loads(str(data.pop("meta")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise TraceFileError(f"{p}: missing or corrupt 'meta' entry") from exc
    if not isinstance(meta, dict) or meta.get("schema_version") != SCHEMA_VERSION:
        got = meta.get("schema_version") if isinstance(meta, dict) else None
        raise TraceFileError(f"{p}: schema_version {got!r}, expected {SCHEMA_VERSION}")
    try:
        _meta_checks(p, meta)
        _dtype_checks(p, data)
        _shape_checks(p, data, meta)
        _value_checks(p, data, meta)
    except TraceFileError:
        raise
    except ValueError as exc:  # the crowdpilot.irl.checks messages already name p and the key
        raise TraceFileError(str(exc)) from exc
    meta["path"] = str(p)
    ts = TraceSet(data, meta)
    for i in range(len(ts)):
        st = ts.trace(i).states
        if st.size > 1:
            try:
                ts.lattice.actions_of(st)
            except ValueError as exc:
                raise TraceFileError(f"{p}: cells/headings of walker {i}: {exc}") from exc
    return ts
