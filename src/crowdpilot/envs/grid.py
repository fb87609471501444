"""Discrete grid navigation (Bhargava & Bush, discrete stage): GridGoal0/1/2.

Description:
    A point robot with a heading (N/E/S/W) on a ``size x size`` grid (default 20 x 20) must
    reach a goal cell. ``GridGoal0`` is empty; ``GridGoal1`` adds static obstacles drawn as
    pedestrians; ``GridGoal2`` replaces them by pedestrians that move: a crowd model of
    :mod:`crowdpilot.crowd` (social force by default) runs on the scenario's continuous map
    (``crossing``, 20 x 20 m, one cell per metre) and its agents are discretised to the cells
    they stand in. The robot is an external agent of that crowd, so pedestrians react to it.

Action Space:
    ``Discrete(4)``: 0 turn left (90 deg counter-clockwise), 1 turn right, 2 turn back,
    3 move forward one cell along the heading. With ``action_mode="turn"`` (default) turns
    never move the robot. With ``action_mode="relative"`` every action moves: the robot turns,
    then steps one cell along its new heading (left / right / back / forward relative to its
    heading). This is the reading under which the seed's 400-state Q-table can solve GridGoal0:
    a table indexed by the cell alone cannot first turn and then advance in the same cell, so
    with turn-in-place actions it can only walk straight lines. A move off the grid leaves
    the robot in place (a bump, no cost). A move into an obstacle cell is a collision: the
    robot stays in place.

Observation Space (``obs_mode``):
    ``"dict"`` (default), a ``Dict``:

    ==============  =========================  =============================================
    key             space                      meaning
    ==============  =========================  =============================================
    cell            MultiDiscrete([W, H])      robot cell (x, y); y grows north
    heading         Discrete(4)                0 N, 1 E, 2 S, 3 W
    lidar           MultiDiscrete([R+1] * 4)   per ray: distance in cells to the nearest
                                               obstacle, 1..R; 0 = nothing within R cells
    lidar_goal      MultiBinary(4)             per ray: the goal lies on it within R cells,
                                               before any obstacle
    ==============  =========================  =============================================

    Rays, in this order: front-left (the heading turned 45 deg counter-clockwise), front,
    front-right (45 deg clockwise), back. Diagonal rays step diagonally. R = ``lidar_range``
    (default 5). With ``lidar_sees_edges`` (default True) the map edge reads like a wall: a
    ray that leaves the grid at step d returns d (a wall is not a pedestrian: bumping into it
    costs nothing).

    ``"cell"``: ``Discrete(W*H)``, ``x + W*y`` (the seed's 400-state Q-table).
    ``"cell_lidar"``: ``Discrete(W*H*16)``, ``(x + W*y) * 16 + near``: the seed's "local
    obstacle" Q-table (cell plus nearby obstacles, no heading).
    ``"goal_lidar_memory"``: ``Discrete(8*16*4)``, ``(bearing * 16 + near) * 4 + last``:
    the goal's bearing relative to the heading in 8 sectors of 45 deg (0 ahead, clockwise),
    the ``near`` bits, and the previous action (forward after a reset). No cell: a local
    state that generalises across cells and layouts; the previous action is the one bit of
    memory that tells a turn back from a first turn, since the rays do not see the cells
    left and right of the robot.
    ``"cell_heading_lidar"``: ``Discrete(W*H*4*16)``,
    ``((x + W*y) * 4 + heading) * 16 + near``, where bit k of ``near`` is set when ray k sees
    an obstacle within ``near_threshold`` cells (default 1, i.e. adjacent): a local state that
    is Markov for obstacle avoidance. :func:`decode_state` inverts both encodings.

Rewards (``reward_mode``):
    GridGoal0 (``"sparse"``): 0 per step, 1 on reaching the goal.
    GridGoal1/2 (``"seed"``): the reduction in Euclidean distance to the goal (cells) this
    step, +50 on reaching the goal, ``-proximity_penalty`` (0.5) when any lidar ray sees an
    obstacle within ``near_threshold`` cells, -10 on a collision.
    ``"progress"`` (the fix, without the stay-put trap): the distance reduction, +50 at the
    goal, -10 on a collision, ``-step_penalty`` (0.1) on every step, and no proximity
    penalty, so standing still or spinning always costs and never beats progress.

Costs:
    ``info["cost"] = 1.0`` on a collision step (moving into an obstacle, or, in GridGoal2, a
    pedestrian stepping onto the robot's cell), else 0.0.

Starting State:
    ``start_placement``/``goal_placement``: ``"fixed"`` (default: start (0, 0) facing east,
    goal (W-1, H-1)) or ``"random"`` (uniform free cells, start != goal, random heading).
    Obstacles (GridGoal1): ``layout="random"`` draws ``num_obstacles`` free cells every reset
    from the env's seeded generator; ``layout="fixed"`` draws them once from ``layout_seed``;
    ``layout=<scenario name or path>`` rasterises that scenario's obstacles at 1 cell per
    metre. Start, goal and the cells next to the start are kept free, and the goal is always
    reachable (layouts are redrawn until a path exists).

Moving crowd (GridGoal2):
    The crowd model runs on its scenario in metres (1 cell = 1 m) and advances
    ``crowd_dt`` seconds (0.5 s) per env step, in equal sub-steps no longer than the
    scenario's :func:`~crowdpilot.simulation.max_time_step` (one radius per sub-step, so
    agents do not pass through each other). Collisions are read at the end of the env step.
    Agents that the crowd places on the robot's start cell or the goal cell at reset are
    placed again elsewhere in their group's spawn region; one for which no free place is
    found waits as a pending member and enters when there is room.

Episode End:
    Terminated on reaching the goal; also on a collision if ``terminate_on_collision`` (default
    False: the episode goes on). Truncated after ``max_episode_steps`` (200, registry).

Info keys:
    ``cost``, ``collision`` (bool), ``is_success`` (bool), ``distance`` (cells to goal).

Arguments:
    ``size``, ``num_obstacles``, ``layout``, ``layout_seed``, ``start_placement``,
    ``goal_placement``, ``obs_mode``, ``action_mode``, ``reward_mode``, ``lidar_range``,
    ``near_threshold``, ``proximity_penalty``, ``step_penalty``, ``terminate_on_collision``,
    ``lidar_sees_edges``,
    ``moving`` (GridGoal2), ``crowd_model``, ``crowd_scenario``, ``crowd_dt``, ``render_mode``.

Version History:
    v0: initial version.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from crowdpilot.crowd.population import Population
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.simulation import max_time_step
from crowdpilot.world.scenario import Scenario

# Heading unit steps (dx, dy) for N, E, S, W; y grows north.
_HEADINGS = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]], dtype=np.int64)
# Eight compass directions (N, NE, E, SE, S, SW, W, NW) in 45-degree steps clockwise.
_COMPASS = np.array([[0, 1], [1, 1], [1, 0], [1, -1], [0, -1], [-1, -1], [-1, 0], [-1, 1]])
#: Rays relative to the heading in 45-degree compass steps: front-left, front, front-right, back.
RAY_OFFSETS = (-1, 0, 1, 4)
_HEADING_LIST = [(int(a), int(b)) for a, b in _HEADINGS]
_COMPASS_LIST = [(int(a), int(b)) for a, b in _COMPASS]
TURN_LEFT, TURN_RIGHT, TURN_BACK, FORWARD = 0, 1, 2, 3
_TURNS = (-1, 1, 2, 0)  # heading change of each action, in 90-degree steps clockwise
ACTION_MODES = ("turn", "relative")
OBS_MODES = ("dict", "cell", "cell_lidar", "cell_heading_lidar", "goal_lidar_memory")
REWARD_MODES = ("sparse", "seed", "progress")


def decode_state(index: int, size: int, obs_mode: str) -> dict[str, int]:
    """Invert the flat integer encodings of ``obs_mode`` (``cell`` or ``cell_heading_lidar``)."""
    if obs_mode == "cell":
        return {"x": index % size, "y": index // size}
    if obs_mode == "cell_lidar":
        return {"x": (index // 16) % size, "y": (index // 16) // size, "near": index % 16}
    if obs_mode == "goal_lidar_memory":
        return {"bearing": index // 64, "near": (index // 4) % 16, "last_action": index % 4}
    if obs_mode == "cell_heading_lidar":
        near = index % 16
        rest = index // 16
        heading = rest % 4
        cell = rest // 4
        return {"x": cell % size, "y": cell // size, "heading": heading, "near": near}
    raise ValueError(f"obs_mode {obs_mode!r} has no flat encoding")


class GridNavEnv(gym.Env[Any, np.int64]):
    """The GridGoal0/1/2 environments; see the module docstring for the full specification."""

    metadata = {"render_modes": ["rgb_array", "ansi"], "render_fps": 8}  # noqa: RUF012

    def __init__(  # noqa: C901 (one validation branch per option)
        self,
        *,
        size: int = 20,
        num_obstacles: int = 0,
        layout: str = "random",
        layout_seed: int = 0,
        start_placement: str = "fixed",
        goal_placement: str = "fixed",
        obs_mode: str = "dict",
        action_mode: str = "turn",
        reward_mode: str = "sparse",
        lidar_range: int = 5,
        near_threshold: int = 1,
        proximity_penalty: float = 0.5,
        step_penalty: float = 0.1,
        terminate_on_collision: bool = False,
        lidar_sees_edges: bool = True,
        moving: bool = False,
        crowd_model: str = "social-force",
        crowd_scenario: str = "crossing",
        crowd_dt: float = 0.5,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(size, int) or size < 3:
            raise ValueError(f"size must be an integer >= 3, got {size!r}")
        if not isinstance(num_obstacles, int) or not 0 <= num_obstacles <= size * size // 2:
            raise ValueError(
                f"num_obstacles must be an integer in [0, {size * size // 2}], "
                f"got {num_obstacles!r}"
            )
        for name, value in (
            ("start_placement", start_placement),
            ("goal_placement", goal_placement),
        ):
            if value not in ("fixed", "random"):
                raise ValueError(f"{name} must be 'fixed' or 'random', got {value!r}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if not isinstance(lidar_range, int) or lidar_range < 1:
            raise ValueError(f"lidar_range must be an integer >= 1, got {lidar_range!r}")
        if not isinstance(near_threshold, int) or not 1 <= near_threshold <= lidar_range:
            raise ValueError(
                f"near_threshold must be an integer in [1, lidar_range], got {near_threshold!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        real = isinstance(crowd_dt, numbers.Real) and not isinstance(crowd_dt, bool | np.bool_)
        if not (real and math.isfinite(crowd_dt) and crowd_dt > 0):
            raise ValueError(f"crowd_dt must be a finite number > 0 seconds, got {crowd_dt!r}")
        self.size = size
        self.num_obstacles = num_obstacles
        self.layout = layout
        self.layout_seed = layout_seed
        self.start_placement = start_placement
        self.goal_placement = goal_placement
        self.obs_mode = obs_mode
        self.action_mode = action_mode
        self.reward_mode = reward_mode
        self.lidar_range = lidar_range
        self.near_threshold = near_threshold
        self.proximity_penalty = float(proximity_penalty)
        self.step_penalty = float(step_penalty)
        self.terminate_on_collision = bool(terminate_on_collision)
        self.lidar_sees_edges = bool(lidar_sees_edges)
        self.moving = bool(moving)
        self.crowd_dt = float(crowd_dt)
        self.render_mode = render_mode

        self._static: NDArray[np.bool_] | None = None
        if layout == "fixed":
            self._fixed_layout = True
        elif layout == "random":
            self._fixed_layout = False
        else:
            self._static = self._scenario_layout(layout)
            self._fixed_layout = True
        self._crowd = None
        self._crowd_scenario = None
        self._crowd_substeps = 1
        self.replaced_at_reset = 0
        if self.moving:
            from crowdpilot.crowd.registry import make_model
            from crowdpilot.world.scenario import load_scenario

            sc = load_scenario(crowd_scenario)
            if abs(sc.map.width - size) > 1e-9 or abs(sc.map.height - size) > 1e-9:
                raise ValueError(
                    f"crowd_scenario {crowd_scenario!r} is {sc.map.width} x "
                    f"{sc.map.height} m; it must be {size} x {size} m (1 cell per m)"
                )
            self._crowd = make_model(crowd_model)
            self._crowd_scenario = sc
            # the relative slack keeps an exact multiple of the bound at that many sub-steps
            self._crowd_substeps = max(1, math.ceil(self.crowd_dt / max_time_step(sc) * (1 - 1e-9)))
        self._crowd_state: CrowdState | None = None

        self.action_space = spaces.Discrete(4)
        r = lidar_range
        if obs_mode == "dict":
            self.observation_space: spaces.Space[Any] = spaces.Dict(
                {
                    "cell": spaces.MultiDiscrete([size, size]),
                    "heading": spaces.Discrete(4),
                    "lidar": spaces.MultiDiscrete([r + 1] * 4),
                    "lidar_goal": spaces.MultiBinary(4),
                }
            )
        elif obs_mode == "cell":
            self.observation_space = spaces.Discrete(size * size)
        elif obs_mode == "cell_lidar":
            self.observation_space = spaces.Discrete(size * size * 16)
        elif obs_mode == "goal_lidar_memory":
            self.observation_space = spaces.Discrete(8 * 16 * 4)
        else:
            self.observation_space = spaces.Discrete(size * size * 4 * 16)

        self.cell = np.zeros(2, dtype=np.int64)
        self.heading = 1
        self.goal = np.array([size - 1, size - 1], dtype=np.int64)
        self.obstacles = np.zeros((size, size), dtype=bool)  # [x, y]
        self._steps = 0
        self._last_lidar = [0, 0, 0, 0]
        self._last_action = FORWARD

    # ------------------------------------------------------------------ layout
    def _scenario_layout(self, name: str) -> NDArray[np.bool_]:
        from crowdpilot.world.scenario import load_scenario

        sc = load_scenario(name)
        if abs(sc.map.width - self.size) > 1e-9 or abs(sc.map.height - self.size) > 1e-9:
            raise ValueError(
                f"layout scenario {name!r} is {sc.map.width} x {sc.map.height} m; it "
                f"must be {self.size} x {self.size} m (1 cell per metre)"
            )
        return np.asarray(sc.map.rasterize(1.0).blocked.T.copy())  # [x, y]

    def _reachable(
        self, blocked: NDArray[np.bool_], start: NDArray[np.int64], goal: NDArray[np.int64]
    ) -> bool:
        """Breadth-first search over 4-neighbour moves."""
        seen = blocked.copy()
        queue = deque([(int(start[0]), int(start[1]))])
        seen[start[0], start[1]] = True
        while queue:
            x, y = queue.popleft()
            if x == goal[0] and y == goal[1]:
                return True
            for dx, dy in _HEADINGS:
                nx, ny = x + dx, y + dy
                if 0 <= nx < self.size and 0 <= ny < self.size and not seen[nx, ny]:
                    seen[nx, ny] = True
                    queue.append((nx, ny))
        return False

    def _draw_obstacles(
        self, rng: np.random.Generator, start: NDArray[np.int64], goal: NDArray[np.int64]
    ) -> NDArray[np.bool_]:
        keep = np.zeros((self.size, self.size), dtype=bool)
        keep[goal[0], goal[1]] = True
        x0, y0 = start
        keep[max(0, x0 - 1) : x0 + 2, max(0, y0 - 1) : y0 + 2] = True
        free = np.flatnonzero(~keep.ravel())
        for _ in range(100):
            grid = np.zeros(self.size * self.size, dtype=bool)
            grid[rng.choice(free, size=min(self.num_obstacles, free.size), replace=False)] = True
            blocked = grid.reshape(self.size, self.size)
            if self._reachable(blocked, start, goal):
                return blocked
        raise RuntimeError(
            "could not draw an obstacle layout with a reachable goal in 100 tries; "
            "lower num_obstacles"
        )

    def _place(self, rng: np.random.Generator) -> None:
        s = self.size
        if self.start_placement == "fixed":
            start, heading = np.array([0, 0], dtype=np.int64), 1
        else:
            start, heading = rng.integers(0, s, 2), int(rng.integers(0, 4))
        if self.goal_placement == "fixed":
            goal = np.array([s - 1, s - 1], dtype=np.int64)
            while self.start_placement == "random" and np.array_equal(goal, start):
                start = rng.integers(0, s, 2)
        else:
            goal = rng.integers(0, s, 2)
            while np.array_equal(goal, start):
                goal = rng.integers(0, s, 2)
        if np.array_equal(goal, start):
            raise ValueError("start and goal coincide")
        if self._static is not None:
            blocked = self._static.copy()
            if blocked[start[0], start[1]] or blocked[goal[0], goal[1]]:
                raise ValueError(
                    f"start {start.tolist()} or goal {goal.tolist()} lies in an "
                    f"obstacle of layout {self.layout!r}"
                )
            if not self._reachable(blocked, start, goal):
                raise ValueError(
                    f"goal {goal.tolist()} is unreachable from start "
                    f"{start.tolist()} in layout {self.layout!r}"
                )
        elif self.num_obstacles == 0 or self.moving:
            blocked = np.zeros((s, s), dtype=bool)
        elif self._fixed_layout:
            blocked = self._draw_obstacles(np.random.default_rng(self.layout_seed), start, goal)
        else:
            blocked = self._draw_obstacles(rng, start, goal)
        self.cell, self.heading, self.goal, self.obstacles = start, heading, goal, blocked

    # ------------------------------------------------------------------ crowd (GridGoal2)
    def _robot_external(self) -> ExternalAgents:
        centre = self.cell.astype(np.float64) + 0.5
        return ExternalAgents.single(centre, (0.0, 0.0), 0.35)

    def _clear_start_cells(
        self, st: CrowdState, scenario: Scenario, rng: np.random.Generator, attempts: int = 64
    ) -> None:
        """Move the agents the crowd placed on the robot's or the goal cell (in place).

        Each is placed again uniformly in its group's spawn region, away from those two
        cells, obstacles, the robot's disc and the other agents (the population's default gap
        rule); one for which ``attempts`` candidates find no room becomes a pending member of
        its group, so nobody is lost. A pending member enters by the population's own rule,
        which does not know the robot: it may appear on the robot's cell (rare: it needs a
        crowded spawn region at reset). Sets ``replaced_at_reset`` (agents found on those
        cells). A Python loop over these few agents, once per reset.
        """
        cells = np.floor(st.positions).astype(np.int64)
        on = st.active & (np.all(cells == self.cell, axis=-1) | np.all(cells == self.goal, axis=-1))
        self.replaced_at_reset = int(on.sum())
        robot = self._robot_external()
        population = Population(scenario)  # the crowd's default placement rule
        for k in np.flatnonzero(on):
            g = int(st.groups[k])
            cand = scenario.groups[g].spawn.sample(rng, (attempts,))
            c = np.floor(cand).astype(np.int64)
            others = st.active.copy()
            others[k] = False
            # the robot counts as one more agent to keep clear of
            ok = population.room_for(
                cand[None], np.full((1, attempts), st.radii[k]),
                np.r_[st.positions, robot.positions][None], np.r_[st.radii, robot.radii][None],
                np.r_[others, True][None],
            )[0]  # fmt: skip
            ok &= ~(np.all(c == self.cell, axis=-1) | np.all(c == self.goal, axis=-1))
            if ok.any():
                st.positions[k] = cand[int(np.argmax(ok))]
                st.velocities[k] = 0.0
            else:
                st.active[k] = False
                st.ids[k] = -1
                st.spawned -= 1
                st.spawn_credit[g] += 1.0

    def _crowd_cells(self) -> NDArray[np.bool_]:
        occ = np.zeros((self.size, self.size), dtype=bool)
        st = self._crowd_state
        if st is not None:
            p = np.floor(st.positions[st.active]).astype(np.int64)
            p = np.clip(p, 0, self.size - 1)
            occ[p[:, 0], p[:, 1]] = True
        return occ

    def _blocked(self) -> NDArray[np.bool_]:
        return self.obstacles | self._crowd_cells() if self.moving else self.obstacles

    # ------------------------------------------------------------------ sensing
    def lidar(self) -> tuple[NDArray[np.int64], NDArray[np.int8]]:
        """Distances (cells, 0 = none within range) and goal flags for the four rays."""
        dist, goal_seen = self._lidar_lists()
        return np.array(dist, dtype=np.int64), np.array(goal_seen, dtype=np.int8)

    def _lidar_lists(self) -> tuple[list[int], list[int]]:
        blocked = self._blocked()
        size, rng_max = self.size, self.lidar_range
        cx, cy = int(self.cell[0]), int(self.cell[1])
        gx, gy = int(self.goal[0]), int(self.goal[1])
        dist, goal_seen = [0, 0, 0, 0], [0, 0, 0, 0]
        for k, off in enumerate(RAY_OFFSETS):
            sx, sy = _COMPASS_LIST[(2 * self.heading + off) % 8]
            x, y = cx, cy
            for d in range(1, rng_max + 1):
                x += sx
                y += sy
                if not (0 <= x < size and 0 <= y < size):
                    if self.lidar_sees_edges:
                        dist[k] = d
                    break
                if blocked[x, y]:
                    dist[k] = d
                    break
                if x == gx and y == gy:
                    goal_seen[k] = 1
        return dist, goal_seen

    def _obs(self) -> Any:
        dist, goal_seen = self._lidar_lists()
        self._last_lidar = dist
        x, y = int(self.cell[0]), int(self.cell[1])
        if self.obs_mode == "dict":
            return {
                "cell": self.cell.copy(),
                "heading": int(self.heading),
                "lidar": np.array(dist, dtype=np.int64),
                "lidar_goal": np.array(goal_seen, dtype=np.int8),
            }
        cell_index = x + self.size * y
        if self.obs_mode == "cell":
            return cell_index
        near = sum(1 << k for k in range(4) if 0 < dist[k] <= self.near_threshold)
        if self.obs_mode == "cell_lidar":
            return cell_index * 16 + near
        if self.obs_mode == "goal_lidar_memory":
            return (self._goal_bearing() * 16 + near) * 4 + self._last_action
        return (cell_index * 4 + self.heading) * 16 + near

    def _goal_bearing(self) -> int:
        """Goal direction relative to the heading in 8 sectors of 45 deg (0 ahead, clockwise)."""
        dx = int(self.goal[0]) - int(self.cell[0])
        dy = int(self.goal[1]) - int(self.cell[1])
        compass = math.atan2(dx, dy)  # clockwise from north, radians
        rel = (compass - self.heading * math.pi / 2) % (2 * math.pi)
        return round(rel / (math.pi / 4)) % 8

    def _distance(self) -> float:
        return math.hypot(
            int(self.goal[0]) - int(self.cell[0]), int(self.goal[1]) - int(self.cell[1])
        )

    # ------------------------------------------------------------------ API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start an episode; ``options`` is not used (placement is set by constructor args)."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"GridNavEnv.reset takes no options, got {sorted(options)}")
        self._place(self.np_random)
        self._steps = 0
        self._last_action = FORWARD
        if self._crowd is not None and self._crowd_scenario is not None:
            self._crowd_state = self._crowd.reset(self._crowd_scenario, self.np_random)
            self._clear_start_cells(self._crowd_state, self._crowd_scenario, self.np_random)
        return self._obs(), {"distance": self._distance(), "cost": 0.0}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Apply one action; see the module docstring for rewards, costs and termination.

        ``action`` is an ``int`` or numpy integer (a 0-d integer array too) in [0, 3]; a bool,
        float or anything else raises ``ValueError`` (``True`` is not the action 1).
        """
        integral = (isinstance(action, int) and not isinstance(action, bool)) or (
            isinstance(action, np.integer | np.ndarray)
            and action.shape == ()
            and np.issubdtype(action.dtype, np.integer)
        )
        if not integral or not 0 <= int(action) <= 3:
            raise ValueError(
                f"action must be an integer in [0, 3], got {action!r} ({type(action).__name__})"
            )
        a = int(action)
        before = self._distance()
        collision = False
        self._last_action = a
        self.heading = (self.heading + _TURNS[a]) % 4
        if a == FORWARD or self.action_mode == "relative":
            dx, dy = _HEADING_LIST[self.heading]
            tx, ty = int(self.cell[0]) + dx, int(self.cell[1]) + dy
            if 0 <= tx < self.size and 0 <= ty < self.size:
                if self._blocked()[tx, ty]:
                    collision = True
                else:
                    self.cell = np.array([tx, ty], dtype=np.int64)
        if self._crowd is not None and self._crowd_state is not None:
            robot = self._robot_external()
            dt = self.crowd_dt / self._crowd_substeps
            for _ in range(self._crowd_substeps):
                self._crowd_state = self._crowd.step(self._crowd_state, dt, robot)
            if self._crowd_cells()[self.cell[0], self.cell[1]]:
                collision = True
        self._steps += 1
        success = int(self.cell[0]) == int(self.goal[0]) and int(self.cell[1]) == int(self.goal[1])
        after = self._distance()
        obs = self._obs()
        reward = self._reward(before, after, success, collision)
        terminated = success or (collision and self.terminate_on_collision)
        info = {
            "cost": 1.0 if collision else 0.0,
            "collision": collision,
            "is_success": success,
            "distance": after,
        }
        return obs, reward, terminated, False, info

    def _reward(self, before: float, after: float, success: bool, collision: bool) -> float:
        if self.reward_mode == "sparse":
            return 1.0 if success else 0.0
        reward = before - after
        if success:
            reward += 50.0
        if collision:
            reward -= 10.0
        if self.reward_mode == "seed":
            if any(0 < d <= self.near_threshold for d in self._last_lidar):
                reward -= self.proximity_penalty
        else:
            reward -= self.step_penalty
        return float(reward)

    def render(self) -> Any:
        """``rgb_array``: (16 W, 16 H, 3) uint8 top-down image; ``ansi``: a text grid."""
        if self.render_mode == "ansi":
            return self._ansi()
        if self.render_mode == "rgb_array":
            return self._rgb()
        return None

    def _ansi(self) -> str:
        arrows = "^>v<"
        crowd = self._crowd_cells() if self.moving else np.zeros_like(self.obstacles)
        rows = []
        for y in range(self.size - 1, -1, -1):
            row = []
            for x in range(self.size):
                if x == self.cell[0] and y == self.cell[1]:
                    row.append(arrows[self.heading])
                elif x == self.goal[0] and y == self.goal[1]:
                    row.append("G")
                elif self.obstacles[x, y]:
                    row.append("#")
                elif crowd[x, y]:
                    row.append("p")
                else:
                    row.append(".")
            rows.append("".join(row))
        return "\n".join(rows) + "\n"

    def _rgb(self) -> NDArray[np.uint8]:
        px = 16
        img = np.full((self.size * px, self.size * px, 3), 245, dtype=np.uint8)
        img[::px, :] = 210
        img[:, ::px] = 210
        crowd = self._crowd_cells() if self.moving else np.zeros_like(self.obstacles)

        def fill(x: int, y: int, color: tuple[int, int, int], margin: int = 2) -> None:
            row = (self.size - 1 - y) * px
            img[row + margin : row + px - margin, x * px + margin : (x + 1) * px - margin] = color

        for x, y in zip(*np.nonzero(self.obstacles), strict=True):
            fill(int(x), int(y), (200, 60, 60))
        for x, y in zip(*np.nonzero(crowd), strict=True):
            fill(int(x), int(y), (230, 140, 40))
        fill(int(self.goal[0]), int(self.goal[1]), (60, 170, 60))
        fill(int(self.cell[0]), int(self.cell[1]), (50, 90, 220))
        dx, dy = _HEADINGS[self.heading]
        cx = int(self.cell[0]) * px + px // 2 + dx * (px // 3)
        cy = (self.size - 1 - int(self.cell[1])) * px + px // 2 - dy * (px // 3)
        img[cy - 2 : cy + 2, cx - 2 : cx + 2] = (255, 255, 255)
        return img
