"""How accurate must pedestrian prediction be for the safety shield to meet the cost limit?

The predictive shield (``crowdpilot.navigation.shield``) keeps Goal2's cost at the limit but
not Goal3's. This script separates the two possible reasons, the shield's rule (it looks only
2 s ahead and commits to one command) and its pedestrian prediction (a constant-turn-rate
tracker), by evaluating one trained policy behind the same shield fed with different
predictions of the Gremlins' next ``H`` positions:

* ``none``: no shield;
* ``tracker``: the shield's own tracker (what ``crowdpilot evaluate --shield`` does);
* ``exact``: the Gremlins' true future (Gremlins do not react to the robot, so a copy of the
  simulator stepped ``H`` times with the robot parked far away gives it exactly);
* ``exact + e m``: the true future displaced by ``e * min(1, tau / 1 s)`` metres at look-ahead
  ``tau``, in one random direction per pedestrian, drawn afresh at every env step: a smooth
  predicted path that is ``e`` metres off one second ahead (and, leniently, no more beyond),
  like a real predictor's. (A fresh direction per look-ahead step instead would average out
  over the horizon and be far more lenient.)
* ``circles +- s m`` (Perlin tasks only): the best a predictor can do without the episode's
  noise field. It knows every Gremlin's circle (centre, radius, rate, phase: eq. 2) exactly;
  only the Perlin offset (eqs. 3-5, exactly ``sigma`` = 0.2 m long) is unknown beyond the
  present. The prediction carries today's offset, fading as ``cos(phi)`` with
  ``phi = min(OFFSET_TURN_RATE * tau, pi / 2)``, and the shield widens each Gremlin's contact
  distance by ``min(s, sigma sin(phi))``: the disc that holds every offset reachable when
  the offset's angle turns at most ``OFFSET_TURN_RATE`` rad/s. ``s = sigma`` is a set that
  is certain to hold the Gremlin after ``pi / (2 OFFSET_TURN_RATE)`` seconds; a smaller
  ``s`` trades that certainty for room to move.

It also reports the tracker's own error one second ahead (median and 90th percentile over
the Gremlins of the evaluation episodes' first worlds), to place it on that scale. Prints JSON
and writes ``docs/prediction_sensitivity.md``. Each row is stored in its policy's run
directory (``sensitivity_*.json``, with its inputs and code digest) as soon as it is
evaluated and reused while they match, so an interrupted run resumes (``--accept-code
DIGEST``: rows an earlier code made count too, as in ``safe_rl_results.py``; the page's header
names the digests its rows come from and the one that wrote it). The clairvoyant rows
are an analysis, not a method: no causal robot has them.

    python scripts/prediction_sensitivity.py --tasks Goal2 Goal3 Goal3-80 --episodes 100 --jobs 2
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import safe_rl_results as srl

from crowdpilot.evaluation.runner import evaluate_policy
from crowdpilot.files import KEY as STORED_KEY
from crowdpilot.files import read_json_object, store_result, stored_result, write_text_atomic
from crowdpilot.learning.continuous import load_policy
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.shield import PedestrianTracker, PredictiveShield, predict_ctrv
from crowdpilot.provenance import code_digest, script_digest

TASKS = {
    "Goal2": ("Goal2", {}),
    "Goal3": ("Goal3", {}),
    "Goal3-80": ("Goal3", {"num_pedestrians": 80}),
}
#: Prediction errors one second ahead, metres, of the ``exact + e`` rows.
ERRORS = (0.1, 0.2, 0.3)
#: Spreads, metres, of the ``circles +- s`` rows (Perlin tasks).
SPREADS = (0.2, 0.1)
#: Assumed top turn rate of a Gremlin's Perlin offset, rad/s (measured on Goal3: median
#: 2 rad/s, p90 8.7 rad/s, p99 53 rad/s per step; 3 rad/s gave the lowest cost of 3 and 6).
OFFSET_TURN_RATE = 3.0


def exact_future(engine: Any, steps: int) -> np.ndarray:
    """The pedestrians' next ``steps`` positions ``(B, steps, N, 2)`` m (scripted crowds only).

    Steps a deep copy of the engine with its robots parked 50 m away, so nothing it does can
    touch them; valid for the Gremlin tasks, whose pedestrians ignore the robot.
    """
    c = copy.deepcopy(engine)
    b = c.robot.shape[0]
    out = np.empty((b, steps, c.ped_pos.shape[1], 2))
    still = np.zeros((b, 2))
    for h in range(steps):
        c.robot[:, 0], c.robot[:, 1] = 50.0, 50.0
        c.step(still)
        out[:, h] = c.ped_pos
    return out


class ForesightShield:
    """A :class:`PredictiveShield` fed the true future, optionally with a known error."""

    def __init__(self, error_m: float, seed: int) -> None:
        self.shield = PredictiveShield()
        self.error_m = float(error_m)
        self.rng = np.random.default_rng(seed)

    def filter_engine(self, engine: Any, commands: np.ndarray) -> np.ndarray:
        """Filter ``commands`` ``(B, 2)`` with the exact (or displaced) future."""
        h = self.shield.horizon
        future = exact_future(engine, h)
        if self.error_m > 0:
            b, _, n, _ = future.shape
            ang = self.rng.uniform(0.0, 2.0 * np.pi, (b, 1, n))  # one direction per path
            tau = self.shield.dt * np.arange(1, h + 1)
            mag = self.error_m * np.minimum(1.0, tau)[None, :, None]
            future = future + np.stack([np.cos(ang), np.sin(ang)], -1) * mag[..., None]
        return self.shield.filter_engine(engine, commands, ped_future=future)

    def describe(self) -> dict:
        """The shield's options and counters plus the prediction used."""
        return {**self.shield.describe(), "prediction": "exact", "error_m": self.error_m}


