"""Columnar trajectory files (``.npz``): one row per active agent per recorded frame.

Format (schema version 1), every array of length ``R`` (rows) unless noted:

==============  =======  =====  ===============================================
key             dtype    unit   meaning
==============  =======  =====  ===============================================
frame           int64    -      step index (0 = initial state)
t               float64  s      simulated time of the frame
agent_id        int64    -      unique id of the agent within the run
group           int64    -      group index (see ``group_names``)
x, y            float64  m      position in the world frame
vx, vy          float64  m/s    velocity over the step that ended at the frame
radius          float64  m      body radius
group_names     str      -      (G,) group names of the scenario
meta            str      -      () JSON: schema_version, scenario, model, seed, dt
==============  =======  =====  ===============================================

Rows are sorted by ``frame`` then slot; ``frame`` >= 0, ``group`` indexes ``group_names``,
``radius`` > 0. :func:`load_trajectories` validates all of it and raises
:class:`TrajectoryFileError` naming the file, the column and the problem.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from crowdpilot.crowd.state import CrowdState
from crowdpilot.files import write_atomic
from crowdpilot.values import is_real

SCHEMA_VERSION = 1
_COLUMNS: dict[str, type] = {
    "frame": np.int64,
    "t": np.float64,
    "agent_id": np.int64,
    "group": np.int64,
    "x": np.float64,
    "y": np.float64,
    "vx": np.float64,
    "vy": np.float64,
    "radius": np.float64,
}


class TrajectoryFileError(ValueError):
    """A trajectory file is missing, corrupt, or of an unknown schema."""


@dataclass
class Trajectories:
    """Recorded agent trajectories in columnar form (see the module docstring).

    Attributes:
        columns: Column name -> array of shape ``(R,)``.
        group_names: Group names, index = ``group`` value.
        meta: Run metadata (``scenario``, ``model``, ``seed``, ``dt``, ...).
    """

    columns: dict[str, NDArray[Any]]
    group_names: list[str]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        """Number of rows."""
        return int(self.columns["frame"].shape[0])

    @property
    def num_frames(self) -> int:
        """Number of recorded frames (max frame index + 1)."""
        return int(self.columns["frame"].max()) + 1 if len(self) else 0

    def agent_ids(self) -> NDArray[np.int64]:
        """Sorted unique agent ids."""
        return np.unique(self.columns["agent_id"])

    def path(self, agent_id: int) -> NDArray[np.float64]:
        """Positions of one agent over time, shape ``(T_i, 2)``, metres."""
        rows = self.columns["agent_id"] == agent_id
        return np.stack([self.columns["x"][rows], self.columns["y"][rows]], axis=-1)

    def frame(self, index: int) -> dict[str, NDArray[Any]]:
        """Every column restricted to one frame."""
        rows = self.columns["frame"] == index
        return {k: v[rows] for k, v in self.columns.items()}


class TrajectoryRecorder:
    """Accumulates frames of an unbatched :class:`CrowdState` into :class:`Trajectories`."""

    def __init__(self, group_names: list[str], meta: dict[str, Any]) -> None:
        self._chunks: list[dict[str, NDArray[Any]]] = []
        self.group_names = list(group_names)
        self.meta = dict(meta)

    def record(self, frame: int, state: CrowdState) -> None:
        """Append the active agents of ``state`` (no batch axis) as frame ``frame``."""
        if state.batch_shape:
            raise ValueError("TrajectoryRecorder records one world; got a batched state")
        a = state.active
        n = int(a.sum())
        self._chunks.append(
            {
                "frame": np.full(n, frame, np.int64),
                "t": np.full(n, float(state.time)),
                "agent_id": state.ids[a].astype(np.int64),
                "group": state.groups[a].astype(np.int64),
                "x": state.positions[a, 0].copy(),
                "y": state.positions[a, 1].copy(),
                "vx": state.velocities[a, 0].copy(),
                "vy": state.velocities[a, 1].copy(),
                "radius": state.radii[a].copy(),
            }
        )

    def result(self) -> Trajectories:
        """All recorded frames as one :class:`Trajectories`."""
        cols = {
            k: (
                np.concatenate([c[k] for c in self._chunks]) if self._chunks else np.zeros(0, dtype)
            )
            for k, dtype in _COLUMNS.items()
        }
        return Trajectories(cols, self.group_names, {**self.meta, "schema_version": SCHEMA_VERSION})


def save_trajectories(traj: Trajectories, path: str | Path) -> Path:
    """Write ``traj`` to ``path`` (``.npz``) atomically (temp file + rename)."""
    path = Path(path)
    meta = json.dumps({**traj.meta, "schema_version": SCHEMA_VERSION})
    arrays: dict[str, Any] = {k: np.asarray(v, _COLUMNS[k]) for k, v in traj.columns.items()}
    arrays["group_names"] = np.asarray(traj.group_names, dtype=str)
    arrays["meta"] = np.asarray(meta)
    write_atomic(path, lambda f: np.savez_compressed(f, **arrays), "wb")
    return path


def load_trajectories(path: str | Path) -> Trajectories:
    """Read and validate a trajectory file written by :func:`save_trajectories`.

    Raises:
        TrajectoryFileError: the file is missing, not an npz archive, lacks a column, has
            columns of different lengths or wrong dtypes, unsorted or negative frames, times
            that are negative or not one per frame increasing with it, an agent twice in a
            frame, group indices outside ``group_names``, radii <= 0, a ``meta.dt`` that is
            not > 0, or a different schema version.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryFileError(f"{path}: trajectory file not found")
    if not zipfile.is_zipfile(path):
        # np.load would call any other file "pickled (object) data"
        raise TrajectoryFileError(f"{path}: not a .npz trajectory file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise TrajectoryFileError(f"{path}: not a readable .npz trajectory file ({exc})") from exc
    try:
        meta = json.loads(str(data["meta"]))
    except (KeyError, json.JSONDecodeError) as exc:
        raise TrajectoryFileError(f"{path}: missing or corrupt 'meta' entry") from exc
    if not isinstance(meta, dict):
        raise TrajectoryFileError(f"{path}: 'meta' must be a JSON object")
    dt = meta.get("dt")
    if dt is not None and (not is_real(dt) or not 0 < dt < math.inf):
        raise TrajectoryFileError(f"{path}: meta.dt must be a number > 0 (seconds), got {dt!r}")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise TrajectoryFileError(
            f"{path}: schema_version {meta.get('schema_version')!r}, expected {SCHEMA_VERSION}"
        )
    missing = [k for k in (*_COLUMNS, "group_names") if k not in data]
    if missing:
        raise TrajectoryFileError(f"{path}: missing column(s) {', '.join(missing)}")
    lengths = {k: data[k].shape for k in _COLUMNS}
    if len(set(lengths.values())) != 1 or data["frame"].ndim != 1:
        raise TrajectoryFileError(f"{path}: columns must be 1-D of equal length, got {lengths}")
    for k, dtype in _COLUMNS.items():
        if data[k].dtype != dtype:
            raise TrajectoryFileError(
                f"{path}: column {k} has dtype {data[k].dtype}, expected {np.dtype(dtype)}"
            )
    cols = {k: data[k] for k in _COLUMNS}
    for k in ("t", "x", "y", "vx", "vy", "radius"):
        if not np.all(np.isfinite(cols[k])):
            raise TrajectoryFileError(f"{path}: column {k} contains NaN or inf")
    names = data["group_names"]
    if names.ndim != 1 or names.dtype.kind != "U":
        raise TrajectoryFileError(
            f"{path}: group_names must be a 1-D array of strings, got shape {names.shape} "
            f"dtype {names.dtype}"
        )
    _check_rows(path, cols, len(names))
    return Trajectories(cols, [str(g) for g in names], meta)


def _check_rows(path: Path, cols: dict[str, NDArray[Any]], num_groups: int) -> None:
    """Row invariants of the format; :class:`TrajectoryFileError` naming the column and row."""

    def first(bad: NDArray[np.bool_]) -> int:
        return int(np.flatnonzero(bad)[0])

    frame, group, radius = cols["frame"], cols["group"], cols["radius"]
    if np.any(frame < 0):
        i = first(frame < 0)
        raise TrajectoryFileError(f"{path}: column frame must be >= 0, row {i} has {frame[i]}")
    if np.any(np.diff(frame) < 0):
        i = first(np.diff(frame) < 0) + 1
        raise TrajectoryFileError(
            f"{path}: column frame must be sorted (non-decreasing), row {i} has frame "
            f"{frame[i]} after {frame[i - 1]}"
        )
    outside = (group < 0) | (group >= num_groups)
    if np.any(outside):
        i = first(outside)
        raise TrajectoryFileError(
            f"{path}: column group must index group_names (0..{num_groups - 1}), row {i} has "
            f"{group[i]}"
        )
    if np.any(radius <= 0):
        i = first(radius <= 0)
        raise TrajectoryFileError(f"{path}: column radius must be > 0 m, row {i} has {radius[i]}")
    t, ids = cols["t"], cols["agent_id"]
    if np.any(t < 0):
        i = first(t < 0)
        raise TrajectoryFileError(f"{path}: column t must be >= 0 s, row {i} has {t[i]}")
    later = np.diff(frame) > 0
    if np.any(later & (np.diff(t) <= 0)) or np.any(~later & (np.diff(t) != 0)):
        i = first((later & (np.diff(t) <= 0)) | (~later & (np.diff(t) != 0))) + 1
        raise TrajectoryFileError(
            f"{path}: column t must be one time per frame, increasing with it; row {i} has "
            f"t {t[i]} at frame {frame[i]} after t {t[i - 1]} at frame {frame[i - 1]}"
        )
    order = np.lexsort((ids, frame))
    twice = (np.diff(frame[order]) == 0) & (np.diff(ids[order]) == 0)
    if np.any(twice):
        i = int(order[first(twice) + 1])
        raise TrajectoryFileError(
            f"{path}: agent_id {ids[i]} appears twice in frame {frame[i]} (row {i})"
        )
