"""``crowdpilot train`` and ``crowdpilot evaluate``: the learning sub-commands.

* ``crowdpilot train TASK --algo qlearning|dqn --state cell|cell_heading_lidar --episodes N
  --seed S --out DIR`` trains on a grid task (``GridGoal0/1/2``) and writes a run directory
  (see :mod:`crowdpilot.learning.grid`); ``--reward seed|progress`` picks the reward,
  ``--resume`` continues an interrupted Q-learning run from its last checkpoint.
* ``crowdpilot evaluate DIR --episodes 200 --json`` plays the greedy policy of a run and
  prints ``success_rate``, ``collision_rate``, ``timeout_rate``, ``mean_steps_to_goal``,
  ``mean_return``, ``episodes``; the result is also saved as ``DIR/eval.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _cmd_train(args: argparse.Namespace) -> int:
    from crowdpilot.learning.grid import GridTrainConfig, train_grid

    config = GridTrainConfig(
        task=args.task,
        algo=args.algo,
        state=args.state,
        reward=args.reward,
        episodes=args.episodes,
        seed=args.seed,
    )
    metrics = train_grid(config, args.out, resume=args.resume, progress=not args.quiet)
    if not args.quiet:
        print(json.dumps(metrics, indent=2))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from crowdpilot.cli import write_json_atomic
    from crowdpilot.learning.grid import evaluate_run

    result = evaluate_run(args.run, episodes=args.episodes, seed=args.seed)
    write_json_atomic(Path(args.run) / "eval.json", result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>20}: {v}")
    return 0


def add_learning_parsers(sub: Any) -> None:
    """Add the ``train`` and ``evaluate`` sub-parsers to the ``crowdpilot`` program."""
    from crowdpilot.learning.grid import ALGOS, REWARDS, STATES

    p = sub.add_parser("train", help="train a policy on a task and write a run directory")
    p.add_argument("task", help="env id or short name, e.g. GridGoal1")
    p.add_argument("--algo", choices=ALGOS, default="qlearning", help="learning algorithm")
    p.add_argument(
        "--state",
        choices=STATES,
        default="cell",
        help="observation encoding of the grid tasks (default: cell, 400 states)",
    )
    p.add_argument(
        "--reward", choices=REWARDS, default="default", help="reward mode (default: the task's own)"
    )
    p.add_argument("--episodes", type=int, default=15_000, help="training episodes")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--out", required=True, help="run directory (created if missing)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a trained run")
    p.add_argument("run", help="run directory written by `crowdpilot train`")
    p.add_argument("--episodes", type=int, default=200, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=10_000, help="seed of the first episode")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_evaluate)
