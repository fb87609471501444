"""A safety filter for any policy's wheel commands, built on the space-time planner.

Design:
    The predictive shield (:mod:`crowdpilot.navigation.shield`) checks a command against a
    2 s constant-turn-rate extrapolation of the pedestrians, which is too poor for Goal3's
    Perlin-jittered Gremlins (docs/results.md). The space-time planner
    (:mod:`crowdpilot.navigation.planner`) predicts them far better: circles identified
    online, offsets from the mapped noise field, contact probabilities where they are unknown.
    :class:`PlannerFilter` puts that prediction and the planner's search between a policy
    and the Car, in the shield's place and with the shield's interface
    (``filter_engine(engine, commands) -> commands``):

    * Every env step the planner takes in the Gremlins' positions, as when it drives.
    * **Check**: the best continuation of the policy's command, found by the planner's beam
      search with every sequence forced to start with that command held for one primitive
      (``primitive_steps`` env steps, 0.24 s) and the planner's primitives over the rest of
      its 2.9 s horizon (cost-to-go beyond). Its predicted contact steps ``c_pi`` (expected
      steps in contact, summed over the horizon, with the unknown offsets' probabilities)
      say whether a safe way on exists after the command.
    * **Rule**: keep the policy's command when ``c_pi <= tolerance``; otherwise the planner
      plans freely (``c_plan``) and its first command replaces the policy's when
      ``c_plan < c_pi``. When the planner finds no safer way either, the policy's command is
      kept (intervening would not help by the planner's own prediction).
    * Minimal intervention: the check runs every step, so the policy drives whenever its
      command keeps a safe continuation; the planner's plan is only a fallback. Once the
      planner has taken over, its plan stands for one primitive as when it drives alone
      (the comparison then uses that plan's contacts as predicted when it was made), and
      the policy gets control back as soon as its command passes the check
      (``hold_steps``: only after that many steps; not the default: on 16 Goal3-80
      validation episodes, seed 30000, behind the Goal3-80 PPO run, 25 steps gave success
      0.50 / cost 3.69 / 50 % timeouts against 0.31 / 4.19 / 69 % with 0, both far below the
      planner alone, 0.81 / 3.50: the timed-out robots drove 10-16 m without reaching goals
      1-3 m away).
    * **Liveness** (``stall_s``, 4 s by default): the check accepts any command with a safe
      continuation, also one that leads nowhere, and a policy that was not trained behind
      the filter can keep proposing commands the filter turns away. A world whose robot has
      not come ``progress_m`` (0.5 m) closer to its goal than its best for ``stall_s`` is
      handed to the planner until its episode ends or its goal moves (near the goal,
      half the distance left to the goal disc counts as progress). Validation episodes
      (seed 30000; the safe-RL PPO runs; ``hold_steps`` 0): Goal3, 32 episodes, success /
      cost 0.94 / 0.78 without the rule, 1.00 / 0.53 with 2 s and with 4 s, 1.00 / 0.78
      with 8 s (the planner alone 1.00 / 0.56); with 4 s the planner took over 41 % of the
      episodes, with 8 s 22 % (with 2 s, 77 % of the evaluation episodes); Goal3-80, 16
      episodes, 0.31 / 4.19 without, 0.81 / 3.50 with 2 s, 0.75 / 3.56 with 4 s (the planner
      alone 0.81 / 3.50; the 4 s number measured with a plain 0.5 m before the near-goal
      rule, the others with it). 4 s is the default: on validation the same Goal3 outcome
      as 2 s, and on the evaluation episodes 50 % of Goal3's episodes handed over against
      77 % with 2 s (Goal3-80's validation difference is one episode). The handed-over
      episodes are in ``EpisodeRecord.handed_over`` (evaluation key ``handover_rate``): 31 %
      of Goal3's and 70 % of Goal3-80's evaluation episodes with the lattice planner
      (docs/planner_filter.md, digest ae7313b604c2; 29 % and 67 % at 1e0224f9d8a8 with other
      PPO runs, 50 % and 84 % with the map-only planner).
    * Reuse: the cost-to-go lattice beyond the search horizon is recomputed on the
      planner's own schedule (every ``primitive_steps``, every step early in an episode and
      at a new episode or goal) and read up to ``primitive_steps - 1`` steps (0.2 s) later in
      between; the Gremlin predictions inside the horizon are fresh every step.

    Cost per env step and world: the check's search (beam ``check_beam``, 64 against the
    planner's 256), fresh predictions, the lattice on the planner's schedule and a full
    search where the planner takes over (a world handed over needs no check): on Goal3
    100 episodes behind a PPO policy took 357-409 s with the 4 s liveness rule (733 s without
    it; the planner alone 221 s; it depends on how often the policy's commands fail the
    check and how many worlds are handed over). Counters (``commands``,
    ``checks``, ``overrides``, ``handovers``) are over every world stepped, including
    evaluation worlds whose recorded episode has already ended (they stand still, so they
    are handed over too); the evaluation's ``intervention_rate`` and ``handover_rate``
    (:mod:`crowdpilot.evaluation.metrics`) count the recorded episodes only. A world handed
    over is no longer checked.

Shapes: ``B`` worlds; commands ``(B, 2)`` wheel commands in ``[-1, 1]``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from crowdpilot.crowd.state import FloatArray
from crowdpilot.evaluation.metrics import STALL_PROGRESS_M
from crowdpilot.navigation.engine import P_AMAX, P_AMIN
from crowdpilot.navigation.liveness import StallClock
from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner


class PlannerFilter:
    """Keeps a policy's command while it has a safe continuation (see module doc).

    Args:
        config: The planner's options (prediction, search).
        tolerance: Predicted contact steps over the horizon a kept command may have
            (expected steps in contact; >= 0).
        check_beam: Beam width of the check's search (the fallback plan uses the
            planner's); a narrower beam may miss a safe continuation, which only makes the
            filter intervene more.
        hold_steps: Once the planner has replaced a command, it keeps driving for this many
            env steps before the policy's commands are checked again (0: every step).
        stall_s: Liveness: a world whose robot has not come ``progress_m`` closer to its goal
            than its best so far (or half the way left to the goal disc, when that is less)
            for this long is handed to the planner for the rest of
            the episode (or until a new goal); seconds of simulated time, 0 disables.
        progress_m: Gain in distance to the goal, metres, that counts as progress for ``stall_s``
            (> 0).

    Attributes:
        commands: The policy's commands seen (worlds x steps).
        checks: Commands checked (those of worlds not handed over).
        overrides: Commands replaced by the planner's.
        handovers: Worlds handed to the planner by the liveness rule.
        handed: The worlds handed over now ``(B,)`` bool.
    """

    def __init__(
        self,
        config: PlannerConfig | None = None,
        tolerance: float = 0.05,
        check_beam: int = 64,
        hold_steps: int = 0,
        stall_s: float = 4.0,
        progress_m: float = STALL_PROGRESS_M,
    ) -> None:
        if not (math.isfinite(tolerance) and tolerance >= 0):
            raise ValueError(f"tolerance must be finite and >= 0 contact steps, got {tolerance!r}")
        if check_beam < 1:
            raise ValueError(f"check_beam must be >= 1, got {check_beam!r}")
        if hold_steps < 0:
            raise ValueError(f"hold_steps must be >= 0 env steps, got {hold_steps!r}")
        if not (math.isfinite(stall_s) and stall_s >= 0):
            raise ValueError(f"stall_s must be finite and >= 0 seconds, got {stall_s!r}")
        self.hold_steps = int(hold_steps)
        self.stall_s = float(stall_s)
        self._clock = StallClock(progress_m)
        self.progress_m = self._clock.progress_m
        self.handed = np.zeros(0, dtype=bool)
        self.handovers = 0
        self._hold = np.zeros(0, dtype=np.int64)
        self.planner = SpaceTimePlanner(config)
        self.tolerance = float(tolerance)
        self.check_beam = int(check_beam)
        self._lattice: tuple[FloatArray, FloatArray] | None = None
        self._age = np.zeros(0, dtype=np.int64)
        self._plan_age = np.zeros(0, dtype=np.int64)
        self._plan_hits = np.zeros(0)
        self._following = np.zeros(0, dtype=bool)
        self.commands = 0
        self.checks = 0
        self.overrides = 0
        self.policy_contacts = 0.0

    @property
    def override_rate(self) -> float:
        """Fraction of the policy's commands that were replaced."""
        return self.overrides / self.commands if self.commands else 0.0

    def filter_engine(self, engine: Any, commands: FloatArray) -> FloatArray:
        """The commands to execute ``(B, 2)``: the policy's, or the planner's where unsafe."""
        u = np.asarray(commands, dtype=np.float64)
        b = engine.num_envs
        if u.shape != (b, 2):
            raise ValueError(f"commands must be (B={b}, 2) wheel commands, got {u.shape}")
        if not np.isfinite(u).all():
            bad = np.unique(np.nonzero(~np.isfinite(u))[0]).tolist()
            raise ValueError(f"non-finite wheel commands in worlds {bad}")
        p = self.planner
        due = p.observe(engine)
        prepared = self._prepare(engine, due)
        if self._hold.shape[0] != b:
            self._hold = np.zeros(b, dtype=np.int64)
        self._hold[np.asarray(engine.steps) == 0] = 0  # a new episode: the policy drives
        check = ~self._liveness(engine)  # a world handed over is not checked
        held = (self._hold > 0) | ~check
        # The engine clips commands to its range; the check simulates what it will execute.
        lo, hi = float(engine.params[P_AMIN]), float(engine.params[P_AMAX])
        c_pi = np.full(b, np.inf)
        if check.any():
            forced, hits = p._search(
                engine, check, prepared, first=np.clip(u, lo, hi), beam=self.check_beam,
                age=self._age,
            )  # fmt: skip
            # no continuation found: unsafe
            c_pi = np.where(check & (forced[:, 0] >= 0), hits, np.inf)
        unsafe = (c_pi > self.tolerance) | held
        out = u.copy()
        self.commands += b
        self.checks += int(check.sum())
        self.policy_contacts += float(c_pi[check].sum())
        # The planner's plan of a world it drove last step stands for one primitive, as when
        # it drives alone; otherwise (or on the planner's schedule) it plans afresh.
        steps = p.config.primitive_steps
        new_plan = unsafe & (~self._following | (self._plan_age >= steps) | due)
        if new_plan.any():
            # the previous plan's continuation is aligned only a full primitive later
            p.continuation[new_plan & ~(self._following & (self._plan_age == steps))] = -1
            seq, hits = p._search(engine, new_plan, prepared, age=self._age)
            p._adopt(new_plan, seq, hits)
            # a search that found no sequence at all proves nothing safe
            hits = np.where(seq[:, 0] < 0, np.inf, hits)
            self._plan_hits[new_plan] = hits[new_plan]
            self._plan_age[new_plan] = 0
        better = unsafe & ((self._plan_hits < c_pi) | held)
        out[better] = p.command[better]
        self._hold = np.where(better & ~held, self.hold_steps, np.maximum(self._hold - 1, 0))
        self.overrides += int(better.sum())
        self._following = better
        # a kept command leaves the planner's plan behind: the next fallback plans afresh
        p.continuation[~better] = -1
        self._age += 1
        self._plan_age += 1
        p.phase += 1
        return out

    def _liveness(self, engine: Any) -> np.ndarray:
        """Update the stall clock; the worlds handed to the planner ``(B,)`` bool.

        A world whose :class:`~crowdpilot.navigation.liveness.StallClock` reaches
        ``round(stall_s / dt)`` steps is handed over until its episode or goal changes.
        """
        b = engine.num_envs
        fresh = self._clock.update(engine)
        if self.handed.shape[0] != b:
            self.handed = np.zeros(b, dtype=bool)
        self.handed &= ~fresh
        if self.stall_s > 0:
            limit = max(1, round(self.stall_s / self.planner.dt))
            new = (self._clock.stalled >= limit) & ~self.handed
            self.handovers += int(new.sum())
            self.handed |= new
        return self.handed

    def _prepare(self, engine: Any, due: np.ndarray) -> tuple[Any, ...]:
        """The planner's kernel inputs with fresh obstacles.

        The cost-to-go lattice is recomputed only for the worlds ``due`` (the planner's
        replanning schedule) and otherwise reused, read ``self._age`` steps later.
        """
        p = self.planner
        b = engine.num_envs
        if self._lattice is None or self._lattice[0].shape[0] != b:
            self._lattice = None
            self._age = np.zeros(b, dtype=np.int64)
            self._plan_age = np.zeros(b, dtype=np.int64)
            self._plan_hits = np.zeros(b)
            self._following = np.zeros(b, dtype=bool)
            due = np.ones(b, dtype=bool)
        if not due.any():
            return p._prepare(engine, due, lattice=self._lattice)
        prepared = p._prepare(engine, due)
        value, origin = prepared[-2], prepared[-1]
        if self._lattice is None:
            self._lattice = (value, origin)
        else:
            self._lattice[0][due] = value[due]
            self._lattice[1][due] = origin[due]
        self._age[due] = 0
        return (*prepared[:-2], *self._lattice)

    def describe(self) -> dict[str, Any]:
        """Options and counters, for result files."""
        return {
            "filter": "planner",
            "tolerance": self.tolerance,
            "check_beam": self.check_beam,
            "hold_steps": self.hold_steps,
            "stall_s": self.stall_s,
            "progress_m": self.progress_m,
            "handovers": self.handovers,
            "override_rate": self.override_rate,
            "policy_contacts_per_check": self.policy_contacts / self.checks if self.checks else 0.0,
            "commands": self.commands,
            "checks": self.checks,
            "planner": self.planner.describe(),
        }
