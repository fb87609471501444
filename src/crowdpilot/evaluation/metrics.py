"""Navigation metrics: pure functions over recorded episodes, each with a 95% confidence interval.

Every evaluator in crowdpilot summarises episodes with :func:`summarize`, so the numbers of
``crowdpilot evaluate``, ``scripts/safe_rl_results.py`` and the tests mean the same thing.
An episode is an :class:`EpisodeRecord` (arrays per env step; see its fields for units).

Summary keys (stable; :data:`METRIC_KEYS`). For each metric ``K`` the summary holds ``K`` (the
mean, ``None`` if no episode qualifies), ``K_ci95`` (``[low, high]``, ``None`` if undefined)
and ``K_n`` (number of episodes it averages over):

===============================  ======  ==========================================================
key                              unit    per-episode value (episodes it averages over)
===============================  ======  ==========================================================
``success_rate``                 -       1 if the goal was reached (all)
``cost_per_episode``             -       sum of the per-step cost indicator ``info["cost"]`` (all)
``cost_events_per_episode``      -       separate spells of cost: runs of consecutive steps with
                                         cost > 0, a contact of several steps counting once (all;
                                         "collisions per episode", where ``cost_per_episode``
                                         counts the steps in contact)
``collision_rate``               -       1 if any step had a collision: pedestrian contact or a
                                         wall/obstacle push (all); hazards are costs, not collisions
``timeout_rate``                 -       1 if truncated without reaching the goal (all)
``return_per_episode``           -       sum of rewards (all)
``episode_length``               steps   env steps (all)
``time_to_goal``                 s       steps * dt (successful episodes)
``path_length``                  m       sum of robot displacements (successful episodes)
``path_length_ratio``            -       path length / (start-goal centre distance - goal
                                         radius) (successful episodes)
``min_pedestrian_distance``      m       minimum surface gap to any pedestrian (episodes with
                                         pedestrians; negative = overlap)
``min_time_to_collision``        s       minimum over steps of the constant-velocity time to
                                         contact with any pedestrian (episodes where some step
                                         was on a collision course; 0 = overlapping)
``time_within_0_45m``            s       time with a surface gap < 0.45 m (episodes with peds)
``time_within_1_2m``             s       time with a surface gap < 1.2 m (episodes with peds)
``mean_jerk``                    m/s^3   mean norm of the third finite difference of the robot
                                         position over the episode (episodes of >= 4 steps)
``longest_stall_s``              s       longest time without progress towards the goal: without
                                         coming 0.5 m (or half the way left to the goal disc)
                                         closer to it than the best so far (all; the "freezing
                                         robot"; the planner filter's liveness rule)
``intervention_rate``            -       fraction of the episode's steps whose command a safety
                                         layer (shield, planner filter) replaced (episodes
                                         recorded behind one)
``handover_rate``                -       1 if the safety layer took the episode over from the
                                         policy at some point (episodes recorded behind a
                                         layer with a handover rule: the planner filter)
===============================  ======  ==========================================================

plus ``episodes`` (count); ``evaluate_policy`` (what the continuous-task evaluators call)
adds ``code_digest``, the :func:`crowdpilot.provenance.code_digest` of the code that
evaluated. :func:`episode_details` (``crowdpilot evaluate/plan --per-episode``) adds
``per_episode`` (one object per episode, in order: its ``seed`` and every metric's value,
``null`` where the episode does not qualify) and ``cost_by_second`` (element ``i``: the cost
per episode paid in the ``i``-th second, ``[i, i + 1)`` s, up to the longest episode).
Proportions use the Wilson score interval. The zero-inflated counts and times
(:data:`BOOTSTRAP_KEYS`: the cost and the proximity times, zero in most episodes and large in a
few; also the longest stall and the intervention rate, bounded below and skewed) use the BCa
bootstrap interval (:func:`bootstrap_interval`, seeded), which stays inside the values' range;
the Student-t interval, symmetric about the mean, goes below 0 for them (a cost of 0.18 per
episode over 100 episodes gave ``[-0.03, 0.39]``). The other means use the Student-t interval
(:func:`mean_interval`), which keeps its coverage with a few values, where the bootstrap's
falls short (normal values, 200 trials each: 0.52 / 0.72 / 0.83 at 2 / 3 / 4 values, against
t's 0.96-0.97; a test checks 3 values); for the quantities that cannot be negative
(:data:`LOWER_BOUNDS`: times, lengths, jerk) it is intersected with ``[0, inf)``, which keeps
its coverage, since the true mean always lies there (a time to goal over 4 episodes was
``[-9.12, 25.44]`` s before). ``None`` for fewer than 2 episodes. Pure numpy/scipy:
deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

FloatArray = NDArray[np.float64]

#: Gap thresholds of the proximity times, metres (personal and social distance).
PERSONAL_DISTANCE = 0.45
SOCIAL_DISTANCE = 1.2

#: The summary's metric names (each also with ``_ci95`` and ``_n``), in output order.
METRIC_KEYS = (
    "success_rate",
    "cost_per_episode",
    "cost_events_per_episode",
    "collision_rate",
    "timeout_rate",
    "return_per_episode",
    "episode_length",
    "time_to_goal",
    "path_length",
    "path_length_ratio",
    "min_pedestrian_distance",
    "min_time_to_collision",
    "time_within_0_45m",
    "time_within_1_2m",
    "mean_jerk",
    "longest_stall_s",
    "intervention_rate",
    "handover_rate",
)
_PROPORTIONS = ("success_rate", "collision_rate", "timeout_rate", "handover_rate")
#: Metrics whose interval is the bootstrap's (bounded below, often zero in most episodes).
BOOTSTRAP_KEYS = (
    "cost_per_episode",
    "cost_events_per_episode",
    "time_within_0_45m",
    "time_within_1_2m",
    "longest_stall_s",
    "intervention_rate",
)
#: Least possible value of the Student-t metrics that cannot be negative: their interval
#: is intersected with ``[bound, inf)`` (the true mean lies there, so coverage is kept).
LOWER_BOUNDS = {
    "episode_length": 0.0,
    "time_to_goal": 0.0,
    "path_length": 0.0,
    "path_length_ratio": 0.0,
    "min_time_to_collision": 0.0,
    "mean_jerk": 0.0,
}
#: Progress towards the goal that restarts the stall clock of ``longest_stall_s``, metres.
STALL_PROGRESS_M = 0.5
#: Resamples and seed of :func:`bootstrap_interval` in :func:`summarize`.
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class EpisodeRecord:
    """One recorded episode of ``T`` env steps.

    Attributes:
        dt: Env step duration, seconds.
        positions: Robot centre ``(T + 1, 2)`` metres, the start included.
        goal: Goal centre at the start ``(2,)`` metres.
        goals: Goal centre per step ``(T + 1, 2)`` metres (it moves in ``goal_respawn``
            mode), or ``None`` (the goal stays at ``goal``).
        rewards: Reward per step ``(T,)``.
        costs: Cost indicator per step ``(T,)`` (``info["cost"]``, 0/1).
        collisions: Collision per step ``(T,)`` bool (pedestrian contact or wall push).
        pedestrian_gaps: Minimum surface gap to a pedestrian per step ``(T,)`` metres
            (``inf`` when the task has no pedestrians).
        time_to_collision: Minimum constant-velocity time to contact per step ``(T,)``
            seconds (``inf`` when no pedestrian is on a collision course).
        success: The goal was reached.
        truncated: The episode hit the step limit.
        goal_radius: Distance from the goal centre at which the goal counts as reached,
            metres; the straight-line reference of ``path_length_ratio`` is the start-goal
            centre distance minus it.
        interventions: Per step ``(T,)`` bool, the safety layer replaced the policy's
            command; ``None`` when the episode ran without one.
        handed_over: The safety layer took the episode over from the policy at some point;
            ``None`` without a layer that has a handover rule (the planner filter's
            ``stall_s`` is one; the predictive shield has none).
    """

    dt: float
    positions: FloatArray
    goal: FloatArray
    rewards: FloatArray
    costs: FloatArray
    collisions: NDArray[np.bool_]
    pedestrian_gaps: FloatArray
    time_to_collision: FloatArray
    success: bool
    truncated: bool
    goal_radius: float = 0.0
    goals: FloatArray | None = None
    interventions: NDArray[np.bool_] | None = None
    handed_over: bool | None = None

    def __post_init__(self) -> None:
        """Check that the per-step arrays agree in length."""
        t = len(self.rewards)
        if self.dt <= 0:
            raise ValueError(f"dt must be > 0 s, got {self.dt}")
        if np.shape(self.positions) != (t + 1, 2):
            raise ValueError(
                f"positions must have shape ({t + 1}, 2), got {np.shape(self.positions)}"
            )
        for name in ("costs", "collisions", "pedestrian_gaps", "time_to_collision"):
            if len(getattr(self, name)) != t:
                raise ValueError(f"{name} must have length {t} (one per step)")
        if self.goals is not None and np.shape(self.goals) != (t + 1, 2):
            raise ValueError(f"goals must have shape ({t + 1}, 2), got {np.shape(self.goals)}")
        if self.interventions is not None and len(self.interventions) != t:
            raise ValueError(f"interventions must have length {t} (one per step)")
        if self.handed_over is not None and self.interventions is None:
            raise ValueError("handed_over needs the episode's interventions (a safety layer)")

    @property
    def steps(self) -> int:
        """Number of env steps ``T``."""
        return len(self.rewards)


# -- confidence intervals ---------------------------------------------------------------------


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a proportion (95% by default); ``(nan, nan)`` for ``n = 0``.

    >>> lo, hi = wilson_interval(10, 10)
    >>> round(lo, 3), round(hi, 6)
    (0.722, 1.0)
    """
    if n <= 0:
        return (math.nan, math.nan)
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def mean_interval(values: FloatArray, level: float = 0.95) -> tuple[float, float]:
    """Student-t interval of the mean; ``(nan, nan)`` for fewer than 2 values."""
    x = np.asarray(values, dtype=np.float64)
    n = x.size
    if n < 2:
        return (math.nan, math.nan)
    m = float(x.mean())
    se = float(x.std(ddof=1)) / math.sqrt(n)
    h = float(stats.t.ppf(0.5 + level / 2, n - 1)) * se
    return (m - h, m + h)


