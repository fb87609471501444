"""Regenerate docs/grid_results.md: the discrete-stage table (seed reproduction and the fix).

Usage: .venv/bin/python scripts/grid_results.py [--episodes 15000] [--out runs/grid] [--fresh]

Every row is `crowdpilot train ... && crowdpilot evaluate RUN --episodes 200 --json`
(frozen greedy policy, evaluation seeds 10000-10199, disjoint from training resets). A row
whose run directory already holds a finished run with the same configuration, trained by the
same code (``code_digest`` in its ``metrics.json``, :mod:`crowdpilot.provenance`), is
evaluated again but not retrained (``--fresh`` retrains everything), so an interrupted job
continues; any other run there is moved aside (``<run>.stale<k>``) and trained again.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from crowdpilot.files import write_text_atomic
from crowdpilot.learning.grid import GridTrainConfig, evaluate_run, train_grid
from crowdpilot.provenance import code_digest, set_aside

#: The seed's lr 0.9, gamma 0.9, decay 1e-4 are the GridTrainConfig defaults.
SEED_HP: dict[str, float] = {}
FIX_HP = {"lr": 0.2, "final_lr": 0.2, "gamma": 0.95}
#: The seed's other reading of its actions ("with the direction dependent on its current
#: orientation"): every action moves; the seed's lr 0.9 is kept after epsilon reaches 0 (the
#: seed never lowers it).
RELATIVE: dict[str, Any] = {"action_mode": "relative", "final_lr": 0.9}

# (task, algo, state, reward, what, hyper-parameters, episodes or None for --episodes)
ROWS = [
    ("GridGoal0", "qlearning", "cell", "default", "seed: 400-state table", SEED_HP, None),
    ("GridGoal1", "qlearning", "cell", "default", "seed: 400-state table", SEED_HP, None),
    (
        "GridGoal1",
        "qlearning",
        "cell_lidar",
        "default",
        "seed: local-obstacle table",
        SEED_HP,
        None,
    ),
    (
        "GridGoal1",
        "qlearning",
        "goal_lidar_memory",
        "default",
        "local state, seed reward",
        SEED_HP,
        None,
    ),
    (
        "GridGoal1",
        "qlearning",
        "goal_lidar_memory",
        "progress",
        "local state, progress reward",
        SEED_HP,
        None,
    ),
    (
        "GridGoal1",
        "qlearning",
        "goal_lidar_memory",
        "progress",
        "local state, progress reward, lr 0.2, gamma 0.95",
        FIX_HP,
        20_000,
    ),
    (
        "GridGoal1",
        "qlearning",
        "cell_heading_lidar",
        "progress",
        "cell+heading+lidar, progress reward, lr 0.2, gamma 0.95",
        FIX_HP,
        20_000,
    ),
    (
        "GridGoal1",
        "dqn",
        "goal_lidar_memory",
        "progress",
        "DQN, local state, progress reward",
        {},
        -1,
    ),
    (
        "GridGoal2",
        "qlearning",
        "cell",
        "default",
        "seed: 400-state table, moving pedestrians, epsilon decay 4e-4",
        {"epsilon_decay": 4e-4},
        3_000,
    ),
    (
        "GridGoal2",
        "qlearning",
        "goal_lidar_memory",
        "progress",
        "local state, progress reward, lr 0.2, gamma 0.95, moving pedestrians, epsilon decay 4e-4",
        {**FIX_HP, "epsilon_decay": 4e-4},
        3_000,
    ),
    (
        "GridGoal0",
        "qlearning",
        "cell",
        "default",
        "seed: 400-state table, relative actions, lr 0.9 throughout",
        RELATIVE,
        None,
    ),
    (
        "GridGoal0",
        "qlearning",
        "cell",
        "default",
        "seed: 400-state table, time limit 1600",
        {"max_episode_steps": 1600},
        None,
    ),
]


def _finished(run: Path, cfg: GridTrainConfig) -> dict[str, Any] | None:
    """The stored training metrics if ``run`` holds a finished run of ``cfg`` trained by this
    code, else None. (The same code writes the same config keys, so the stored config must
    match the whole of ``cfg``.)"""
    try:
        old = json.loads((run / "config.json").read_text())
        metrics = json.loads((run / "metrics.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    new = {**asdict(cfg), "env_kwargs": cfg.env_kwargs()}
    new["task"] = old.get("task")  # stored as the full env id
    same = all(k in old and old[k] == v for k, v in new.items())
    ok = same and metrics.get("code_digest") == code_digest()
    return dict(metrics) if ok else None


EXPLANATION = """
## Reading the table

