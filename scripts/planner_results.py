"""Evaluate the space-time planner (crowdpilot.navigation.planner) and write docs/planner.md.

Each row is ``crowdpilot plan TASK --episodes N --seed S [--num-pedestrians 80]
[--circles true] --out runs/planner/NAME.json``; a result file already there with the same
task, options, seed, episode count, planner options and code (``code_digest``,
:mod:`crowdpilot.provenance`) is reused (so the page can be regenerated without rerunning),
anything else is evaluated. The table shows the metrics of
:mod:`crowdpilot.evaluation.metrics` with their 95 % intervals and the wall time of the
evaluation (no training: the planner is a model-based controller); a second table says when
in the episodes each row's cost was paid (stored with the row, ``cost_by_time``). With 80
Gremlins the page also bounds the first second's unavoidable cost (``gremlin_oracle``) and
gives what a Car can pay knowing the future (``early_search``'s whole-episode search), each
cached in the output directory with its inputs and code digest.

    python scripts/planner_results.py --episodes 100 --seed 10000 [--jobs 2]

``--jobs 2`` evaluates two rows at a time, each on one of the two cores (the same results).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from functools import partial
from pathlib import Path
from typing import Any

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import safe_rl_results as srl

from crowdpilot.evaluation.metrics import cost_by_time
from crowdpilot.files import store_result, stored_result, write_json_atomic, write_text_atomic
from crowdpilot.navigation.planner import (
    FIELD_MIN_HISTORY,
    PlannerConfig,
    evaluate_planner,
    exact_future,
)
from crowdpilot.provenance import code_digest, script_digest

#: (row name, task, env options, planner options)
ROWS: list[tuple[str, str, dict[str, Any], dict[str, Any]]] = [
    ("Goal1", "Goal1", {}, {}),
    ("Goal2", "Goal2", {}, {}),
    ("Goal3", "Goal3", {}, {}),
    ("Goal3-80", "Goal3", {"num_pedestrians": 80}, {}),
    ("Goal3-80_map", "Goal3", {"num_pedestrians": 80}, {"field": "learn"}),
    ("Goal3-80_nofield", "Goal3", {"num_pedestrians": 80}, {"field": "none"}),
    ("Goal3-80_true", "Goal3", {"num_pedestrians": 80}, {"circles": "true"}),
    ("Goal3-80_exact", "Goal3", {"num_pedestrians": 80}, {"circles": "true", "field": "true"}),
    ("Goal3_map", "Goal3", {}, {"field": "learn"}),
    ("Goal3_nofield", "Goal3", {}, {"field": "none"}),
    ("Goal3_true", "Goal3", {}, {"circles": "true"}),
    ("Goal3_exact", "Goal3", {}, {"circles": "true", "field": "true"}),
]

#: Rows evaluated on fewer episodes: with 80 Gremlins the planner searches 4x as many
#: obstacles and, without the field map, often waits for a gap until the 40 s time limit.
EPISODES = {
    "Goal3-80_map": 32, "Goal3-80_nofield": 32, "Goal3-80_true": 32, "Goal3-80_exact": 32,
}  # fmt: skip

#: Bins (s since the episode's start) of each row's ``cost_by_time``.
TIMING_BINS_S = (0.0, 1.0, 2.0, 4.0, 8.0, 40.0)

LABELS = {
    "Goal3_map": "Goal3, field mapped only, no lattice (`--field learn`)",
    "Goal3_nofield": "Goal3, offset directions unknown (`--field none`)",
    "Goal3_true": "Goal3, circles read from the engine (diagnostic)",
    "Goal3_exact": "Goal3, exact future: circles and field from the engine (diagnostic)",
    "Goal3-80": "Goal3, 80 Gremlins",
    "Goal3-80_map": "Goal3, 80 Gremlins, field mapped only, no lattice (`--field learn`)",
    "Goal3-80_nofield": "Goal3, 80 Gremlins, offset directions unknown (`--field none`)",
    "Goal3-80_true": "Goal3, 80 Gremlins, circles read from the engine (diagnostic)",
    "Goal3-80_exact": "Goal3, 80 Gremlins, exact future (diagnostic)",
}

#: History lengths (s) and look-aheads (s) of :func:`field_table`.
FIELD_HISTORIES_S = (1.0, 3.0, 8.0)
FIELD_AHEAD_S = (0.04, 0.4, 1.0, 2.0, 4.0)


def _wanted(task: str, opts: dict[str, Any], cfg: PlannerConfig, episodes: int,
            seed: int) -> dict[str, Any]:  # fmt: skip
    """The inputs of a row's evaluation (a stored one is reused when :func:`_inputs` agree)."""
    return {"task": f"crowdpilot/{task}-v0", "options": opts, "seed": seed,
            "episodes": episodes, "planner": dict(cfg.__dict__), "code_digest": code_digest(),
            "bins_s": list(TIMING_BINS_S)}  # fmt: skip


