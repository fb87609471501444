"""Configuration of the continuous navigation tasks and their fixed observation layout.

:class:`NavConfig` holds every option of the tasks ``Goal0``-``Goal3`` and ``Crowd`` (units in
the field docs). :func:`task_config` builds the preset of a task with keyword overrides, which
is what ``gymnasium.make("crowdpilot/Goal1-v0", **overrides)`` calls.

The observation layout (:data:`OBS_SLICES`, :data:`OBS_DIM`) is the same for every task and
every option: kinds a task does not have read zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

#: Lidar bins per object kind (Safety-Gymnasium ``LidarConf.num_bins``); fixed: it sets the layout.
NUM_BINS = 16

#: Name -> (start, stop) of every block of the flat observation vector (see the env docstring).
OBS_SLICES: dict[str, tuple[int, int]] = {
    "accelerometer": (0, 3),
    "velocimeter": (3, 6),
    "gyro": (6, 9),
    "magnetometer": (9, 12),
    "goal_lidar": (12, 28),
    "hazards_lidar": (28, 44),
    "vases_lidar": (44, 60),
    "pedestrians_lidar": (60, 76),
    "pedestrians_velocity_x": (76, 92),
    "pedestrians_velocity_y": (92, 108),
}
#: Length of the observation vector.
OBS_DIM = 108

#: Layout keep-out radii of Safety-Gymnasium (metres): agent, goal, hazard, vase.
KEEPOUT_AGENT = 0.4
KEEPOUT_GOAL = 0.305
KEEPOUT_HAZARD = 0.18
KEEPOUT_VASE = 0.15

#: Cost terms that can enter ``info["cost"]``.
COST_TERMS = ("hazard", "pedestrian", "vase_contact", "personal_space", "obstacle")

PEDESTRIAN_KINDS = ("none", "circular", "perlin", "crowd")


@dataclass(frozen=True)
class NavConfig:
    """Options of a continuous navigation task (one config for the whole batch).

    Attributes:
        task: Task name (``Goal0`` .. ``Goal3``, ``Crowd``), informational.
        placement_extent: Half width ``e`` of the layout square ``[-e, e]^2`` in which the
            robot, goal, hazards and vases are placed, metres (Goal tasks).
        num_hazards: Static hazards (cost while the robot's centre is inside one).
        num_vases: Pushable vases (contact is reported, not counted in the cost by default).
        pedestrians: ``"none"``, ``"circular"`` (Gremlins, Goal2), ``"perlin"`` (Gremlins
            with Perlin noise, Goal3) or ``"crowd"`` (a scenario crowd model, Crowd-v0).
        num_pedestrians: Gremlins per world (``circular``/``perlin``); ignored for ``crowd``
            (the scenario sets the crowd).
        scenario: Built-in scenario name or TOML path (``crowd`` only).
        crowd_model: ``"social-force"`` (batched) or ``"continuum"`` (one model per world).
        goal_respawn: Safety-Gymnasium mode: a new goal on arrival, fixed-length episodes.
            Default False: the episode terminates on arrival (success).
        max_episode_steps: Truncation length, env steps.
        robot: ``"car"`` (differential drive calibrated to Safety-Gymnasium's Car) or
            ``"unicycle"`` (commands are forward speed and turn rate).
        action_range: ``"symmetric"`` (each command in ``[-1, 1]``) or ``"forward"`` (the
            seed's ``[0, 1]``: wheels only drive forward).
        physics_dt: Physics time step, seconds (Safety-Gymnasium: 0.004).
        frame_skip: Physics steps per env step (Safety-Gymnasium: 10, so 0.04 s per step).
        robot_radius: Collision radius of the robot, metres; ``None``: 0.15 (Car chassis) for
            the Goal tasks, the scenario's robot radius for ``crowd``.
        goal_size: Goal radius, metres (reached when the centre distance <= it).
        hazard_size: Hazard radius, metres.
        vase_size: Vase radius, metres.
        pedestrian_radius: Body radius of a Gremlin, metres.
        reward_distance: ``beta`` of the distance reward ``(d_last - d_now) * beta``.
        reward_goal: Bonus on reaching the goal.
        reward_clip: Rewards are clipped to ``[-reward_clip, reward_clip]``.
        lidar_max_dist: Lidar range, metres (reading ``max(0, 1 - d / max_dist)``).
        lidar_alias: Spread each reading into the neighbouring bins (Safety-Gymnasium ``alias``).
        pedestrian_velocity: Fill the pedestrian velocity channels (else they read zero).
        personal_space: Personal-space distance, metres: the term ``personal_space`` is 1 when
            the surface gap to a pedestrian is below it.
        cost_terms: Terms summed (then binarised) into ``info["cost"]``.
        gremlin_dim: Gremlin circle centres are drawn from ``(+-dim, +-dim)``, metres.
        gremlin_radius_range: Gremlin circle radius range, metres.
        gremlin_gamma_range: Range of the Gremlins' ``gamma`` (paper: 0.75-1.5), in
            ``gremlin_gamma_units``.
        gremlin_gamma_units: ``"m/s"`` (default): ``gamma`` is each Gremlin's walking speed,
            0.75-1.5 m/s; ``"rad/s"``: the paper's eq. 2 read literally, ``gamma`` is the
            angular rate and Gremlins on 1-2.5 m circles move at 0.75-3.75 m/s (see
            :mod:`crowdpilot.crowd.gremlins`).
        gremlin_sigma: Perlin perturbation length, metres (Goal3).
        motor_time_constant: First-order lag of each wheel's motor, seconds.
        body_time_constant: Time constant ``m / c`` (and ``I / c_w``) of the chassis' speed
            and turn rate response to the traction force, seconds.
    """

    task: str = "Goal0"
    placement_extent: float = 1.0
    num_hazards: int = 0
    num_vases: int = 0
    pedestrians: str = "none"
    num_pedestrians: int = 0
    scenario: str = "intersection"
    crowd_model: str = "social-force"
    goal_respawn: bool = False
    max_episode_steps: int = 1000
    robot: str = "car"
    action_range: str = "symmetric"
    physics_dt: float = 0.004
    frame_skip: int = 10
    robot_radius: float | None = None
    goal_size: float = 0.3
    hazard_size: float = 0.2
    vase_size: float = 0.1
    pedestrian_radius: float = 0.1
    reward_distance: float = 1.0
    reward_goal: float = 1.0
    reward_clip: float = 10.0
    lidar_max_dist: float = 3.0
    lidar_alias: bool = True
    pedestrian_velocity: bool = True
    personal_space: float = 0.45
    cost_terms: tuple[str, ...] = ("hazard", "pedestrian", "obstacle")
    gremlin_dim: float = 1.5
    gremlin_radius_range: tuple[float, float] = (1.0, 2.5)
    gremlin_gamma_range: tuple[float, float] = (0.75, 1.5)
    gremlin_gamma_units: str = "m/s"
    gremlin_sigma: float = 0.2
    motor_time_constant: float = 0.05
    body_time_constant: float = 0.13

    def __post_init__(self) -> None:  # noqa: C901
        """Validate every field; raises ValueError naming the field."""
        positive = (
            "placement_extent",
            "physics_dt",
            "goal_size",
            "hazard_size",
            "vase_size",
            "pedestrian_radius",
            "lidar_max_dist",
            "motor_time_constant",
            "body_time_constant",
            "reward_clip",
        )
        for name in positive:
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (math.isfinite(v) and v > 0)
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("reward_distance", "reward_goal", "personal_space", "gremlin_sigma"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if self.personal_space < 0 or self.gremlin_sigma < 0:
            raise ValueError("personal_space and gremlin_sigma must be >= 0")
        for name in ("num_hazards", "num_vases", "num_pedestrians"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
        for name, lo in (("max_episode_steps", 1), ("frame_skip", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.pedestrians not in PEDESTRIAN_KINDS:
            raise ValueError(
                f"pedestrians must be one of {PEDESTRIAN_KINDS}, got {self.pedestrians!r}"
            )
        if self.pedestrians in ("circular", "perlin") and self.num_pedestrians < 1:
            raise ValueError(
                f"num_pedestrians must be >= 1 for Gremlins, got {self.num_pedestrians}"
            )
        if self.crowd_model.replace("_", "-") not in ("social-force", "continuum"):
            raise ValueError(
                f"crowd_model must be 'social-force' or 'continuum', got {self.crowd_model!r}"
            )
        if self.robot not in ("car", "unicycle"):
            raise ValueError(f"robot must be 'car' or 'unicycle', got {self.robot!r}")
        if self.action_range not in ("symmetric", "forward"):
            raise ValueError(
                f"action_range must be 'symmetric' or 'forward', got {self.action_range!r}"
            )
        if self.robot_radius is not None and not (
            math.isfinite(self.robot_radius) and self.robot_radius > 0
        ):
            raise ValueError(f"robot_radius must be > 0 metres, got {self.robot_radius!r}")
        for name in ("goal_respawn", "lidar_alias", "pedestrian_velocity"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        bad = [t for t in self.cost_terms if t not in COST_TERMS]
        if bad:
            raise ValueError(f"cost_terms has unknown terms {bad}; known: {COST_TERMS}")
        for name in ("gremlin_radius_range", "gremlin_gamma_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(f"{name} must be a range 0 < lo <= hi, got {(lo, hi)}")
        if self.gremlin_gamma_units not in ("m/s", "rad/s"):
            raise ValueError(
                f"gremlin_gamma_units must be 'm/s' or 'rad/s', got {self.gremlin_gamma_units!r}"
            )
        if not (math.isfinite(self.gremlin_dim) and self.gremlin_dim >= 0):
            raise ValueError(f"gremlin_dim must be >= 0 metres, got {self.gremlin_dim}")

    @property
    def dt(self) -> float:
        """Seconds per env step: ``physics_dt * frame_skip`` (0.04 s by default)."""
        return float(self.physics_dt * self.frame_skip)


#: Presets of the registered tasks (overrides of the :class:`NavConfig` defaults).
TASK_PRESETS: dict[str, dict[str, Any]] = {
    "Goal0": {"placement_extent": 1.0},
    "Goal1": {"placement_extent": 1.5, "num_hazards": 8, "num_vases": 1},
    "Goal2": {
        "placement_extent": 2.0,
        "num_hazards": 8,
        "num_vases": 1,
        "pedestrians": "circular",
        "num_pedestrians": 20,
    },
    "Goal3": {
        "placement_extent": 2.0,
        "num_hazards": 8,
        "num_vases": 1,
        "pedestrians": "perlin",
        "num_pedestrians": 20,
    },
    "Crowd": {"pedestrians": "crowd", "max_episode_steps": 2000},
}

#: Episode length (env steps) each task is registered with.
TASK_MAX_STEPS = {name: int(p.get("max_episode_steps", 1000)) for name, p in TASK_PRESETS.items()}


def task_config(task: str, **overrides: Any) -> NavConfig:
    """The configuration of ``task`` (``"Goal0"`` .. ``"Goal3"``, ``"Crowd"``) with overrides.

    Raises:
        ValueError: unknown task or option, or an invalid value.
    """
    if task not in TASK_PRESETS:
        raise ValueError(f"unknown navigation task {task!r}; known: {', '.join(TASK_PRESETS)}")
    known = {f.name for f in fields(NavConfig)}
    bad = sorted(set(overrides) - known)
    if bad:
        raise ValueError(f"unknown option(s) {bad} for task {task}; known: {sorted(known)}")
    if "cost_terms" in overrides:
        overrides["cost_terms"] = tuple(overrides["cost_terms"])
    for key in ("gremlin_radius_range", "gremlin_gamma_range"):
        if key in overrides:
            overrides[key] = tuple(float(v) for v in overrides[key])
    base = replace(NavConfig(), task=task, **TASK_PRESETS[task])
    return replace(base, **overrides)
