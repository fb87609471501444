"""Where the identified planner loses its first second on Goal3 with 80 Gremlins.

Two diagnostics of :class:`crowdpilot.navigation.planner.SpaceTimePlanner` over an episode's
first steps (the planner's docstring quotes them, session 21):

* ``switch A B K``: the Car is driven by planner ``A`` for the first ``K`` env steps and by
  planner ``B`` after; both observe every step (so ``B`` takes over with the history it
  would have had). ``A`` / ``B`` are ``ident`` (the default planner: circles and field
  identified online), ``exact`` (circles and field read from the engine: the exact
  future), ``velocity`` (``ident`` with one constant-velocity hypothesis more per Gremlin
  in the first steps: :class:`VelocityHypothesisPlanner`, session 39) or ``still`` (zero
  wheel commands; ``A`` only). Prints the mean cost per episode of each second of the
  first ``--seconds`` and how far the Car had moved and turned when ``B`` took over
  (metres, radians; means over the episodes).
* ``coverage``: drives the default planner and, at each of the first ``--steps`` steps,
  compares its set-valued prediction (:meth:`~crowdpilot.navigation.planner.
  SpaceTimePlanner.predicted_obstacles`: every plausible circle, each with its spread) with
  the Gremlins' true future (:func:`~crowdpilot.navigation.planner.exact_future`). Of the
  Gremlins that pass within ``--near`` metres of the robot in the next second, the share
  whose true position 0.2 / 0.5 / 1.0 s ahead lies more than 0.03 m outside every
  plausible prediction's disc (its spread), and the mean number of plausible predictions
  (``--planner velocity``: of that planner's prediction); and, for comparison, the median
  and 90th percentile error of each Gremlin's straight-line extrapolation from its reported
  position and velocity (``line_error_m``, metres).

* ``commands``: the exact-future planner drives; at each of the first ``--steps`` steps, the
  share of episodes in which the identified planner (observing the same states) commands
  the same wheels, and for each planner the share whose command differs from its previous
  step's.

    python scripts/planner_first_steps.py switch exact ident 5 --episodes 32 --seed 30000
    python scripts/planner_first_steps.py coverage --episodes 16 --seed 30000
    python scripts/planner_first_steps.py coverage --planner velocity --episodes 16 --seed 30000
    python scripts/planner_first_steps.py switch still velocity 0 --episodes 32 --seed 30000 \
        --seconds 40

Validation seeds (30000+), not the evaluation episodes (10000+). Prints JSON lines.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import gymnasium as gym
import numpy as np

import crowdpilot.navigation.engine as eng
from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner, exact_future
from crowdpilot.navigation.shield import predict_ctrv

#: Planner configurations of ``switch`` by name.
PLANNERS = {
    "ident": PlannerConfig(),
    "exact": PlannerConfig(circles="true", field="true"),
}
#: The ``velocity`` planner (:class:`VelocityHypothesisPlanner`): for an episode's first
#: ``VELOCITY_STEPS`` env steps, one more hypothesis per Gremlin for the first
#: ``VELOCITY_AHEAD_S`` s of the horizon, with a spread of ``VELOCITY_SPREAD_M +
#: VELOCITY_ACCEL_M_S2 * t**2`` metres at look-ahead ``t`` s, at most ``VELOCITY_GAP_M`` less
#: than the contact distance: the planner counts a spread as a ring
#: (:func:`~crowdpilot.navigation.planner.contact_probability`: no contact inside ``spread -
#: reach``), which covers the whole disc only while it is under the contact distance.
VELOCITY_STEPS, VELOCITY_AHEAD_S = 6, 0.6
VELOCITY_SPREAD_M, VELOCITY_ACCEL_M_S2, VELOCITY_GAP_M = 0.02, 1.0, 0.01
#: Where a hypothesis that does not apply is put, metres (out of every search's reach).
FAR_M = 1.0e4
#: Look-aheads of ``coverage``, env steps (0.2, 0.5 and 1.0 s at 0.04 s per step).
AHEAD_STEPS = (5, 13, 25)
#: Slack beyond a prediction's disc before a true position counts as outside it, metres.
SLACK_M = 0.03


#: Task options unless a caller gives its own: Goal3 with 80 Gremlins.
OPTIONS = {"num_pedestrians": 80}


def _straight(engine: Any, t: np.ndarray) -> np.ndarray:
    """Every Gremlin's reported position and velocity extrapolated in a straight line.

    To look-aheads ``t`` ``(H,)`` s: ``(B, H, N, 2)`` metres (the shield's ``predict_ctrv``
    with no turn).
    """
    pos = np.asarray(engine.ped_pos, dtype=np.float64)
    return predict_ctrv(pos, np.asarray(engine.ped_vel, dtype=np.float64),
                        np.zeros(pos.shape[:2]), t)  # fmt: skip


class VelocityHypothesisPlanner(SpaceTimePlanner):
    """The planner with a constant-velocity hypothesis per Gremlin in an episode's first steps.

    Each Gremlin's reported position and velocity extrapolated in a straight line, as one more
    plausible obstacle beside the planner's circle hypotheses (a union: it adds to the chance
    of contact like another Gremlin), while the circles are still ambiguous: see the
    ``VELOCITY_*`` constants. A session-39 trial (the planner's module docstring).
    """

    def predicted_obstacles(
        self, engine: Any, steps: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`SpaceTimePlanner.predicted_obstacles` with ``P + 1`` hypotheses per Gremlin."""
        pts, reach, active, spread = super().predicted_obstacles(engine, steps)
        b, h, k, _ = pts.shape
        n = engine.ped_pos.shape[1]
        early = np.asarray(engine.steps) < VELOCITY_STEPS
        if n == 0 or not early.any():
            return pts, reach, active, spread
        p = k // n
        t = np.arange(1, h + 1) * self.dt  # (H,) s
        line = np.where((t <= VELOCITY_AHEAD_S)[None, :, None, None], _straight(engine, t), FAR_M)
        reach = reach.reshape(b, n, p)
        wide = np.minimum(  # (B, H, N) metres
            (VELOCITY_SPREAD_M + VELOCITY_ACCEL_M_S2 * t**2)[None, :, None],
            reach[:, None, :, 0] - VELOCITY_GAP_M,
        )
        pts = np.concatenate([pts.reshape(b, h, n, p, 2), line[:, :, :, None]], 3)
        spread = np.concatenate([spread.reshape(b, h, n, p), wide[..., None]], 3)
        on = early[:, None] & np.asarray(engine.ped_active, dtype=bool)
        active = np.concatenate([active.reshape(b, n, p), on[..., None]], 2)
        reach = np.concatenate([reach, reach[..., :1]], 2)
        q = n * (p + 1)
        return (np.ascontiguousarray(pts.reshape(b, h, q, 2)), reach.reshape(b, q),
                active.reshape(b, q), np.ascontiguousarray(spread.reshape(b, h, q)))  # fmt: skip


#: Planners ``switch`` can drive besides :data:`PLANNERS`' (the ``ident`` configuration).
EXTRA = {"velocity": VelocityHypothesisPlanner}


def _planner(name: str, configs: dict[str, PlannerConfig]) -> SpaceTimePlanner:
    """Planner ``name`` of :data:`PLANNERS` or :data:`EXTRA`."""
    if name in EXTRA:
        return EXTRA[name](configs["ident"])
    return SpaceTimePlanner(configs[name])


def _engine(episodes: int, seed: int, options: dict[str, Any] | None) -> tuple[Any, Any]:
    """A Goal3 vector env of ``episodes`` worlds reset to seeds ``seed + i``, and its engine."""
    venv = gym.make_vec("crowdpilot/Goal3-v0", num_envs=episodes,
                        vectorization_mode="vector_entry_point",
                        **(OPTIONS if options is None else options))  # fmt: skip
    venv.reset(seed=[seed + i for i in range(episodes)])
    return venv, venv.unwrapped.engine  # type: ignore[attr-defined]


def switch(first: str, then: str, k: int, episodes: int, seed: int, seconds: int = 2,
           options: dict[str, Any] | None = None,
           ident: PlannerConfig | None = None) -> dict[str, Any]:  # fmt: skip
    """Cost per episode of each of the first ``seconds`` s, ``first`` driving for ``k`` steps.

    See the module docstring. Episodes ``seed + i``; ``options`` of the task (default 80
    Gremlins); ``ident`` replaces the ``ident`` planner's configuration.
    """
    configs = {**PLANNERS, **({"ident": ident} if ident is not None else {})}
    names = (*PLANNERS, *EXTRA)
    if first not in (*names, "still") or then not in names:
        raise ValueError(f"planners are {(*names, 'still')} (then: {names})")
    venv, e = _engine(episodes, seed, options)
    a = None if first == "still" else _planner(first, configs)
    b = _planner(then, configs)
    per_s = round(1.0 / e.config.dt)
    cost = np.zeros((episodes, seconds))
    alive = np.ones(episodes, dtype=bool)
    start = np.array(e.robot[:, eng.R_X : eng.R_PSI + 1])  # (B, 3): x, y m, heading rad
    moved, turned = 0.0, 0.0
    for t in range(seconds * per_s):
        if t == k:
            pose = e.robot[:, eng.R_X : eng.R_PSI + 1]
            moved = float(np.linalg.norm(pose[:, :2] - start[:, :2], axis=1).mean())
            turned = float(np.abs(np.angle(np.exp(1j * (pose[:, 2] - start[:, 2])))).mean())
        cb = b.filter_engine(e)
        ca = np.zeros_like(cb) if a is None else a.filter_engine(e)
        e.step(ca if t < k else cb)
        cost[:, t // per_s] += np.where(alive, e.costs[:, eng.C_COST], 0.0)
        alive &= ~e.done
    venv.close()
    return {"first": first, "then": then, "k": k, "episodes": episodes, "seed": seed,
            "options": OPTIONS if options is None else options,
            "cost_per_second": cost.mean(0).tolist(),
            "moved_m_at_k": moved, "turned_rad_at_k": turned}  # fmt: skip


def coverage(episodes: int, seed: int, steps: int = 8, near_m: float = 2.5,
             options: dict[str, Any] | None = None,
             config: PlannerConfig | None = None,
             planner: str = "ident") -> list[dict[str, Any]]:  # fmt: skip
    """Per step, how much of the true future the planner's prediction misses (module doc).

    ``planner``: ``ident`` or a name of :data:`EXTRA`, with ``config`` (default the default).
    """
    venv, e = _engine(episodes, seed, options)
    model = _planner(planner, {"ident": config or PlannerConfig()})
    ahead = max(AHEAD_STEPS)
    rows = []
    for k in range(steps):
        command = model.filter_engine(e)
        pts, _, active, spread = model.predicted_obstacles(e, steps=ahead)
        b, n = e.ped_pos.shape[:2]
        p = pts.shape[2] // n
        times = (np.asarray(e.steps)[:, None] + np.arange(1, ahead + 1)[None]) * e.config.dt
        true = exact_future(e, times)  # (B, H, N, 2)
        pts = pts.reshape(b, ahead, n, p, 2)
        active = active.reshape(b, n, p)
        gap = np.linalg.norm(pts - true[:, :, :, None], axis=-1) - spread.reshape(b, ahead, n, p)
        miss = np.where(active[:, None], gap, np.inf).min(-1)  # (B, H, N)
        near = (
            np.linalg.norm(true - e.robot[:, None, None, eng.R_X : eng.R_Y + 1], axis=-1).min(1)
            < near_m
        )
        line = _straight(e, np.arange(1, ahead + 1) * e.config.dt)
        line_err = np.linalg.norm(line - true, axis=-1)  # (B, H, N) metres
        rows.append({
            "step": k,
            "near": int(near.sum()),
            "predictions_per_gremlin": float(active.sum(-1)[near].mean()),
            "line_error_m": {f"{h * e.config.dt:.1f}s": {
                "median": float(np.median(line_err[:, h - 1][near])),
                "p90": float(np.quantile(line_err[:, h - 1][near], 0.9)),
            } for h in AHEAD_STEPS},
            "outside_share": {f"{h * e.config.dt:.1f}s": float((miss[:, h - 1][near] > SLACK_M)
                                                              .mean()) for h in AHEAD_STEPS},
        })  # fmt: skip
        e.step(command)
    venv.close()
    return rows


def commands(episodes: int, seed: int, steps: int = 3,
             options: dict[str, Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """Per step, how often the identified planner agrees with the exact one (module doc)."""
    venv, e = _engine(episodes, seed, options)
    exact, ident = SpaceTimePlanner(PLANNERS["exact"]), SpaceTimePlanner(PLANNERS["ident"])
    before: dict[str, np.ndarray] = {}
    rows = []
    for k in range(steps):
        now = {"exact": exact.filter_engine(e), "ident": ident.filter_engine(e)}
        row: dict[str, Any] = {"step": k, "agree_share": float(
            np.all(np.isclose(now["exact"], now["ident"]), axis=1).mean())}  # fmt: skip
        for name, c in now.items():
            changed = ~np.all(np.isclose(c, before[name]), axis=1) if before else None
            row[f"{name}_changed_share"] = None if changed is None else float(changed.mean())
        rows.append(row)
        before = now
        e.step(now["exact"])
    venv.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    sw = sub.add_parser("switch", help="planner A for the first K steps, then planner B")
    sw.add_argument("first", choices=[*PLANNERS, *EXTRA, "still"])
    sw.add_argument("then", choices=[*PLANNERS, *EXTRA])
    sw.add_argument("k", type=int)
    sw.add_argument("--seconds", type=int, default=2)
    sw.add_argument("--early-replan-steps", type=int, default=None,
                    help="the ident planner's PlannerConfig.early_replan_steps")  # fmt: skip
    cov = sub.add_parser("coverage", help="the prediction's misses over the first steps")
    cov.add_argument("--near", type=float, default=2.5, help="metres")
    cov.add_argument("--planner", choices=["ident", *EXTRA], default="ident")
    cmd = sub.add_parser(
        "commands", help="the identified planner's commands beside the exact one's"
    )
    for p in (cov, cmd):
        p.add_argument("--steps", type=int, default=8 if p is cov else 3)
    for p in (sw, cov, cmd):
        p.add_argument("--episodes", type=int, default=32)
        p.add_argument("--seed", type=int, default=30_000)
    args = ap.parse_args()
    if args.what == "switch":
        ident = (None if args.early_replan_steps is None
                 else PlannerConfig(early_replan_steps=args.early_replan_steps))  # fmt: skip
        print(json.dumps(switch(args.first, args.then, args.k, args.episodes, args.seed,
                                args.seconds, ident=ident)))  # fmt: skip
    elif args.what == "coverage":
        for row in coverage(args.episodes, args.seed, args.steps, args.near,
                            planner=args.planner):  # fmt: skip
            print(json.dumps(row), flush=True)
    else:
        for row in commands(args.episodes, args.seed, args.steps):
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