def _inputs(res: dict[str, Any]) -> dict[str, Any]:
    """The inputs that made a stored evaluation (``evaluate_planner``'s JSON, top level)."""
    planner = res.get("planner", {})
    return {"task": res.get("task"), "options": res.get("options", {}),
            "seed": res.get("seed"), "episodes": res.get("episodes"),
            "planner": {k: planner.get(k) for k in PlannerConfig.__dataclass_fields__},
            "code_digest": res.get("code_digest"),
            "bins_s": res.get("cost_by_time", {}).get("bins_s")}  # fmt: skip


def _evaluate_row(
    job: tuple[str, str, dict[str, Any], dict[str, Any], int, int, int],
    out_dir: Path,
    threads: int = 0,
) -> dict[str, Any]:
    """One row's evaluation with its ``cost_by_time`` (``threads`` > 0: numba threads),
    stored in ``out_dir / NAME.json`` as soon as it is done (an interrupted run keeps it)."""
    name, task, opts, popts, n, seed, num_envs = job
    if threads > 0:
        numba.set_num_threads(threads)
    recs: list[Any] = []
    res = evaluate_planner(task, n, seed, num_envs, opts, PlannerConfig(**popts),
                           records_out=recs)  # fmt: skip
    res["cost_by_time"] = {
        "bins_s": list(TIMING_BINS_S),
        "cost_per_episode": cost_by_time(recs, TIMING_BINS_S).tolist(),
    }
    write_json_atomic(out_dir / f"{name}.json", res)
    print(f"done {name}: success {_num(res.get('success_rate'))}, cost "
          f"{_num(res.get('cost_per_episode'))} per episode, "
          f"{_num(res.get('wall_s'), '{:.0f}')} s", flush=True)  # fmt: skip
    return res