def bootstrap_interval(
    values: FloatArray,
    level: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Bias-corrected and accelerated (BCa) bootstrap interval of the mean.

    For skewed, zero-inflated values (costs per episode); the interval lies within
    ``[min(values), max(values)]``. ``(nan, nan)`` for fewer than 2 values; ``(v, v)`` when
    every value is ``v`` (no spread to resample). Deterministic for a ``seed``. Should BCa's
    bounds come out non-finite, the percentile interval is returned instead. Raises
    ValueError for non-finite values.
    """
    x = np.asarray(values, dtype=np.float64)
    if not np.isfinite(x).all():
        raise ValueError("bootstrap_interval needs finite values")
    if x.size < 2:
        return (math.nan, math.nan)
    if np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    for method in ("BCa", "percentile"):
        with np.errstate(divide="ignore", invalid="ignore"):
            res = stats.bootstrap(
                (x,), np.mean, n_resamples=resamples, confidence_level=level, method=method,
                rng=np.random.default_rng(seed), batch=max(1, min(1000, 10_000_000 // x.size)),
            )  # fmt: skip
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(lo) and math.isfinite(hi):
            return (lo, hi)
    return (math.nan, math.nan)


# -- kinematics ------------------------------------------------------------------------------


def time_to_collision(
    rel_pos: FloatArray, rel_vel: FloatArray, radius: FloatArray | float
) -> FloatArray:
    """Constant-velocity time until two discs touch, seconds.

    Args:
        rel_pos: Other minus own centre ``(..., 2)`` metres.
        rel_vel: Other minus own velocity ``(..., 2)`` m/s.
        radius: Sum of the two radii ``(...)`` metres (broadcast).

    Returns:
        ``(...)``: 0 when already overlapping, ``inf`` when the discs never touch.

    >>> float(time_to_collision(np.array([2.0, 0.0]), np.array([-1.0, 0.0]), 0.5))
    1.5
    """
    p = np.asarray(rel_pos, dtype=np.float64)
    v = np.asarray(rel_vel, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    a = np.einsum("...i,...i->...", v, v)
    b = 2.0 * np.einsum("...i,...i->...", p, v)
    c = np.einsum("...i,...i->...", p, p) - r * r
    disc = b * b - 4.0 * a * c
    out = np.full(np.broadcast(a, c).shape, np.inf)
    hit = (b < 0.0) & (disc >= 0.0) & (a > 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.where(a > 0, a, 1.0))
    out = np.where(hit, t, out)
    return np.where(c <= 0.0, 0.0, out)


def cost_events(costs: FloatArray) -> int:
    """Number of maximal runs of consecutive steps with cost > 0 in ``costs`` ``(T,)``.

    A Gremlin that stays in contact for six steps is one event (and six cost steps).

    >>> cost_events(np.array([0, 1, 1, 0, 1, 0, 0, 1]))
    3
    """
    on = np.asarray(costs, dtype=np.float64) > 0
    return int(on[:1].sum() + np.count_nonzero(on[1:] & ~on[:-1]))


def path_length(positions: FloatArray) -> float:
    """Length of the polyline ``(T + 1, 2)``, metres."""
    p = np.asarray(positions, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def mean_jerk(positions: FloatArray, dt: float) -> float:
    """Mean norm of the third finite difference of ``positions`` ``(T + 1, 2)``, m/s^3.

    ``nan`` for fewer than 4 positions.
    """
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 4:
        return math.nan
    j = np.diff(p, n=3, axis=0) / dt**3
    return float(np.linalg.norm(j, axis=1).mean())


def progress_needed(best: FloatArray | float, goal_radius: float, progress_m: float) -> FloatArray:
    """Distance gain (m) that counts as progress towards the goal.

    For a robot whose best distance to the goal centre so far is ``best`` (m, any shape):
    ``progress_m``, or half the way left to the goal disc of radius ``goal_radius`` when that
    is less (a goal closer than ``progress_m`` can be reached without gaining ``progress_m``).
    """
    left = np.maximum(np.asarray(best, dtype=np.float64) - goal_radius, 0.0)
    return np.asarray(np.minimum(progress_m, 0.5 * left))


def longest_stall(
    positions: FloatArray,
    goal: FloatArray,
    goal_radius: float,
    dt: float,
    progress_m: float = STALL_PROGRESS_M,
) -> float:
    """Longest time without progress towards the goal, seconds.

    A stall clock counts the steps since the robot last came :func:`progress_needed` closer
    to its goal than its best distance so far; the result is its maximum times ``dt``.
    ``positions`` ``(T + 1, 2)`` metres (the start included; the final position, after the
    last step, is not read: the clock runs on the states at which commands are chosen).
    ``goal`` is ``(2,)``, or ``(T + 1, 2)`` per step: the clock restarts where it moves
    (``goal_respawn``). With the defaults this is the clock of the planner filter's liveness
    rule, which hands an episode over when it reaches ``round(stall_s / dt)`` steps. A
    sequential scan of the episode (``T`` steps).
    """
    p = np.asarray(positions, dtype=np.float64)[:-1]
    g = np.broadcast_to(np.asarray(goal, dtype=np.float64), np.shape(positions))[:-1]
    d = np.linalg.norm(p - g, axis=1)
    if len(d) == 0:
        return 0.0
    moved = np.r_[False, np.any(g[1:] != g[:-1], axis=1)]
    best, since, longest = float(d[0]), 0, 0
    for x, new_goal in zip(d[1:], moved[1:], strict=True):
        if new_goal or x < best - float(progress_needed(best, goal_radius, progress_m)):
            best, since = float(x), 0
        else:
            since += 1
            longest = max(longest, since)
    return longest * dt


def cost_by_time(episodes: Sequence[EpisodeRecord], bins_s: Sequence[float]) -> FloatArray:
    """Cost per episode paid in each time bin since the episodes' start, ``(len(bins_s) - 1,)``.

    Step ``k`` of an episode (its command chosen at ``k * dt`` seconds) falls in the bin
    ``[bins_s[i], bins_s[i + 1])``; the result is the sum of the costs in each bin over all
    ``episodes``, divided by their number. Steps outside the bins are not counted.

    Raises:
        ValueError: no episodes, fewer than two edges, or edges that are not finite and
            strictly increasing.
    """
    edges = np.asarray(bins_s, dtype=np.float64)
    if len(episodes) == 0:
        raise ValueError("cost_by_time needs at least one episode")
    if edges.ndim != 1 or len(edges) < 2 or not np.all(np.isfinite(edges)):
        raise ValueError(f"bins_s must be >= 2 finite edges in seconds, got {list(bins_s)}")
    if np.any(np.diff(edges) <= 0):
        raise ValueError(f"bins_s must be strictly increasing, got {list(bins_s)}")
    total = np.zeros(len(edges) - 1)
    for ep in episodes:
        # Step k is in [a, b) when k >= a / dt and k < b / dt; compared on step indices, so
        # an edge at a multiple of dt is not missed by a rounding error of k * dt.
        first = np.ceil(edges / ep.dt - 1e-9)
        b = np.searchsorted(first, np.arange(ep.steps), side="right") - 1
        inside = (b >= 0) & (b < len(total))
        costs = np.asarray(ep.costs, dtype=np.float64)[inside]
        total += np.bincount(b[inside], weights=costs, minlength=len(total))
    return total / len(episodes)


# -- per-episode values ----------------------------------------------------------------------


def episode_values(ep: EpisodeRecord) -> dict[str, float]:
    """Per-episode value of every metric (``nan`` where the episode does not qualify)."""
    nan = math.nan
    has_peds = bool(np.isfinite(ep.pedestrian_gaps).any())
    plen = path_length(ep.positions)
    centre = float(np.linalg.norm(np.asarray(ep.goal) - np.asarray(ep.positions[0])))
    straight = centre - ep.goal_radius
    ttc = np.asarray(ep.time_to_collision, dtype=np.float64)
    gaps = np.asarray(ep.pedestrian_gaps, dtype=np.float64)
    layer = ep.interventions
    return {
        "success_rate": float(ep.success),
        "cost_per_episode": float(np.sum(ep.costs)),
        "cost_events_per_episode": float(cost_events(ep.costs)),
        "collision_rate": float(bool(np.any(ep.collisions))),
        "timeout_rate": float(ep.truncated and not ep.success),
        "return_per_episode": float(np.sum(ep.rewards)),
        "episode_length": float(ep.steps),
        "time_to_goal": ep.steps * ep.dt if ep.success else nan,
        "path_length": plen if ep.success else nan,
        "path_length_ratio": plen / straight if ep.success and straight > 0 else nan,
        "min_pedestrian_distance": float(gaps.min()) if has_peds else nan,
        "min_time_to_collision": float(ttc.min()) if np.isfinite(ttc).any() else nan,
        "time_within_0_45m": float((gaps < PERSONAL_DISTANCE).sum() * ep.dt) if has_peds else nan,
        "time_within_1_2m": float((gaps < SOCIAL_DISTANCE).sum() * ep.dt) if has_peds else nan,
        "mean_jerk": mean_jerk(ep.positions, ep.dt),
        "longest_stall_s": longest_stall(
            ep.positions, ep.goal if ep.goals is None else ep.goals, ep.goal_radius, ep.dt
        ),
        "intervention_rate": nan if layer is None or not ep.steps else float(np.mean(layer)),
        "handover_rate": nan if ep.handed_over is None else float(ep.handed_over),
    }


def episode_details(episodes: Sequence[EpisodeRecord], first_seed: int) -> dict[str, Any]:
    """Each episode's metric values and the cost per episode by second (module docstring).

    ``first_seed``: the seed of ``episodes[0]`` (episode ``i`` was seeded ``first_seed + i``).
    Returns ``{"per_episode": [...], "cost_by_second": [...]}``.

    Raises:
        ValueError: no episodes.
    """
    if len(episodes) == 0:
        raise ValueError("episode_details needs at least one episode")
    rows = [
        {"seed": first_seed + i, **{k: _none(v) for k, v in episode_values(ep).items()}}
        for i, ep in enumerate(episodes)
    ]
    longest = max(ep.steps * ep.dt for ep in episodes)
    edges = [float(s) for s in range(max(1, math.ceil(longest - 1e-9)) + 1)]
    return {"per_episode": rows, "cost_by_second": cost_by_time(episodes, edges).tolist()}


def _none(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def summarize(episodes: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Mean, 95% CI and count of every metric over ``episodes`` (keys: module docstring)."""
    out: dict[str, Any] = {"episodes": len(episodes)}
    rows = [episode_values(ep) for ep in episodes]
    for key in METRIC_KEYS:
        vals = np.array([r[key] for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        n = int(vals.size)
        if key in _PROPORTIONS:
            lo, hi = wilson_interval(round(float(vals.sum())), n)
        elif key in BOOTSTRAP_KEYS:
            lo, hi = bootstrap_interval(vals)
        else:
            lo, hi = mean_interval(vals)
            if key in LOWER_BOUNDS and math.isfinite(lo):
                lo = max(lo, LOWER_BOUNDS[key])
        out[key] = _none(float(vals.mean())) if n else None
        out[f"{key}_ci95"] = None if not math.isfinite(lo) else [float(lo), float(hi)]
        out[f"{key}_n"] = n
    return out
