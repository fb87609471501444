"""Cost of the space-time planner per env step and per search (not a test).

Prints a JSON list of records ``{"task", "num_envs", "num_pedestrians", "beam",
"env_steps_per_s_plain", "env_steps_per_s_planned", "planner_ms_per_world_step",
"ms_per_world_search", "world_steps_measured"}``: the batched engine stepped with zero
commands, alone and driven by :class:`SpaceTimePlanner` (which searches every
``primitive_steps`` steps), measured in one run so the ratio is fair on a shared machine.
Compile time is excluded (one warm-up step).

Usage: ``python benchmarks/bench_planner.py [--seconds 5] [--num-envs 16]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from bench_args import positive_float, positive_int

from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner

CASES = [("Goal1", {}), ("Goal3", {}), ("Goal3", {"num_pedestrians": 80})]


def _rate(venv: NavigationVectorEnv, planner: SpaceTimePlanner | None, seconds: float) -> float:
    zero = np.zeros((venv.num_envs, 2))
    e = venv.engine
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(zero if planner is None else planner.filter_engine(e, zero))
        n += 1
    return n * venv.num_envs / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=positive_float, default=5.0, help="time per measurement")
    p.add_argument("--num-envs", type=positive_int, default=16, help="worlds")
    args = p.parse_args()
    out = []
    for task, opts in CASES:
        venv = NavigationVectorEnv(num_envs=args.num_envs, task=task, **opts)
        venv.reset(seed=0)
        planner = SpaceTimePlanner(PlannerConfig())
        venv.step(planner.filter_engine(venv.engine))  # compile
        plain = _rate(venv, None, args.seconds)
        searches = planner.plans
        t0 = time.perf_counter()
        planned = _rate(venv, planner, args.seconds)
        elapsed = time.perf_counter() - t0
        world_steps = planned * elapsed
        out.append(
            {
                "task": task,
                "num_envs": args.num_envs,
                "num_pedestrians": int(venv.engine.ped_pos.shape[1]),
                "beam": planner.config.beam,
                "env_steps_per_s_plain": plain,
                "env_steps_per_s_planned": planned,
                "planner_ms_per_world_step": 1000.0 * (1.0 / planned - 1.0 / plain),
                "ms_per_world_search": 1000.0 * elapsed / max(planner.plans - searches, 1),
                "world_steps_measured": world_steps,
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
