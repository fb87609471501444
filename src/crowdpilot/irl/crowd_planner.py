"""A robot that plans on the lattice and walks through a live crowd (Henry et al. 2010, Sec. 2.4).

The robot is an :class:`~crowdpilot.crowd.state.ExternalAgents` of the crowd model: the crowd
sees it (density, velocity, minimum distance) and reacts, but the model never moves it. Each
simulation step the robot walks at a fixed speed (the replaced pedestrian's preferred speed)
towards the centre of the next cell of its plan; when it reaches that centre it has *entered*
the cell, and it replans with A* from its new lattice state (leftover walking distance of the
step is carried on). Costs come from a :class:`CostModel`:

* :class:`LearnedCost`: ``theta . f`` with features of the *current* crowd (density and mean
  velocity splatted from the active pedestrians with
  :func:`~crowdpilot.crowd.continuum.splat_density_velocity`) within ``radius`` cells
  (Euclidean, cell centres) of the robot's cell and the prior fields elsewhere, exactly the
  world estimate ``W_t`` of :mod:`crowdpilot.irl.local`. Only the cells inside the sensed
  window are recomputed per replan (the cell features of the built-in set depend on the
  cell's own fields only); feature sets with ``"edge"`` features are recomputed in full.
  The A* heuristic is ``theta_distance * octile`` (admissible, all features >= 0).
* :class:`ShortestCost`: the distance feature only (metres), the baseline.

Both planners use the same A* with its default straight-line tie-break
(:func:`~crowdpilot.irl.astar.astar`, ``tie_break=1e-6``): among (nearly) equal-cost lattice
paths the one closest to the segment from the robot's current cell to the goal wins, so the
robot does not pick an arbitrary octile path far from the straight line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from crowdpilot.crowd.continuum import splat_density_velocity
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.irl.astar import astar
from crowdpilot.irl.features import FeatureSet, clearance_map
from crowdpilot.irl.lattice import FloatArray, IntArray, Lattice


class CostModel(Protocol):
    """Move costs for a replan."""

    heuristic_weight: float

    def __call__(
        self, cell: tuple[int, int], density: FloatArray, velocity: FloatArray
    ) -> FloatArray:
        """``(S, A)`` costs for a robot in ``cell`` seeing the given full-grid fields."""
        ...


@dataclass
class ShortestCost:
    """Distance-only costs (metres per move); ignores the crowd."""

    lattice: Lattice
    heuristic_weight: float = 1.0

    def __post_init__(self) -> None:
        """Precompute the cost table."""
        lat = self.lattice
        self._cost = np.where(lat.nxt >= 0, lat.length, np.inf)

    def __call__(
        self, cell: tuple[int, int], density: FloatArray, velocity: FloatArray
    ) -> FloatArray:
        """The fixed distance costs."""
        return np.asarray(self._cost)


@dataclass
class LearnedCost:
    """Learned costs with locally sensed crowd features (see the module docstring).

    Args:
        lattice: Full lattice.
        features: Feature set of the weights.
        theta: ``(K,)`` weights, >= 0.
        radius: Sensing radius in cells.
        prior_density: ``(ny, nx)`` prior density outside the sensed disc (default 0).
        prior_velocity: ``(ny, nx, 2)`` prior velocity, m/s (default 0).
    """

    lattice: Lattice
    features: FeatureSet
    theta: FloatArray
    radius: float
    prior_density: FloatArray | None = None
    prior_velocity: FloatArray | None = None
    heuristic_weight: float = field(init=False)

    def __post_init__(self) -> None:
        """Validate and precompute the prior costs."""
        lat = self.lattice
        ny, nx = lat.shape
        th = np.asarray(self.theta, dtype=np.float64)
        if (
            th.shape != (self.features.num_features,)
            or np.any(th < 0)
            or not np.all(np.isfinite(th))
        ):
            raise ValueError(
                f"theta must be finite, >= 0, with shape ({self.features.num_features},)"
            )
        if not self.radius >= 0:
            raise ValueError(f"radius must be >= 0, got {self.radius}")
        self.theta = th
        self._pd = np.zeros((ny, nx)) if self.prior_density is None else self.prior_density
        self._pv = np.zeros((ny, nx, 2)) if self.prior_velocity is None else self.prior_velocity
        self._clear = clearance_map(lat.blocked, lat.cell_size)
        prior = self.features.compute(lat, self._pd, self._pv, self._clear)
        m = prior.per_metre
        self._tm, self._tn = th * m, th * ~m
        self._u0 = prior.phi @ self._tm
        self._v0 = prior.phi @ self._tn
        self._p = prior.psi @ self._tm
        self._q = prior.psi @ self._tn
        self._windowed = prior.edge is None
        self._tgt = np.maximum(lat.nxt, 0)
        self._sub: dict[tuple[int, int, int, int], tuple[Lattice, IntArray]] = {}
        self.heuristic_weight = (
            float(th[self.features.index("distance")])
            if "distance" in self.features.labels
            else 0.0
        )

    def _window(self, y0: int, y1: int, x0: int, x1: int) -> tuple[Lattice, IntArray]:
        key = (y0, y1, x0, x1)
        hit = self._sub.get(key)
        if hit is None:
            lat = self.lattice
            sub = Lattice(lat.blocked[y0:y1, x0:x1], lat.cell_size, lat.turns, lat.corner_cutting)
            gy, gx = np.meshgrid(np.arange(y0, y1), np.arange(x0, x1), indexing="ij")
            idx = ((gy * lat.shape[1] + gx)[..., None] * 8 + np.arange(8)).reshape(-1)
            hit = (sub, idx)
            if len(self._sub) > 4096:
                self._sub.clear()
            self._sub[key] = hit
        return hit

    def __call__(
        self, cell: tuple[int, int], density: FloatArray, velocity: FloatArray
    ) -> FloatArray:
        """Costs ``(S, A)`` with the fields sensed from ``cell``."""
        lat = self.lattice
        ny, nx = lat.shape
        cy, cx = int(cell[0]), int(cell[1])
        r = math.ceil(self.radius)
        if not self._windowed:
            gy, gx = np.ogrid[0:ny, 0:nx]
            seen = (gy - cy) ** 2 + (gx - cx) ** 2 <= self.radius**2
            dens = np.where(seen, density, self._pd)
            vel = np.where(seen[..., None], velocity, self._pv)
            return self.features.compute(lat, dens, vel, self._clear).cost(self.theta)
        y0, y1 = max(0, cy - r), min(ny, cy + r + 1)
        x0, x1 = max(0, cx - r), min(nx, cx + r + 1)
        sub, idx = self._window(y0, y1, x0, x1)
        gy, gx = np.ogrid[y0:y1, x0:x1]
        seen = (gy - cy) ** 2 + (gx - cx) ** 2 <= self.radius**2
        dens = np.where(seen, density[y0:y1, x0:x1], self._pd[y0:y1, x0:x1])
        vel = np.where(seen[..., None], velocity[y0:y1, x0:x1], self._pv[y0:y1, x0:x1])
        f = self.features.compute(sub, dens, vel, self._clear[y0:y1, x0:x1])
        u = self._u0.copy()
        v = self._v0.copy()
        u[idx] = f.phi @ self._tm
        v[idx] = f.phi @ self._tn
        t = self._tgt
        c = lat.length * (u[t] + self._p[None, :]) + v[t] + self._q[None, :]
        return np.where(lat.nxt >= 0, c, np.inf)


@dataclass
class RobotRun:
    """Outcome of one plan-and-walk run.

    Attributes:
        cells: ``(n, 2)`` cells ``(iy, ix)`` the robot entered, start cell first.
        positions: ``(steps+1, 2)`` robot positions per simulation step, metres.
        reached: Whether the robot entered the goal cell.
        steps: Simulation steps taken.
        replans: Number of A* calls.
        final_state: Crowd state at the end.
        min_clearance: Smallest centre distance robot - pedestrian minus both radii, metres.
    """

    cells: IntArray
    positions: FloatArray
    reached: bool
    steps: int
    replans: int
    final_state: CrowdState
    min_clearance: float


def heading_towards(start: tuple[int, int], goal: tuple[int, int]) -> int:
    """Lattice heading (0..7) closest to the direction from ``start`` to ``goal`` cells."""
    dy, dx = goal[0] - start[0], goal[1] - start[1]
    if dx == 0 and dy == 0:
        return 0
    return round(math.atan2(dy, dx) / (math.pi / 4)) % 8


def crowd_fields(
    state: CrowdState,
    origin: tuple[float, float],
    cell_size: float,
    shape: tuple[int, int],
    rho_bar: float = 0.5,
) -> tuple[FloatArray, FloatArray]:
    """Density ``(ny, nx)`` and mean velocity ``(ny, nx, 2)`` of the active pedestrians."""
    a = state.active
    return splat_density_velocity(
        state.positions[a], state.velocities[a], None, origin, cell_size, shape, rho_bar
    )


def run_robot(
    model: Any,
    crowd: CrowdState,
    lattice: Lattice,
    origin: tuple[float, float],
    start_xy: tuple[float, float],
    goal: tuple[int, int],
    speed: float,
    cost_model: CostModel,
    dt: float,
    max_steps: int,
    radius: float = 0.25,
    start_cell: tuple[int, int] | None = None,
    rho_bar: float = 0.5,
) -> RobotRun:
    """Insert the robot into the crowd and let it plan-and-walk to ``goal``.

    Args:
        model: Crowd model, already ``reset`` (its rng positioned as wanted).
        crowd: Crowd state to start from (not modified).
        lattice: Planning lattice over the scenario's raster (same origin as ``origin``).
        origin: World ``(x, y)`` of the lattice's lower-left corner, metres.
        start_xy: Robot start position, metres.
        goal: Goal cell ``(iy, ix)``.
        speed: Walking speed, m/s (> 0).
        cost_model: Move costs per replan (:class:`LearnedCost` or :class:`ShortestCost`).
        dt: Simulation step, seconds.
        max_steps: Step limit (the run stops early at the goal).
        radius: Robot radius, metres (seen by the crowd).
        start_cell: Start cell (default: the cell containing ``start_xy``).
        rho_bar: Splatting corner density of the crowd fields.

    Raises:
        ValueError: goal or start in an obstacle / outside the grid, bad speed or steps.
        UnreachableGoalError: no lattice path from the start to the goal.
    """
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be > 0 m/s, got {speed}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    lattice.goal_states(goal)  # raises for a blocked / outside goal
    h = lattice.cell_size
    ny, nx = lattice.shape
    pos = np.asarray(start_xy, dtype=np.float64).copy()
    if start_cell is None:
        start_cell = (
            int(np.clip(math.floor((pos[1] - origin[1]) / h), 0, ny - 1)),
            int(np.clip(math.floor((pos[0] - origin[0]) / h), 0, nx - 1)),
        )
    if lattice.blocked[start_cell]:
        raise ValueError(f"start cell {start_cell} is inside an obstacle")

    def centre(state_index: int) -> FloatArray:
        iy, ix, _ = lattice.decode(state_index)
        return np.array([origin[0] + (int(ix) + 0.5) * h, origin[1] + (int(iy) + 0.5) * h])

    def replan(s: int, st: CrowdState) -> IntArray:
        iy, ix, _ = lattice.decode(s)
        dens, vel = crowd_fields(st, origin, h, (ny, nx), rho_bar)
        cost = cost_model((int(iy), int(ix)), dens, vel)
        return astar(lattice, cost, s, goal, cost_model.heuristic_weight).states

    s = int(lattice.state_index(start_cell[0], start_cell[1], heading_towards(start_cell, goal)))
    cells = [start_cell]
    state = crowd.copy()
    reached = start_cell == tuple(goal)
    plan = replan(s, state) if not reached else np.array([s])
    replans = 1
    k = 0  # index of the current state in plan
    vel = np.zeros(2)
    positions = [pos.copy()]
    min_clear = math.inf
    steps = 0
    while not reached and steps < max_steps:
        ext = ExternalAgents.single(pos, vel, radius)
        state = model.step(state, dt, ext)
        steps += 1
        budget = speed * dt
        new = pos.copy()
        while budget > 1e-12 and not reached:
            target = centre(int(plan[k + 1]))
            d = float(np.linalg.norm(target - new))
            if d > budget:
                new += (target - new) * (budget / d)
                break
            new = target
            budget -= d
            k += 1
            s = int(plan[k])
            iy, ix, _ = lattice.decode(s)
            cells.append((int(iy), int(ix)))
            if cells[-1] == tuple(goal):
                reached = True
                break
            plan = replan(s, state)
            replans += 1
            k = 0
        vel = (new - pos) / dt
        pos = new
        positions.append(pos.copy())
        a = state.active
        if a.any():
            gap = np.linalg.norm(state.positions[a] - pos, axis=1) - state.radii[a] - radius
            min_clear = min(min_clear, float(gap.min()))
    return RobotRun(
        np.asarray(cells, dtype=np.int64).reshape(-1, 2),
        np.asarray(positions),
        reached,
        steps,
        replans,
        state,
        min_clear,
    )
