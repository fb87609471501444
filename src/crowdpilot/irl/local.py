"""Locally observable, dynamic MaxEnt IRL (Henry, Vollmer, Ferris & Fox, ICRA 2010).

Each step ``t`` of a demonstration becomes one *local demonstration*:

1. World estimate ``W_t``: crowd fields within ``radius`` cells (Euclidean, cell centres) of
   the walker's cell come from the fields the walker saw at ``t``; elsewhere the *prior* fields
   (default: empty crowd, so only static features such as distance, turning, obstacles fire).
2. Local problem: the states of a square window of half-width ``window`` cells around the
   walker (clipped to the grid) plus a one-cell ring around it. Ring states and goal-cell
   states absorb; at the horizon ``H`` the paths stop. The log value of a path that stops at a
   non-goal state ``s`` (in the ring, or alive at ``H``) is the *terminal prior*
   ``V_term(s) = -theta_distance * d(s)``, ``d`` = octile or geodesic (obstacle-aware,
   precomputed per goal) distance to the goal in metres. This is a cheap stand-in for the
   soft value of the full problem beyond the window, and it is a lower bound on the cost-to-go
   (so ``-V_term`` never overestimates the remaining cost for ``theta >= 0``).
3. Gradient of ``-log P(local prefix)`` where the prefix is the demo from ``s_t`` for up to
   ``H`` steps, cut where it enters an absorbing state: ``f~ - E[f]`` with both sides
   including, when ``terminal_gradient``, the terminal term ``d(end) e_distance``
   (``d/dtheta`` of ``-V_term``). Features are always evaluated in ``W_t``.
4. One stochastic (Adam on log-weights) step per local demonstration.

Reduction to the full problem: with ``terminal="none"`` the terminal prior is ``-inf`` (paths
must reach the goal by ``H``) and there is no ring inside the grid when ``window`` covers it;
with static fields, ``radius`` covering the grid and ``H`` equal to the full horizon, the local
problem at ``t = 0`` is exactly the full MaxEnt problem of :mod:`crowdpilot.irl.maxent` and the
local gradient equals the full gradient of that demonstration (tested).

Cost per update: a ``(2w+3)^2 x 8``-state problem for ``H`` steps (about 4,200 states for
``w = 10``), independent of the grid size.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray

from crowdpilot.irl.astar import cost_to_go
from crowdpilot.irl.features import FeatureSet, FloatArray, clearance_map
from crowdpilot.irl.lattice import IntArray, Lattice
from crowdpilot.irl.maxent import solve_lattice


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One demonstrated path plus the crowd fields the walker saw at each step.

    Attributes:
        states: ``(L+1,)`` lattice states (``L >= 1`` moves), ending in the goal cell.
        density: ``(L+1, ny, nx)`` people per cell at each step, or ``(ny, nx)`` if static.
        velocity: ``(L+1, ny, nx, 2)`` mean crowd velocity in m/s, or ``(ny, nx, 2)``.
        goal: Goal cell ``(iy, ix)``; default: the cell of the last state (set by the learner).
        source: Optional lazy field provider ``source(t) -> (density (ny, nx), velocity
            (ny, nx, 2))`` for step ``t``; when given, ``density``/``velocity`` may be None
            (used by :mod:`crowdpilot.irl.traces` to avoid storing ``L+1`` full-grid fields).
    """

    states: IntArray
    density: FloatArray | None
    velocity: FloatArray | None
    goal: tuple[int, int] | None = None
    source: Callable[[int], tuple[FloatArray, FloatArray]] | None = None

    def __post_init__(self) -> None:
        """Validate shapes."""
        s = np.asarray(self.states, dtype=np.int64)
        if s.ndim != 1 or s.size < 2:
            raise ValueError("a Demonstration needs at least two states (one move)")
        object.__setattr__(self, "states", s)
        if self.source is not None and self.density is None and self.velocity is None:
            return
        d = np.asarray(self.density)
        v = np.asarray(self.velocity)
        if d.ndim == 2:
            ok = v.shape == (*d.shape, 2)
        elif d.ndim == 3:
            ok = d.shape[0] == s.size and v.shape == (*d.shape, 2)
        else:
            ok = False
        if not ok:
            raise ValueError(
                f"density must be (ny, nx) or (L+1={s.size}, ny, nx) with velocity (..., 2); "
                f"got {d.shape} and {v.shape}"
            )
        object.__setattr__(self, "density", d)
        object.__setattr__(self, "velocity", v)

    @property
    def num_steps(self) -> int:
        """``L``, number of moves."""
        return int(self.states.size - 1)

    def fields_at(self, t: int) -> tuple[FloatArray, FloatArray]:
        """Density ``(ny, nx)`` and velocity ``(ny, nx, 2)`` seen at step ``t``."""
        if self.source is not None:
            return self.source(t)
        assert self.density is not None
        assert self.velocity is not None
        if self.density.ndim == 2:
            return self.density, self.velocity
        return self.density[t], self.velocity[t]