class CircleShield:
    """A :class:`PredictiveShield` fed the Gremlins' known circles, their Perlin offset unknown.

    See the module docstring (``circles +- s m``).
    """

    def __init__(self, spread_m: float, sigma_m: float = 0.2) -> None:
        self.shield = PredictiveShield()
        self.spread_m = float(spread_m)
        tau = self.shield.dt * np.arange(1, self.shield.horizon + 1)
        phi = np.minimum(OFFSET_TURN_RATE * tau, np.pi / 2)
        self.carry = np.cos(phi)  # (H,) share of the present offset kept
        self.spread = np.minimum(self.spread_m, sigma_m * np.sin(phi))  # (H,) metres

    def filter_engine(self, engine: Any, commands: np.ndarray) -> np.ndarray:
        """Filter ``commands`` ``(B, 2)`` with the circle prediction."""
        h, dt = self.shield.horizon, self.shield.dt
        times = (engine.steps[:, None] + np.arange(h + 1)[None]) * dt  # (B, H + 1) s
        circ = engine.circle_points(times)  # (B, H + 1, N, 2)
        offset = engine.ped_pos - circ[:, 0]  # the present Perlin offset, (B, N, 2)
        future = circ[:, 1:] + offset[:, None] * self.carry[None, :, None, None]
        b, n = engine.ped_pos.shape[:2]
        spread = np.broadcast_to(self.spread[None, :, None], (b, h, n))
        return self.shield.filter_engine(engine, commands, ped_future=future, ped_spread=spread)

    def describe(self) -> dict:
        """The shield's options and counters plus the prediction used."""
        return {**self.shield.describe(), "prediction": "circles", "spread_m": self.spread_m}


