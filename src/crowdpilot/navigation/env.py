"""Continuous safe-navigation tasks ``Goal0``-``Goal3`` and ``Crowd`` (Gymnasium envs).

Description:
    A two-wheeled guide robot must drive to a goal disc while avoiding hazards, pushing vases
    aside and staying clear of pedestrians, on a fast batched 2-D replica of
    Safety-Gymnasium's goal tasks (``safety_gymnasium/tasks/safe_navigation/goal``; sizes from
    there) with the paper's Gremlins and crowd models of :mod:`crowdpilot.crowd`.

    ======================  ==============================================================
    id                      contents
    ======================  ==============================================================
    crowdpilot/Goal0-v0     robot + goal; layout in ``[-1, 1]^2``
    crowdpilot/Goal1-v0     + 8 hazards (cost while inside) + 1 pushable vase (no cost);
                            layout in ``[-1.5, 1.5]^2``
    crowdpilot/Goal2-v0     Goal1 + 20 circular Gremlins (cost on contact); layout in
                            ``[-2, 2]^2`` (Safety-Gymnasium level 2), Gremlin circles centred
                            at ``(+-1.5, +-1.5)`` with radii 1-2.5 m, so they sweep the
                            whole layout square and beyond (to 4.2 m)
    crowdpilot/Goal3-v0     Goal2 with Perlin-noise Gremlins (``num_pedestrians`` 20 by
                            default, 80 supported)
    crowdpilot/Crowd-v0     scenario ``intersection`` (24 x 24 m, four blocks) with a
                            reactive social-force crowd (``crowd_model="continuum"`` for
                            Continuum Crowds) that sees the robot; the robot crosses the
                            pedestrian traffic from its start (12, 1.5) to (12, 22.5)
    ======================  ==============================================================

    Gremlins follow the paper's eqs. 2-5 (each with its own direction, speed modifier
    ``gamma`` in ``[0.75, 1.5]``, phase, radius and centre; see :mod:`crowdpilot.crowd.gremlins`),
    not Safety-Gymnasium's in-phase circling. ``gamma`` is read as the walking speed in m/s
    (angular rate ``gamma / r``), as the paper describes it; ``gremlin_gamma_units="rad/s"``
    takes eq. 2 literally (0.75-3.75 m/s on the 1-2.5 m circles). Goal3's Gremlins read their
    noise at their previous position (eq. 3), so each episode starts them 1 s (25 steps)
    before t = 0 and runs eqs. 3-5 up to it: the first step is an ordinary one. Goal2/Goal3
    keep Goal1's hazards and vase (the table's "+" read cumulatively; ``num_hazards=0,
    num_vases=0`` removes them).

Action Space:
    ``Box(-1, 1, (2,), float32)``: the two wheel commands of the Car (``(+1, +1)`` forward,
    ``(+1, -1)`` turns left). Command 1 corresponds to Safety-Gymnasium's saturated motor
    torque 0.02, so the whole range is meaningful (there, anything above 0.02 is the same).
    ``action_range="forward"``: ``Box(0, 1)``, the seed's forward-only range. Out-of-range
    values are clipped; NaN/inf or a wrong shape raise ``ValueError``.
    ``robot="unicycle"``: command 0 = forward speed / 0.785 m/s, command 1 = turn rate /
    1.40 rad/s (counter-clockwise positive). Dynamics: :mod:`crowdpilot.navigation.robot`
    (physics step 0.004 s, frame skip 10: **0.04 s per env step**; top speed 0.785 m/s, top
    turn rate 1.40 rad/s, Safety-Gymnasium's Car measured).

Observation Space:
    ``Box(-inf, inf, (108,), float32)``, **the same layout for every task** (kinds a task
    lacks read 0), so a policy trained on Goal0 runs on Goal3. Vectors are in the sensor
    frame of Safety-Gymnasium's Car body: x = the robot's left, y = backwards, z = up.

    =========  ========================  ======  ========================================
    indices    name                      unit    meaning
    =========  ========================  ======  ========================================
    0-2        accelerometer             m/s^2   (v omega, -dv/dt, 9.81): incl. gravity
    3-5        velocimeter               m/s     (0, -v, 0)
    6-8        gyro                      rad/s   (0, 0, omega)
    9-11       magnetometer              -       world field (0, -0.5, 0) in the frame
    12-27      goal_lidar                [0, 1]  pseudo-lidar of the goal
    28-43      hazards_lidar             [0, 1]  hazards; in Crowd: walls (ray per bin)
    44-59      vases_lidar               [0, 1]  vases
    60-75      pedestrians_lidar         [0, 1]  Gremlins / crowd members
    76-91      pedestrians_velocity_x    m/s     velocity (sensor x) of the pedestrian
                                                 owning each bin (nearest in it), else 0
    92-107     pedestrians_velocity_y    m/s     same, sensor y (+ = moving backwards
                                                 relative to the robot's heading)
    =========  ========================  ======  ========================================

    Pseudo-lidar (Safety-Gymnasium's default): 16 bins, bin 0 starting at sensor +x and
    turning counter-clockwise (straight ahead is bin 12), reading ``max(0, 1 - d / 3)`` for
    centre distance ``d`` metres, max over objects, aliasing into the neighbours
    (:mod:`crowdpilot.navigation.lidar`). ``pedestrian_velocity=False`` zeroes 76-107.
    Block boundaries: :data:`crowdpilot.navigation.config.OBS_SLICES`.

Rewards:
    ``(d_last - d_now) * reward_distance + reward_goal * [d_now <= 0.3]``, ``d`` the
    robot-goal centre distance (m), ``reward_distance = reward_goal = 1``, clipped to
    ``[-10, 10]``. With ``goal_respawn`` the next goal's distance becomes ``d_last`` (no
    jump). Crowd: the same with its fixed goal.

Costs:
    ``info["cost"]`` is 1 if any term listed in ``cost_terms`` is 1, else 0
    (Safety-Gymnasium's ``constrain_indicator``). Terms, each 0/1, in ``info``:

    * ``cost_hazard``: robot centre strictly within 0.2 m of a hazard centre (counted);
    * ``cost_pedestrian``: robot disc (radius 0.15 m; Crowd 0.3 m) overlaps a pedestrian
      (Gremlin radius 0.1 m; crowd members their own radius) (counted);
    * ``cost_vase_contact``: the robot touches a vase (radius 0.1 m) and pushes it out of
      its disc (not counted: Goal1's vase is unconstrained, cost 0);
    * ``cost_personal_space``: surface gap to a pedestrian below 0.45 m (not counted by
      default; add ``"personal_space"`` to ``cost_terms``);
    * ``cost_obstacle``: Crowd only, the robot was pushed out of a wall (counted).

Starting State:
    Goal tasks: Safety-Gymnasium's rejection sampler: robot (keep-out 0.4 m), goal (0.305),
    hazards (0.18), vases (0.15) uniform in the layout square shrunk by their keep-out, every
    pair at least the sum of keep-outs apart (100 tries per object, 10 000 layouts); the
    robot also keeps 0.5 m from the Gremlins' first positions. Heading uniform. At rest.
    Gremlins: fresh parameters (and Perlin field) per episode, time 0. Crowd: the
    scenario's robot start and goal, random heading, the scenario's initial crowd.

Episode End:
    Default (navigation mode): terminated on reaching the goal (``is_success``).
    ``goal_respawn=True`` (Safety-Gymnasium mode): a new goal is sampled on arrival
    (terminated only if that fails) and episodes run the full ``max_episode_steps``.
    Truncated after ``max_episode_steps`` (1000; Crowd 2000).

Info keys:
    ``cost``, ``cost_hazard``, ``cost_pedestrian``, ``cost_vase_contact``,
    ``cost_personal_space``, ``cost_obstacle`` (floats 0/1), ``goal_met`` and
    ``is_success`` (both True on the step the robot reaches a goal; in navigation mode that
    step ends the episode), ``min_pedestrian_distance`` (surface gap to the nearest pedestrian, m;
    negative on overlap, ``inf`` without pedestrians), ``goal_distance`` (m).

Arguments:
    Every field of :class:`~crowdpilot.navigation.config.NavConfig`, e.g.
    ``gymnasium.make("crowdpilot/Goal3-v0", num_pedestrians=80, goal_respawn=True)``, plus
    ``render_mode`` (``"rgb_array"``) and ``render_lidar`` (draw the lidar bins).

Vectorized environment:
    ``gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`` returns a
    :class:`NavigationVectorEnv` over the same batched engine (no per-env Python loop).
    Autoreset mode **SAME_STEP**: a world whose episode ends is reset inside ``step``; the
    returned observation is the new episode's first, the last one is in
    ``info["final_obs"]`` (object array, entries for ``info["_final_obs"]``) and its info in
    ``info["final_info"]``. ``reset(seed=s)`` seeds world ``i`` with ``s + i``, so world
    ``i`` behaves exactly like ``gymnasium.make(id)`` reset with ``seed=s + i`` (Goal tasks;
    Crowd's batched crowd model draws its spawns from one shared generator).
    :class:`~crowdpilot.navigation.sb3.NavigationSB3VecEnv` adapts it to Stable-Baselines3;
    :class:`~crowdpilot.navigation.safe.SafeNavigationWrapper` gives the 6-tuple.

Version History:
    * v0: initial version.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.config import OBS_DIM, OBS_SLICES, NavConfig, task_config
from crowdpilot.navigation.engine import (
    C_COST,
    C_HAZARD,
    C_OBSTACLE,
    C_PEDESTRIAN,
    C_PERSONAL,
    C_VASE,
    F_GOAL,
    F_TERM,
    F_TRUNC,
    NavEngine,
)

_COST_KEYS = (
    ("cost", C_COST),
    ("cost_hazard", C_HAZARD),
    ("cost_pedestrian", C_PEDESTRIAN),
    ("cost_vase_contact", C_VASE),
    ("cost_personal_space", C_PERSONAL),
    ("cost_obstacle", C_OBSTACLE),
)
INFO_KEYS = (
    *(k for k, _ in _COST_KEYS),
    "goal_met",
    "is_success",
    "min_pedestrian_distance",
    "goal_distance",
)


def observation_space() -> spaces.Box:
    """The fixed observation space of every task (see the module docstring)."""
    low = np.full(OBS_DIM, -np.inf, dtype=np.float32)
    high = np.full(OBS_DIM, np.inf, dtype=np.float32)
    for name in ("goal_lidar", "hazards_lidar", "vases_lidar", "pedestrians_lidar"):
        a, b = OBS_SLICES[name]
        low[a:b] = 0.0
        high[a:b] = 1.0
    return spaces.Box(low, high, dtype=np.float32)


def action_space(config: NavConfig) -> spaces.Box:
    """``Box(-1, 1, (2,))`` or, with ``action_range="forward"``, ``Box(0, 1, (2,))``."""
    low = 0.0 if config.action_range == "forward" else -1.0
    return spaces.Box(low, 1.0, shape=(2,), dtype=np.float32)


class NavigationEnv(gym.Env[np.ndarray, np.ndarray]):
    """One world of a navigation task: the ``B = 1`` view of :class:`NavEngine`.

    See the module docstring for spaces, rewards, costs and info keys.

    Args:
        task: ``"Goal0"`` .. ``"Goal3"`` or ``"Crowd"``.
        render_mode: ``None`` or ``"rgb_array"``.
        render_lidar: Draw the lidar readings around the robot.
        **options: Fields of :class:`NavConfig` overriding the task's preset.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}  # noqa: RUF012

    def __init__(
        self,
        task: str = "Goal0",
        render_mode: str | None = None,
        render_lidar: bool = False,
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = task_config(task, **options)
        self.engine = NavEngine(self.config, 1)
        self.observation_space = observation_space()
        self.action_space = action_space(self.config)
        self.render_mode = render_mode
        self.render_lidar = bool(render_lidar)
        self._seeded = False
        self._needs_reset = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; a seed restarts the world's random streams."""
        super().reset(seed=seed)
        if seed is not None or not self._seeded:
            self.engine.reseed(0, self.np_random)
            self._seeded = True
        self.engine.reset_worlds(np.zeros(1, dtype=np.int64))
        self._needs_reset = False
        return self.engine.obs[0].copy(), self._info()

    def _info(self) -> dict[str, Any]:
        e = self.engine
        c = e.costs[0]
        f = e.flags[0]
        goal_met = bool(f[F_GOAL])
        return {
            "cost": float(c[C_COST]),
            "cost_hazard": float(c[C_HAZARD]),
            "cost_pedestrian": float(c[C_PEDESTRIAN]),
            "cost_vase_contact": float(c[C_VASE]),
            "cost_personal_space": float(c[C_PERSONAL]),
            "cost_obstacle": float(c[C_OBSTACLE]),
            "goal_met": goal_met,
            "is_success": goal_met,
            "min_pedestrian_distance": float(e.extra[0, 0]),
            "goal_distance": float(e.extra[0, 1]),
        }

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance 0.04 s. Raises ValueError on NaN/inf or a wrong-shape action."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {np.shape(action)}")
        e = self.engine
        e.step(a.reshape(1, 2))
        f = e.flags[0]
        term, trunc = bool(f[F_TERM]), bool(f[F_TRUNC])
        if term or trunc:
            self._needs_reset = True
        return e.obs[0].copy(), float(e.reward[0]), term, trunc, self._info()

    def render(self) -> np.ndarray | None:
        """Top-down RGB image ``(H, W, 3)`` uint8 (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without render_mode; returning None")
            return None
        from crowdpilot.navigation.rendering import render_world

        return render_world(self.engine, 0, lidar=self.render_lidar)


class NavigationVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` worlds of a navigation task in one batched engine (SAME_STEP autoreset).

    Args:
        num_envs: Number of worlds ``B``.
        task: ``"Goal0"`` .. ``"Goal3"`` or ``"Crowd"``.
        render_mode: ``None`` or ``"rgb_array"`` (``render()`` returns one image per world).
        max_episode_steps: Truncation length (env steps); default the task's.
        render_lidar: Draw the lidar readings.
        **options: Fields of :class:`NavConfig`.
    """

    metadata = {  # noqa: RUF012
        "render_modes": ["rgb_array"],
        "render_fps": 25,
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "Goal0",
        render_mode: str | None = None,
        max_episode_steps: int | None = None,
        render_lidar: bool = False,
        **options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps is not None:
            options["max_episode_steps"] = int(max_episode_steps)
        self.config = task_config(task, **options)
        self.engine = NavEngine(self.config, num_envs)
        self.num_envs = int(num_envs)
        self.single_observation_space = observation_space()
        self.single_action_space = action_space(self.config)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self.render_lidar = bool(render_lidar)
        self._seeded = False
        self._all_true = np.ones(self.num_envs, dtype=bool)

    def seed_worlds(self, seed: int | list[int | None] | None) -> None:
        """World ``i`` gets generator ``np_random(seed + i)`` (or ``seed[i]``; None: fresh)."""
        b = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * b
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(b)]
        else:
            seeds = list(seed)
            if len(seeds) != b:
                raise ValueError(f"expected {b} seeds, got {len(seeds)}")
        for i, s in enumerate(seeds):
            self.engine.reseed(i, seeding.np_random(s)[0])
        self._np_random, _ = seeding.np_random(seeds[0])
        self._seeded = True

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every world; ``seed`` as in :meth:`seed_worlds`."""
        if seed is not None or not self._seeded:
            self.seed_worlds(seed)
        self.engine.reset_worlds()
        return self.engine.obs.copy(), self._infos()

    def _infos(self) -> dict[str, Any]:
        e = self.engine
        mask = self._all_true
        info: dict[str, Any] = {}
        for key, col in _COST_KEYS:
            info[key] = e.costs[:, col].copy()
            info["_" + key] = mask
        goal = e.flags[:, F_GOAL].copy()
        info["goal_met"] = goal
        info["is_success"] = goal
        info["min_pedestrian_distance"] = e.extra[:, 0].copy()
        info["goal_distance"] = e.extra[:, 1].copy()
        for key in ("goal_met", "is_success", "min_pedestrian_distance", "goal_distance"):
            info["_" + key] = mask
        return info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, FloatArray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every world; ended ones are reset in the same call (SAME_STEP)."""
        e = self.engine
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, 2), got {np.shape(actions)}"
            )
        e.step(a)
        term = e.flags[:, F_TERM].copy()
        trunc = e.flags[:, F_TRUNC].copy()
        rew = e.reward.copy()
        info = self._infos()
        done = term | trunc
        if done.any():
            idx = np.flatnonzero(done)
            final = np.full(self.num_envs, None, dtype=object)
            for i in idx:
                final[i] = e.obs[i].copy()
            info["final_obs"] = final
            info["_final_obs"] = done
            info["final_info"] = {
                k: v for k, v in info.items() if k not in ("final_obs", "_final_obs")
            }
            e.reset_worlds(idx)
        return e.obs.copy(), rew, term, trunc, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One top-down image per world (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            return None
        from crowdpilot.navigation.rendering import render_world

        return tuple(
            render_world(self.engine, i, lidar=self.render_lidar) for i in range(self.num_envs)
        )

    def close_extras(self, **kwargs: Any) -> None:
        """Nothing to release."""


def make_task_env(task: str, **kwargs: Any) -> NavigationEnv:
    """Entry point helper: ``NavigationEnv(task=task, **kwargs)``."""
    return NavigationEnv(task=task, **kwargs)