* **The 400-state table cannot solve GridGoal0 with turn-in-place actions.** A table indexed
  by the cell alone gives one greedy action per cell. Turning leaves the robot in the same
  cell, so the same action repeats and the robot spins there; the only paths it can follow
  are straight lines along its start heading, and the goal (the far corner) is not on one.
  A longer time limit does not help (the 1,600-step row: the table sees the goal from the
  second episode on, yet its greedy policy still spins), so it is a property of the state,
  not of exploration.
* **It does solve GridGoal0 when every action moves** (`--action-mode relative`: turn, then
  step; the seed's own wording is "turn left, turn right, turn backwards, and move forward,
  with the direction dependent on its current orientation"). The table is still not Markov
  (what "left" does depends on the unobserved heading), but from the fixed start the greedy
  policy visits each cell with one heading, so a cell-indexed policy can encode a path. It
  needs the seed's learning rate 0.9 to the end: with our default of 1e-4 once epsilon
  reaches 0, the frozen greedy policy of 2 seeds out of 5 loops (with a 400-step limit; the
  online agent, still updating, escapes its loops, the frozen table cannot), and seed 0 with
  the 200-step limit did not converge even online. With lr 0.9 throughout it succeeds in
  every evaluation episode for each of seeds 0-4 at the default 200-step limit (seed 0 in
  the table; `crowdpilot train GridGoal0 --action-mode relative --final-lr 0.9 --seed S`).
  The default env keeps turn-in-place actions, which the issue's invariants assume.
* **GridGoal1 with the seed's reward has a stay-put trap.** The proximity penalty (-0.5 per
  step whenever a ray sees an obstacle or wall within one cell) and -10 per collision make
  the cells near the start, where the walls are, cost the same whether the robot advances
  or spins, and with gamma 0.9 the +50 goal bonus 38 moves away is worth 0.9^38 * 50 = 0.9.
  Every table trained on it ends with success 0-1 %, even the local state below, which
  reached rolling success 0.9 while it still explored.
* **The fix.** A local state, `goal_lidar_memory`: the goal's bearing relative to the
  heading (8 sectors), the four near-obstacle bits of the lidar, and the previous action
  (the one bit of memory that tells a turn back from a first turn, since the rays do not
  see the cells left and right of the robot); the `progress` reward (distance reduction,
  +50 at the goal, -10 per collision, -0.1 per step, no proximity penalty, so spinning always
  costs); and a learning rate that averages over random layouts (0.2 instead of 0.9, which
  tracks the last sample), gamma 0.95.
* **The cell + heading + lidar table** (25,600 states) learns a good *online* behaviour
  (train success 0.74) but its frozen greedy policy loops (0.29): the same state stands for
  layouts that need different actions (perceptual aliasing), and only the online updates
  broke the loops during training.
* **DQN** (SB3, one-hot local state, 128-128 MLP, epsilon decaying linearly over the first
  50,000 env steps) learns in far fewer episodes than the table (rolling training success 0.9
  after about 200 episodes), but its greedy policy fluctuates from one update to the next, so
  the run keeps the parameters with the best greedy success on 50 validation layouts (seeds
  50000+, checked every 20,000 env steps; the evaluation seeds are 10000+). Each episode costs
  more wall time than the table's (a gradient step every 4 env steps; the wall times here were
  measured on a machine shared with other jobs). Training is deterministic here (two runs give
  the same returns), but the row is not reproducible across set-ups: commit beddd12's doc
  reports 0.93, and that commit's code gives 0.86 on this machine, with the same seed, so read
  the DQN row as one sample of its spread. Seeds 1-3 (`crowdpilot train GridGoal1 --algo dqn
  --state goal_lidar_memory --reward progress --episodes 3000 --seed S --out RUN`, then
  `crowdpilot evaluate RUN --episodes 200 --json`; session 12, not rerun by this script) give
  0.94, 0.91 and 0.885 success, no collisions: with the row's 0.86, a mean of 0.90 over four
  seeds.