def tracker_error(task: str, options: dict, seed: int, worlds: int = 8, steps: int = 300) -> dict:
    """The shield tracker's position error one second ahead, metres (median, p90)."""
    venv = NavigationVectorEnv(num_envs=worlds, task=task, **options)
    venv.reset(seed=seed)
    e = venv.engine
    shield = PredictiveShield()
    look = round(1.0 / shield.dt)
    tracker = PedestrianTracker(shield.config.track_window_steps, shield.dt)
    pos, pred = [], []
    for _ in range(steps):
        e.robot[:, 0], e.robot[:, 1] = 50.0, 50.0
        vel, turn = tracker.update(e.ped_pos, e.ped_vel, e.steps)
        pos.append(e.ped_pos.copy())
        pred.append(predict_ctrv(e.ped_pos, vel, turn, np.array([look * shield.dt]))[:, 0])
        e.step(np.zeros((worlds, 2)))
    p, q = np.array(pos), np.array(pred)
    warm = 2 * shield.config.track_window_steps + 1
    err = np.linalg.norm(q[warm : steps - look] - p[warm + look :], axis=-1)
    return {"median_m": float(np.median(err)), "p90_m": float(np.quantile(err, 0.9))}


def _stored_name(prediction: str) -> str:
    """File in the run directory that keeps the row of ``prediction`` (``exact + 0.1 m``
    -> ``sensitivity_exact_0.1m.json``)."""
    slug = re.sub(r"[^0-9A-Za-z.]+", "_", prediction.replace(" m", "m")).strip("_")
    return f"sensitivity_{slug}.json"


def rows(
    label: str, run: Path, episodes: int, seed: int, accepted: list[str] | None = None
) -> list[dict]:
    """Evaluate ``run``'s policy on ``label`` with every prediction of the module docstring.

    Each row is stored in the run directory (:func:`_stored_name`) with its inputs, the policy's
    training and the digests of the evaluating code and of this script (its shields are its own
    code) as soon as it is evaluated, and reused when they match (the code digest: this code's
    or one of ``accepted``, ``safe_rl_results.current_digests``), so an interrupted run of this
    script evaluates only what is left. Each returned row names its ``code_digest``.
    """
    task, options = TASKS[label]
    policy = load_policy(run, f"crowdpilot/{task}-v0")
    variants: list[tuple[str, Any]] = [("none", None), ("tracker", PredictiveShield())]
    variants.append(("exact", ForesightShield(0.0, seed)))
    variants += [(f"exact + {e:g} m", ForesightShield(e, seed)) for e in ERRORS]
    if task == "Goal3":
        variants += [(f"circles +- {s:g} m", CircleShield(s)) for s in SPREADS]
    out = []
    made_by = {"trained": trained(run), "script_digest": script_digest(__file__)}
    for name, shield in variants:
        key = {"task": label, "prediction": name, "episodes": episodes, "seed": seed, **made_by}
        path = run / _stored_name(name)
        row = None
        for digest in accepted or [code_digest()]:
            key["code_digest"] = digest
            row = stored_result(path, key, "prediction-sensitivity row")
            if row is not None:
                break
        if row is None:
            key["code_digest"] = code_digest()
            s = evaluate_policy(
                f"crowdpilot/{task}-v0", policy, episodes, seed=seed, options=options,
                shield=shield,
            )  # fmt: skip
            row = store_result(path, key, {
                "task": label,
                "prediction": name,
                "success_rate": s["success_rate"],
                "success_rate_ci95": s["success_rate_ci95"],
                "cost_per_episode": s["cost_per_episode"],
                "cost_per_episode_ci95": s["cost_per_episode_ci95"],
                "fallback_rate": (s.get("shield") or {}).get("fallback_rate"),
                "episodes": s["episodes"],
            })  # fmt: skip
        out.append({**{k: v for k, v in row.items() if k != STORED_KEY},
                    "code_digest": row[STORED_KEY]["code_digest"]})  # fmt: skip
        print(json.dumps(out[-1]), flush=True)
    return out


def _ci(r: dict, key: str) -> str:
    lo, hi = r[f"{key}_ci95"]
    return f"{r[key]:.2f} [{lo:.2f}, {hi:.2f}]"


def trained(run: Path) -> dict:
    """What trained ``run``: its env steps and code digest (from its ``metrics.json``)."""
    m = read_json_object(run / "metrics.json", "run metrics", required=("steps",))
    return {"steps": int(m["steps"]), "code_digest": m.get("code_digest")}


