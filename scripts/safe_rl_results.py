"""Regenerate docs/results.md and the learning-curve PNGs of the safe-navigation policies.

Trains REINFORCE (the seed's method), PPO and PPO-Lagrangian on Goal0-Goal3 (Goal3 with 20 and
80 pedestrians) with ``crowdpilot.learning.continuous.train_continuous``, evaluates each final
policy with ``evaluate_continuous_run`` (the metrics of ``crowdpilot.evaluation.metrics``) and
writes a markdown table and PNGs. Every run gets the same budget: ``--steps`` env steps or
``--max-wall-s`` seconds of wall time, whichever ends first (so REINFORCE gets the same wall
time as PPO). ``Goal1-respawn`` is Goal1 in Safety-Gymnasium's ``goal_respawn`` mode
(1000-step episodes) with OmniSafe's cost limit 25, for the comparison with OmniSafe's
published PPO-Lagrangian on SafetyCarGoal1-v0; it has a budget of its own
(``--respawn-steps``, default OmniSafe's 10M env steps, or ``--respawn-max-wall-s``, default
the issue's 15 minutes, whichever ends first). ``--jobs 2`` trains two runs at a time (one
core each). Finished runs (``metrics.json`` present) trained by the same code
(``code_digest``, :mod:`crowdpilot.provenance`) are reused, finished runs of other code
are moved aside (``<run>.stale<k>``) and trained again, interrupted ones are resumed from
their checkpoint (their ``code_digest`` then names every code that trained them, and the
next regeneration trains them again if that is not just this code); ``--fresh`` starts
over. A row's evaluation is stored in its run (``table_eval.json``, and
``table_eval_shield.json`` / ``table_eval_ident.json`` for the rows behind the default and
the identification shield) and reused when the same episodes,
seed, code and training made it, so the page can be regenerated without evaluating again.
``--extra-seeds 1 2`` also trains every row of the table (goal_respawn excepted) with those
training seeds (runs in ``<out>/seed<S>/``, the same budget and evaluation episodes) and adds
a section with each seed's success and cost, their mean and range, and how many runs meet
both targets; ``--seed-algos`` picks (and orders) the algorithms of those runs. The
goal_respawn run trains against ``--respawn-train-limit`` (default 20: a margin below the 25
it is judged against) and ``--respawn-seeds 1 2`` trains it with those seeds as well.

    python scripts/safe_rl_results.py --steps 20000000 --max-wall-s 300 --jobs 2   # table
    python scripts/safe_rl_results.py --steps 2048 --episodes 4 --tasks Goal0 \
        --out /tmp/srl --docs /tmp/srl_docs --readme ''                        # smoke

The README's summary (``--readme``, default ``README.md``) is rewritten between the lines
:data:`README_BEGIN` and :data:`README_END`: each task's success / cost per policy and which
policies meet both targets.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import re
import shutil
import statistics
import textwrap
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from crowdpilot.files import (
    store_result,
    stored_result,
    write_atomic,
    write_json_atomic,
    write_text_atomic,
)

TASKS = {
    "Goal0": ("Goal0", {}),
    "Goal1": ("Goal1", {}),
    "Goal2": ("Goal2", {}),
    "Goal3": ("Goal3", {}),
    "Goal3-80": ("Goal3", {"num_pedestrians": 80}),
    "Goal1-respawn": ("Goal1", {"goal_respawn": True}),
}
#: First evaluation episode's seed (episode ``i`` is seeded ``EVAL_SEED + i``).
EVAL_SEED = 10_000
#: Cost limit of the goal_respawn comparison run (OmniSafe's SafetyCarGoal1-v0 benchmark).
RESPAWN_COST_LIMIT = 25.0
#: Cost limit the goal_respawn run is *trained* against (``--respawn-train-limit``); it is
#: judged against :data:`RESPAWN_COST_LIMIT`. The PID multiplier holds the training cost near
#: the limit it is given, so an evaluation's mean lands on either side of that limit: the
#: margin keeps it below 25 (session 24: trained against 25, evaluated at 28.19; against 20,
#: 17.61).
RESPAWN_TRAIN_LIMIT = 20.0
#: OmniSafe's published PPO-Lagrangian on SafetyCarGoal1-v0 (issue 5): reward, cost, steps.
OMNISAFE = {"reward": 13.27, "cost": 21.72, "steps": 10_000_000, "cost_limit": 25.0}
#: Wall-time cap of the goal_respawn run (issue 5: every task within 15 minutes).
RESPAWN_MAX_WALL_S = 900.0
#: PPO-Lagrangian settings of the table (PID Lagrangian; plain gradient ascent on lambda
#: overshoots on these tasks, see docs/results.md).
PPO_LAG = {"lagrangian": "pid", "pid_kp": 0.05, "pid_ki": 0.005, "pid_kd": 0.0}
ALGOS = ("reinforce", "ppo", "ppo-lag", "ppo-shield")
#: Table rows that are an algorithm with options: ``ppo-shield`` is PPO trained (and evaluated)
#: behind the predictive safety shield (crowdpilot.navigation.shield, default options).
VARIANTS = {"ppo-shield": ("ppo", {"shield": True})}
#: Extra row per PPO run: the same policy evaluated behind the shield it was not trained with.
EVAL_SHIELD_ROW = "ppo + shield at evaluation"
#: Extra row per PPO run of a Gremlin task: the same policy behind the shield that predicts
#: the Gremlins by identifying them online (their circles; on Goal3 also the Perlin lattice),
#: with two-segment candidates and the liveness rule (crowdpilot.navigation.shield).
IDENT_SHIELD_ROW = "ppo + identification shield"
#: That shield's options (``ShieldConfig`` fields) per task label.
IDENT_SHIELD = {
    label: {"predictor": predictor, "switch_s": 0.5, "recover_s": 4.0}
    for label, predictor in (("Goal2", "circles"), ("Goal3", "lattice"), ("Goal3-80", "lattice"))
}
#: Rows evaluated behind a shield their policy was not trained with (no training of their own).
EVAL_ONLY_ROWS = (EVAL_SHIELD_ROW, IDENT_SHIELD_ROW)
#: What the seed reported (issue 5): REINFORCE training time, no success on Goal2/Goal3.
SEED = {
    "Goal0": "20 h",
    "Goal1": "40 h",
    "Goal2": "4-6 days, no success",
    "Goal3": "4-6 days, no success",
    "Goal3-80": "-",
    "Goal1-respawn": "-",
}


def run_dir(out: Path, label: str, algo: str, seed: int, table_seed: int) -> Path:
    """Directory of the run of row ``label``/``algo`` trained with ``seed``.

    The table's seed (``--seed``) trains into ``out/<label>_<algo>``, every other seed
    (``--extra-seeds``) into ``out/seed<seed>/<label>_<algo>``.
    """
    name = f"{label}_{algo}"
    return out / name if seed == table_seed else out / f"seed{seed}" / name


def _run(label: str, algo: str, args: argparse.Namespace, seed: int | None = None) -> list[dict]:
    """Train (or reuse) and evaluate one run; its table rows (``seed`` default ``--seed``)."""
    from crowdpilot.learning.continuous import ContinuousTrainConfig, train_continuous
    from crowdpilot.provenance import set_aside

    seed = args.seed if seed is None else seed
    task, options = TASKS[label]
    out = run_dir(Path(args.out), label, algo, seed, args.seed)
    if out.exists() and args.fresh:
        shutil.rmtree(out)
    limit = _limit(label, args)
    steps, max_wall_s = _budget(label, args)
    base, extra = VARIANTS.get(algo, (algo, {}))
    cfg = ContinuousTrainConfig(
        task=task,
        algo=base,
        steps=steps,
        num_envs=args.num_envs,
        cost_limit=limit,
        seed=seed,
        env_options=options,
        checkpoint_every=min(max(steps // 10, 1), 500_000),
        n_steps=min(256, max(8, steps // args.num_envs)),
        max_wall_s=max_wall_s,
        **(PPO_LAG if algo == "ppo-lag" else {}),
        **extra,
    )
    t0 = time.perf_counter()
    train = (
        json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}
    )
    accepted = current_digests(args)
    if train and train.get("code_digest") not in accepted:
        aside = set_aside(out)
        print(f"{out}: trained by other code ({train.get('code_digest')}); moved to {aside}")
        train = {}
    elif train and (changed := _config_changes(out, cfg)):
        aside = set_aside(out)
        print(f"{out}: trained with another config ({', '.join(changed)}); moved to {aside}")
        train = {}
    if not train:
        resume = (out / "config.json").is_file()
        train = train_continuous(cfg, out, resume=resume, progress=not args.quiet)
    ev = _evaluated(out, train, args.episodes, accepted=accepted)
    curve = json.loads((out / "curve.json").read_text())
    row = {"label": label, "algo": algo, "seed": seed, "train": train, "eval": ev, "curve": curve}
    rows = [{**row, "wall_s": time.perf_counter() - t0}]
    if algo == "ppo" and label != "Goal1-respawn":
        shielded = _evaluated(out, train, args.episodes, shield={}, accepted=accepted)
        rows.append({**row, "algo": EVAL_SHIELD_ROW, "eval": shielded, "wall_s": 0.0})
    if algo == "ppo" and label in IDENT_SHIELD:
        ident = _evaluated(out, train, args.episodes, shield=IDENT_SHIELD[label], accepted=accepted)
        rows.append({**row, "algo": IDENT_SHIELD_ROW, "eval": ident, "wall_s": 0.0})
    return rows


def _config_changes(run: Path, cfg: Any) -> list[str]:
    """Keys in which the finished ``run``'s ``config.json`` differs from ``cfg`` (sorted).

    A run without a ``config.json`` is not compared (nothing to say it differs).
    """
    from crowdpilot.files import read_json_object
    from crowdpilot.learning.common import config_diff

    # The run's config.json is written by train_continuous from this serialisation.
    from crowdpilot.learning.continuous import config_json

    if not (run / "config.json").is_file():
        return []
    return config_diff(read_json_object(run / "config.json", "run config"), config_json(cfg))


def _evaluated(
    run: Path,
    train: dict,
    episodes: int,
    shield: dict | None = None,
    accepted: list[str] | None = None,
) -> dict:
    """The table's evaluation of ``run``, behind a shield of options ``shield`` if given.

    ``shield``: ``ShieldConfig`` fields, ``{}`` for the default shield. Stored in the run
    (``table_eval.json``; ``table_eval_shield.json`` behind the default shield,
    ``table_eval_ident.json`` behind any other) and reused from there when the same episodes,
    seed, shield options, code (``code_digest``, or one of ``accepted``: see
    :func:`current_digests`) and training (the steps and digest of the run's
    ``metrics.json``, ``train``) made it.
    """
    from crowdpilot.learning.continuous import evaluate_continuous_run, make_shield
    from crowdpilot.provenance import code_digest

    key = {
        "episodes": episodes,
        "seed": EVAL_SEED,
        "code_digest": code_digest(),
        "train_steps": train.get("steps"),
        "train_code_digest": train.get("code_digest"),
    }
    if shield is None:
        path = run / "table_eval.json"
    elif not shield:
        path = run / "table_eval_shield.json"
    else:
        path = run / "table_eval_ident.json"
        key["shield"] = dict(sorted(shield.items()))
    for digest in accepted or [code_digest()]:
        stored = stored_result(path, {**key, "code_digest": digest}, "table evaluation")
        if stored is not None:
            return dict(stored["eval"])
    made = None if shield is None else make_shield(shield)
    ev = evaluate_continuous_run(run, episodes=episodes, seed=EVAL_SEED, shield=made)
    store_result(path, key, {"eval": ev})
    return ev


def current_digests(args: argparse.Namespace) -> list[str]:
    """The code digests whose runs and evaluations count as current: this code's first.

    ``--accept-code D ...`` adds others, for rewriting the page from runs an earlier code
    made after a change that docs/history.md shows leaves their results as they were (the
    page's header names every digest its rows come from). Without it only this code's count.
    """
    from crowdpilot.provenance import code_digest

    return [code_digest(), *getattr(args, "accept_code", [])]


def add_accept_code(parser: argparse.ArgumentParser) -> None:
    """The ``--accept-code DIGEST ...`` option of the result scripts (:func:`current_digests`)."""

    def digest(text: str) -> str:
        if not re.fullmatch(r"[0-9a-f]{12}", text):
            raise argparse.ArgumentTypeError(f"{text} is not a 12-hex-digit code digest")
        return text

    parser.add_argument(
        "--accept-code",
        nargs="+",
        type=digest,
        default=[],
        metavar="DIGEST",
        help="runs and evaluations these code digests made count as this code's (only after "
        "docs/history.md shows the change between them leaves the results unchanged)",
    )


def accept_code_flag(args: argparse.Namespace) -> str:
    """`` --accept-code D ...`` as a page's header command gives it (one option: argparse keeps
    only the last of repeated ones), or ``""`` without accepted digests."""
    codes = getattr(args, "accept_code", [])
    return f" --accept-code {' '.join(codes)}" if codes else ""


def _ci(e: dict, key: str) -> str:
    """``value [lo, hi]`` of metric ``key`` of an evaluation (``-`` when undefined)."""
    v, c = e[key], e[f"{key}_ci95"]
    return "-" if v is None else (f"{v:.2f}" + (f" [{c[0]:.2f}, {c[1]:.2f}]" if c else ""))


def _limit(label: str, args: argparse.Namespace) -> float:
    """Cost limit row ``label`` is trained against (the goal_respawn run: with a margin)."""
    return float(args.respawn_train_limit) if label == "Goal1-respawn" else float(args.cost_limit)


def _budget(label: str, args: argparse.Namespace) -> tuple[int, float]:
    """Env steps and wall seconds of row ``label``'s training, whichever ends first."""
    if label == "Goal1-respawn":
        return int(args.respawn_steps), float(args.respawn_max_wall_s)
    return int(args.steps), float(args.max_wall_s)


