"""Cost of the online circle identification, warm-started against refitting (not a test).

Prints a JSON list of records ``{"task", "num_envs", "num_pedestrians", "history_steps",
"ms_per_fit_warm", "ms_per_fit_refit", "speedup", "kept_fraction"}``: two
:class:`~crowdpilot.crowd.gremlin_fit.CircleIdentifier` (the default warm start and
``exact_tolerance=0``, which refits every fit) observe the same Gremlins every env step and
fit after each observation, as the planner filter does; the times are over the steps after
``--warmup`` steps of history, measured in one run so the ratio is fair on a shared machine.

Usage: ``python benchmarks/bench_gremlin_fit.py [--steps 150] [--warmup 40] [--num-envs 16]``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from bench_args import non_negative_int, positive_int

from crowdpilot.crowd.gremlin_fit import CircleIdentifier
from crowdpilot.navigation.env import NavigationVectorEnv

CASES = [("Goal2", {}), ("Goal3", {}), ("Goal3", {"num_pedestrians": 80})]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=positive_int, default=150, help="env steps observed")
    p.add_argument(
        "--warmup", type=non_negative_int, default=40, help="steps before the timing starts"
    )
    p.add_argument("--num-envs", type=positive_int, default=16, help="worlds")
    args = p.parse_args()
    out = []
    for task, opts in CASES:
        venv = NavigationVectorEnv(num_envs=args.num_envs, task=task, **opts)
        venv.reset(seed=0)
        e = venv.engine
        n = e.ped_pos.shape[1]
        warm = CircleIdentifier.for_task(e.config, args.num_envs, n)
        cold = CircleIdentifier.for_task(e.config, args.num_envs, n, exact_tolerance=0.0)
        spent = {"warm": 0.0, "cold": 0.0}
        kept = []
        zero = np.zeros((args.num_envs, 2))
        for k in range(args.steps):
            for name, idf in (("warm", warm), ("cold", cold)):
                idf.observe(e.ped_pos, e.steps * e.config.dt)
                t0 = time.perf_counter()
                idf.fit_all()
                if k >= args.warmup:
                    spent[name] += time.perf_counter() - t0
            if k >= args.warmup:
                kept.append(warm.kept_fraction)
            e.robot[:, 0] = 50.0  # the robot parked away: no episode ends
            e.step(zero)
        timed = max(args.steps - args.warmup, 1)
        out.append(
            {
                "task": task,
                "num_envs": args.num_envs,
                "num_pedestrians": n,
                "history_steps": args.steps,
                "ms_per_fit_warm": 1000.0 * spent["warm"] / timed,
                "ms_per_fit_refit": 1000.0 * spent["cold"] / timed,
                "speedup": spent["cold"] / max(spent["warm"], 1e-12),
                "kept_fraction": float(np.mean(kept)) if kept else 0.0,
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