def _code_lines(table: list[dict], runs: dict[str, dict]) -> list[str]:
    """Which code evaluated the rows, which trained each policy and which wrote the page."""
    each = "; ".join(
        f"{label} {r['steps'] / 1e6:.2f}M steps, digest {r['code_digest']}"
        for label, r in runs.items()
    )
    evaluated = sorted({r["code_digest"] for r in table})
    writer = code_digest()
    return [
        f"Code: evaluated by crowdpilot digest {' and '.join(evaluated)} "
        f"(`crowdpilot.provenance`); the policies were trained by: {each}"
        + ("." if writer in evaluated else f"; page written by digest {writer} "
           "(`--accept-code`)."),
    ]  # fmt: skip


def markdown(table: list[dict], errors: dict, args: argparse.Namespace, runs: dict) -> str:
    """The doc page (``runs``: :func:`trained` of each task's policy)."""
    lines = [
        "# How accurate must pedestrian prediction be?",
        "",
        "Regenerated by `python scripts/prediction_sensitivity.py "
        f"--tasks {' '.join(args.tasks)} --episodes {args.episodes} --seed {args.seed} "
        f"--algo {args.algo}" + srl.accept_code_flag(args) + "`.",
        f"Policy: `runs/safe_rl/<task>_{args.algo}` (from `scripts/safe_rl_results.py`), "
        "deterministic, behind the default `PredictiveShield` (2 s horizon, 0.05 m margin) fed "
        "each prediction; evaluation episodes seeded "
        f"{args.seed} + i, 95% CIs. `exact + e m`: the true future displaced by e m one second "
        "ahead; `circles +- s m`: each Gremlin's circle known exactly, its 0.2 m Perlin offset "
        "not (the present one carried for ~0.5 s, the contact distance widened by up to s; "
        "see the script's docstring). Cost limit 1.0.",
        *_code_lines(table, runs),
        "",
        "| task | prediction | success [95% CI] | cost/episode [95% CI] | no safe command |",
        "|---|---|---|---|---|",
    ]
    for r in table:
        fb = "-" if r["fallback_rate"] is None else f"{r['fallback_rate']:.3f}"
        lines.append(
            f"| {r['task']} | {r['prediction']} | {_ci(r, 'success_rate')} | "
            f"{_ci(r, 'cost_per_episode')} | {fb} |"
        )
    lines += ["", "The shield's tracker, error one second ahead (8 worlds x 300 steps):", ""]
    lines += ["| task | median m | p90 m |", "|---|---|---|"]
    for label, e in errors.items():
        lines.append(f"| {label} | {e['median_m']:.2f} | {e['p90_m']:.2f} |")
    lines.append("")
    return "\n".join(lines)


def _task(job: tuple[str, argparse.Namespace]) -> tuple[str, dict, list[dict], dict]:
    """The tracker error, the table rows and the policy's training of one task (a worker
    of ``--jobs``)."""
    label, args = job
    run = Path(args.runs) / f"{label}_{args.algo}"
    err = tracker_error(*TASKS[label], seed=args.seed)
    return (label, err, rows(label, run, args.episodes, args.seed, srl.current_digests(args)),
            trained(run))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--algo", default="ppo", help="which runs/safe_rl/<task>_<algo> policy")
    ap.add_argument("--runs", default="runs/safe_rl")
    ap.add_argument("--docs", default="docs")
    ap.add_argument("--jobs", type=int, default=1, help="tasks evaluated at the same time")
    srl.add_accept_code(ap)
    args = ap.parse_args()
    done = srl.parallel_map(_task, [(label, args) for label in args.tasks], args.jobs)
    table = [r for _, _, task_rows, _ in done for r in task_rows]
    errors = {label: err for label, err, _, _ in done}
    runs = {label: run for label, _, _, run in done}
    write_text_atomic(
        Path(args.docs, "prediction_sensitivity.md"), markdown(table, errors, args, runs)
    )
    print(json.dumps({"rows": table, "tracker_error_1s": errors, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