* **GridGoal2** (the same grid with the `crossing` crowd walking through it, social force, the
  robot seen by the crowd; 0.5 s of crowd motion per env step, in three sub-steps of at most
  one pedestrian radius each, makes an env step about 90x slower than GridGoal1's (0.73
  against 0.008 ms, measured side by side), so these rows use 3,000 episodes and an epsilon
  decay of 4e-4 per episode, greedy for the last 500): the seed's table fails as on GridGoal1,
  while the local state with the progress reward reaches the goal in every evaluation episode.
  Its collision rate is not 0 (episodes with at least one contact with a moving pedestrian),
  which the static GridGoal1 cannot show: its state says where obstacles are now, not where
  pedestrians are going.
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=15_000)
    ap.add_argument("--dqn-episodes", type=int, default=3_000)
    ap.add_argument("--out", default="runs/grid")
    ap.add_argument("--doc", default="docs/grid_results.md")
    ap.add_argument("--fresh", action="store_true", help="retrain rows that already finished")
    args = ap.parse_args()
    lines = [
        "# Discrete grid navigation: the seed's Q-tables and the fix",
        "",
        "Generated by `.venv/bin/python scripts/grid_results.py` "
        f"(`--episodes {args.episodes} --dqn-episodes {args.dqn_episodes}`). Each row trains with",
        "`crowdpilot train TASK --algo A --state S --reward R --episodes N --seed 0 --out RUN`",
        "(plus `--lr 0.2 --final-lr 0.2 --gamma 0.95`, `--action-mode relative --final-lr 0.9`,",
        "`--epsilon-decay 4e-4` or `--max-episode-steps 1600` where the row says so) and",
        "evaluates the frozen greedy policy with `crowdpilot evaluate RUN --episodes 200 --json`.",
        "Q-learning uses the seed's hyper-parameters (lr 0.9, gamma 0.9, epsilon 1 decaying 1e-4",
        "per episode) unless the row says otherwise. `train success` is the success rate of the",
        "learning agent over its last 1000 training episodes (still updating its table).",
        "",
        "| task | algo | state | reward | what | episodes | wall s | train success | "
        "eval success | collision rate | mean steps |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    rows: list[tuple[str, str]] = []  # (task, table line); run dirs keep the ROWS index
    for i, (task, algo, state, reward, what, hp, episodes) in enumerate(ROWS):
        eps = args.dqn_episodes if episodes == -1 else (episodes or args.episodes)
        run = Path(args.out) / f"{i}_{task}_{algo}_{state}_{reward}"
        cfg = GridTrainConfig(task=task, algo=algo, state=state, reward=reward, episodes=eps, **hp)
        m = None if args.fresh else _finished(run, cfg)
        if m is None:
            if run.exists():
                print(f"{run}: not a finished run of this config and code; moved to "
                      f"{set_aside(run)}")  # fmt: skip
            m = train_grid(cfg, run, progress=True)
        e = evaluate_run(run, episodes=200)
        steps = "-" if e["mean_steps_to_goal"] is None else f"{e['mean_steps_to_goal']:.1f}"
        rows.append(
            (
                task,
                f"| {task} | {algo} | {state} | {reward} | {what} | {m['episodes']} | "
                f"{m['wall_time_s']:.0f} | {m['train_success_last_1000']:.2f} | "
                f"{e['success_rate']:.2f} | {e['collision_rate']:.2f} | {steps} |",
            )
        )
        print(json.dumps({"row": what, **m, **e}))
    lines += [line for _, line in sorted(rows, key=lambda r: r[0])]  # stable: by task
    lines += ["", *EXPLANATION.strip("\n").splitlines()]
    write_text_atomic(args.doc, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
