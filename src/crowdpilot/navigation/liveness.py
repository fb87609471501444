"""The stall clock of the safety layers' liveness rules: progress towards the goal, online.

A world's best distance to its goal (metres) restarts at a new episode (its step counter is
0) or a new goal (``goal_respawn``); a step that beats it by ``progress_m`` (or by half the
distance left to the goal disc, when that is less: :func:`~crowdpilot.evaluation.metrics.
progress_needed`) resets the world's clock, and otherwise the clock counts the env steps
since. It is the measure of :func:`~crowdpilot.evaluation.metrics.longest_stall_s` over a
recorded episode, kept step by step for the worlds of a
:class:`~crowdpilot.navigation.engine.NavEngine`. Used by
:class:`~crowdpilot.navigation.planner_filter.PlannerFilter` (hand the world to the planner)
and :class:`~crowdpilot.navigation.shield.PredictiveShield` (steer it to its goal).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from crowdpilot.evaluation.metrics import STALL_PROGRESS_M, progress_needed


class StallClock:
    """Env steps since each world's last progress towards its goal.

    Attributes:
        progress_m: Gain in distance to the goal that counts as progress, metres.
        stalled: ``(B,)`` steps since the last progress, after the last :meth:`update`.
    """

    def __init__(self, progress_m: float = STALL_PROGRESS_M) -> None:
        if not (np.isfinite(progress_m) and progress_m > 0):
            raise ValueError(f"progress_m must be finite and > 0 metres, got {progress_m!r}")
        self.progress_m = float(progress_m)
        self.stalled = np.zeros(0, dtype=np.int64)
        self._best = np.zeros(0)
        self._goal = np.zeros((0, 2))

    def update(self, engine: Any) -> np.ndarray:
        """Advance the clocks by one step of ``engine``; ``(B,)`` bool, the fresh worlds.

        A fresh world (new episode or goal) restarts its best distance and its clock.
        """
        b = engine.num_envs
        goal = np.asarray(engine.goal, dtype=np.float64)
        d = np.hypot(*(np.asarray(engine.robot[:, :2], dtype=np.float64) - goal).T)
        if self._best.shape[0] != b:
            self._best = d.copy()
            self.stalled = np.zeros(b, dtype=np.int64)
            self._goal = goal.copy()
        fresh = (np.asarray(engine.steps) == 0) | ~np.all(goal == self._goal, axis=1)
        self._goal = goal.copy()
        need = progress_needed(self._best, float(engine.config.goal_size), self.progress_m)
        progress = fresh | (d < self._best - need)
        self._best = np.where(progress, d, self._best)
        self.stalled = np.where(progress, 0, self.stalled + 1)
        return np.asarray(fresh, dtype=bool)