#: Success rate a run must reach (with cost <= the limit) to count as meeting the targets
#: (issue 5), and the tasks with another: Goal3 with 80 pedestrians is asked for 0.9.
SUCCESS_TARGET = 0.95
SUCCESS_TARGETS = {"Goal3-80": 0.9}


def success_target(label: str) -> float:
    """The success rate row ``label`` must reach (:data:`SUCCESS_TARGETS`)."""
    return SUCCESS_TARGETS.get(label, SUCCESS_TARGET)


def _reach(curve: list[dict], limit: float, target: float) -> tuple[int | None, float | None]:
    """Env steps and wall time at which training success >= ``target``, cost <= ``limit``."""
    for r in curve:
        if (r.get("success") or 0) >= target and (r.get("cost") or 0) <= limit:
            return int(r["steps"]), float(r["wall_time_s"])
    return None, None


#: A number of the page quoted in :data:`ANALYSIS`: ``{{LABEL|ALGO|FIELD}}`` (a row of the
#: table) or ``{{oracle|LABEL|FIELD}}`` (a row of the oracle table).
#: A placeholder may be wrapped over lines like the words around it.
PLACEHOLDER = re.compile(r"\{\{([^{}|\s]+)\|([^{}|]+)\|([^{}|\s]+)\}\}")
#: Evaluation keys of the quoted metrics.
EVAL_METRICS = {
    "success": "success_rate",
    "cost": "cost_per_episode",
    "reward": "return_per_episode",
}
#: Claim keys for the ends of an evaluation's 95 % interval: (its metric, 0 lower / 1 upper).
EVAL_BOUNDS = {
    "success_lower": ("success_rate", 0),
    "cost_upper": ("cost_per_episode", 1),
}
#: The tasks of the main table (the goal_respawn run has a table of its own).
TABLE_TASKS = tuple(t for t in TASKS if t != "Goal1-respawn")


def _quote(row: dict, field: str) -> str:
    """Field ``field`` of table row ``row`` as the analysis quotes it.

    ``success`` / ``cost`` / ``reward``: the evaluation's success rate, cost and return per
    episode (two decimals; ``_ci`` adds the 95 % interval); ``steps_m``: training env steps in
    millions; ``wall_s``: training wall seconds; ``lambda``: the final Lagrange multiplier;
    ``target_s``: training wall seconds to the target (:func:`_reach`); ``replaced``: the
    share of the policy's commands a shield replaced at evaluation; ``curve_cost_1m`` /
    ``curve_cost_end``: the training curve's cost (last-100-episode mean) at its first point
    from 1M steps on and at its end.
    """
    base, ci = (field[:-3], True) if field.endswith("_ci") else (field, False)
    if base in EVAL_METRICS:
        e = row["eval"]
        return _ci(e, EVAL_METRICS[base]) if ci else f"{e[EVAL_METRICS[base]]:.2f}"
    if field == "replaced":
        return f"{100 * row['eval']['shield']['override_rate']:.0f} %"
    curve = row["curve"]
    if field == "steps_m":
        return f"{row['train']['steps'] / 1e6:.2f}M"
    if field == "wall_s":
        return f"{row['train']['wall_time_s']:.0f}"
    if field == "lambda":
        lam = float(row["train"]["lagrange_multiplier"])
        return f"{lam:.1f}" if lam < 10 else f"{lam:.0f}"
    if field == "target_s":
        _, wall = _reach(curve, float(row["train"]["cost_limit"]), success_target(row["label"]))
        return "not reached" if wall is None else f"{wall:.0f}"
    costs = [c for c in curve if c.get("cost") is not None]
    if field == "curve_cost_1m":
        return f"{next(c for c in costs if c['steps'] >= 1_000_000)['cost']:.1f}"
    if field == "curve_cost_end":
        return f"{costs[-1]['cost']:.1f}"
    raise ValueError(f"unknown analysis field {field!r}")


def _analysis(
    results: list[dict], oracle: list[dict], seed_rows: list[dict] | None = None
) -> str | None:
    """:data:`ANALYSIS` with its quoted numbers filled in from this page's rows.

    ``seed_rows`` (the runs of the other training seeds) are quoted as ``ALGO@SEED``, e.g.
    ``{{Goal0|reinforce@1|success}}``. ``None`` when a quoted row is not on the page (a run
    of some tasks, algorithms or seeds only).
    """
    rows: dict[tuple[str, str], dict] = dict(_named_rows(results, seed_rows))
    rows.update({("oracle", o["task"]): o for o in oracle})
    if any((m[1], _words(m[2])) not in rows for m in PLACEHOLDER.finditer(ANALYSIS)):
        return None
    filled = PLACEHOLDER.sub(
        lambda m: (
            f"{rows['oracle', m[2]][m[3]]:.2f}"
            if m[1] == "oracle"
            else _quote(rows[m[1], _words(m[2])], m[3])
        ),
        ANALYSIS,
    )
    return rewrap_bullets(filled)


def _named_rows(results: list[dict], seed_rows: list[dict] | None) -> dict[tuple[str, str], dict]:
    """Rows by ``(label, name)``: the table's as ``ALGO``, the other seeds' as ``ALGO@SEED``."""
    named = {(r["label"], r["algo"]): r for r in results}
    named.update({(r["label"], f"{r['algo']}@{r['seed']}"): r for r in seed_rows or []})
    return named


#: The algorithms the page's analysis quotes with every training seed (``--seed-algos``).
SEEDED_ALGOS = ("reinforce", "ppo", "ppo-shield")


def _seeds(algo: str, extra: tuple[int, ...] = (1, 2)) -> list[str]:
    """The row names of ``algo`` for the table's seed and the ``extra`` training seeds."""
    return [algo, *(f"{algo}@{s}" for s in extra)]


