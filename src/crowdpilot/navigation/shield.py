"""A predictive safety shield: a minimally invasive filter on the policy's wheel commands.

Design:
    Every env step, before the physics, the shield checks the policy's command against a
    short-horizon prediction and replaces it only when the prediction says it leads to a
    cost. This is the "shield" of safe RL (Alshiekh et al., AAAI 2018) in its predictive,
    model-based form, as used in front of learned crowd-navigation policies.

    * **What it senses** (per world): the pedestrians within ``sensing_range`` metres (3 m, the
      pedestrian lidar's range) with their current positions and velocities, the tracked
      pedestrian state that the lidar's distance and velocity channels encode, at full angular
      resolution; and the hazards within the same range. It does not know the Gremlins'
      circles, phases or Perlin field. Pedestrians are extrapolated with the tracker's
      **constant turn rate and speed** model (CTRV): :class:`PedestrianTracker` estimates each
      one's velocity and turn rate from its last ``2 k + 1`` positions, so a Gremlin's circle
      is followed and a straight walker keeps its line.
    * **Robot prediction**: each candidate command is held for the horizon; the Car's forward
      speed and turn rate relax to the command's steady state (:data:`CAR_TABLE`, bilinear)
      with one time constant ``robot_time_constant`` (0.18 s, the motor and chassis lags of
      :mod:`crowdpilot.navigation.robot` lumped), integrated at the env step.
    * **Candidates**: the policy's own command plus the 5 x 5 command grid ``CAR_GRID^2``.
      Each is held for the whole horizon, or with ``switch_s`` > 0 (two segments) held for
      ``switch_s`` and then continued by each of the 25 grid commands: a candidate that is
      not safe from the pedestrians held is judged by its best continuation (the first safe
      one, else the least intrusion), since the robot replans every step and a command held
      for 2 s is a longer commitment than any it makes (the 26 x 25 paths are searched only
      for candidates that fail held, and a continuation is dropped as soon as it cannot
      replace the best one so far: exact, and with the held path stepped once it halves the
      cost of the option, docs/benchmarks.md). The static hazards keep the held check:
      relaxed, it lets a policy that aims through a hazard drive up to its edge and stall
      there.
    * **Clearance** of a candidate: the minimum over the horizon's steps and the sensed objects
      of the surface gap ``|p_robot - p_ped| - r_robot - r_ped`` (metres) and, for hazards,
      ``|p_robot - p_hazard| - hazard_size`` (the hazard cost is the centre inside the disc),
      over the first ``hazard_horizon_s``.
    * **Rule**: keep the policy's command if its clearance is at least ``margin`` (pedestrians;
      ``hazard_margin`` for hazards); otherwise take the safe candidate whose predicted position
      after ``match_horizon_s`` is closest to the policy command's (the policy's intent in space:
      a robot blocked by a hazard slides along it instead of stopping at its edge); if none is
      safe, the candidate that keeps out of the hazards (or, failing that, intrudes least),
      then has the smallest time-weighted pedestrian intrusion
      ``sum_t (1 - t / (H + 1)) max(0, margin - clearance_t)`` (near contacts are more certain
      than far ones), then is closest to the policy's aim.
    * **Deadlock**: when the replacement would leave a robot at rest where it is (it stops at a
      hazard's edge while the policy keeps pushing into the hazard, and nothing changes again)
      for longer than ``deadlock_s``, the safe candidate that moves at least 5 cm within
      ``match_horizon_s`` and ends closest to the policy's aim is taken instead, so the robot
      slides along the obstacle.
    * **Liveness** (``recover_s`` > 0; off by default): a robot that has not come 0.5 m (or
      half the way left to the goal disc) closer to its goal than its best this episode for
      ``recover_s`` is steered to its goal until it does: every candidate, the policy's
      included, is compared by its distance from the goal after ``match_horizon_s``, with
      the same safety rule, so the shield stays as safe and the robot greedily leaves the
      spot where the policy waits for a gap that never comes. The clock is
      :class:`~crowdpilot.navigation.planner_filter.PlannerFilter`'s (its ``stall_s``), but
      what takes over is this greedy step, not the planner.
    * **Limits** (measured, docs/results.md): the prediction is good for Goal2's circling
      Gremlins and poor for Goal3's Perlin-jittered ones (median error 0.6 m one second ahead),
      so the shield helps on Goal1/Goal2 and not on Goal3.
    * **Identified Gremlins** (``predictor = "circles"`` or ``"lattice"``): the space-time
      planner's prediction instead of the tracker's
      (:meth:`~crowdpilot.navigation.planner.SpaceTimePlanner.predicted_obstacles`, without
      its search): every Gremlin's circle identified online from the positions seen so far,
      each plausible circle an object of its own while the history is ambiguous, widened by
      the Perlin offset's length (the worst case of its ring), and with ``"lattice"`` the
      offsets predicted from the noise field mapped and identified online where known. It
      observes every Gremlin each step (the planner's global view, not the lidar's 3 m);
      ``sensing_range_m`` still limits which predictions are checked. Identification costs
      about 0.8 ms per world and step (``_fit_circles``, 64 Goal3 worlds), 250-800 env
      steps/s behind the shield against ~14,000 without, too slow to train PPO behind it
      in minutes, so it is a deployment layer: a policy trained behind the tracking shield
      is evaluated behind this one. Validation (seeds 30000+, the Goal3 PPO run trained
      behind the tracking shield, ``runs/safe_rl/Goal3_ppo-shield``; success / cost per
      episode): tracking shield 0.91 / 19.05 (evaluation seeds, docs/results.md);
      ``"lattice"`` over 96 episodes 0.93 / 1.25 [0.80, 1.89], 0.70 of it in the first
      second (the 2 s horizon), 0.89 / 1.15 with a 3 s horizon (more timeouts); over 32
      episodes 0.97 / 1.31 with 5 m sensing, 0.88 / 0.66 with a 0.1 m margin (against 0.97
      / 1.06 with the defaults on the same 32). Behind PPO trained without a shield
      (``Goal3_ppo``, 32 episodes): ``"circles"`` 0.62 / 3.03, ``"lattice"`` 0.94 / 0.97.
      Evaluation (100 episodes, seeds 10000+, ``crowdpilot evaluate RUN --shield-predictor
      lattice --episodes 100 --seed 10000``; docs/results.md): Goal3 ``ppo`` 0.96 [0.90,
      0.98] / 0.79 [0.46, 1.32] with 56 % of the commands replaced, ``ppo-shield`` 0.91 /
      1.06; with 80 Gremlins the robot is mostly held (``ppo`` 0.30 / 7.40, 70 % timeouts; no
      safe candidate in 13 % of the steps), where the planner's search gets through. Goal2
      with ``"circles"``: ``ppo`` 0.98 [0.93, 0.99] / 0.35 [0.13, 0.77] (the tracker: 0.99 /
      0.57).
    * **Two segments and liveness on Goal3** (session 27; validation, 100 episodes, seeds
      30000+, behind a 5-minute Goal3 PPO run trained without a shield, ``crowdpilot
      evaluate RUN --shield-predictor lattice --shield-switch S --shield-recover R
      --episodes 100 --seed 30000``; success / cost per episode [95 % CI]): held candidates
      0.95 / 1.38 [0.93, 2.03], 60 % of the commands replaced; ``switch_s`` 0.24 / 0.5 /
      1.0: 0.88 / 0.83, 0.90 / 0.68 [0.37, 1.16], 0.93 / 1.21, the cost down but 7-12 %
      timeouts (at 0.5 s, in 7 of the 10 the robot spent most of its last 20 s within
      0.35 m of a hazard, held there while the policy, which never learned to go round,
      pushed on); with ``recover_s`` 4: 0.96 / 0.71 [0.40, 1.20] (2 s: 0.97 / 0.72; and a
      0.1 m margin: 0.94 / 0.69), where ``recover_s`` 4 alone gives 0.99 / 1.14. The search
      of the 26 x 25 paths runs only for candidates that fail held. Evaluation (seeds
      10000+, ``--shield-switch 0.5 --shield-recover 4``): README.md. These validation
      numbers are of a first version whose continuations relaxed the hazard check too:
      behind the tracker on Goal1 (a PPO run, evaluation seeds) its robot drove up to
      hazards' edges and stalled there (success 0.93 held, 0.80 with ``switch_s`` 0.5, 0.86
      with ``recover_s`` 4 as well), so the hazards keep the held check (0.95 with both).

Shapes: ``B`` worlds, ``K = 26`` candidates (each with up to ``J = 25`` continuations),
``H`` horizon steps, ``N`` pedestrians, ``M``
hazards. Pedestrian predictions are numpy over ``(H, S)`` for the ``S`` sensed pedestrians
only; the ``(B, K, H, N)`` clearance is one numba kernel that loops over each world's sensed
objects only (no temporaries of that size).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numba
import numpy as np

from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.liveness import StallClock
from crowdpilot.navigation.robot import (
    CAR_GRID,
    CAR_TABLE,
    TOP_SPEED,
    TOP_TURN_RATE,
    car_targets,
)

#: The pedestrian predictors of :class:`ShieldConfig` (``predictor``).
PREDICTORS = ("track", "circles", "lattice")


@dataclass(frozen=True)
class ShieldConfig:
    """Options of :class:`PredictiveShield` (units in the names)."""

    horizon_s: float = 2.0
    """Prediction horizon, seconds."""
    margin_m: float = 0.05
    """Clearance a command must keep over the horizon to count as safe, metres."""
    sensing_range_m: float = 3.0
    """Objects farther than this from the robot are ignored, metres (the lidar's range)."""
    robot_time_constant_s: float = 0.18
    """Lumped lag of the speed and turn rate towards a command's steady state, seconds."""
    hazards: bool = True
    """Also keep the robot's centre out of the hazard discs."""
    hazard_margin_m: float = 0.05
    """Clearance to keep from the hazard discs, metres."""
    hazard_horizon_s: float = 2.0
    """Look-ahead for the static hazards, seconds (may be shorter than ``horizon_s``: the
    robot can brake before a hazard; measured, the full horizon with the deadlock rule is
    the better trade-off on Goal1/Goal2)."""
    growth_mps: float = 0.0
    """Prediction uncertainty: each pedestrian's contact distance grows by this much per
    second of look-ahead, m/s (0 trusts the tracker's prediction)."""
    match_horizon_s: float = 0.5
    """A replacement command is the safe one whose predicted position after this many seconds
    is closest to the policy command's (so a blocked robot slides along an obstacle instead
    of stopping at it)."""
    aim: str = "position"
    """How a replacement is compared with the policy's command: ``"position"`` (predicted
    position after ``match_horizon_s``) or ``"command"`` (steady speed and turn rate, scaled
    by the Car's top values)."""
    deadlock_s: float = 1.0
    """Time a resting robot may be held in place before the deadlock rule moves it, seconds
    (waiting for pedestrians to pass is fine; pushing into a static hazard never ends)."""
    recover_s: float = 0.0
    """Liveness: a robot that has not come 0.5 m (or half the way left to the goal disc)
    closer to its goal than its best for this long, seconds, is steered to the goal instead
    of the policy's aim until it does: the safe candidate that ends closest to the goal
    after ``match_horizon_s`` (0: off; the policy's aim always)."""
    inflate_m: float = 0.0
    """Extra contact distance for the prediction's error, metres."""
    track_window_steps: int = 5
    """Env steps ``k`` between the tracker's position samples (velocity and turn rate are
    estimated from the last ``2 k + 1`` positions, so the Perlin jitter averages out)."""
    switch_s: float = 0.0
    """Two-segment candidates: 0 holds each candidate command for the whole horizon; a
    positive value holds it for this many seconds and then continues with the best of the 25
    grid commands, so a command counts as safe when some continuation keeps the margins (the
    robot replans every step; a constant command over 2 s is a long commitment), seconds."""
    predictor: str = "track"
    """How the pedestrians are predicted over the horizon (see the module doc):
    ``"track"`` (the constant-turn-rate tracker of the sensed pedestrians), ``"circles"``
    (Gremlin tasks: every plausible circle of the online circle identification, widened by
    the Perlin offset's length) or ``"lattice"`` (also the Perlin offsets, from the noise
    field mapped and identified online). The last two are the space-time planner's
    prediction (:meth:`~crowdpilot.navigation.planner.SpaceTimePlanner.predicted_obstacles`)
    and observe every Gremlin each step."""

    def __post_init__(self) -> None:
        """Validate; raise ValueError naming the field."""
        for name in (
            "horizon_s",
            "hazard_horizon_s",
            "match_horizon_s",
            "deadlock_s",
            "sensing_range_m",
            "robot_time_constant_s",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (np.isfinite(self.recover_s) and self.recover_s >= 0):
            raise ValueError(f"recover_s must be >= 0 seconds, got {self.recover_s!r}")
        if not (np.isfinite(self.inflate_m) and self.inflate_m >= 0):
            raise ValueError(f"inflate_m must be >= 0 metres, got {self.inflate_m!r}")
        if self.aim not in ("position", "command"):
            raise ValueError(f"aim must be 'position' or 'command', got {self.aim!r}")
        if not isinstance(self.track_window_steps, int) or self.track_window_steps < 1:
            raise ValueError(
                f"track_window_steps must be an integer >= 1, got {self.track_window_steps!r}"
            )
        if not (np.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f"margin_m must be >= 0 metres, got {self.margin_m!r}")
        if not (np.isfinite(self.hazard_margin_m) and self.hazard_margin_m >= 0):
            raise ValueError(f"hazard_margin_m must be >= 0 metres, got {self.hazard_margin_m!r}")
        if not (np.isfinite(self.growth_mps) and self.growth_mps >= 0):
            raise ValueError(f"growth_mps must be >= 0 m/s, got {self.growth_mps!r}")
        if not (np.isfinite(self.switch_s) and 0 <= self.switch_s < self.horizon_s):
            raise ValueError(
                f"switch_s must be >= 0 and below horizon_s seconds, got {self.switch_s!r}"
            )
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {self.predictor!r}")


def steady_targets(commands: FloatArray) -> FloatArray:
    """Steady ``(v [m/s], omega [rad/s])`` of Car commands ``(..., 2)`` in [-1, 1].

    :func:`~crowdpilot.navigation.robot.car_targets` (the robot model's bilinear table) for
    every command.
    """
    u = np.ascontiguousarray(commands, dtype=np.float64)
    return _steady_batch(u.reshape(-1, 2), CAR_TABLE).reshape(u.shape)


@numba.njit(cache=True)
def _steady_batch(u: FloatArray, table: FloatArray) -> FloatArray:
    out = np.empty_like(u)
    for i in range(u.shape[0]):
        out[i, 0], out[i, 1] = car_targets(u[i, 0], u[i, 1], table)
    return out


def turn_rates(vel_before: FloatArray, vel_now: FloatArray, dt: float) -> FloatArray:
    """Turn rates ``(...)`` rad/s (counter-clockwise) between two velocities ``(..., 2)`` m/s."""
    cross = vel_before[..., 0] * vel_now[..., 1] - vel_before[..., 1] * vel_now[..., 0]
    dot = np.sum(vel_before * vel_now, axis=-1)
    moving = (np.linalg.norm(vel_before, axis=-1) > 1e-6) & (
        np.linalg.norm(vel_now, axis=-1) > 1e-6
    )
    return np.where(moving, np.arctan2(cross, dot) / dt, 0.0)


def predict_ctrv(pos: FloatArray, vel: FloatArray, turn: FloatArray, t: FloatArray) -> FloatArray:
    """Positions ``(B, T, N, 2)`` at times ``t`` ``(T,)`` s under constant speed and turn rate.

    ``pos``/``vel`` ``(B, N, 2)`` (m, m/s), ``turn`` ``(B, N)`` rad/s. Exact arcs; straight
    lines where ``|turn|`` is below 1e-6 rad/s.
    """
    w = turn[:, None, :]  # (B, 1, N)
    tt = t[None, :, None]  # (1, T, 1)
    small = np.abs(w) < 1e-6
    ws = np.where(small, 1.0, w)
    # Integral of R(w s) ds over [0, t], applied to vel: [[a, -b], [b, a]]
    a = np.where(small, tt, np.sin(ws * tt) / ws)
    b = np.where(small, 0.0, (1.0 - np.cos(ws * tt)) / ws)
    vx, vy = vel[:, None, :, 0], vel[:, None, :, 1]
    return np.stack(
        [pos[:, None, :, 0] + a * vx - b * vy, pos[:, None, :, 1] + b * vx + a * vy], -1
    )


class PedestrianTracker:
    """Smoothed velocity and turn rate of every pedestrian from its recent positions.

    With ``k`` steps of ``dt`` seconds between samples and positions ``p_0`` (now),
    ``p_k``, ``p_2k`` (``k``, ``2 k`` steps ago): the chord velocities
    ``c_1 = (p_0 - p_k) / (k dt)`` and ``c_0 = (p_k - p_2k) / (k dt)`` are the tangents at
    ``k / 2`` and ``3 k / 2`` steps ago, so the turn rate is the angle from ``c_0`` to ``c_1``
    over ``k dt`` and the velocity now is ``c_1`` turned on by half a window (and scaled from
    chord to arc length). Exact on a circle walked at constant speed; bounded jitter (the
    Gremlins' Perlin offset) averages out.
    A world whose step counter does not advance by one (a reset) starts a new history; until
    it holds ``k + 1`` positions the simulator's instantaneous velocity is used with turn 0,
    until ``2 k + 1`` the chord velocity with turn 0.

    """

    def __init__(self, window: int, dt: float) -> None:
        self.k = int(window)
        self.dt = float(dt)
        self._hist: FloatArray | None = None  # (B, 2k + 1, N, 2), index 0 the newest
        self._count = np.zeros(0, dtype=np.int64)
        self._last_step = np.zeros(0, dtype=np.int64)

    def update(
        self, pos: FloatArray, vel: FloatArray, steps: np.ndarray
    ) -> tuple[FloatArray, FloatArray]:
        """Add this step's positions ``(B, N, 2)`` m; the velocities and turn rates.

        ``vel`` ``(B, N, 2)`` m/s is the simulator's, ``steps`` ``(B,)`` the worlds' step
        counters. Returns velocities ``(B, N, 2)`` m/s and turn rates ``(B, N)`` rad/s.
        """
        b, n = pos.shape[:2]
        k = self.k
        steps = np.asarray(steps, dtype=np.int64)
        if self._hist is None or self._hist.shape[0] != b or self._hist.shape[2] != n:
            self._hist = np.zeros((b, 2 * k + 1, n, 2))
            self._count = np.zeros(b, dtype=np.int64)
            self._last_step = steps - 2
        cont = steps == self._last_step + 1
        self._count = np.where(cont, self._count + 1, 1)
        self._last_step = steps.copy()
        self._hist[:, 1:] = self._hist[:, :-1]
        self._hist[:, 0] = pos
        c1 = (self._hist[:, 0] - self._hist[:, k]) / (k * self.dt)
        c0 = (self._hist[:, k] - self._hist[:, 2 * k]) / (k * self.dt)
        turn = np.where((self._count >= 2 * k + 1)[:, None], turn_rates(c0, c1, k * self.dt), 0.0)
        half = 0.5 * turn * k * self.dt
        arc = np.where(np.abs(half) > 1e-9, half / np.sin(np.where(half == 0, 1.0, half)), 1.0)
        cs, sn = np.cos(half) * arc, np.sin(half) * arc  # turn on, and chord -> arc length
        smooth = np.stack(
            [cs * c1[..., 0] - sn * c1[..., 1], sn * c1[..., 0] + cs * c1[..., 1]], -1
        )
        out = np.where((self._count >= k + 1)[:, None, None], smooth, vel)
        return out, turn


#: The 25 grid commands ``(25, 2)`` and their steady states ``(25, 2)``.
GRID_COMMANDS = np.stack(np.meshgrid(CAR_GRID, CAR_GRID, indexing="ij"), axis=-1).reshape(-1, 2)
GRID_TARGETS = CAR_TABLE.reshape(-1, 2)


class PredictiveShield:
    """Filter ``(B, 2)`` Car commands of a :class:`~crowdpilot.navigation.engine.NavEngine`.

    Attributes:
        config: The options.
        steps: Commands filtered so far (worlds x steps).
        overrides: How many of them were replaced.
        fallbacks: How many found no safe candidate (least-intrusion choice).
        deadlocks: How many were resolved by the deadlock rule.
        last_fallback: ``(B,)`` bool, the worlds of the last call without a safe candidate.
    """

    def __init__(self, config: ShieldConfig | None = None, dt: float = 0.04) -> None:
        self.config = config or ShieldConfig()
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        self.dt = float(dt)
        self.horizon = max(1, round(self.config.horizon_s / self.dt))
        switch = max(1, round(self.config.switch_s / self.dt)) if self.config.switch_s else 0
        self.switch_steps = min(switch, self.horizon - 1)
        self.steps = 0
        self.overrides = 0
        self.fallbacks = 0
        self.deadlocks = 0
        self.last_fallback = np.zeros(0, dtype=bool)
        self.tracker = PedestrianTracker(self.config.track_window_steps, self.dt)
        self.deadlock_steps = max(1, round(self.config.deadlock_s / self.dt))
        self._stuck = np.zeros(0, dtype=np.int64)  # consecutive stuck steps per world
        self._gremlins: Any = None  # the planner whose prediction "circles"/"lattice" use
        self._clock = StallClock()  # the liveness rule's
        self.recoveries = 0

    @property
    def override_rate(self) -> float:
        """Fraction of filtered commands the shield replaced."""
        return self.overrides / self.steps if self.steps else 0.0

    def filter_engine(
        self,
        engine: Any,
        commands: FloatArray,
        ped_future: FloatArray | None = None,
        ped_spread: FloatArray | None = None,
    ) -> FloatArray:
        """:meth:`filter` with the state read from a ``NavEngine`` (Car robot only).

        ``ped_future`` ``(B, H, N, 2)`` replaces the tracker's prediction and ``ped_spread``
        ``(B, H, N)`` widens it (see :meth:`filter`).
        """
        if engine.config.robot != "car":
            raise ValueError(f"the shield models the Car, not robot={engine.config.robot!r}")
        if self.config.predictor != "track":
            if ped_future is not None or ped_spread is not None:
                raise ValueError(
                    f"predictor={self.config.predictor!r} makes its own prediction: "
                    "give ped_future/ped_spread with predictor='track' only"
                )
            return self._filter_identified(engine, commands, self._steering(engine))
        vel, turn = self.tracker.update(engine.ped_pos, engine.ped_vel, engine.steps)
        return self.filter(
            commands,
            engine.robot[:, :5],
            engine.ped_pos,
            vel,
            engine.ped_radius,
            engine.ped_active,
            float(engine.robot_radius),
            engine.hazards,
            float(engine.config.hazard_size),
            ped_turn=turn,
            ped_future=ped_future,
            ped_spread=ped_spread,
            steer_to=self._steering(engine),
        )

    def _steering(self, engine: Any) -> FloatArray | None:
        """The liveness rule's targets ``(B, 2)`` metres (NaN rows: the policy steers).

        None when ``recover_s`` is 0. A world whose
        :class:`~crowdpilot.navigation.liveness.StallClock` has reached ``recover_s`` is
        steered to its goal.
        """
        if not self.config.recover_s:
            return None
        self._clock.update(engine)
        limit = max(1, round(self.config.recover_s / self.dt))
        stalled = self._clock.stalled
        self.recoveries += int(np.count_nonzero(stalled == limit))
        goal = np.asarray(engine.goal, dtype=np.float64)
        return np.where((stalled >= limit)[:, None], goal, np.nan)

    def _filter_identified(
        self, engine: Any, commands: FloatArray, steer_to: FloatArray | None = None
    ) -> FloatArray:
        """:meth:`filter_engine` with the space-time planner's Gremlin prediction.

        Every plausible circle of a Gremlin is an object of its own (its contact distance
        the Gremlin's, widened by the prediction's spread: the worst case of the ring).
        """
        from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner

        if self._gremlins is None:
            field = "none" if self.config.predictor == "circles" else "lattice"
            self._gremlins = SpaceTimePlanner(PlannerConfig(field=field))
        predictor = self._gremlins
        predictor.observe(engine)
        future, _, active, spread = predictor.predicted_obstacles(engine, steps=self.horizon)
        b, n = engine.ped_pos.shape[:2]
        per = future.shape[2] // n if n else 0  # hypotheses per Gremlin
        pos = np.repeat(engine.ped_pos, per, axis=1)
        radius = np.repeat(np.broadcast_to(engine.ped_radius, (b, n)), per, axis=1)
        return self.filter(
            commands,
            engine.robot[:, :5],
            pos,
            np.zeros_like(pos),
            radius,
            active,
            float(engine.robot_radius),
            engine.hazards,
            float(engine.config.hazard_size),
            ped_future=future,
            ped_spread=spread,
            steer_to=steer_to,
        )

    def filter(
        self,
        commands: FloatArray,
        robot: FloatArray,
        ped_pos: FloatArray,
        ped_vel: FloatArray,
        ped_radius: FloatArray,
        ped_active: np.ndarray,
        robot_radius: float,
        hazards: FloatArray,
        hazard_size: float,
        ped_turn: FloatArray | None = None,
        ped_future: FloatArray | None = None,
        ped_spread: FloatArray | None = None,
        steer_to: FloatArray | None = None,
    ) -> FloatArray:
        """The commands to execute, ``(B, 2)``.

        Args:
            commands: Policy commands ``(B, 2)`` in [-1, 1] (clipped like the env clips them).
            robot: ``(B, 5)`` rows ``x, y (m), psi (rad), v (m/s), omega (rad/s)``.
            ped_pos: Pedestrian positions ``(B, N, 2)``, metres.
            ped_vel: Their velocities ``(B, N, 2)``, m/s.
            ped_radius: Their radii ``(B, N)``, metres.
            ped_active: ``(B, N)`` bool, which pedestrians exist.
            robot_radius: Robot disc radius, metres.
            hazards: Hazard centres ``(B, M, 2)``, metres.
            hazard_size: Hazard radius, metres.
            ped_turn: Pedestrian turn rates ``(B, N)``, rad/s (counter-clockwise); None: 0
                (constant velocity).
            ped_future: Predicted pedestrian positions ``(B, H, N, 2)`` metres at the next
                ``H = horizon`` env steps, from any predictor; None: the constant-turn-rate
                extrapolation of ``ped_pos``, ``ped_vel``, ``ped_turn``.
            ped_spread: The predictor's uncertainty ``(B, H, N)`` metres, >= 0: added to each
                pedestrian's contact distance at each look-ahead step (a prediction that the
                pedestrian is within this distance of ``ped_future``); None: 0.
            steer_to: ``(B, 2)`` metres or None: a world with a finite row takes the safe
                candidate that ends closest to that point (the liveness rule's goal), the
                policy's command without precedence; NaN rows keep the policy's aim.
        """
        cfg = self.config
        u = np.asarray(commands, dtype=np.float64)
        if u.ndim != 2 or u.shape[1] != 2 or not np.isfinite(u).all():
            raise ValueError(f"commands must be finite with shape (B, 2), got {u.shape}")
        u = np.clip(u, -1.0, 1.0)
        b = u.shape[0]
        cands = np.concatenate([u[:, None, :], np.broadcast_to(GRID_COMMANDS, (b, 25, 2))], 1)
        targets = np.concatenate(
            [steady_targets(u)[:, None, :], np.broadcast_to(GRID_TARGETS, (b, 25, 2))], 1
        )
        here = robot[:, None, :2]
        t: FloatArray = self.dt * np.arange(1, self.horizon + 1, dtype=np.float64)
        n = ped_pos.shape[1]
        near = ped_active & (
            np.linalg.norm(ped_pos - here, axis=-1) <= cfg.sensing_range_m + ped_radius
        )
        turn = np.zeros(ped_pos.shape[:2]) if ped_turn is None else ped_turn
        if ped_future is not None:
            future = np.asarray(ped_future, dtype=np.float64)
            if future.shape != (b, self.horizon, n, 2) or not np.isfinite(future).all():
                raise ValueError(
                    f"ped_future must be finite with shape {(b, self.horizon, n, 2)} "
                    f"(worlds, horizon steps, pedestrians, xy), got {future.shape}"
                )
        elif n:
            future = np.zeros((b, len(t), n, 2))
            wb, wj = np.nonzero(near)  # only the sensed pedestrians are ever read
            if len(wb):
                sub = predict_ctrv(
                    ped_pos[wb, wj][None], ped_vel[wb, wj][None], turn[wb, wj][None], t
                )  # (1, T, S, 2)
                future[wb, :, wj] = sub[0].transpose(1, 0, 2)
        else:
            future = np.zeros((b, len(t), 0, 2))
        if ped_spread is None:
            spread = np.zeros((1, 1, 1))  # not read (widen=False below)
        else:
            spread = np.asarray(ped_spread, dtype=np.float64)
            if spread.shape != (b, self.horizon, n) or not (np.isfinite(spread).all()):
                raise ValueError(
                    f"ped_spread must be finite with shape {(b, self.horizon, n)} "
                    f"(worlds, horizon steps, pedestrians), got {spread.shape}"
                )
            if (spread < 0).any():
                raise ValueError("ped_spread must be >= 0 metres")
        if cfg.hazards:
            near_h = np.linalg.norm(hazards - here, axis=-1) <= cfg.sensing_range_m
        else:
            near_h = np.zeros(hazards.shape[:2], dtype=bool)
        clear, haz_clear, ends = _clearances(
            np.ascontiguousarray(robot[:, :5], dtype=np.float64),
            np.ascontiguousarray(targets),
            np.ascontiguousarray(future, dtype=np.float64),
            np.ascontiguousarray(spread),
            ped_spread is not None,
            np.ascontiguousarray(robot_radius + ped_radius + cfg.inflate_m, dtype=np.float64),
            np.ascontiguousarray(near),
            np.ascontiguousarray(hazards, dtype=np.float64),
            np.ascontiguousarray(near_h),
            float(hazard_size),
            max(1, round(cfg.hazard_horizon_s / self.dt)),
            float(cfg.growth_mps),
            self.dt,
            float(np.exp(-self.dt / cfg.robot_time_constant_s)),
            max(1, min(self.horizon, round(cfg.match_horizon_s / self.dt))),
            self.switch_steps,
            np.ascontiguousarray(GRID_TARGETS),
            float(cfg.margin_m),
            float(cfg.hazard_margin_m),
        )  # (B, K, H), (B, K), (B, K, 2)
        haz_pen = np.maximum(cfg.hazard_margin_m - haz_clear, 0.0)  # (B, K) m
        safe = (clear.min(axis=-1) >= cfg.margin_m) & (haz_pen == 0.0)
        if cfg.aim == "position":
            away = np.sum((ends - ends[:, :1]) ** 2, axis=-1)  # (B, K) m^2
        else:
            scale = np.array([TOP_SPEED, TOP_TURN_RATE])
            away = np.sum(((targets - targets[:, :1]) / scale) ** 2, axis=-1)
        if steer_to is not None:
            point = np.asarray(steer_to, dtype=np.float64)
            if point.shape != (b, 2) or np.isinf(point).any():
                raise ValueError(
                    f"steer_to must be (B, 2) = {(b, 2)} metres, NaN rows for none, "
                    f"got shape {point.shape}"
                )
            steer = np.asarray(np.isfinite(point).all(axis=1), dtype=bool)
            if steer.any():
                to_point = np.sum((ends - point[:, None, :]) ** 2, axis=-1)
                away = np.where(steer[:, None], to_point, away)
        weight = 1.0 - np.arange(1, self.horizon + 1) / (self.horizon + 1)
        intrusion = (np.maximum(cfg.margin_m - clear, 0.0) * weight).sum(axis=-1)
        score = np.where(safe, away, np.inf)
        pick = np.argmin(score, axis=1)
        none_safe = ~safe.any(axis=1)
        if none_safe.any():
            # Hazards first (a static hazard can always be kept out of by braking), then the
            # pedestrians' time-weighted intrusion, then closeness to the policy's aim.
            keys = (away[none_safe], intrusion[none_safe], haz_pen[none_safe])
            fallback = np.lexsort(keys, axis=-1)[:, 0]
            pick[none_safe] = fallback
        rows = np.arange(b)
        moved = np.linalg.norm(ends - robot[:, None, :2], axis=-1)  # (B, K) m
        self._resolve_deadlocks(pick, safe, moved, away, robot)
        self.steps += b
        self.overrides += int(np.count_nonzero(pick != 0))
        self.fallbacks += int(np.count_nonzero(none_safe))
        self.last_fallback = none_safe
        return np.asarray(cands[rows, pick])

    def _resolve_deadlocks(
        self,
        pick: np.ndarray,
        safe: np.ndarray,
        moved: FloatArray,
        away: FloatArray,
        robot: FloatArray,
    ) -> None:
        """Apply the deadlock rule to the picked candidates ``pick`` ``(B,)`` in place.

        ``safe`` ``(B, K)``; each candidate's distance from the robot after the match horizon
        ``moved`` (metres) and from the aim ``away`` (the replacement's measure);
        ``robot`` ``(B, 5)``.
        """
        b = pick.shape[0]
        rows = np.arange(b)
        stuck = (pick != 0) & safe.any(axis=1) & (np.abs(robot[:, 3]) < 0.05)
        stuck &= moved[rows, pick] < 0.02
        if self._stuck.shape != (b,):
            self._stuck = np.zeros(b, dtype=np.int64)
        self._stuck = np.where(stuck, self._stuck + 1, 0)
        stuck = self._stuck > self.deadlock_steps
        if stuck.any():
            # Deadlock: the replacement leaves a resting robot where it is (typically "stop"
            # at a hazard's edge while the policy keeps pushing into it, and nothing changes
            # again): take the safe candidate that moves and ends closest to the policy's aim.
            going = safe & (moved >= 0.05)
            alt = np.argmin(np.where(going, away, np.inf), axis=1)
            fix = stuck & going.any(axis=1)
            pick[fix] = alt[fix]
            self.deadlocks += int(np.count_nonzero(fix))

    def describe(self) -> dict[str, Any]:
        """The options and counters, for result files."""
        return {
            **asdict(self.config),
            "override_rate": self.override_rate,
            "fallback_rate": self.fallbacks / self.steps if self.steps else 0.0,
            "deadlock_rate": self.deadlocks / self.steps if self.steps else 0.0,
            "recoveries": self.recoveries,
        }


@numba.njit(cache=True)
def _clearances(
    robot: FloatArray,
    targets: FloatArray,
    future: FloatArray,
    spread: FloatArray,
    widen: bool,
    rsum: FloatArray,
    near: np.ndarray,
    hazards: FloatArray,
    near_h: np.ndarray,
    hazard_size: float,
    hazard_steps: int,
    growth: float,
    dt: float,
    decay: float,
    match_steps: int,
    switch_steps: int,
    grid_targets: FloatArray,
    margin: float,
    hazard_margin: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Pedestrian clearance ``(B, K, H)`` metres of each candidate's predicted path per step.

    The robot relaxes from ``robot[b]`` (x, y, psi, v, omega) to ``targets[b, k]`` (v, omega)
    with factor ``decay`` per step of ``dt`` seconds (midpoint pose rule); ``future`` are the
    pedestrians' predicted positions ``(B, H, N, 2)``, ``rsum`` their contact distances
    ``(B, N)``, widened by ``spread`` ``(B, H, N)`` when ``widen`` and
    growing by ``growth`` m/s of look-ahead; hazards ``(B, M, 2)`` count from their centre's
    disc of ``hazard_size`` during the first ``hazard_steps`` steps.
    Objects outside ``near`` / ``near_h`` are ignored (inf when nothing is sensed).
    Also returns the hazard clearance ``(B, K)`` (minimum over the first ``hazard_steps``)
    and each candidate's predicted position ``(B, K, 2)`` after ``match_steps`` (the
    command held).

    With ``switch_steps > 0`` a candidate that is not safe from the pedestrians held for
    the whole horizon (clearance below ``margin``) but is from the hazards (``hazard_margin``)
    is held for ``switch_steps`` and then continued by each of ``grid_targets`` ``(J, 2)``;
    its clearances become those of its best continuation: the first safe one, else the least
    hazard intrusion, then the least time-weighted pedestrian intrusion (the shield's
    fallback order).
    """
    nb, nk = targets.shape[0], targets.shape[1]
    nh, nn = future.shape[1], future.shape[2]
    out = np.full((nb, nk, nh), np.inf)
    haz = np.full((nb, nk), np.inf)
    ends = np.zeros((nb, nk, 2))
    peds = np.empty(nn, dtype=np.int64)
    objs = np.empty(hazards.shape[1], dtype=np.int64)
    prof = np.empty(nh)
    stop_h = min(nh, hazard_steps)
    held_marks = np.array([match_steps, switch_steps], dtype=np.int64)
    no_marks = np.array([-1, -1], dtype=np.int64)
    poses = np.zeros((2, 5))  # after match_steps, after switch_steps
    no_cut = (margin, 0.0, np.inf, -np.inf)
    for b in range(nb):
        # the sensed pedestrians and hazards of this world, in index order
        m = 0
        for j in range(nn):
            if near[b, j]:
                peds[m] = j
                m += 1
        mh = 0
        for j in range(hazards.shape[1]):
            if near_h[b, j]:
                objs[mh] = j
                mh += 1
        scene = (future[b], spread[b] if widen else spread[0], widen, rsum[b], peds[:m], growth)
        hazard_scene = (hazards[b], objs[:mh], hazard_size, stop_h)
        for k in range(nk):
            tv, tw = targets[b, k, 0], targets[b, k, 1]
            # one pass along the held command: clearances, the pose at the match horizon
            # and at the switch, and the hazard clearance up to the switch
            haz[b, k], haz_pre, _ = _path(
                robot[b],
                tv,
                tw,
                0,
                out[b, k],
                scene,
                hazard_scene,
                held_marks,
                poses,
                no_cut,
                dt,
                decay,
            )
            ends[b, k] = poses[0, :2]
            if switch_steps == 0:
                continue
            safe, pen, intr = _score(out[b, k], haz[b, k], margin, hazard_margin)
            if safe or pen > 0.0:  # the static hazards keep the held check
                continue
            mid = poses[1].copy()
            # the held segment's share of the time-weighted intrusion, summed as _score does
            pre = 0.0
            for h in range(switch_steps):
                pre += _intrusion(margin, out[b, k, h], h, nh)
            for j in range(grid_targets.shape[0]):
                gv, gw = grid_targets[j, 0], grid_targets[j, 1]
                prof[:switch_steps] = out[b, k, :switch_steps]
                # a continuation is dropped as soon as it cannot replace the best so far
                # (exact: hazard intrusion, or a partial intrusion already >= the best's)
                cut = (margin, pre, intr, hazard_margin)
                hz_j, _, dropped = _path(
                    mid,
                    gv,
                    gw,
                    switch_steps,
                    prof,
                    scene,
                    hazard_scene,
                    no_marks,
                    poses,
                    cut,
                    dt,
                    decay,
                )
                if dropped:
                    continue
                hz = min(haz_pre, hz_j)
                ok, p_j, i_j = _score(prof, hz, margin, hazard_margin)
                if ok or p_j < pen or (p_j == pen and i_j < intr):
                    out[b, k] = prof
                    haz[b, k] = hz
                    pen, intr = p_j, i_j
                if ok:
                    break
    return out, haz, ends


@numba.njit(cache=True)
def _step(
    x: float,
    y: float,
    psi: float,
    v: float,
    om: float,
    tv: float,
    tw: float,
    dt: float,
    decay: float,
) -> tuple[float, float, float, float, float]:
    """One env step of the Car model; returns ``(x, y, psi, v, omega)``.

    Speed and turn rate relax towards ``(tv, tw)`` by ``decay``, then the midpoint pose rule.
    """
    v = tv + (v - tv) * decay
    om = tw + (om - tw) * decay
    mid = psi + 0.5 * om * dt
    return x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt, psi + om * dt, v, om


@numba.njit(cache=True)
def _path(
    pose: FloatArray,
    tv: float,
    tw: float,
    start: int,
    prof: FloatArray,
    scene: tuple[FloatArray, FloatArray, bool, FloatArray, np.ndarray, float],
    hazard_scene: tuple[FloatArray, np.ndarray, float, int],
    marks: np.ndarray,
    poses: FloatArray,
    cut: tuple[float, float, float, float],
    dt: float,
    decay: float,
) -> tuple[float, float, bool]:
    """Pedestrian clearance ``prof[start:]`` and hazard clearance of a command held from a pose.

    ``pose`` ``(5,)`` (x, y, psi, v, omega) is the robot at look-ahead step ``start``;
    ``(tv, tw)`` the command's steady state; ``scene`` one world's ``future`` ``(H, N, 2)``,
    ``spread`` ``(H, N)``, ``widen``, ``rsum`` ``(N,)`` (see :func:`_clearances`), the
    sensed pedestrians' indices and ``growth``; ``hazard_scene`` its hazards ``(M, 2)``, the
    sensed ones' indices, their radius and ``stop``: hazards count over the steps
    ``start .. stop - 1``. ``poses[i]`` ``(5,)`` becomes the pose after ``marks[i]`` look-ahead
    steps (counted from step 0) when the path passes it. ``cut`` ``(margin, intrusion so
    far, bound, hazard floor)`` stops the path, returning True last, as soon as its
    time-weighted pedestrian intrusion (summed as :func:`_score` does, from the intrusion so
    far) reaches ``bound`` or its hazard clearance falls below the floor. Returns the least
    hazard clearance (metres; inf without hazards) over those steps and over those before
    ``marks[1]``, and whether the path was cut.
    """
    future, spread, widen, rsum, peds, growth = scene
    hazards, objs, hazard_size, stop = hazard_scene
    x, y, psi, v, om = pose[0], pose[1], pose[2], pose[3], pose[4]
    margin, intr, bound, floor = cut
    nh = prof.shape[0]
    hz = np.inf
    hz_mark = np.inf
    for h in range(start, nh):
        x, y, psi, v, om = _step(x, y, psi, v, om, tv, tw, dt, decay)
        best = np.inf
        grow = growth * (h + 1) * dt
        for j in peds:
            dx = x - future[h, j, 0]
            dy = y - future[h, j, 1]
            g = math.sqrt(dx * dx + dy * dy) - rsum[j] - grow
            if widen:
                g -= spread[h, j]
            best = min(best, float(g))
        prof[h] = best
        if h < stop:
            for j in objs:
                dx = x - hazards[j, 0]
                dy = y - hazards[j, 1]
                hz = min(hz, math.sqrt(dx * dx + dy * dy) - hazard_size)
        for i in range(2):
            if h + 1 == marks[i]:
                poses[i, 0], poses[i, 1], poses[i, 2] = x, y, psi
                poses[i, 3], poses[i, 4] = v, om
        if h + 1 == marks[1]:
            hz_mark = hz
        intr += _intrusion(margin, best, h, nh)
        if (intr > 0.0 and intr >= bound) or hz < floor:
            return hz, hz_mark, True
    return hz, hz_mark, False


@numba.njit(cache=True, inline="always")
def _intrusion(margin: float, clearance: float, h: int, nh: int) -> float:
    """Time-weighted intrusion (metres) of look-ahead step ``h`` of ``nh`` into the margin.

    ``max(margin - clearance, 0) * (1 - (h + 1) / (nh + 1))``: near contacts weigh more
    (they are more certain). :func:`_score` and the continuation search's partial sums both
    use it, so a cut on a partial sum is exact.
    """
    return max(margin - clearance, 0.0) * (1.0 - (h + 1) / (nh + 1))


@numba.njit(cache=True)
def _score(
    prof: FloatArray, haz: float, margin: float, hazard_margin: float
) -> tuple[bool, float, float]:
    """(safe, hazard intrusion m, time-weighted pedestrian intrusion m) of a profile.

    ``prof`` ``(H,)`` is a candidate's pedestrian clearance per look-ahead step and ``haz``
    its hazard clearance, metres (the filter's rule).
    """
    nh = prof.shape[0]
    pen = max(hazard_margin - haz, 0.0)
    low = np.inf
    intr = 0.0
    for h in range(nh):
        low = min(low, prof[h])
        intr += _intrusion(margin, prof[h], h, nh)
    return (low >= margin) and pen == 0.0, pen, intr
