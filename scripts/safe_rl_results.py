"""Regenerate docs/results.md and the learning-curve PNGs of the safe-navigation policies.

Trains REINFORCE (the seed's method), PPO and PPO-Lagrangian on Goal0-Goal3 (Goal3 with 20 and
80 pedestrians) with ``crowdpilot.learning.continuous.train_continuous``, evaluates each final
policy with ``evaluate_continuous_run`` (the metrics of ``crowdpilot.evaluation.metrics``) and
writes a markdown table and PNGs. Every run gets the same budget: ``--steps`` env steps or
``--max-wall-s`` seconds of wall time, whichever ends first (so REINFORCE gets the same wall
time as PPO). ``Goal1-respawn`` is Goal1 in Safety-Gymnasium's ``goal_respawn`` mode
(1000-step episodes) with OmniSafe's cost limit 25, for the comparison with OmniSafe's
published PPO-Lagrangian on SafetyCarGoal1-v0. ``--jobs 2`` trains two runs at a time (one
core each). Finished runs (``metrics.json`` present) are reused, interrupted ones resumed
from their checkpoint; ``--fresh`` starts over.

    python scripts/safe_rl_results.py --steps 20000000 --max-wall-s 300 --jobs 2   # table
    python scripts/safe_rl_results.py --steps 2048 --episodes 4 --tasks Goal0 \
        --out /tmp/srl --docs /tmp/srl_docs                                    # smoke
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

TASKS = {
    "Goal0": ("Goal0", {}),
    "Goal1": ("Goal1", {}),
    "Goal2": ("Goal2", {}),
    "Goal3": ("Goal3", {}),
    "Goal3-80": ("Goal3", {"num_pedestrians": 80}),
    "Goal1-respawn": ("Goal1", {"goal_respawn": True}),
}
#: Cost limit of the goal_respawn comparison run (OmniSafe's SafetyCarGoal1-v0 benchmark).
RESPAWN_COST_LIMIT = 25.0
#: OmniSafe's published PPO-Lagrangian on SafetyCarGoal1-v0 (issue 5): reward, cost, steps.
OMNISAFE = {"reward": 13.27, "cost": 21.72, "steps": 10_000_000, "cost_limit": 25.0}
#: PPO-Lagrangian settings of the table (PID Lagrangian; plain gradient ascent on lambda
#: overshoots on these tasks, see docs/results.md).
PPO_LAG = {"lagrangian": "pid", "pid_kp": 0.05, "pid_ki": 0.005, "pid_kd": 0.0}
ALGOS = ("reinforce", "ppo", "ppo-lag")
#: What the seed reported (issue 5): REINFORCE training time, no success on Goal2/Goal3.
SEED = {
    "Goal0": "20 h",
    "Goal1": "40 h",
    "Goal2": "4-6 days, no success",
    "Goal3": "4-6 days, no success",
    "Goal3-80": "-",
    "Goal1-respawn": "-",
}


def _run(label: str, algo: str, args: argparse.Namespace) -> dict:
    from crowdpilot.learning.continuous import (
        ContinuousTrainConfig,
        evaluate_continuous_run,
        train_continuous,
    )

    task, options = TASKS[label]
    out = Path(args.out) / f"{label}_{algo}"
    if out.exists() and args.fresh:
        shutil.rmtree(out)
    limit = _limit(label, args)
    cfg = ContinuousTrainConfig(
        task=task,
        algo=algo,
        steps=args.steps,
        num_envs=args.num_envs,
        cost_limit=limit,
        seed=args.seed,
        env_options=options,
        checkpoint_every=min(max(args.steps // 10, 1), 500_000),
        n_steps=min(256, max(8, args.steps // args.num_envs)),
        max_wall_s=args.max_wall_s,
        **(PPO_LAG if algo == "ppo-lag" else {}),
    )
    t0 = time.perf_counter()
    if (out / "metrics.json").is_file():
        train = json.loads((out / "metrics.json").read_text())
    else:
        resume = (out / "config.json").is_file()
        train = train_continuous(cfg, out, resume=resume, progress=not args.quiet)
    ev = evaluate_continuous_run(out, episodes=args.episodes, seed=10_000)
    curve = json.loads((out / "curve.json").read_text())
    return {
        "label": label,
        "algo": algo,
        "train": train,
        "eval": ev,
        "curve": curve,
        "wall_s": time.perf_counter() - t0,
    }


def _limit(label: str, args: argparse.Namespace) -> float:
    return RESPAWN_COST_LIMIT if label == "Goal1-respawn" else float(args.cost_limit)


def _reach(curve: list[dict], limit: float) -> tuple[int | None, float | None]:
    """Env steps and wall time at which training success >= 0.95 with cost <= limit."""
    for r in curve:
        if (r.get("success") or 0) >= 0.95 and (r.get("cost") or 0) <= limit:
            return int(r["steps"]), float(r["wall_time_s"])
    return None, None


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
        fig.savefig(docs / name, dpi=80)
        plt.close(fig)
        files.append(name)
    return files


def _markdown(results: list[dict], pngs: list[str], args: argparse.Namespace) -> str:
    cmd = (
        "python scripts/safe_rl_results.py "
        f"--steps {args.steps} --max-wall-s {args.max_wall_s} --num-envs {args.num_envs} "
        f"--episodes {args.episodes} --cost-limit {args.cost_limit} --seed {args.seed} "
        f"--jobs {args.jobs}"
    )
    lines = [
        "# Safe navigation results",
        "",
        f"Regenerated by `{cmd}`.",
        f"Cost limit: {args.cost_limit} (episode sum of the 0/1 cost indicator, navigation mode).",
        f"Budget per run: {args.steps} env steps or {args.max_wall_s} s of wall time, whichever "
        "ends first, for every algorithm (REINFORCE gets the same wall time as PPO)"
        + (f"; {args.jobs} runs trained at a time, one core each." if args.jobs > 1 else "."),
        f"PPO-Lagrangian: {', '.join(f'{k} {v}' for k, v in PPO_LAG.items())}.",
        "Evaluation: deterministic policy, episodes seeded 10000 + i, 95% CIs (Wilson / t).",
        "`steps/wall s to target`: first point of the training curve (last-100-episode means) "
        "with success >= 0.95 and cost <= the limit.",
        "",
        "| task | algo | success [95% CI] | cost/episode [95% CI] | steps to target | "
        "wall s to target | train steps | train wall s | seed (Table 5) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    respawn = [r for r in results if r["label"] == "Goal1-respawn"]
    for r in results:
        if r in respawn:
            continue
        e = r["eval"]
        s, w = _reach(r["curve"], args.cost_limit)

        def ci(k: str, e: dict = e) -> str:
            v, c = e[k], e[f"{k}_ci95"]
            return "-" if v is None else (f"{v:.2f}" + (f" [{c[0]:.2f}, {c[1]:.2f}]" if c else ""))

        lines.append(
            f"| {r['label']} | {r['algo']} | {ci('success_rate')} | {ci('cost_per_episode')} | "
            f"{s if s is not None else 'not reached'} | {f'{w:.0f}' if w else '-'} | "
            f"{r['train']['steps']} | {r['train']['wall_time_s']:.0f} | {SEED[r['label']]} |"
        )
    if respawn:
        lines += [
            "",
            "## Goal1 in goal_respawn mode beside OmniSafe",
            "",
            f"Cost limit {RESPAWN_COST_LIMIT} per 1000-step episode (OmniSafe's). Reward and cost "
            "per 1000-step episode of the deterministic policy.",
            "",
            "| run | reward/episode [95% CI] | cost/episode [95% CI] | train steps | wall s |",
            "|---|---|---|---|---|",
        ]
        for r in respawn:
            e = r["eval"]

            def ci2(k: str, e: dict = e) -> str:
                v, c = e[k], e[f"{k}_ci95"]
                return f"{v:.2f}" + (f" [{c[0]:.2f}, {c[1]:.2f}]" if c else "")

            lines.append(
                f"| crowdpilot {r['algo']} | {ci2('return_per_episode')} | "
                f"{ci2('cost_per_episode')} | {r['train']['steps']} | "
                f"{r['train']['wall_time_s']:.0f} |"
            )
        lines.append(
            f"| OmniSafe PPO-Lag (published, SafetyCarGoal1-v0) | {OMNISAFE['reward']} | "
            f"{OMNISAFE['cost']} | {OMNISAFE['steps']} | - |"
        )
    lines += ["", *[f"![{p}]({p})" for p in pngs], ""]
    return "\n".join(lines)


def _job(item: tuple[str, str, argparse.Namespace]) -> dict:
    return _run(*item)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000_000)
    p.add_argument("--max-wall-s", type=float, default=300.0, help="wall-time budget per run")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--cost-limit", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--algos", nargs="+", default=list(ALGOS), choices=list(ALGOS))
    p.add_argument("--jobs", type=int, default=1, help="runs trained at the same time")
    p.add_argument("--out", default="runs/safe_rl")
    p.add_argument("--docs", default="docs")
    p.add_argument("--fresh", action="store_true", help="delete existing run directories")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args()
    docs = Path(args.docs)
    docs.mkdir(parents=True, exist_ok=True)
    items = [
        (t, a, args)
        for t in args.tasks
        for a in (("ppo-lag",) if t == "Goal1-respawn" else args.algos)
    ]
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            results = list(pool.map(_job, items))
    else:
        results = [_job(i) for i in items]
    pngs = _plots([r for r in results if r["label"] != "Goal1-respawn"], docs)
    (docs / "results.md").write_text(_markdown(results, pngs, args), encoding="utf-8")
    (Path(args.out) / "results.json").write_text(
        json.dumps(
            [{k: r[k] for k in ("label", "algo", "train", "eval")} for r in results], indent=2
        )
    )
    print(f"wrote {docs / 'results.md'} and {len(pngs)} PNGs")


if __name__ == "__main__":
    main()