@dataclass(frozen=True)
class LocalConfig:
    """Parameters of the locally observable learner.

    Attributes:
        radius: Sensing radius in cells (fields refreshed within it), >= 0.
        horizon: Local horizon ``H`` in steps, >= 1.
        window: Half-width of the local window in cells (default ``max(radius, horizon)``;
            with ``window >= horizon`` the walker cannot leave it within ``H`` steps).
        terminal: Terminal prior: ``"octile"``, ``"geodesic"`` or ``"none"`` (see module doc).
        terminal_gradient: Include the terminal prior's dependence on theta in the gradient.
        lr: Adam step size on log-weights.
        stride: Use every ``stride``-th time step of each demonstration.
        min_weight: Lower bound on every weight (> 0).
    """

    radius: float = 10.0
    horizon: int = 10
    window: int | None = None
    terminal: Literal["octile", "geodesic", "none"] = "octile"
    terminal_gradient: bool = True
    lr: float = 0.02
    stride: int = 1
    min_weight: float = 1e-6

    def __post_init__(self) -> None:
        """Validate every field."""
        if not self.radius >= 0:
            raise ValueError(f"radius must be >= 0, got {self.radius}")
        if int(self.horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.window is not None and int(self.window) < 0:
            raise ValueError(f"window must be >= 0, got {self.window}")
        if self.terminal not in ("octile", "geodesic", "none"):
            raise ValueError(f"terminal must be octile/geodesic/none, got {self.terminal!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if int(self.stride) < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if not self.min_weight > 0:
            raise ValueError(f"min_weight must be > 0, got {self.min_weight}")

    @property
    def half_width(self) -> int:
        """Effective window half-width in cells."""
        if self.window is not None:
            return int(self.window)
        return int(max(math.ceil(self.radius), self.horizon))


@dataclass
class LocalResult:
    """One local update: loss ``-log P(prefix)``, gradient, and the counts."""

    loss: float
    grad: FloatArray
    empirical: FloatArray
    expected: FloatArray
    steps: int


@dataclass
class LocalIRL:
    """Locally observable dynamic IRL on a lattice.

    Args:
        lattice: Full lattice.
        features: Feature set (must contain ``distance`` unless ``terminal == "none"``).
        config: Learner parameters.
        prior_density: ``(ny, nx)`` prior people per cell outside the sensed disc (default 0).
        prior_velocity: ``(ny, nx, 2)`` prior velocity in m/s (default 0).
    """

    lattice: Lattice
    features: FeatureSet
    config: LocalConfig = field(default_factory=LocalConfig)
    prior_density: FloatArray | None = None
    prior_velocity: FloatArray | None = None

    def __post_init__(self) -> None:
        """Precompute static maps."""
        ny, nx = self.lattice.shape
        self._clear = clearance_map(self.lattice.blocked, self.lattice.cell_size)
        self._pd = (
            np.zeros((ny, nx))
            if self.prior_density is None
            else np.asarray(self.prior_density, dtype=np.float64)
        )
        self._pv = (
            np.zeros((ny, nx, 2))
            if self.prior_velocity is None
            else np.asarray(self.prior_velocity, dtype=np.float64)
        )
        if self._pd.shape != (ny, nx) or self._pv.shape != (ny, nx, 2):
            raise ValueError("prior fields must be (ny, nx) and (ny, nx, 2)")
        if "distance" in self.features.labels:
            self._dcol = self.features.index("distance")
        elif self.config.terminal != "none":
            raise ValueError("terminal prior needs the 'distance' feature (or terminal='none')")
        else:
            self._dcol = -1
        self._dist_cache: dict[tuple[int, int], FloatArray] = {}
        self._sub_cache: dict[tuple[int, int, int, int], Lattice] = {}

    def _goal_distance(self, goal: tuple[int, int]) -> FloatArray:
        """Per-cell distance to the goal, metres, shape ``(ny, nx)`` (cached)."""
        if goal not in self._dist_cache:
            lat = self.lattice
            ny, nx = lat.shape
            if self.config.terminal == "geodesic":
                d = cost_to_go(lat, np.where(lat.nxt >= 0, lat.length, np.inf), goal)
                d = d.reshape(ny, nx, 8).min(axis=2)
            else:
                lat.goal_states(goal)  # validates
                d = lat.octile_distance(goal).reshape(ny, nx, 8)[:, :, 0]
            self._dist_cache[goal] = d
        return self._dist_cache[goal]

    def _sub_lattice(self, y0: int, y1: int, x0: int, x1: int) -> Lattice:
        key = (y0, y1, x0, x1)
        lat = self._sub_cache.get(key)
        if lat is None:
            full = self.lattice
            lat = Lattice(
                full.blocked[y0:y1, x0:x1], full.cell_size, full.turns, full.corner_cutting
            )
            if len(self._sub_cache) > 4096:
                self._sub_cache.clear()
            self._sub_cache[key] = lat
        return lat

    def local_gradient(self, theta: object, demo: Demonstration, t: int) -> LocalResult:
        """Loss and gradient of the local demonstration starting at step ``t`` of ``demo``."""
        cfg = self.config
        th = np.asarray(theta, dtype=np.float64)
        lat = self.lattice
        ny, nx = lat.shape
        goal = demo.goal if demo.goal is not None else _cell(lat, int(demo.states[-1]))
        if not 0 <= t < demo.num_steps:
            raise ValueError(f"t must be in [0, {demo.num_steps}), got {t}")
        w = cfg.half_width
        s_t = int(demo.states[t])
        cy, cx = divmod(s_t // 8, nx)
        y0, y1 = max(0, cy - w - 1), min(ny, cy + w + 2)
        x0, x1 = max(0, cx - w - 1), min(nx, cx + w + 2)
        sub = self._sub_lattice(y0, y1, x0, x1)
        hx = x1 - x0
        # World estimate W_t on the window.
        dens_t, vel_t = demo.fields_at(t)
        d_win = np.asarray(dens_t)[y0:y1, x0:x1].astype(np.float64, copy=False)
        v_win = np.asarray(vel_t)[y0:y1, x0:x1].astype(np.float64, copy=False)
        if d_win.shape != (y1 - y0, hx) or v_win.shape != (y1 - y0, hx, 2):
            raise ValueError(f"crowd fields at step {t} do not cover the {ny}x{nx} grid")
        dens, vel = _window_fields(
            d_win, v_win, self._pd, self._pv, y0, x0, cy, cx, float(cfg.radius) ** 2
        )
        feats = self.features.compute(sub, dens, vel, self._clear[y0:y1, x0:x1])
        cost = feats.cost(th)
        # Absorbing states: ring at Chebyshev distance w+1, and the goal cell.
        none = cfg.terminal == "none"
        if none:
            dist_c = np.zeros((0, 0))
            th_d = 0.0
        else:
            dist_c = self._goal_distance(goal)[y0:y1, x0:x1]
            th_d = float(th[self._dcol])
        absorb, goal_s, term, absorb_val, dist_s = _window_states(
            y1 - y0, hx, cy - y0, cx - x0, w, goal[0] - y0, goal[1] - x0, dist_c, th_d, none
        )
        if none:
            if not goal_s.any():
                raise ValueError("terminal='none' needs the goal inside the local window")
            potential = -cost_to_go(sub, cost, (goal[0] - y0, goal[1] - x0))
        else:
            potential = term
        start = ((cy - y0) * hx + (cx - x0)) * 8 + s_t % 8
        p0 = np.zeros(sub.num_states)
        p0[start] = 1.0
        res = solve_lattice(
            sub, cost, potential, absorb, absorb_val, term, int(cfg.horizon), p0, 0.0
        )
        expected = feats.expected_counts(res.edge_counts)
        # Empirical local prefix in W_t, cut where it leaves the window or is absorbed.
        ss = [start]
        for s in demo.states[t + 1 : t + cfg.horizon + 1].tolist():
            iy, ix = divmod(s // 8, nx)
            inside = y0 <= iy < y1 and x0 <= ix < x1
            ss.append(((iy - y0) * hx + (ix - x0)) * 8 + s % 8)
            if not inside or absorb[ss[-1]]:
                break
        acts = sub.actions_of(ss)
        emp = feats.edge_features(ss[:-1], acts).sum(axis=0)
        end = ss[-1]
        end_term = 0.0 if goal_s[end] else float(term[end])
        loss = float(th @ emp) - end_term + float(res.value[start])
        if not none and cfg.terminal_gradient:
            emp = emp.copy()
            emp[self._dcol] += 0.0 if goal_s[end] else dist_s[end]
            expected = expected.copy()
            expected[self._dcol] += float(res.end_mass @ np.where(res.end_mass > 0, dist_s, 0.0))
        return LocalResult(loss, emp - expected, emp, expected, len(ss) - 1)

    def fit(
        self,
        demos: Sequence[Demonstration],
        theta0: object | None = None,
        epochs: int = 5,
        rng: np.random.Generator | None = None,
        average: float = 0.0,
    ) -> FloatArray:
        """Stochastic learning: one Adam step on log-weights per local demonstration.

        Args:
            demos: Demonstrations (non-empty).
            theta0: Initial weights (default ones).
            epochs: Passes over all (demo, t) pairs, shuffled each pass.
            rng: Shuffling randomness (default ``default_rng(0)``).
            average: Iterate averaging (Polyak-Ruppert): return the mean log-weights over the
                last ``average`` fraction of the steps, in ``[0, 1)``; 0 returns the last
                iterate. Averaging removes most of the step-to-step noise of the stochastic
                steps, so the result depends much less on the visiting order.

        Returns:
            Learned weights ``(K,)``, all >= ``min_weight``.
        """
        if not 0.0 <= average < 1.0:
            raise ValueError(f"average must be in [0, 1), got {average!r}")
        if len(demos) == 0:
            raise ValueError("no demonstrations given")
        cfg = self.config
        k = self.features.num_features
        th = np.ones(k) if theta0 is None else np.asarray(theta0, dtype=np.float64).copy()
        if th.shape != (k,) or np.any(th <= 0):
            raise ValueError(f"theta0 must be positive with shape ({k},)")
        rng = np.random.default_rng(0) if rng is None else rng
        pairs = np.array(
            [(i, t) for i, d in enumerate(demos) for t in range(0, d.num_steps, cfg.stride)]
        )
        logt = np.log(th)
        m = np.zeros(k)
        v = np.zeros(k)
        it = 0
        total = int(epochs) * len(pairs)
        first_avg = total - max(1, round(average * total)) if average > 0 else total
        acc = np.zeros(k)
        for _ in range(int(epochs)):
            for i, t in pairs[rng.permutation(len(pairs))]:
                r = self.local_gradient(np.exp(logt), demos[int(i)], int(t))
                g = r.grad * np.exp(logt)
                it += 1
                m = 0.9 * m + 0.1 * g
                v = 0.999 * v + 0.001 * g * g
                logt -= cfg.lr * (m / (1 - 0.9**it)) / (np.sqrt(v / (1 - 0.999**it)) + 1e-12)
                logt = np.maximum(logt, math.log(cfg.min_weight))
                if it > first_avg:
                    acc += logt
        if average > 0 and it > first_avg:
            return np.exp(acc / (it - first_avg))
        return np.exp(logt)


@njit(cache=True)
def _window_fields(
    dens_w: FloatArray,
    vel_w: FloatArray,
    prior_d: FloatArray,
    prior_v: FloatArray,
    y0: int,
    x0: int,
    cy: int,
    cx: int,
    r2: float,
) -> tuple[FloatArray, FloatArray]:
    """Fields of ``W_t`` on a window whose first cell is ``(y0, x0)`` (grid indices).

    ``dens_w (h, w)`` / ``vel_w (h, w, 2)`` are the sensed fields on the window, used within
    ``sqrt(r2)`` cells of ``(cy, cx)`` (cell centres); the full-grid prior fields elsewhere.
    Returns the ``(h, w)`` density and the ``(h, w, 2)`` velocity (m/s).
    """
    hy, hx = dens_w.shape
    dens = np.empty((hy, hx))
    vel = np.empty((hy, hx, 2))
    for i in range(hy):
        gy = y0 + i
        for j in range(hx):
            gx = x0 + j
            if (gy - cy) ** 2 + (gx - cx) ** 2 <= r2:
                dens[i, j] = dens_w[i, j]
                vel[i, j, 0] = vel_w[i, j, 0]
                vel[i, j, 1] = vel_w[i, j, 1]
            else:
                dens[i, j] = prior_d[gy, gx]
                vel[i, j, 0] = prior_v[gy, gx, 0]
                vel[i, j, 1] = prior_v[gy, gx, 1]
    return dens, vel


@njit(cache=True)
def _window_states(
    hy: int,
    hx: int,
    cy: int,
    cx: int,
    w: int,
    gy: int,
    gx: int,
    dist: FloatArray,
    th_d: float,
    none: bool,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], FloatArray, FloatArray, FloatArray]:
    """Per-state arrays of the local problem (window coordinates, ``(S_sub,)`` each).

    Returns ``(absorb, goal, term, absorb_value, dist)``: absorbing states (the goal cell, and
    the ring at Chebyshev distance > ``w`` from ``(cy, cx)`` unless ``none``), goal-cell states,
    terminal log value ``-th_d * dist`` (0 on the goal; ``-inf`` everywhere if ``none``), the
    absorbing log value (0 on the goal, else ``term``) and the distance to the goal in metres
    (0 on the goal and if ``none``).
    """
    n = hy * hx * 8
    absorb = np.zeros(n, dtype=np.bool_)
    goal = np.zeros(n, dtype=np.bool_)
    term = np.empty(n)
    a_val = np.empty(n)
    dist_s = np.zeros(n)
    for i in range(hy):
        for j in range(hx):
            in_goal = i == gy and j == gx
            ring = max(abs(i - cy), abs(j - cx)) > w
            for o in range(8):
                s = (i * hx + j) * 8 + o
                goal[s] = in_goal
                absorb[s] = in_goal or (ring and not none)
                if none:
                    term[s] = -np.inf
                elif in_goal:
                    term[s] = 0.0
                else:
                    term[s] = -th_d * dist[i, j]
                    dist_s[s] = dist[i, j]
                a_val[s] = 0.0 if in_goal else term[s]
    return absorb, goal, term, a_val, dist_s


def _cell(lat: Lattice, s: int) -> tuple[int, int]:
    iy, ix, _ = lat.decode(s)
    return (int(iy), int(ix))