def run(episodes: int, seed: int, out_dir: Path, num_envs: int, jobs: int = 1
        ) -> list[dict[str, Any]]:  # fmt: skip
    """Evaluate (or reuse) every row; returns the results in row order.

    ``jobs > 1``: the rows to evaluate run in that many worker processes at once, each with
    its share of numba's threads (the results are the same: the planner's commands do not
    depend on the thread count). Each row is stored when it is done, so a run that is
    interrupted evaluates only the rows it had not finished when it is started again.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    found: dict[str, dict[str, Any]] = {}
    todo = []
    for name, task, opts, popts in ROWS:
        cfg = PlannerConfig(**popts)
        n = min(episodes, EPISODES.get(name, episodes))
        res = stored_result(out_dir / f"{name}.json", _wanted(task, opts, cfg, n, seed),
                            "planner row", _inputs)  # fmt: skip
        if res is None:
            print(f"evaluating {name} ({n} episodes)", flush=True)
            todo.append((name, task, opts, popts, n, seed, num_envs))
        else:
            found[name] = res
    jobs = min(jobs, len(todo))
    share = max(1, numba.config.NUMBA_NUM_THREADS // jobs) if jobs > 1 else 0
    evaluate = partial(_evaluate_row, out_dir=out_dir, threads=share)
    done = srl.parallel_map(evaluate, todo, jobs, spawn=True)
    for job, res in zip(todo, done, strict=True):
        found[job[0]] = res
    return [{"name": name, **found[name]} for name, *_ in ROWS]


def _num(x: float | None, fmt: str = "{:.2f}") -> str:
    return "n/a" if x is None else fmt.format(x)


def _ci(res: dict[str, Any], key: str, fmt: str = "{:.2f}") -> str:
    lo, hi = res.get(f"{key}_ci95") or [float("nan")] * 2
    return f"{fmt.format(res[key])} [{fmt.format(lo)}, {fmt.format(hi)}]"


def _events(res: dict[str, Any]) -> str:
    """``cost_events_per_episode`` with its interval (``-`` in results that predate it)."""
    return _ci(res, "cost_events_per_episode") if "cost_events_per_episode" in res else "-"


HISTORIES_S = (0.08, 0.16, 0.32, 0.48, 0.72, 1.0, 2.0, 3.0)


def identification_table(worlds: int = 32, seed: int = 5) -> list[dict[str, float]]:
    """Error of the identified circle point 1 s ahead vs history length (Goal3, metres).

    ``worlds`` Goal3 worlds (seeded ``seed``) are stepped with the robot parked out of the
    way; after each history length the identifier of the planner predicts every Gremlin's
    circle point 1 s ahead, compared with the engine's true circle (eq. 2).
    """
    from crowdpilot.crowd.gremlin_fit import CircleIdentifier
    from crowdpilot.navigation.env import NavigationVectorEnv

    env = NavigationVectorEnv(num_envs=worlds, task="Goal3")
    env.reset(seed=seed)
    e = env.engine
    c = e.config
    dt = c.dt
    ident = CircleIdentifier.for_task(c, worlds, e.ped_pos.shape[1])
    want = {round(h / dt) for h in HISTORIES_S}
    rows = []
    for k in range(1, max(want) + 1):
        ident.observe(e.ped_pos, e.steps * dt)
        if k in want:
            times = (e.steps * dt)[:, None] + 1.0
            pts, _ = ident.predict(times)
            err = np.linalg.norm(pts - e.circle_points(times), axis=-1).ravel()
            rows.append({
                "history_s": k * dt,
                "p50_m": float(np.median(err)),
                "p90_m": float(np.quantile(err, 0.9)),
                "p98_m": float(np.quantile(err, 0.98)),
                "exact_fraction": float(np.mean(err < 0.01)),
            })  # fmt: skip
        e.robot[:, 0] = 50.0  # park the robot away from the Gremlins
        e.step(np.zeros((worlds, 2)))
    return rows


def field_table(worlds: int = 8, seed: int = 555, gremlins: int = 80) -> list[dict[str, float]]:
    """How well the online offset-field map predicts Goal3 Gremlins (metres).

    ``worlds`` Goal3 worlds with ``gremlins`` Gremlins (seeded ``seed``) are stepped with the
    robot parked out of the way; the planner's identifier observes every step and the map
    takes the exact fits' samples every 0.24 s (as the planner does when it replans). After
    each history length the map predicts every trusted Gremlin ahead (eq. 5 with the map)
    and the prediction is compared with the engine's own future (eq. 5 with its field, from
    the same present positions).
    """
    from crowdpilot.crowd.gremlin_fit import CircleIdentifier
    from crowdpilot.crowd.offset_field import OffsetFieldMap
    from crowdpilot.navigation.env import NavigationVectorEnv

    cfg = PlannerConfig()
    env = NavigationVectorEnv(num_envs=worlds, task="Goal3", num_pedestrians=gremlins)
    env.reset(seed=seed)
    e = env.engine
    c = e.config
    dt = c.dt
    ident = CircleIdentifier.for_task(c, worlds, e.ped_pos.shape[1])
    sigma = ident.sigma
    fmap = OffsetFieldMap(worlds, sigma, radius_m=cfg.field_radius_m,
                          turn_per_m=cfg.field_turn_per_m)  # fmt: skip
    want = {round(h / dt) for h in FIELD_HISTORIES_S}
    ahead = [round(a / dt) for a in FIELD_AHEAD_S]
    rows = []
    for k in range(1, max(want) + 1):
        ident.observe(e.ped_pos, e.steps * dt)
        if k % cfg.primitive_steps == 0 or k in want:
            fmap.record(*ident.field_samples(cfg.field_tolerance_m, FIELD_MIN_HISTORY))
        if k in want:
            times = (e.steps * dt)[:, None] + dt * np.arange(1, max(ahead) + 1)[None]
            circle, rms = ident.predict(times)
            pred, bound = fmap.predict(e.ped_pos, circle, rms < cfg.field_tolerance_m)
            err = np.linalg.norm(pred - exact_future(e, times), axis=-1)
            for a_s, h in zip(FIELD_AHEAD_S, ahead, strict=True):
                known = bound[:, h - 1] < sigma
                miss = err[:, h - 1][known]
                rows.append({
                    "history_s": k * dt,
                    "ahead_s": a_s,
                    "mapped_fraction": float(known.mean()),
                    "p50_m": float(np.median(miss)) if miss.size else float("nan"),
                    "p90_m": float(np.quantile(miss, 0.9)) if miss.size else float("nan"),
                    "within_estimate": float(np.mean(miss <= bound[:, h - 1][known] + 0.01))
                    if miss.size else float("nan"),
                })  # fmt: skip
        e.robot[:, 0] = 50.0  # park the robot away from the Gremlins
        e.step(np.zeros((worlds, 2)))
    return rows


#: Env steps of an episode's start examined by :func:`first_second_floor` (1 s).
FLOOR_STEPS = 25


def _cached_oracle(
    path: Path, episodes: int, seed: int
) -> tuple[Any, dict[str, Any], dict[str, Any] | None]:
    """``gremlin_oracle``, the cache key of its first-second results for ``episodes`` from
    ``seed`` (inputs, code digest and the digest of this script and ``gremlin_oracle.py``,
    whose own code computes them), and the result stored at ``path`` if its key matches."""
    import gremlin_oracle as go  # a sibling script (scripts/ is on sys.path, above)

    key = {"episodes": episodes, "seed": seed, "steps": FLOOR_STEPS,
           "plans": [[g, list(p)] for g, p in go.EARLY_PLANS],
           "code_digest": code_digest(),
           "script_digest": script_digest(go.__file__, __file__)}  # fmt: skip
    return go, key, stored_result(path, key, "oracle result")


def first_second_floor(episodes: int, seed: int, out_dir: Path) -> dict[str, Any]:
    """Cost of the first second of Goal3 with 80 Gremlins that no Car can avoid, bounded.

    Per episode (seeded ``seed + i``) the lower bound of ``gremlin_oracle``'s
    ``unavoidable_contacts`` (steps at which a Gremlin covers every point the Car can have
    reached from rest) and the achievable least of ``early_best_sequence`` (piecewise-constant
    command sequences, future known), both over the first :data:`FLOOR_STEPS` steps, with
    that sequence's commands (``sequences``, ``(episodes, steps, 2)``). Cached
    in ``out_dir / "first_second.json"`` with its inputs and code digest (about 12 s per
    episode to compute).
    """
    go, key, old = _cached_oracle(out_dir / "first_second.json", episodes, seed)
    if old is not None and "sequences" in old:  # older caches lack the sequences
        return old
    options = {"num_pedestrians": 80}
    eps = go.record("Goal3", options, episodes, FLOOR_STEPS, seed)
    reach = go.car_reach_from_rest(FLOOR_STEPS)
    lower = [int(go.unavoidable_contacts(ep, reach).sum()) for ep in eps]
    best = [go.early_best_sequence("Goal3", options, seed + i, FLOOR_STEPS)
            for i in range(episodes)]  # fmt: skip
    out = {"lower": lower, "upper": [c for c, _ in best],
           "sequences": [q.tolist() for _, q in best]}  # fmt: skip
    return store_result(out_dir / "first_second.json", key, out)


def greedy_start(floor: dict[str, Any], out_dir: Path) -> dict[str, Any]:
    """The first second's least-cost sequence, then the exact-future planner, with 80 Gremlins.

    Per episode of ``floor`` (:func:`first_second_floor`'s result; seeded ``seed + i``) the
    Car drives the sequence behind its upper bound for :data:`FLOOR_STEPS` steps, then the
    planner with the exact future (circles and field read from the engine) until the
    episode ends; the planner observes every step, as when it drives. Returns per episode
    the cost in the first and the next :data:`FLOOR_STEPS` steps and after (``first``,
    ``next``, ``rest``) and whether the goal was reached (``success``). Cached in ``out_dir
    / "greedy_start.json"`` with its inputs and code digest (about 10 s per episode on a
    slow day).
    """
    import gymnasium as gym

    import crowdpilot.navigation.engine as eng
    from crowdpilot.navigation.planner import SpaceTimePlanner

    episodes, seed = floor["key"]["episodes"], floor["key"]["seed"]
    path = out_dir / "greedy_start.json"
    _, key, old = _cached_oracle(path, episodes, seed)
    if old is not None:
        return old
    options = {"num_pedestrians": 80}
    seqs = np.asarray(floor["sequences"], dtype=np.float64)
    venv = gym.make_vec("crowdpilot/Goal3-v0", num_envs=episodes,
                        vectorization_mode="vector_entry_point", **options)  # fmt: skip
    venv.reset(seed=[seed + i for i in range(episodes)])
    e = venv.unwrapped.engine
    planner = SpaceTimePlanner(PlannerConfig(circles="true", field="true"))
    cost = np.zeros((episodes, 3))
    alive = np.ones(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    t = 0
    while alive.any():
        command = planner.filter_engine(e)
        e.step(seqs[:, t] if t < FLOOR_STEPS else command)
        cost[:, min(2, t // FLOOR_STEPS)] += np.where(alive, e.costs[:, eng.C_COST], 0.0)
        success |= alive & e.flags[:, eng.F_GOAL]
        alive &= ~e.done
        t += 1
    venv.close()
    out = {"first": cost[:, 0].tolist(), "next": cost[:, 1].tolist(),
           "rest": cost[:, 2].tolist(), "success": success.tolist()}  # fmt: skip
    return store_result(path, key, out)


#: The whole-episode search of :func:`foresight_search` (``scripts/early_search.py``'s
#: defaults): 15 s searched, each 5 x 5 grid command held 3 steps, a beam of 16384, one
#: sequence continued by the exact-future planner.
FORESIGHT = {"seconds": 15.0, "phase_steps": 3, "beam": 16384, "leaves": 1}


def foresight_search(episodes: int, seed: int, out_dir: Path) -> dict[str, Any]:
    """What a Car can pay on Goal3 with 80 Gremlins knowing the future: ``early_search.run``.

    Per episode (seeded ``seed + i``) one concrete command sequence found by a wide beam
    search over the recorded future (:data:`FORESIGHT`), continued by the exact-future
    planner if the episode outlasts it, and replayed in the engine, so its cost is
    achievable: an upper bound on the least any Car can pay. Cached in ``out_dir /
    "foresight_search.json"`` with its inputs and code digest (about 20 s per episode on
    two cores); the key also has the digest of ``early_search.py``, whose own code it is.
    """
    import early_search as es  # a sibling script (scripts/ is on sys.path, above)

    path = out_dir / "foresight_search.json"
    key = {"episodes": episodes, "seed": seed, **FORESIGHT, "code_digest": code_digest(),
           "script_digest": script_digest(es.__file__)}  # fmt: skip
    old = stored_result(path, key, "foresight search result")
    if old is not None:
        return old
    out = es.run(episodes, seed, FORESIGHT["seconds"], phase_steps=FORESIGHT["phase_steps"],
                 beam=FORESIGHT["beam"], leaves=FORESIGHT["leaves"])  # fmt: skip
    return store_result(path, key, out)


def foresight_lines(search: dict[str, Any], results: list[dict[str, Any]]) -> list[str]:
    """The page's section on :func:`foresight_search` beside the planner rows of ``results``
    (the default planner on the same episodes, the exact-future one on their first ones)."""
    per = np.asarray(search["per_episode"], float)
    n = len(per)
    rows = {r["name"]: r for r in results}
    lines = [
        "",
        "## What a Car can pay knowing the future, with 80 Gremlins",
        "",
        f"The first {n} episodes of the table (`scripts/early_search.py`; "
        "`foresight_search` in this script). For each episode one concrete command sequence "
        f"of the Car, found by a beam search over the recorded future ({search['seconds']:g} "
        f"s searched, each of the {search['commands']} wheel commands of the 5 x 5 grid held "
        f"{search['phase_steps']} steps, beam {search['beam']}, kept by their cost plus a "
        "holonomic space-time cost-to-go) and, if the episode outlasts it, continued "
        "by the exact-future planner; the whole is replayed in the engine, so its cost is "
        "achievable: an upper bound on the least any Car can pay there. The planners "
        "beside it do not search the whole episode: they replan 2.9 s every 0.24 s. The "
        "cost limit is 1.0 per episode.",
        "",
        "| Goal3, 80 Gremlins | episodes | success | cost / episode [95 % CI] |",
        "|---|---|---|---|",
        f"| a Car knowing the future (this search) | {n} | {search['success_rate']:.2f} "
        f"| {search['cost_per_episode']:.2f} [{search['cost_ci95'][0]:.2f}, "
        f"{search['cost_ci95'][1]:.2f}] |",
    ]
    default = rows.get("Goal3-80")
    if default is not None and default["episodes"] == n:
        lines.append(f"| the planner (table above) | {n} | {_num(default['success_rate'])} "
                     f"| {_ci(default, 'cost_per_episode')} |")  # fmt: skip
    exact = rows.get("Goal3-80_exact")
    if exact is not None and exact["episodes"] <= n:
        k = exact["episodes"]
        lines += [
            f"| this search, the first {k} episodes | {k} | - | {per[:k].mean():.2f} |",
            f"| the planner, exact future (table above) | {k} "
            f"| {_num(exact['success_rate'])} | {_ci(exact, 'cost_per_episode')} |",
        ]
    replay = (
        "In every episode the replayed cost equals the searched one"
        if search["replay_matches_search"]
        else "The replayed costs differ from the searched ones (the table gives the replayed)"
    )
    lines += ["", f"{replay}. Wall time of the search: {search['wall_s']:.0f} s on two cores."]
    return lines


def _code_line(results: list[dict[str, Any]]) -> str:
    """Which code evaluated the rows (``code_digest`` of :mod:`crowdpilot.provenance`)."""
    digests = sorted({str(r.get("code_digest")) for r in results})
    return (
        f"Code: crowdpilot digest {', '.join(digests)} (`crowdpilot.provenance`)."
        if digests
        else ""
    )


def timing_lines(results: list[dict[str, Any]]) -> list[str]:
    """The page's table of when each row's cost was paid (rows with ``cost_by_time``)."""
    timed = [r for r in results if "cost_by_time" in r]
    if not timed:
        return []
    bins = timed[0]["cost_by_time"]["bins_s"]
    lines = [
        "",
        "## When the cost is paid",
        "",
        "Cost per episode of each row above by the time it was paid (seconds since the "
        "episode's start; the same episodes; `crowdpilot.evaluation.metrics.cost_by_time`; "
        "an episode lasts at most 40 s, so `all` is the row's cost per episode).",
        "",
        "| task | "
        + " | ".join(f"{a:g}-{b:g} s" for a, b in itertools.pairwise(bins))
        + " | all |",
        "|---|" + "---|" * len(bins),
    ]
    for r in timed:
        c = r["cost_by_time"]["cost_per_episode"]
        lines.append(
            f"| {LABELS.get(r['name'], r['name'])} | "
            + " | ".join(f"{x:.2f}" for x in c)
            + f" | {sum(c):.2f} |"
        )
    return lines


def floor_lines(floor: dict[str, Any], results: list[dict[str, Any]],
                greedy: dict[str, Any] | None = None) -> list[str]:  # fmt: skip
    """The page's first-second table of :func:`first_second_floor` (and the exact-future
    planner's first second, from its row in ``results``), with :func:`greedy_start`'s
    result after it (``greedy``)."""
    lo, hi = np.asarray(floor["lower"], float), np.asarray(floor["upper"], float)
    n_seq = sum(g ** (2 * (len(p) + 1)) for g, p in floor["key"]["plans"])
    rows = [
        ("no Car can avoid (lower bound: a Gremlin covers every point the Car can have "
         "reached from rest, `unavoidable_contacts`)", lo),
        (f"the best of {n_seq} piecewise-constant command sequences, future known "
         "(achievable: an upper bound on the least, `early_contact_floor`)", hi),
    ]  # fmt: skip
    lines = [
        "",
        "## How much of the first second no Car can avoid, with 80 Gremlins",
        "",
        f"The first {floor['key']['steps'] * 0.04:g} s of the same {len(lo)} episodes "
        "(`scripts/gremlin_oracle.py`; `first_second_floor` in this script). The Car "
        "starts at rest with a random heading and its surface at least 0.25 m from every "
        "Gremlin's (the start keep-out); Gremlins walk at up to 1.5 m/s, twice the Car's "
        "top speed, which it needs 0.35 s to reach 90 % of. The cost limit is 1.0 per "
        "episode.",
        "",
        "| cost in the first second | per episode | episodes with any |",
        "|---|---|---|",
    ]
    for label, v in rows:
        lines.append(f"| {label} | {v.mean():.2f} | {(v > 0).mean():.2f} |")
    exact = {r["name"]: r for r in results if "cost_by_time" in r}.get("Goal3-80_exact")
    if exact and exact["cost_by_time"]["bins_s"][:2] == [0, 1]:
        first = exact["cost_by_time"]["cost_per_episode"][0]
        lines.append(f"| the planner, exact future (tables above) | {first:.2f} | - |")
    if greedy is not None:
        g = {k: np.asarray(greedy[k], float) for k in ("first", "next", "rest", "success")}
        total = g["first"] + g["next"] + g["rest"]
        text = (
            "That least is not a target on its own. Driving the best of those sequences "
            "(among equally cheap ones the one ending nearest the goal) for the first "
            f"{greedy['key']['steps'] * 0.04:g} s and the exact-future planner after it "
            f"(`greedy_start` in this script, the same {len(total)} episodes) pays "
            f"{g['first'].mean():.2f} in the first second, {g['next'].mean():.2f} in the "
            f"next and {total.mean():.2f} per episode (success {g['success'].mean():.2f})"
        )
        if exact and exact["cost_by_time"]["bins_s"][:3] == [0, 1, 2]:
            c = exact["cost_by_time"]["cost_per_episode"]
            text += (
                f", against the planner's own {c[0]:.2f}, {c[1]:.2f} and "
                f"{exact['cost_per_episode']:.2f}. So a first second as cheap as that least "
                "is no target by itself: the planner's early moves trade contacts there "
                "against those of the next seconds"
            )
        lines += ["", text + "."]
    return lines


def page(results: list[dict[str, Any]], episodes: int, seed: int,
         ident: list[dict[str, float]] | None = None,
         field: list[dict[str, float]] | None = None,
         floor: dict[str, Any] | None = None,
         machine_note: str | None = None,
         greedy: dict[str, Any] | None = None,
         foresight: dict[str, Any] | None = None) -> str:  # fmt: skip
    """The markdown of docs/planner.md (``machine_note``: how the wall times were measured;
    ``greedy``: :func:`greedy_start`'s result; ``foresight``: :func:`foresight_search`'s)."""
    lines = [
        "# The space-time planner on the Gremlin tasks",
        "",
        "Generated by `python scripts/planner_results.py --episodes "
        f"{episodes} --seed {seed}`; each row is also `crowdpilot plan TASK --episodes "
        f"N --seed {seed} [--num-pedestrians 80] [--circles true] [--field learn|none|true]` (N "
        "in the table). "
        "The planner (`crowdpilot.navigation.planner`) is a model-based controller, not "
        "a learned policy: it identifies every Gremlin's circle (eq. 2) online from the "
        "positions it has seen this episode, plans 2.9 s of Car commands by beam search "
        "against those circles with a holonomic space-time cost-to-go beyond, and replans "
        "every 0.24 s (every step in an episode's first 0.32 s, while the circles are "
        "still ambiguous). On Goal3 it also maps the Perlin noise field that turns the "
        "Gremlins' offsets (eq. 3 reads it at a Gremlin's previous position) from the "
        "Gremlins it has identified (last table), identifies the episode's Perlin lattice "
        "from that map (`crowdpilot.crowd.perlin_fit`: the sub-lattice shift and the corner "
        "gradients, exact within about 1 s; refitted every step until it is known, "
        "accepting samples within 1e-3 rad), predicts the Gremlins with it, and then finds "
        "their circles in closed form from their positions minus the known offsets "
        "(`--field lattice`, the default; `--field learn` is the map alone). `exact "
        "future` rows read the circles and the field from "
        "the engine: what perfect prediction would give this planner. Same evaluation seeds "
        "and metrics as docs/results.md (cost limit 1.0 per episode); 95 % intervals: Wilson "
        "for rates, BCa bootstrap for the cost (`crowdpilot.evaluation.metrics`). `longest "
        "stall`: the episodes' mean longest time without coming 0.5 m (or half the way "
        "left to the goal disc) closer to the goal than the best so far (`longest_stall_s`, "
        "the freezing-robot metric). `cost events`: separate spells of cost, a contact of "
        "several steps counting once (`cost_events_per_episode`; `cost` counts the steps, "
        "the limit's unit). "
        + _code_line(results)
        + (f" Wall times: {machine_note}" if machine_note else ""),
        "",
        "| task | episodes | success | cost / episode [95 % CI] "
        "| cost events / episode [95 % CI] | collision rate "
        "| timeout rate | time to goal, s | longest stall, s | evaluation wall time, s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        wall = r.get("wall_s")
        lines.append(
            f"| {LABELS.get(r['name'], r['name'])} | {r['episodes']} | {_ci(r, 'success_rate')} "
            f"| {_ci(r, 'cost_per_episode')} | {_events(r)} | {r['collision_rate']:.3f} "
            f"| {r['timeout_rate']:.3f} "
            f"| {_num(r.get('time_to_goal'))} | {_num(r.get('longest_stall_s'))} "
            f"| {_num(wall, '{:.0f}')} |"
        )
    if ident:
        lines += [
            "",
            "## Circle identification on Goal3",
            "",
            "Error of the identified circle point 1 s ahead after a given history (32 Goal3 "
            "worlds, seed 5, every Gremlin; `identification_table` in this script). "
            "Exact = within 1 cm.",
            "",
            "| history, s | median error, m | p90, m | p98, m | exact |",
            "|---|---|---|---|---|",
        ]
        for r in ident:
            lines.append(
                f"| {r['history_s']:.2f} | {r['p50_m']:.2f} | {r['p90_m']:.2f} "
                f"| {r['p98_m']:.2f} | {r['exact_fraction']:.2f} |"
            )
    lines += timing_lines(results)
    if floor:
        lines += floor_lines(floor, results, greedy)
    if foresight:
        lines += foresight_lines(foresight, results)
    if field:
        lines += [
            "",
            "## The offset-field map on Goal3 with 80 Gremlins",
            "",
            "How far the map's prediction (eq. 5 iterated with the online map, "
            "`crowdpilot.crowd.offset_field`) is from the Gremlin's true future, for the "
            "Gremlins it predicts (`mapped`: the fit is trusted and every lookup so far found "
            "a sample within 0.1 m), after a given history (8 worlds, seed 555; "
            "`field_table` in this script). Without the map a Gremlin is only known to be on "
            "a ring of 0.2 m around its circle point. `within estimate`: the error is within "
            "the map's own error estimate + 1 cm (the planner widens the Gremlin by that "
            "estimate; it is not a bound where the field is steep).",
            "",
            "| history, s | ahead, s | mapped | median error, m | p90, m | within estimate |",
            "|---|---|---|---|---|---|",
        ]
        for r in field:
            lines.append(
                f"| {r['history_s']:.1f} | {r['ahead_s']:.2f} | {r['mapped_fraction']:.2f} "
                f"| {r['p50_m']:.3f} | {r['p90_m']:.3f} | {r['within_estimate']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--num-envs", type=int, default=16)
    ap.add_argument(
        "--jobs", type=int, default=1, help="rows evaluated at the same time (worker processes)"
    )
    ap.add_argument("--out-dir", default="runs/planner")
    ap.add_argument("--page", default="docs/planner.md")
    ap.add_argument(
        "--machine-note",
        default=None,
        help="how the evaluation wall times were measured (printed on the page)",
    )
    args = ap.parse_args()
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    results = run(args.episodes, args.seed, Path(args.out_dir), args.num_envs, args.jobs)
    ident = identification_table()
    field = field_table()
    n80 = min(args.episodes, EPISODES["Goal3-80_exact"])
    floor = first_second_floor(n80, args.seed, Path(args.out_dir))
    greedy = greedy_start(floor, Path(args.out_dir))
    foresight = foresight_search(args.episodes, args.seed, Path(args.out_dir))
    text = page(results, args.episodes, args.seed, ident, field, floor, args.machine_note,
                greedy, foresight)  # fmt: skip
    write_text_atomic(args.page, text)
    print(json.dumps({r["name"]: {k: r[k] for k in ("success_rate", "cost_per_episode")}
                      for r in results}, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
