"""The ``crowdpilot render`` sub-command: one episode of a navigation task as a GIF.

``crowdpilot render --task TASK --policy random --gif OUT.gif [--seed S] [--steps N]
[--every K] [--fps F] [--lidar]`` runs one episode (up to ``--steps`` env steps) of a
continuous navigation task (``Goal0`` .. ``Goal3``, ``Crowd`` or a full id) with the policy
named by ``--policy`` (:func:`crowdpilot.navigation.policies.make_policy`: ``random``,
``seek``; the safe-RL issue registers a loader for ``--policy RUN_DIR``), writes the GIF
atomically and prints a JSON summary (task, policy, seed, steps, return, cost, is_success,
frames, gif). Invalid input raises ``ValueError`` (printed by ``crowdpilot.cli.main``, exit
status 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from crowdpilot.files import write_gif_atomic


def cmd_render(args: argparse.Namespace) -> int:
    """Run ``crowdpilot render``; returns the exit status."""
    import gymnasium as gym
    import numpy as np

    from crowdpilot.envs import resolve_env_id
    from crowdpilot.navigation.policies import make_policy

    env_id = resolve_env_id(args.task)
    if not env_id.startswith("crowdpilot/") or "Grid" in env_id:
        raise ValueError(
            f"--task must be a continuous navigation task (Goal0-Goal3, Crowd), got {args.task!r}"
        )
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    if args.fps < 1:
        raise ValueError(f"--fps must be >= 1, got {args.fps}")
    out = Path(args.gif)
    if out.suffix.lower() != ".gif":
        raise ValueError(f"--gif must name a .gif file, got {args.gif!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id, render_mode="rgb_array", render_lidar=args.lidar)
    policy = make_policy(args.policy, env, seed=args.seed)
    obs, _ = env.reset(seed=args.seed)
    frames = [env.render()]
    ret, cost, steps, success = 0.0, 0.0, 0, False
    for _ in range(args.steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        ret += float(reward)
        cost += float(info["cost"])
        steps += 1
        success = success or bool(info["is_success"])
        if steps % args.every == 0 or terminated or truncated:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    write_gif_atomic(out, np.stack([np.asarray(f) for f in frames]), 1000.0 / args.fps)
    summary = {
        "task": env_id,
        "policy": args.policy,
        "seed": args.seed,
        "steps": steps,
        "return": ret,
        "cost": cost,
        "is_success": success,
        "frames": len(frames),
        "gif": str(out),
    }
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    return 0


def add_render_parser(sub: Any) -> None:
    """Add the ``render`` sub-parser to the ``crowdpilot`` sub-parsers ``sub``."""
    p = sub.add_parser("render", help="render an episode of a continuous navigation task as a GIF")
    p.add_argument("--task", required=True, help="Goal0, Goal1, Goal2, Goal3, Crowd (or a full id)")
    p.add_argument(
        "--policy",
        default="random",
        help="'random' (default), 'seek' (scripted goal seeker) or a run directory",
    )
    p.add_argument("--gif", required=True, help="output .gif path")
    from crowdpilot.cli import seed_int

    p.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    p.add_argument("--steps", type=int, default=250, help="max env steps (default 250)")
    p.add_argument("--every", type=int, default=2, help="keep every n-th frame (default 2)")
    p.add_argument("--fps", type=int, default=12, help="GIF frames per second (default 12)")
    p.add_argument("--lidar", action="store_true", help="draw the lidar readings")
    p.add_argument("--quiet", action="store_true", help="no summary on stdout")
    p.set_defaults(func=cmd_render)