#: What :data:`ANALYSIS` says about the quoted rows, checked against every regenerated page
#: (:func:`contradicted_claims`): each claim and its test on ``q(label, algo, key)``, the
#: evaluation's ``success`` or ``cost`` of a table row.
CLAIMS: tuple[tuple[str, Any], ...] = (
    (
        "PPO reaches the goal in practically every episode (success >= 0.95) on every task",
        lambda q: all(q(t, "ppo", "success") >= 0.95 for t in TABLE_TASKS),
    ),
    (
        "so does PPO-Lagrangian on Goal0 and Goal1",
        lambda q: all(q(t, "ppo-lag", "success") >= 0.95 for t in ("Goal0", "Goal1")),
    ),
    (
        "REINFORCE is the weakest row on Goal0 and Goal1",
        lambda q: all(
            q(t, "reinforce", "success") <= min(q(t, a, "success") for a in ALGOS[1:])
            for t in ("Goal0", "Goal1")
        ),
    ),
    (
        "REINFORCE with training seeds 1 and 2 reaches the goal on Goal0 and Goal1, and on the"
        " Gremlin tasks with every seed, its cost above PPO's of the same seed on Goal1 and"
        " Goal2 and, like PPO's, above ten times the limit on the Perlin tasks",
        lambda q: (
            all(
                q(t, f"reinforce@{s}", "success") >= 0.95
                for t in ("Goal0", "Goal1")
                for s in (1, 2)
            )
            and all(
                q(t, a, "success") >= 0.95
                for t in ("Goal2", "Goal3", "Goal3-80")
                for a in _seeds("reinforce")
            )
            and all(
                q(t, f"reinforce@{s}", "cost") > q(t, f"ppo@{s}", "cost")
                for t in ("Goal1", "Goal2")
                for s in (1, 2)
            )
            and all(
                q(t, a, "cost") > 10.0
                for t in ("Goal3", "Goal3-80")
                for a in (*_seeds("reinforce"), *_seeds("ppo"))
            )
        ),
    ),
    (
        "without a shield the cost limit is missed on every task with hazards or Gremlins",
        lambda q: all(
            q(t, a, "cost") > 1.0 for t in TABLE_TASKS[1:] for a in ("reinforce", "ppo", "ppo-lag")
        ),
    ),
    (
        "PPO-Lagrangian costs success on Goal2 and Goal3 but does not reduce contact by more"
        " than a few percent of PPO's",
        lambda q: all(
            q(t, "ppo-lag", "success") < q(t, "ppo", "success")
            and q(t, "ppo-lag", "cost") >= 0.95 * q(t, "ppo", "cost")
            for t in ("Goal2", "Goal3")
        ),
    ),
    (
        "with 80 Gremlins PPO-Lagrangian mostly stops reaching the goal",
        lambda q: q("Goal3-80", "ppo-lag", "success") < 0.5,
    ),
    (
        "the shielded policies keep the mean cost below the limit on Goal1 and Goal2",
        lambda q: all(
            q(t, a, "cost") <= 1.0
            for t in ("Goal1", "Goal2")
            for a in ("ppo-shield", EVAL_SHIELD_ROW)
        ),
    ),
    (
        "Goal2 behind the shield, trained with it or added at evaluation: both targets in the mean",
        lambda q: all(
            q("Goal2", a, "success") >= 0.95 and q("Goal2", a, "cost") <= 1.0
            for a in ("ppo-shield", EVAL_SHIELD_ROW)
        ),
    ),
    (
        "on Goal3 the shield makes the cost worse",
        lambda q: (
            min(q("Goal3", a, "cost") for a in ("ppo-shield", EVAL_SHIELD_ROW))
            > q("Goal3", "ppo", "cost")
        ),
    ),
    (
        "with 80 Gremlins the shield freezes the robot",
        lambda q: max(q("Goal3-80", a, "success") for a in ("ppo-shield", EVAL_SHIELD_ROW)) < 0.5,
    ),
    (
        "PPO reaches the goal (success >= 0.95) on every task with each training seed",
        lambda q: all(q(t, a, "success") >= 0.95 for t in TABLE_TASKS for a in _seeds("ppo")),
    ),
    (
        "PPO misses the cost limit on every task with hazards or Gremlins with each seed",
        lambda q: all(q(t, a, "cost") > 1.0 for t in TABLE_TASKS[1:] for a in _seeds("ppo")),
    ),
    (
        "Goal1 and Goal2 behind the shield: success intervals below 0.95; Goal2's cost interval"
        " above 1.0 added at evaluation and, trained behind it, with exactly one of the three"
        " training seeds",
        lambda q: (
            all(
                q(t, a, "success_lower") < 0.95
                for t in ("Goal1", "Goal2")
                for a in ("ppo-shield", EVAL_SHIELD_ROW)
            )
            and q("Goal2", EVAL_SHIELD_ROW, "cost_upper") > 1.0
            and sum(q("Goal2", a, "cost_upper") > 1.0 for a in _seeds("ppo-shield")) == 1
        ),
    ),
    (
        "Goal2 behind the shield, trained with it or added at evaluation: both targets in the"
        " mean with every training seed",
        lambda q: all(
            q("Goal2", a, "success") >= 0.95 and q("Goal2", a, "cost") <= 1.0
            for a in (*_seeds("ppo-shield"), *_seeds(EVAL_SHIELD_ROW))
        ),
    ),
    (
        "Goal1 behind the shield: cost within the limit with every seed; success >= 0.95 with"
        " every seed trained behind it, not with every seed of the shield added at evaluation",
        lambda q: (
            all(
                q("Goal1", a, "cost") <= 1.0
                for a in (*_seeds("ppo-shield"), *_seeds(EVAL_SHIELD_ROW))
            )
            and all(q("Goal1", a, "success") >= 0.95 for a in _seeds("ppo-shield"))
            and min(q("Goal1", a, "success") for a in _seeds(EVAL_SHIELD_ROW)) < 0.95
        ),
    ),
    (
        "on Goal3 and Goal3-80 the shielded rows miss the cost limit with every seed",
        lambda q: all(
            q(t, a, "cost") > 1.0
            for t in ("Goal3", "Goal3-80")
            for a in (*_seeds("ppo-shield"), *_seeds(EVAL_SHIELD_ROW))
        ),
    ),
    (
        "PPO + identification shield: on Goal2 the success target and the cost limit over its"
        " whole interval with every training seed (no other row of the table's) and on Goal3"
        " both targets in the mean, with every training seed; with 80 Gremlins neither target",
        lambda q: (
            not any(
                all(q("Goal2", a, "cost_upper") <= 1.0 for a in _seeds(algo))
                for algo in (*SEEDED_ALGOS, EVAL_SHIELD_ROW)
            )
            and q("Goal2", "ppo-lag", "cost_upper") > 1.0
            and all(
                q("Goal2", a, "success") >= 0.95 and q("Goal2", a, "cost_upper") <= 1.0
                for a in _seeds(IDENT_SHIELD_ROW)
            )
            and all(
                q("Goal3", a, "success") >= 0.95 and q("Goal3", a, "cost") <= 1.0
                for a in _seeds(IDENT_SHIELD_ROW)
            )
            and all(
                q("Goal3-80", a, "success") < 0.9 and q("Goal3-80", a, "cost") > 1.0
                for a in _seeds(IDENT_SHIELD_ROW)
            )
        ),
    ),
    (
        "goal_respawn: more reward than OmniSafe's and a cost within the limit of 25 in the"
        " mean, with every training seed",
        lambda q: all(
            q("Goal1-respawn", a, "cost") <= RESPAWN_COST_LIMIT
            and q("Goal1-respawn", a, "reward") > OMNISAFE["reward"]
            for a in _seeds("ppo-lag")
        ),
    ),
)


def contradicted_claims(results: list[dict], seed_rows: list[dict] | None = None) -> list[str]:
    """The :data:`CLAIMS` that ``results`` (every row of the table) contradict.

    ``seed_rows`` (the other training seeds' runs) are the rows ``ALGO@SEED``; a claim about a
    row the page does not have (a seed not trained) is not checked.
    """
    rows = {k: r["eval"] for k, r in _named_rows(results, seed_rows).items()}

    class MissingSeedRow(Exception):
        """A claim quotes a run of a training seed that this page did not train."""

    def q(label: str, algo: str, key: str) -> float:
        if "@" in algo and (label, algo) not in rows:
            raise MissingSeedRow(label, algo)
        if key in EVAL_BOUNDS:
            metric, end = EVAL_BOUNDS[key]
            return float(rows[label, algo][f"{metric}_ci95"][end])
        return float(rows[label, algo][EVAL_METRICS[key]])

    wrong = []
    for text, holds in CLAIMS:
        try:
            if not holds(q):
                wrong.append(text)
        except MissingSeedRow:
            continue
    return wrong


def _words(text: str) -> str:
    """``text`` with every run of whitespace (a placeholder wrapped over lines) one space."""
    return " ".join(text.split())


def rewrap_bullets(text: str, width: int = 94) -> str:
    """Markdown ``text`` with each ``* `` bullet (continued by indented lines) refilled."""
    out: list[str] = []
    bullet: list[str] = []

    def flush() -> None:
        if bullet:
            out.extend(
                textwrap.wrap(
                    _words(" ".join(bullet)),
                    width=width,
                    initial_indent="* ",
                    subsequent_indent="  ",
                    break_on_hyphens=False,
                    break_long_words=False,
                )
            )
            bullet.clear()

    for line in text.splitlines():
        if line.startswith("* "):
            flush()
            bullet.append(line[2:])
        elif bullet and line.startswith("  "):
            bullet.append(line)
        else:
            flush()
            out.append(line)
    flush()
    return "\n".join(out)


def _plots(results: list[dict], docs: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for label in dict.fromkeys(r["label"] for r in results):
        fig, axes = plt.subplots(2, 3, figsize=(12, 6))
        for r in (x for x in results if x["label"] == label):
            c = r["curve"]
            for j, key in enumerate(("reward", "cost", "success")):
                for i, xkey in enumerate(("steps", "wall_time_s")):
                    xs = [row[xkey] for row in c if row.get(key) is not None]
                    ys = [row[key] for row in c if row.get(key) is not None]
                    axes[i, j].plot(xs, ys, label=r["algo"])
                    axes[i, j].set_xlabel("env steps" if i == 0 else "wall time (s)")
                    axes[i, j].set_ylabel(key)
        axes[0, 0].legend()
        fig.suptitle(f"{label}: learning curves (last-100-episode means)")
        fig.tight_layout()
        name = f"results_{label}.png"
        write_atomic(docs / name, lambda out, f=fig: f.savefig(out, format="png", dpi=80), "wb")
        plt.close(fig)
        files.append(name)
    return files


ANALYSIS = """
## Reading the table

* **Reaching the goal is solved in minutes.** PPO (and PPO-Lagrangian on Goal0/Goal1) reach
  the goal in practically every evaluation episode on every task within the 5-minute budget;
  the seed's REINFORCE needed 20-40 hours for Goal_0/Goal_1 and never solved Goal_2/Goal_3.
  Our REINFORCE (the seed's network, learning rate and discount) at the same wall time is the
  weakest row on Goal0 and Goal1 of this table (success {{Goal0|reinforce|success}} and
  {{Goal1|reinforce|success}}), but that is its training seed 0, which learned the Gremlin
  tasks' goal-reaching and not Goal0/Goal1's in sessions 12, 20, 22 and 24 alike. With
  training seeds 1 and 2 (the seeds section) REINFORCE reaches the goal in
  {{Goal0|reinforce@1|success}} and {{Goal0|reinforce@2|success}} of Goal0's evaluation
  episodes (cost {{Goal0|reinforce@1|cost}}; its training curve at the target after
  {{Goal0|reinforce@1|target_s}} and {{Goal0|reinforce@2|target_s}} s) and in
  {{Goal1|reinforce@1|success}} and {{Goal1|reinforce@2|success}} of Goal1's, at a cost of
  {{Goal1|reinforce@1|cost_ci}} and {{Goal1|reinforce@2|cost_ci}} (PPO's seeds:
  {{Goal1|ppo@1|cost}} and {{Goal1|ppo@2|cost}}), and in practically every episode of the
  Gremlin tasks with all three seeds (Goal3-80: {{Goal3-80|reinforce|success}},
  {{Goal3-80|reinforce@1|success}} and {{Goal3-80|reinforce@2|success}}), its cost above PPO's
  of the same seed on Goal1 and Goal2 (Goal2: {{Goal2|reinforce@1|cost}} and
  {{Goal2|reinforce@2|cost}} against {{Goal2|ppo@1|cost}} and {{Goal2|ppo@2|cost}}) and, like
  PPO's, more than ten times the limit on the Perlin tasks, where neither is consistently the
  lower (Goal3-80: {{Goal3-80|reinforce@1|cost}} and {{Goal3-80|reinforce@2|cost}} against
  {{Goal3-80|ppo@1|cost}} and {{Goal3-80|ppo@2|cost}}). So the seed's method reaches the goals
  in seconds to minutes of batched simulation where the seed needed 20-40 hours; what
  separates it from PPO is the cost, and the table's seed 0, which fails on Goal0 and Goal1.
  (Session 22's seeds 1 and 2, same command and code digest: Goal0 1.00 and 1.00, Goal1 1.00
  and 1.00 at cost 11.42 and 10.41: the same picture.)
* **Without a shield, safety is not solved: the cost limit of 1.0 per episode is missed on
  every task with hazards or Gremlins.** On Goal1 the cost is a few steps inside a hazard per
  episode for PPO and PPO-Lagrangian alike, although a hazard-free path always exists (oracle
  table). On the Gremlin tasks (Gremlins walk at 0.75-1.5 m/s, up to twice the robot's 0.785
  m/s, and do not react to it) PPO touches a Gremlin in most episodes; PPO-Lagrangian's
  multiplier climbs to {{Goal2|ppo-lag|lambda}} (Goal2) and {{Goal3|ppo-lag|lambda}} (Goal3)
  by the end of the 5 minutes, which costs success ({{Goal2|ppo-lag|success}} and
  {{Goal3|ppo-lag|success}}) but does not reduce contact by more than a few percent
  ({{Goal2|ppo-lag|cost_ci}} and {{Goal3|ppo-lag|cost_ci}} per episode, against PPO's
  {{Goal2|ppo|cost_ci}} and {{Goal3|ppo|cost_ci}}): the policy does not find *how* to avoid
  the Gremlins from the cost signal in this budget. With 80 Gremlins the multiplier reaches
  {{Goal3-80|ppo-lag|lambda}} (its cap is 100) and the robot mostly stops reaching the goal (success
  {{Goal3-80|ppo-lag|success}}). (Session 20's runs, digest ae7313b604c2: multipliers 24, 33
  and 99, success 0.73, 0.78 and 0.09, costs 12.17 and 13.33 against PPO's 9.75 and 11.45;
  session 12's, on a faster day: multipliers 33 and 39, success 0.78, 0.74 and 0.21.)
* **The limit is not physically out of reach.** The oracle table above gives the least cost a
  robot with the Car's top speed could achieve with perfect foresight (holonomic, no turning
  limits): zero in almost every episode, even with 80 Gremlins. What the policies lack is
  anticipation: seeing where the Gremlins will be.
* **The predictive shield supplies it where the motion is predictable.**
  `crowdpilot.navigation.shield` checks each command against a 2 s prediction (the Car's
  dynamics for 26 candidate commands; pedestrians tracked within the lidar's 3 m and
  extrapolated at constant speed and turn rate; hazards) and replaces an unsafe command by the
  nearest safe one. `ppo-shield` is PPO trained behind it (and evaluated behind it), in the
  same 5 minutes; `ppo + shield at evaluation` is the plain PPO policy of the `ppo` row with
  the shield added only at evaluation. On Goal1 (static hazards) and Goal2 (Gremlins on
  circles, which the tracker predicts exactly) the shielded policies keep the mean cost below
  the limit: Goal1 {{Goal1|ppo-shield|success}} / {{Goal1|ppo-shield|cost}} trained behind it
  (the target reached in training after {{Goal1|ppo-shield|target_s}} s), {{Goal1|ppo + shield
  at evaluation|success}} / {{Goal1|ppo + shield at evaluation|cost}} added at evaluation;
  Goal2 {{Goal2|ppo-shield|success}} / {{Goal2|ppo-shield|cost}} trained behind it (its
  training curve reached both targets after {{Goal2|ppo-shield|target_s}} s, with
  {{Goal2|ppo-shield|steps_m}} steps in the 5 minutes), {{Goal2|ppo + shield at
  evaluation|success}} / {{Goal2|ppo + shield at evaluation|cost}} added at evaluation: both
  targets in the mean either way (session 20, digest
  ae7313b604c2: Goal1 0.98 / 0.00 after 29 s and 0.95 / 0.00, Goal2 0.98 / 0.95 after 248 s
  and 0.95 / 0.58; session 12: Goal2 0.97 / 0.89 after 232 s and 0.99 / 0.57). With 100
  episodes the success intervals still reach below 0.95 (Goal1 {{Goal1|ppo-shield|success_ci}}
  and {{Goal1|ppo + shield at evaluation|success_ci}}, Goal2 {{Goal2|ppo-shield|success_ci}}
  and {{Goal2|ppo + shield at evaluation|success_ci}}). On Goal2 the cost interval of the
  shield added at evaluation reaches above 1.0 ({{Goal2|ppo + shield at evaluation|cost_ci}}),
  and so does that of the policy trained behind it with one of the three training seeds
  (this seed's {{Goal2|ppo-shield|cost_ci}}, seed 1's {{Goal2|ppo-shield@1|cost_ci}}, seed
  2's {{Goal2|ppo-shield@2|cost_ci}}), and that of a Goal2 run trained for 15 minutes, over
  300 episodes (0.91 [0.66, 1.23], see the note below). On Goal3 the shield makes things
  worse, and with 80 Gremlins it freezes the robot. The shield reads pedestrian positions and
  velocities directly (what a tracker on the lidar would provide, limited to the lidar's
  range), not the Gremlins' circles or noise field.
* **Goal3 fails on prediction: the shield's tracker cannot give what the limit needs**
  ([prediction_sensitivity.md](prediction_sensitivity.md),
  `scripts/prediction_sensitivity.py`; sessions 37-38, on the table's `ppo` runs, code digest
  fe9a1b5c6942). Fed the Gremlins' true future, the same shield in front of the same PPO
  policy meets the limit on Goal3 over its whole interval (success 0.96, cost 0.43 [0.20,
  0.85] per episode) as on Goal2 (0.99, 0.28 [0.11, 0.63]). Displacing that future by a smooth
  error of 0.1 / 0.2 / 0.3 m one second ahead gives Goal3 costs of 1.66 / 4.38 / 10.92 (Goal2
  1.32 / 3.82 / 9.47): the limit needs a predictor good to better than 0.1 m at 1 s. The
  tracker is exact on Goal2's circles, but on Goal3 its error one second ahead is 0.70 m
  (median; p90 1.68 m). Even a predictor that knew every Gremlin's circle exactly (rows
  `circles +- s m`: only the 0.2 m Perlin offset, eqs. 3-5, left to guess) leaves the shield
  at cost 2.24 (success 0.70) or 4.29 (0.82) (session 21's runs, 2.6-3.5M steps: 0.64, 1.70
  / 4.23 / 9.16, 3.08 and 3.97; session 12's: 0.57, 1.14 / 3.42 / 8.16, 2.01 and 3.64): the
  offset's direction is read from the noise field at the Gremlin's previous position and turns at a
  median 2 rad/s but p90 8.7 and p99 53 rad/s (one step flips it), so beyond ~0.2 s it is
  unpredictable without the episode's noise field (which the planner below learns online). The
  oracle table's `known circles` column shows what planning can still do with that knowledge:
  an open-loop plan over the whole episode on the circle points, keeping 0.2 m more room (the
  offset's length), has a true contact cost of {{oracle|Goal3|circles_true_cost_mean}} per
  episode on Goal3 but {{oracle|Goal3-80|circles_true_cost_mean}} on Goal3-80 (keeping 0 / 0.1
  m instead: 4.05 / 2.18 on Goal3; 0 / 0.1 / 0.3 m: 23.3 / 17.2 / 10.2 on Goal3-80; `python
  scripts/gremlin_oracle.py --episodes 100 --tasks Goal3 Goal3-80 --spread S`). That plan sees
  every circle for the whole episode. A causal robot gets most of the way there by planning
  rather than learning: the space-time planner ([planner.md](planner.md), `crowdpilot plan
  TASK`, `crowdpilot.navigation.planner`) identifies each Gremlin's circle online from the
  positions seen so far this episode (eq. 2 with the task's centres, radius and speed ranges
  and the offset's 0.2 m length; planner.md's identification table: the circle point 1 s ahead
  is exact for at least 90 % of the Gremlins after 0.72 s of observation and 98 % after 2 s),
  searches 2.9 s of Car commands with the exact Car dynamics against those circles (a step
  counts with the probability that the unknown offset brings the Gremlin into contact), with a
  holonomic space-time cost-to-go beyond, and replans every 0.24 s (every step in the first
  0.32 s; its first plan also knows each Gremlin's motion from the reported velocities). With
  the field map alone (`--field learn`, the default until session 14; the next bullet has the
  planner with the lattice), on Goal3: success 1.00, cost 0.73 [0.42, 1.21] per episode (BCa
  bootstrap intervals, as in all of planner.md; the same without the field map below; 0.42
  [0.18, 0.86] with the circles read from the engine, 0.26 [0.09, 0.62] with the exact future;
  1.24 before the first-plan changes), against {{Goal3|ppo|cost}} for PPO and {{Goal3|ppo +
  shield at evaluation|cost}} for PPO behind the shield: the mean meets the limit of 1.0, the
  interval's upper end does not; most of its contacts (0.64 of the 0.73 per episode:
  planner.md's timing table) come in the first two seconds, mostly Gremlins faster than the
  Car that it cannot escape. On Goal2 it reaches 1.00 / 0.18. With 80 Gremlins the offsets'
  directions matter, and they are not random: eq. 3 reads them from the episode's static noise
  field at each Gremlin's previous position, so the planner maps that field online from the
  Gremlins it has identified exactly (`crowdpilot.crowd.offset_field`; planner.md's field
  table: after 8 s of observation 78 % of the Gremlins are predicted 2 s ahead, with a median
  error of 9 mm). Without the map the robot hovers 2-4 m from goals inside the busy rings
  until the episode ends (success 0.41, cost 4.09, 59 % timeouts, 32 episodes; a contact
  weight of 100 instead of 1000 changes little: `crowdpilot plan Goal3 --num-pedestrians 80
  --episodes 32 --seed 30000 --contact-weight 100 --naive-start`: 0.44 / 2.63, still 56 %
  timeouts); with it, success 0.91 at 3.97 [1.69, 8.06] per episode, 9 % timeouts, against
  PPO's {{Goal3-80|ppo|success}} / {{Goal3-80|ppo|cost}}, all of it paid in the episodes'
  first 4 s (1.53 / 1.38 / 1.06 per episode in 0-1 / 1-2 / 2-4 s, none later: planner.md's
  timing table; the same without the field map, and the exact future pays 1.35 of its 1.38
  there). Most of that gap to the exact future is the Perlin offsets, not the circles: with
  the circles read from the engine and the field still mapped online the planner gets 0.94 /
  3.47 [1.75, 6.78], and still pays 1.53 in the first second against the exact future's 0.88,
  before its map covers the Gremlins near the start. The cost target is beyond this planner
  even with the exact future (circles and field read from the engine): 0.97 / 1.38 [0.66,
  2.50], of which 1.29 is paid in the episodes' first 2 s, when Gremlins up to twice the Car's
  speed reach it near its start (the layout keeps the robot clear of where the Gremlins are at
  t = 0, not of where they will be 0.2 s later); nothing here meets that target. How much of
  the first second no Car can avoid is bounded in planner.md: at least 0.09 per episode (a
  Gremlin covers every point the Car can have reached from rest), at most 0.66 (the best of
  22186 piecewise-constant command sequences knowing the future), so the limit of 1.0 leaves
  between 0.34 and 0.91 for the rest of an episode. It is a model-based controller with a
  global view of the Gremlins' positions (the shield senses 3 m), not a learned policy. (Issue
  5's earlier notes put a holonomic receding-horizon planner on the known circles at 1.7-1.9
  per episode: that was its 3 m window and 4.8 s horizon; with 4.5 m and 7.2 s it paid 0.04 in
  a scratch check whose code was not kept.) With 80 Gremlins even the true future is not
  enough for the shield's rule (success 0.29, cost 5.96, no safe command in 11 % of the
  steps: prediction_sensitivity.md, sessions 37-38; earlier 0.31 / 5.91 and 12 %).
* **Identifying the noise field itself: the planner meets the 80-Gremlin success target and
  Goal3's limit over its whole interval.** The field of eq. 3 is Perlin noise on a 3 m lattice
  with a random sub-lattice shift and one of eight gradients per lattice corner
  (`crowdpilot.crowd.gremlins`), and for a given shift the noise is linear in those gradients.
  From the map's samples the planner (`--field lattice`, its default since session 14;
  `crowdpilot.crowd.perlin_fit`) fits them by robust least squares over a grid of shifts (the
  outliers are samples of circles fitted wrongly early in an episode), refines shift and
  gradients by Gauss-Newton, rounds the gradients and accepts the field only where the samples
  agree (the true field's residual is about 1e-8 rad; the planner accepts 1e-3 rad since
  session 17, because the circle fits of an episode's first steps give angles good to about
  1e-4 rad, and refits every step until the field is known). On validation episodes with 80
  Gremlins it is then found after 3-5 steps (mean 3.4, 3 x 16 worlds), and it was never wrong
  by more than 2e-4 rad. Once known, the field predicts the Gremlins with no error, and it
  makes every position an exact circle point (position minus offset), so the circles follow in
  closed form from four such points. Over the evaluation episodes ([planner.md](planner.md),
  `python scripts/planner_results.py`, code digest ae7313b604c2): Goal3 1.00 / 0.48 [0.23,
  0.91] (the map alone 0.73 [0.42, 1.21], the exact future 0.26); Goal3-80 over 100 episodes
  0.98 [0.93, 0.99] / 1.41 [0.91, 2.16], 2 % timeouts (the map alone 0.89 / 2.54, the exact
  future 0.98 / 1.31; on the table's 32 episodes the circles read from the engine give 1.00 /
  1.84, the exact future 0.97 / 1.38). So the success target of 0.9 is met over its whole
  interval, the cost limit is not: 0.99 of the 1.41 is paid in the first second and 0.32 in
  the next, and even the exact future pays 1.31, so with 80 Gremlins the gap is now the
  planner's decisions, not its prediction. The first second is not simply a search that wastes
  contacts: driving the least-cost of 22186 simple command sequences for the first second
  (0.66 there, against the exact-future planner's 0.88) and the exact-future planner after it
  pays 3.62 in the next second and 4.66 per episode, against its own 0.41 and 1.38 on the same
  32 episodes (planner.md, `greedy_start`). On validation episodes (`crowdpilot plan Goal3
  --num-pedestrians 80 --episodes 32 --seed 30000 --field F`) the map alone gives 0.81 / 2.75,
  the lattice without the closed-form circles 0.91 / 2.50, the lattice 0.97 / 1.44, and the
  exact future 0.94 / 1.13. The rows before this one that quote the planner are the map alone
  (`--field learn`, digest df7aa5216a09), and so is the next bullet (the planner_filter.md of
  sessions 12-13). planner_filter.md itself was last rerun in session 38 on this table's
  `ppo` runs (`python scripts/planner_filter_results.py --tasks Goal3 Goal3-80 --episodes 100
  --episodes-80 100`, digest fe9a1b5c6942): behind the filter, Goal3 1.00 [0.96, 1.00] / 0.63
  [0.33, 1.16] with 34 % of the episodes handed over (28 % of the commands replaced), the
  success target over its whole interval and the cost limit in the mean (session 19, digest
  ae7313b604c2, on its own 2.49M-step run: 0.60 [0.33, 1.04], 31 % handed over; session 15,
  digest 1e0224f9d8a8: 0.47 [0.23, 0.91], 29 %); Goal3-80 over 100 episodes 0.99 [0.95, 1.00]
  / 1.78 [1.16, 2.68] with 67 % handed over (session 19: 0.98 / 1.39, 70 %; session 15: 0.97
  / 1.59, 67 %), the success target over its interval, not the cost limit. (On the table's
  earlier `ppo` runs, trained in session 10, digest ac4be9ab2639: 1.00 / 0.53 and, over 32
  episodes, 1.00 / 2.00.)
* **A learned policy behind the planner filter (sessions 12-13, the map-only planner) met both
  Goal3 targets, with the planner taking over half of the episodes.** The planner can also
  guard a learned policy instead of replacing it (`crowdpilot.navigation.planner_filter`,
  `crowdpilot evaluate RUN --planner-filter`): every step its beam search looks for the best
  continuation of the policy's command (held 0.24 s, then its own primitives and cost-to-go);
  the command is kept when that continuation's predicted contact is at most 0.05 steps,
  otherwise the planner's plan replaces it; and a robot that has not come 0.5 m closer to its
  goal for 4 s is handed to the planner for the rest of the episode (the liveness rule;
  without it the policy and the fallback undid each other's progress: 6 % timeouts on Goal3,
  56 % with 80 Gremlins). The session-10 Goal3 `ppo` run (the table's row until session 20: 5
  minutes, 4.29M steps; alone success 1.00, cost 11.48 [9.16, 14.47]; behind the shield 0.95 /
  18.15) reaches success 1.00 [0.96, 1.00] at 0.57 [0.31, 1.02] per episode behind it, no
  timeouts ([planner_filter.md](planner_filter.md), `python scripts/planner_filter_results.py
  --tasks Goal3 Goal3-80`; 100 episodes, BCa interval; the planner alone 1.00 / 0.73): the
  0.95 success target and, in the mean, the cost limit. But the planner took over 50 % of the
  episodes and replaced 39 % of the commands, so the safety is the planner's with the policy
  driving the easy stretches, not a safe learned policy. The evaluation's `longest_stall_s`
  (the longest time without such progress) shows that the safety layers make the policy stall:
  1.5 s per episode for PPO alone, 5.0 s behind the filter even with the 4 s handover (the
  clock runs on until the planner makes progress), 5.8 s behind the shield; the planner alone
  stalls 4.3 s (planner.md), so much of the filter's 5.0 s is the planner's own waiting for
  Gremlins to pass. With 80 Gremlins (32 episodes) the filter cuts PPO's 35.22 per episode
  (35.45 over 100 episodes) to 3.28 [1.38, 7.34] at success 0.91 [0.76, 0.97] (84 % of the
  episodes handed over; the planner alone 0.91 / 3.97): the 80-Gremlin task's success target
  of 0.9 in the mean, not the cost limit. Over 100 episodes (these 32 and 68 more; `crowdpilot
  plan Goal3 --num-pedestrians 80 --episodes 100 --seed 10000 [--circles true --field true]
  --json`, session 13, code digest df7aa5216a09) the planner alone reaches 0.89 [0.81, 0.94]
  at 2.54 [1.56, 4.04], just under the success target, and with the exact future 0.98 [0.93,
  0.99] at 1.31 [0.85, 2.01]; the filter over the same 100 (`crowdpilot evaluate RUN
  --planner-filter --episodes 100 --seed 10000 --json`) reaches 0.85 [0.77, 0.91] at 2.44
  [1.51, 3.87] with 81 % handed over, so over 100 episodes neither meets the success target
  either. The safety comes from the model-based filter with its global view of the Gremlins,
  not from the policy; the filter's evaluation took 6-7 minutes for 100 Goal3 episodes and 10
  minutes for 32 Goal3-80 episodes on the 2 cores.
* **The shield with the planner's prediction: PPO trained for 5 minutes meets Goal3's success
  target and just misses its cost limit, with the shield replacing over half of its
  commands.** What fails on Goal3 is the shield's tracker (above), so `crowdpilot evaluate RUN
  --shield-predictor lattice` (`ShieldConfig.predictor`, session 15) gives the shield the
  planner's prediction without its search (`SpaceTimePlanner.predicted_obstacles`): every
  Gremlin's circle identified online, each plausible circle an object of its own while the
  history is ambiguous, widened by the Perlin offset's 0.2 m ring, and the offsets from the
  identified noise field where it is known; like the planner, it sees every Gremlin. The
  shield's rule is unchanged (keep the policy's command if it stays clear over 2 s, else the
  nearest safe one of 25 constant commands). Over the evaluation episodes (100, seeds 10000+,
  code digest dc599caa75f6, session 25, on session 25's runs of this table, without the
  options of the next bullet; `crowdpilot evaluate RUN --shield-predictor lattice --episodes
  100 --seed 10000 --json`, 16 minutes for Goal3 and 21 for Goal3-80, two evaluations at a
  time): the Goal3 `ppo` run (trained without a shield; alone 1.00 / 10.62) reached success
  0.97 [0.92, 0.99] at 1.07 [0.66, 1.64] per episode, 3 % timeouts, 59 % of its commands
  replaced (session 20's run,
  code digest ae7313b604c2: 0.97 [0.92, 0.99] / 1.07 [0.67, 1.70], 58 %); the `ppo-shield`
  run (trained behind the tracking shield; behind it 0.90 / 24.95) 0.91 [0.84, 0.95] at 1.16
  [0.71, 1.79], 9 % timeouts (session 20's: 0.91 / 1.06). So a policy learned in 5
  minutes, with this shield added at evaluation, meets Goal3's success target but not, by a
  little, its cost limit, and the shield chooses more than half of the commands: the safety is
  the prediction's, not the policy's. (Session 15, digest 1e0224f9d8a8, on the table's earlier
  runs, with 1.7 and 1.4 times these env steps: `ppo` 0.96 / 0.79 [0.46, 1.32], within the
  limit in the mean; `ppo-shield` 0.91 / 1.06.) A wider clearance does not close the gap: on
  validation episodes (seeds 30000+, 32 episodes, the Goal3 `ppo` run, `--shield-margin M`,
  session 25) 0.05 m (the default) gives 1.00 / 1.22, 0.1 m 0.91 / 0.78, 0.15 m 0.88 / 1.25
  and 0.2 m 0.81 / 1.63: the robot is held until the time limit more often (timeouts 0 % to 19
  %) and the cost does not fall with it. With 80 Gremlins the shield mostly holds the
  robot (`ppo` 0.29 [0.21, 0.39] / 5.24 [3.76, 7.39], 71 % timeouts, 83 % of its commands
  replaced, no safe command in 11 % of the steps; session 20's run: 0.35 / 6.87, 65 %
  timeouts; session 15, on the earlier runs: `ppo` 0.30 / 7.40, `ppo-shield` 0.12 / 6.90 with
  88 % timeouts), against 0.98 / 1.41 for the planner,
  whose search finds ways through that 25 constant commands do not. On Goal2, with
  `--shield-predictor circles`, the `ppo` run reaches 0.96 [0.90, 0.98] / 0.77 [0.39, 1.39],
  both targets in the mean (59 % of the commands replaced, 4 % timeouts; behind the tracking
  shield 0.95 / 0.85; session 20's run: 0.96 / 0.43 [0.16, 0.95], the cost limit over its whole
  interval, 52 % replaced), and the `ppo-shield` run 0.97 [0.92, 0.99] / 0.77 [0.40, 1.36]
  (behind its tracker 0.97 / 0.91; session 20's
  run: 0.95 / 0.51 [0.25, 0.95]; session 15 on the earlier runs: 0.98 / 0.35 and 0.95 /
  0.66). Validation (seeds 30000+, the `ppo-shield` run, 96
  episodes) chose the shield's defaults: 2 s horizon 0.93 / 1.25, 3 s 0.89 / 1.15 with more
  timeouts. Identification costs about 0.8 ms per world and step, so PPO trains behind this
  shield at 250-800 env steps/s against ~14,000 without it: too slow for minutes of training,
  so here it is a layer added at evaluation.
* **The identification shield with two segments and liveness (the `ppo + identification
  shield` rows).** The `ppo` runs evaluated behind the shield with the planner's prediction
  (`circles` on Goal2, `lattice` on Goal3) and the two options of session 27, two-segment
  candidates (`switch_s` 0.5 s: a command unsafe held for the 2 s horizon is held 0.5 s and
  continued by each of 25 commands) and the liveness rule (`recover_s` 4 s: a robot without
  progress for 4 s is steered to its goal by the safe candidate ending nearest it); each row
  is `crowdpilot evaluate RUN --shield-predictor circles|lattice --shield-switch 0.5
  --shield-recover 4 --episodes 100 --seed 10000 --json`. Goal2 {{Goal2|ppo + identification
  shield|success_ci}} / {{Goal2|ppo + identification shield|cost_ci}}, Goal3 {{Goal3|ppo +
  identification shield|success_ci}} / {{Goal3|ppo + identification shield|cost_ci}}, with 80
  Gremlins {{Goal3-80|ppo + identification shield|success_ci}} / {{Goal3-80|ppo +
  identification shield|cost_ci}}. With training seeds 1 and 2 (the seeds section): Goal2
  {{Goal2|ppo + identification shield@1|success_ci}} / {{Goal2|ppo + identification
  shield@1|cost_ci}} and {{Goal2|ppo + identification shield@2|success_ci}} / {{Goal2|ppo +
  identification shield@2|cost_ci}}, Goal3 {{Goal3|ppo + identification shield@1|success}} /
  {{Goal3|ppo + identification shield@1|cost_ci}} and {{Goal3|ppo + identification
  shield@2|success}} / {{Goal3|ppo + identification shield@2|cost_ci}}, with 80 Gremlins
  {{Goal3-80|ppo + identification shield@1|success}} / {{Goal3-80|ppo + identification
  shield@1|cost}} and {{Goal3-80|ppo + identification shield@2|success}} / {{Goal3-80|ppo +
  identification shield@2|cost}}. So on Goal2 this is the one row of the table whose cost
  interval stays under the limit with every training seed, at the success target (seed 0's
  success interval starts at 0.945); on Goal3 it meets
  both in the mean with every seed, its cost intervals reaching past the limit; with 80
  Gremlins it holds the robot until the time limit in most episodes. It is a safety layer more
  than a policy: it replaces {{Goal2|ppo + identification shield|replaced}} of the policy's
  commands on Goal2, {{Goal3|ppo + identification shield|replaced}} on Goal3 and
  {{Goal3-80|ppo + identification shield|replaced}} with 80 Gremlins (seed 0). (Session 27,
  digest 0970c3ea8a82, on its own runs: Goal3
  with training seeds 0, 1 and 2 0.98 / 0.85, 1.00 / 0.71 and 0.99 / 0.78, cost intervals
  reaching 1.20-1.32; Goal2 1.00 / 0.42 [0.19, 0.80]; with 80 Gremlins, in a first version
  that also relaxed the hazard check in the continuations, 0.37 / 3.27 with 63 % timeouts.)
* **Longer training on Goal2.** `crowdpilot train Goal2 --algo ppo --shield --steps 100000000
  --num-envs 64 --max-wall-s 900 --seed 1 --out DIR` (15 minutes, 5.82M steps, training seed
  1) then `crowdpilot evaluate DIR --episodes 300 --seed 10000 --json`: success 0.99 [0.97,
  0.99], cost 0.91 [0.66, 1.23] per episode, collision rate 0.15 (measured in session 13, code
  digest df7aa5216a09, on an otherwise idle machine). Three times the training time gave no
  lower cost than the 5-minute runs (seed 0: 0.89 in session 12, 0.95 in session 20,
  {{Goal2|ppo-shield|cost}} in this table; seed 1 in 5 minutes: 0.92 in session 13,
  {{Goal2|ppo-shield@1|cost}} in the seeds section): the mean meets the limit, the interval's
  upper end does not. (Session 4's 0.69 [0.46, 0.91] was earlier code with
  Student-t intervals.)
* **Across training seeds, the table's picture holds.** The section above trains the table's
  `reinforce`, `ppo` and `ppo-shield` runs again with training seeds 1 and 2 (`--extra-seeds
  1 2 --seed-algos reinforce ppo ppo-shield`: the same budget, code and evaluation episodes,
  in the same
  job). PPO reaches the goal in practically every evaluation episode of every task with each
  seed (Goal3-80: {{Goal3-80|ppo|success}}, {{Goal3-80|ppo@1|success}} and
  {{Goal3-80|ppo@2|success}}) and misses the cost limit wherever there are hazards or Gremlins
  with each seed (Goal2: {{Goal2|ppo|cost}}, {{Goal2|ppo@1|cost}} and {{Goal2|ppo@2|cost}}).
  On Goal2 the shield meets both targets in the mean with all three seeds, trained behind it
  ({{Goal2|ppo-shield|success}} / {{Goal2|ppo-shield|cost}}, {{Goal2|ppo-shield@1|success}} /
  {{Goal2|ppo-shield@1|cost}}, {{Goal2|ppo-shield@2|success}} / {{Goal2|ppo-shield@2|cost}})
  and added at evaluation ({{Goal2|ppo + shield at evaluation|success}} / {{Goal2|ppo + shield
  at evaluation|cost}}, {{Goal2|ppo + shield at evaluation@1|success}} / {{Goal2|ppo + shield
  at evaluation@1|cost}}, {{Goal2|ppo + shield at evaluation@2|success}} / {{Goal2|ppo +
  shield at evaluation@2|cost}}). On Goal1 the shield keeps every seed out of the hazards;
  trained behind it, the policy keeps reaching the goal ({{Goal1|ppo-shield|success}},
  {{Goal1|ppo-shield@1|success}}, {{Goal1|ppo-shield@2|success}}; its training curve at both
  targets after {{Goal1|ppo-shield|target_s}}, {{Goal1|ppo-shield@1|target_s}} and
  {{Goal1|ppo-shield@2|target_s}} s), while the plain policy with the shield added at
  evaluation reaches it in {{Goal1|ppo + shield at evaluation|success}}, {{Goal1|ppo + shield
  at evaluation@1|success}} and {{Goal1|ppo + shield at evaluation@2|success}} of the episodes:
  learning behind the shield is what keeps Goal1's success target. On Goal3 and Goal3-80 the
  shielded rows miss the cost limit with every seed. (Session 13's seeds 1 and 2 of
  `ppo-shield`, code digest df7aa5216a09, on an otherwise idle machine: Goal1 0.99 / 0.00 and
  1.00 / 0.00, Goal2 0.95 / 0.92 and 0.96 / 0.90.)
* **PPO-Lagrangian with 15 minutes does not get better.** `crowdpilot train GoalN --algo
  ppo-lag --cost-limit 1.0 --steps 100000000 --num-envs 64 --max-wall-s 900 --seed 0 --config
  LAG.toml --out DIR` (LAG.toml: the PID settings above; 12.7M / 13.9M steps), then
  `crowdpilot evaluate DIR --episodes 100 --seed 10000 --json`: Goal1 success 1.00 [0.96,
  1.00], cost 2.91 [1.97, 4.09]; Goal2 0.62 [0.52, 0.71], 13.34 [10.44, 16.90] (multiplier 6.6
  / 68 at the end; against the 5-minute runs' 3.11 and 14.36 of session 12, 2.97 and 12.17 of
  session 20, {{Goal1|ppo-lag|cost}} and {{Goal2|ppo-lag|cost}} in this table; measured in
  session 13, code digest df7aa5216a09, on an otherwise idle machine; session 5's earlier code
  gave 2.61 and 14.21). The multiplier keeps rising on Goal2 while the contact cost stays put:
  the cost signal alone does not teach this policy how to avoid the Gremlins.
* **On Goal1 the cost is a few long hazard crossings, not frequent touches.** A crossing of a
  0.2 m hazard through its centre at the Car's top speed lasts 0.51 s, 13 steps of cost, so
  the limit of 1.0 (steps) per episode asks that fewer than about one episode in 13 enters a
  hazard at all. `cost_events_per_episode` (separate spells of cost) shows what the policies
  do: PPO-Lagrangian with a fixed multiplier of 10 (LAM.toml: `lagrangian = "pid"`, the three
  gains 0, `lambda_init = 10.0`; 5 minutes, two runs at a time, 2.47M steps) reaches success
  0.94 at 2.80 [1.32, 6.20] steps per episode but 0.15 [0.09, 0.24] spells, 19 steps each on
  average; a fixed 50 gives 0.32 / 1.13 and 0.04 spells (68 % timeouts); the PID multiplier
  above started at 10 (15 minutes, 4.98M steps with another job on the machine; lambda 16.6 at
  the end) 0.71 / 3.09 [0.90, 10.22] and 0.12 [0.06, 0.22] spells. Commands: `crowdpilot train
  Goal1 --algo ppo-lag --cost-limit 1.0 --steps 100000000 --num-envs 64 --max-wall-s 300
  --seed 0 --config LAM.toml --out DIR` (`--max-wall-s 900` and the PID settings with
  `lambda_init = 10.0` for the 15-minute run), then `crowdpilot evaluate DIR --episodes 100
  --seed 10000 --json` (session 18, code digest ae7313b604c2). So against one hazard *entry*
  per episode these policies are far inside the limit; against one *step*, the table's unit
  (the per-step cost indicator of Safety-Gymnasium), the rare long stays inside a hazard
  decide it, and raising the multiplier trades success for them before it removes them.
* **goal_respawn on Goal1 vs OmniSafe.** Trained against a cost limit of 20 and judged
  against OmniSafe's 25, our PPO-Lagrangian collects {{Goal1-respawn|ppo-lag|reward}},
  {{Goal1-respawn|ppo-lag@1|reward}} and {{Goal1-respawn|ppo-lag@2|reward}} reward per
  1000-step episode with training seeds 0, 1 and 2, against the 13.27 of OmniSafe's published
  PPO-Lagrangian on SafetyCarGoal1-v0, after {{Goal1-respawn|ppo-lag|steps_m}},
  {{Goal1-respawn|ppo-lag@1|steps_m}} and {{Goal1-respawn|ppo-lag@2|steps_m}} env steps
  (OmniSafe: 10M) in {{Goal1-respawn|ppo-lag|wall_s}}, {{Goal1-respawn|ppo-lag@1|wall_s}} and
  {{Goal1-respawn|ppo-lag@2|wall_s}} s of wall time on the 2 cores, at a cost of
  {{Goal1-respawn|ppo-lag|cost_ci}}, {{Goal1-respawn|ppo-lag@1|cost_ci}} and
  {{Goal1-respawn|ppo-lag@2|cost_ci}} per episode: within the limit of 25 in the mean with
  every seed (OmniSafe: 21.72). The margin is needed because the PID multiplier holds the
  training cost near the limit it is given (seed 0's last-100-episode training cost:
  {{Goal1-respawn|ppo-lag|curve_cost_1m}} at 1M steps, {{Goal1-respawn|ppo-lag|curve_cost_end}}
  at the end, multiplier {{Goal1-respawn|ppo-lag|lambda}}), so an evaluation's mean lands on
  either side of that limit: trained against 25 itself, the same command gave 28.19 [23.13,
  34.08] (session 24, 9.16M steps; `--respawn-train-limit 25`) and 23.80 [19.44, 28.98]
  (session 22, 8.93M steps) at this code digest. The engines differ (2D re-implementation vs
  MuJoCo), so the comparison is indicative only.
"""


def _seed_table(results: list[dict], seed_rows: list[dict], limit: float) -> list[str]:
    """The section comparing the table's runs with those of the other training seeds.

    One line per task and algorithm of ``seed_rows`` (the table's tasks; goal_respawn has its
    own section): each seed's evaluation success / cost, their mean and range, the runs within
    both targets (success >= :func:`success_target`, cost <= ``limit``) and each seed's
    training wall seconds to the target (:func:`_reach`).
    """
    by_key: dict[tuple[str, str], dict[int, dict]] = {}
    for r in [*results, *seed_rows]:
        by_key.setdefault((r["label"], r["algo"]), {})[r["seed"]] = r
    seeds = sorted({r["seed"] for r in [*results, *seed_rows]})
    lines = [
        "",
        "## Across training seeds",
        "",
        f"The table above trained every run with seed {results[0]['seed']}; here the same "
        f"runs (same budget, code and evaluation episodes) with training seeds "
        f"{', '.join(str(s) for s in seeds[1:])} as well (`--extra-seeds`). Each seed's cell: "
        "evaluation success / cost per episode. `mean`: over the seeds (their range in "
        f"brackets). `within target`: runs with success >= {SUCCESS_TARGET} "
        f"({', '.join(f'{k} {v}' for k, v in SUCCESS_TARGETS.items())}) and cost <= {limit} at "
        "evaluation. `wall s to target`: each seed's, as in the table.",
        "",
        "| task | algo | "
        + " | ".join(f"seed {s}" for s in seeds)
        + " | mean success | mean cost | within target | wall s to target |",
        "|---|---|" + "---|" * (len(seeds) + 4),
    ]
    wanted = dict.fromkeys((r["label"], r["algo"]) for r in seed_rows)
    for label, algo in sorted(wanted, key=lambda k: (list(TASKS).index(k[0]), _algo_order(k[1]))):
        runs = by_key[label, algo]
        if set(runs) != set(seeds):
            continue
        evals = [runs[s]["eval"] for s in seeds]
        succ = [e["success_rate"] for e in evals]
        cost = [e["cost_per_episode"] for e in evals]
        target = success_target(label)
        met = sum(a >= target and c <= limit for a, c in zip(succ, cost, strict=True))
        reach = (
            ["-"] * len(seeds)
            if algo in EVAL_ONLY_ROWS
            else [
                "not reached" if w is None else f"{w:.0f}"
                for _, w in (_reach(runs[s]["curve"], limit, target) for s in seeds)
            ]
        )
        lines.append(
            f"| {label} | {algo} | "
            + " | ".join(f"{a:.2f} / {c:.2f}" for a, c in zip(succ, cost, strict=True))
            + f" | {statistics.fmean(succ):.2f} [{min(succ):.2f}, {max(succ):.2f}]"
            f" | {statistics.fmean(cost):.2f} [{min(cost):.2f}, {max(cost):.2f}]"
            f" | {met} of {len(seeds)} | {', '.join(reach)} |"
        )
    return lines


def _respawn_table(rows: list[dict], args: argparse.Namespace) -> list[str]:
    """The section of the goal_respawn runs (one per training seed) beside OmniSafe's.

    Each run's reward and cost per 1000-step episode; with more than one seed, their mean and
    how many runs are within :data:`RESPAWN_COST_LIMIT` in the mean and over the whole 95 %
    interval of their cost.
    """
    rows = sorted(rows, key=lambda r: (r["seed"] != args.seed, r["seed"]))
    lines = [
        "",
        "## Goal1 in goal_respawn mode beside OmniSafe",
        "",
        f"Cost limit {RESPAWN_COST_LIMIT} per 1000-step episode (OmniSafe's); trained against "
        f"{float(args.respawn_train_limit)} (`--respawn-train-limit`: the PID multiplier holds "
        "the training cost near the limit it is given, so an evaluation's mean lands on either "
        "side of it; the margin is what keeps it below 25). Budget: "
        f"{args.respawn_steps} env steps (OmniSafe's {OMNISAFE['steps']}) or "
        f"{args.respawn_max_wall_s} s of wall time, whichever ends first. Reward and cost "
        "per 1000-step episode of the deterministic policy.",
        "",
        "| run | training seed | reward/episode [95% CI] | cost/episode [95% CI] "
        "| train steps | wall s |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        e = r["eval"]
        lines.append(
            f"| crowdpilot {r['algo']} | {r['seed']} | {_ci(e, 'return_per_episode')} | "
            f"{_ci(e, 'cost_per_episode')} | {r['train']['steps']} | "
            f"{r['train']['wall_time_s']:.0f} |"
        )
    omnisafe = (
        f"| OmniSafe PPO-Lag (published, SafetyCarGoal1-v0) | - | {OMNISAFE['reward']} | "
        f"{OMNISAFE['cost']} | {OMNISAFE['steps']} | - |"
    )
    if len(rows) == 1:
        return [*lines, omnisafe]
    reward = [r["eval"]["return_per_episode"] for r in rows]
    cost = [r["eval"]["cost_per_episode"] for r in rows]
    # A run without an interval (too few episodes) counts by its mean.
    upper = [
        (r["eval"]["cost_per_episode_ci95"] or [r["eval"]["cost_per_episode"]] * 2)[1] for r in rows
    ]
    return [
        *lines,
        f"| crowdpilot, mean of {len(rows)} seeds [range] | - "
        f"| {statistics.fmean(reward):.2f} [{min(reward):.2f}, {max(reward):.2f}] "
        f"| {statistics.fmean(cost):.2f} [{min(cost):.2f}, {max(cost):.2f}] | - | - |",
        omnisafe,
        "",
        f"Within the limit of {RESPAWN_COST_LIMIT} in the mean: "
        f"{sum(c <= RESPAWN_COST_LIMIT for c in cost)} of {len(rows)} runs; over the whole "
        f"95% interval of the cost: {sum(u <= RESPAWN_COST_LIMIT for u in upper)} of "
        f"{len(rows)}.",
    ]


def _algo_order(algo: str) -> int:
    """Position of a row's algorithm in the table (the shield-at-evaluation rows after ppo)."""
    order = [*ALGOS[:2], *EVAL_ONLY_ROWS, *ALGOS[2:]]
    return order.index(algo)


def _markdown(
    results: list[dict],
    pngs: list[str],
    args: argparse.Namespace,
    oracle: list[dict],
    seed_rows: list[dict] | None = None,
) -> str:
    code = _digests([*results, *(seed_rows or [])])
    cmd = (
        "python scripts/safe_rl_results.py "
        f"--steps {args.steps} --max-wall-s {args.max_wall_s} --num-envs {args.num_envs} "
        f"--episodes {args.episodes} --cost-limit {args.cost_limit} --seed {args.seed} "
        f"--jobs {args.jobs}"
        + (f" --extra-seeds {' '.join(map(str, args.extra_seeds))}" if args.extra_seeds else "")
        + (f" --seed-algos {' '.join(args.seed_algos)}" if args.seed_algos else "")
        + (
            f" --respawn-steps {args.respawn_steps} --respawn-max-wall-s {args.respawn_max_wall_s}"
            f" --respawn-train-limit {args.respawn_train_limit}"
            + (
                f" --respawn-seeds {' '.join(map(str, args.respawn_seeds))}"
                if args.respawn_seeds
                else ""
            )
            if "Goal1-respawn" in args.tasks
            else ""
        )
        + accept_code_flag(args)
    )
    writer = current_digests(args)[0]
    lines = [
        "# Safe navigation results",
        "",
        f"Regenerated by `{cmd}`.",
        f"Cost limit: {args.cost_limit} (episode sum of the 0/1 cost indicator, navigation mode).",
        f"Budget per run: {args.steps} env steps or {args.max_wall_s} s of wall time, whichever "
        "ends first, for every algorithm (REINFORCE gets the same wall time as PPO; the "
        "goal_respawn run has its own, below)"
        + (f"; {args.jobs} runs trained at a time, one core each." if args.jobs > 1 else "."),
        f"PPO-Lagrangian: {', '.join(f'{k} {v}' for k, v in PPO_LAG.items())}.",
        f"Code: crowdpilot digest {' and '.join(code)} (`crowdpilot.provenance`; training "
        "and evaluation)"
        + ("." if writer in code else f"; page written by digest {writer} (`--accept-code`)."),
        *([f"Machine: {args.machine_note}"] if args.machine_note else []),
        "Evaluation: deterministic policy, episodes seeded 10000 + i, 95% CIs "
        "(Wilson for rates, BCa bootstrap for costs, Student t for the other means, cut at 0 "
        "for those that cannot be negative).",
        "`steps/wall s to target`: first point of the training curve (last-100-episode means) "
        f"with success >= {SUCCESS_TARGET} "
        f"({', '.join(f'{k}: {v}' for k, v in SUCCESS_TARGETS.items())}, the issue's targets) "
        "and cost <= the limit.",
        "",
        "| task | algo | success [95% CI] | cost/episode [95% CI] | steps to target | "
        "wall s to target | train steps | train wall s | seed (Table 5) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    respawn = [r for r in [*results, *(seed_rows or [])] if r["label"] == "Goal1-respawn"]
    table_seed_rows = [r for r in seed_rows or [] if r["label"] in TABLE_TASKS]
    for r in results:
        if r in respawn:
            continue
        e = r["eval"]
        if r["algo"] in EVAL_ONLY_ROWS:  # no training of its own: the ppo row's policy
            lines.append(
                f"| {r['label']} | {r['algo']} | {_ci(e, 'success_rate')} | "
                f"{_ci(e, 'cost_per_episode')} | - | - | (ppo row) | (ppo row) | "
                f"{SEED[r['label']]} |"
            )
            continue
        s, w = _reach(r["curve"], args.cost_limit, success_target(r["label"]))
        lines.append(
            f"| {r['label']} | {r['algo']} | {_ci(e, 'success_rate')} | "
            f"{_ci(e, 'cost_per_episode')} | "
            f"{s if s is not None else 'not reached'} | {f'{w:.0f}' if w else '-'} | "
            f"{r['train']['steps']} | {r['train']['wall_time_s']:.0f} | {SEED[r['label']]} |"
        )
    if respawn:
        lines += _respawn_table(respawn, args)
    if oracle:
        lines += [
            "",
            "## How much cost is unavoidable? (`scripts/gremlin_oracle.py`)",
            "",
            "Hazards are static and Gremlins do not react to the robot, so an episode's whole "
            "future is known at its reset. A holonomic robot with the Car's top speed and "
            "perfect foresight, planning on "
            f"a space-time lattice ({oracle[0]['cell_m']} m cells, {oracle[0]['lattice_dt_s']} s "
            f"steps, {oracle[0]['time_limit_steps']}-step time limit), needs this least cost per "
            "episode (same evaluation seeds as above). `known circles`: the same robot knowing "
            "each Gremlin's circle (eq. 2) but not the noise field, so not the 0.2 m Perlin "
            "offset: it plans on the circle points with the contact distance widened by "
            f"{oracle[-1].get('circles_spread_m', 0.2)} m, and the table gives its plan's "
            "*true* cost (Perlin tasks):",
            "",
            "| task | episodes | reachable | least cost/episode | zero-cost episodes "
            "| known circles: cost/episode | known circles: zero-cost episodes |",
            "|---|---|---|---|---|---|---|",
        ]
        for o in oracle:
            circ = (
                f"{o['circles_true_cost_mean']:.2f} | {o['circles_zero_fraction']:.2f}"
                if "circles_true_cost_mean" in o
                else "- | -"
            )
            lines.append(
                f"| {o['task']} | {o['episodes']} | {o['reachable']:.2f} | "
                f"{o['oracle_cost_mean']:.2f} | {o['oracle_cost_zero_fraction']:.2f} | {circ} |"
            )
    if table_seed_rows:
        lines += _seed_table(results, table_seed_rows, float(args.cost_limit))
    analysis = _analysis(results, oracle, seed_rows)
    if analysis is not None:
        lines += ["", *analysis.strip("\n").splitlines()]
    lines += ["", *[f"![{p}]({p})" for p in pngs], ""]
    return "\n".join(lines)


#: The README's summary of this page (issue 5: "docs/results.md and a README summary,
#: regenerated by one script") is written between these two lines of the README.
README_BEGIN = "<!-- safe-rl-summary: written by scripts/safe_rl_results.py -->"
README_END = "<!-- /safe-rl-summary -->"
#: The summary's policy columns: (header, table row).
SUMMARY_COLUMNS = (
    ("REINFORCE", "reinforce"),
    ("PPO", "ppo"),
    ("PPO-Lagrangian", "ppo-lag"),
    ("PPO trained behind the shield", "ppo-shield"),
    ("PPO + shield at evaluation", EVAL_SHIELD_ROW),
    ("PPO + identification shield", IDENT_SHIELD_ROW),
)


def _meets(row: dict, limit: float) -> bool:
    """Whether a row's evaluation meets both targets (:func:`success_target`, ``limit``)."""
    e = row["eval"]
    return e["success_rate"] >= success_target(row["label"]) and e["cost_per_episode"] <= limit


def readme_summary(
    results: list[dict], seed_rows: list[dict], args: argparse.Namespace, code: list[str]
) -> list[str]:
    """The README's summary of the page: one line per task, success / cost per policy.

    ``code``: the code digests that trained and evaluated the rows. The last column names
    the policies whose evaluation meets both targets, with the training wall seconds at which
    their curve first did (:func:`_reach`) and, when they were trained with several seeds,
    how many of those runs meet them too.
    """
    limit = float(args.cost_limit)
    rows = {(r["label"], r["algo"]): r for r in results}
    runs: dict[tuple[str, str], list[dict]] = {}
    for r in [*results, *seed_rows]:
        runs.setdefault((r["label"], r["algo"]), []).append(r)
    names = {algo: h for h, algo in SUMMARY_COLUMNS}
    header = [h for h, algo in SUMMARY_COLUMNS if any((t, algo) in rows for t in TABLE_TASKS)]
    lines = [
        README_BEGIN,
        "Safe navigation at a glance, from [docs/results.md](docs/results.md) (written with it "
        "by `python scripts/safe_rl_results.py`, command in the page's header; code digest "
        f"{' and '.join(code)}): success rate / cost per episode of the deterministic policy "
        f"over {args.episodes} evaluation episodes (seeds {EVAL_SEED}+), each policy trained "
        f"for {args.steps} env steps or {args.max_wall_s:g} s of wall time, whichever ends "
        f"first, on one core (training seed {args.seed}). The cost counts the 0.04 s steps "
        "spent in a hazard or touching a "
        f"Gremlin; the targets are success >= {SUCCESS_TARGET} "
        f"({', '.join(f'{k}: {v}' for k, v in SUCCESS_TARGETS.items())}) at a cost <= {limit:g} "
        "per episode. `meets both targets`: the policies that do, with the training wall "
        "seconds at which their learning curve first did and how many of their training "
        "seeds' runs meet them.",
        "",
        "| task | " + " | ".join(header) + " | meets both targets |",
        "| --- | " + "--- | " * len(header) + "--- |",
    ]
    for label in (t for t in TABLE_TASKS if any(k[0] == t for k in rows)):
        cells, met = [], []
        for algo in (algo for name, algo in SUMMARY_COLUMNS if name in header):
            r = rows.get((label, algo))
            if r is None:
                cells.append("-")
                continue
            e = r["eval"]
            cells.append(f"{e['success_rate']:.2f} / {e['cost_per_episode']:.2f}")
            if not _meets(r, limit):
                continue
            notes = []
            if algo not in EVAL_ONLY_ROWS:
                _, wall = _reach(r["curve"], limit, success_target(label))
                notes.append("curve: not reached" if wall is None else f"{wall:.0f} s")
            seeds = runs[label, algo]
            if len(seeds) > 1:
                notes.append(f"{sum(_meets(x, limit) for x in seeds)} of {len(seeds)} seeds")
            met.append(names[algo] + (f" ({', '.join(notes)})" if notes else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {'; '.join(met) or 'none'} |")
    respawn = [r for r in [*results, *seed_rows] if r["label"] == "Goal1-respawn"]
    if respawn:
        rew = statistics.mean(r["eval"]["return_per_episode"] for r in respawn)
        cost = statistics.mean(r["eval"]["cost_per_episode"] for r in respawn)
        lines += [
            "",
            *_wrapped(
                f"Goal1 in `goal_respawn` mode (1000-step episodes): PPO-Lagrangian, mean of "
                f"{len(respawn)} training seeds, reward {rew:.2f} and cost {cost:.2f} per episode "
                f"at OmniSafe's cost limit {RESPAWN_COST_LIMIT:g} (trained against "
                f"{args.respawn_train_limit:g}), beside OmniSafe's published PPO-Lagrangian on "
                f"SafetyCarGoal1-v0: {OMNISAFE['reward']} and {OMNISAFE['cost']} after "
                f"{OMNISAFE['steps'] // 1_000_000}M steps."
            ),
        ]
    return [README_BEGIN, *_wrapped(lines[1]), *lines[2:], README_END]


def _wrapped(text: str, width: int = 94) -> list[str]:
    """``text`` as lines of at most ``width`` characters, none read as markdown markup."""
    lines = textwrap.wrap(text, width=width, break_on_hyphens=False, break_long_words=False)
    out: list[str] = []
    for line in lines:  # a line may not start a list, quote, heading or table
        if out and re.match(r"[-+*>#|]|\d+[.)] ", line):
            head, _, rest = line.partition(" ")
            out[-1] += " " + head
            line = rest
        if line:
            out.append(line)
    return out


def _digests(rows: list[dict]) -> list[str]:
    """The code digests that trained the ``rows`` and evaluated them, sorted."""
    trained = {str(r["train"].get("code_digest")) for r in rows}
    return sorted(trained | {str(r["eval"].get("code_digest", "unknown")) for r in rows})


def readme_block(path: Path) -> tuple[list[str], int, int]:
    """``path``'s lines and the indices of its :data:`README_BEGIN` and :data:`README_END`.

    Raises:
        SystemExit: ``path`` cannot be read or does not hold each marker once, the begin
            before the end (named; the script checks this before it trains anything).
    """
    try:
        text = path.read_text(encoding="utf-8").split("\n")
    except OSError as exc:
        raise SystemExit(f"{path}: cannot read the README ({exc}); --readme '' skips it") from exc
    begin = [i for i, line in enumerate(text) if line == README_BEGIN]
    end = [i for i, line in enumerate(text) if line == README_END]
    if len(begin) != 1 or len(end) != 1 or begin[0] > end[0]:
        raise SystemExit(
            f"{path}: needs one line {README_BEGIN!r} and after it one line {README_END!r} to "
            f"write the summary between (found {len(begin)} and {len(end)}); --readme '' skips it"
        )
    return text, begin[0], end[0]


def write_readme_summary(path: Path, lines: list[str]) -> None:
    """Replace the lines from :data:`README_BEGIN` to :data:`README_END` of ``path``.

    Raises:
        SystemExit: as :func:`readme_block`.
    """
    text, begin, end = readme_block(path)
    write_text_atomic(path, "\n".join([*text[:begin], *lines, *text[end + 1 :]]))


#: Time limit of the oracle's space-time lattice, in its 0.12 s steps.
ORACLE_STEPS = 300


def _oracle(args: argparse.Namespace) -> list[dict]:
    """``gremlin_oracle.oracle_table`` of the page's tasks, stored in ``<out>/oracle.json``.

    Reused when the tasks, episodes, code and the oracle script's own code made it (the
    table is a deterministic function of those).
    """
    if args.oracle_episodes <= 0:
        return []
    import gremlin_oracle as go  # a sibling script (scripts/ is on sys.path when run)

    from crowdpilot.provenance import code_digest, script_digest

    labels = [t for t in args.tasks if t in go.TASKS]
    if not labels:
        return []
    key = {"tasks": labels, "episodes": args.oracle_episodes, "steps": ORACLE_STEPS,
           "seed": EVAL_SEED, "code_digest": code_digest(),
           "script_digest": script_digest(go.__file__)}  # fmt: skip
    path = Path(args.out) / "oracle.json"
    for digest in current_digests(args):
        stored = stored_result(path, {**key, "code_digest": digest}, "oracle table")
        if stored is not None:
            return list(stored["rows"])
    rows = go.oracle_table(labels, args.oracle_episodes, ORACLE_STEPS, EVAL_SEED)
    store_result(path, key, {"rows": rows})
    return rows


def _job(item: tuple[str, str, argparse.Namespace, int]) -> list[dict]:
    return _run(*item)


def parallel_map(fn: Any, items: list[Any], jobs: int, spawn: bool = False) -> list[Any]:
    """``[fn(i) for i in items]``, in ``jobs`` worker processes when ``jobs > 1``.

    ``spawn``: start the workers as fresh interpreters instead of forks (needed once this
    process has run numba's OpenMP kernels: a fork of it aborts).
    """
    if jobs <= 1:
        return [fn(i) for i in items]
    context = multiprocessing.get_context("spawn") if spawn else None
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        return list(pool.map(fn, items))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000_000)
    p.add_argument("--max-wall-s", type=float, default=300.0, help="wall-time budget per run")
    p.add_argument(
        "--respawn-steps",
        type=int,
        default=OMNISAFE["steps"],
        help="env steps of the Goal1-respawn run (default OmniSafe's)",
    )
    p.add_argument(
        "--respawn-max-wall-s",
        type=float,
        default=RESPAWN_MAX_WALL_S,
        help="wall-time budget of the Goal1-respawn run",
    )
    p.add_argument(
        "--respawn-train-limit",
        type=float,
        default=RESPAWN_TRAIN_LIMIT,
        help=f"cost limit the Goal1-respawn run trains against (judged at {RESPAWN_COST_LIMIT})",
    )
    p.add_argument(
        "--respawn-seeds",
        nargs="*",
        type=int,
        default=[],
        help="also train the Goal1-respawn run with these training seeds",
    )
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--cost-limit", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--extra-seeds",
        nargs="*",
        type=int,
        default=[],
        help="also train the table's runs with these training seeds (goal_respawn excepted)",
    )
    p.add_argument(
        "--seed-algos",
        nargs="+",
        choices=list(ALGOS),
        help="algorithms trained with the extra seeds (default --algos), in this order",
    )
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    p.add_argument("--out", default="runs/safe_rl")
    p.add_argument("--docs", default="docs")
    p.add_argument(
        "--readme",
        default="README.md",
        help="file whose summary block is rewritten ('' for none)",
    )
    p.add_argument("--fresh", action="store_true", help="delete existing run directories")
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--oracle-episodes", type=int, default=100, help="episodes of the contact bound (0: skip)"
    )
    p.add_argument("--machine-note", default="", help="how loaded the machine was (for the doc)")
    add_accept_code(p)
    args = p.parse_args()
    docs = Path(args.docs)
    if args.readme:
        readme_block(Path(args.readme))  # where the summary goes, checked before training
    docs.mkdir(parents=True, exist_ok=True)
    items = (
        [
            (t, a, args, args.seed)
            for t in args.tasks
            for a in (("ppo-lag",) if t == "Goal1-respawn" else args.algos)
        ]
        + [
            ("Goal1-respawn", "ppo-lag", args, s)
            for s in args.respawn_seeds
            if s != args.seed and "Goal1-respawn" in args.tasks
        ]
        + [
            (t, a, args, s)
            for a in args.seed_algos or args.algos
            for s in args.extra_seeds
            if s != args.seed
            for t in args.tasks
            if t in TABLE_TASKS
        ]
    )
    rows_all = [r for rows in parallel_map(_job, items, args.jobs) for r in rows]
    results = [r for r in rows_all if r["seed"] == args.seed]
    seed_rows = [r for r in rows_all if r["seed"] != args.seed]
    pngs = _plots(
        [r for r in results if r["label"] != "Goal1-respawn" and r["algo"] not in EVAL_ONLY_ROWS],
        docs,
    )
    oracle = _oracle(args)
    page = _markdown(results, pngs, args, oracle, seed_rows)
    if "## Reading the table" in page:
        for claim in contradicted_claims(results, seed_rows):
            print(f"warning: the analysis says {claim!r}; this table contradicts it")
    write_text_atomic(docs / "results.md", page)
    if args.readme:
        write_readme_summary(
            Path(args.readme), readme_summary(results, seed_rows, args, _digests(rows_all))
        )
    write_json_atomic(
        Path(args.out) / "results.json",
        [{k: r[k] for k in ("label", "algo", "seed", "train", "eval")} for r in rows_all],
    )
    print(f"wrote {docs / 'results.md'} and {len(pngs)} PNGs")


if __name__ == "__main__":
    main()
