"""Crowd-model speed: steps/s per model at 20, 80 and 500 agents (prints a JSON list).

Each record: {"model", "agents", "batch", "steps_per_s", "agent_steps_per_s", "mean_active",
"scenario", "groups", "steps", "cell_size"}. The scenario is the built-in `mall` (40 x 30 m,
4 groups) with every group's count and capacity set to agents / 4, an inflow that refills it,
and spawn regions widened to the group's half of the hall so that 500 people fit at t = 0
(the built-in entrance strips hold about 350). Continuum Crowds runs on its default 0.5 m grid.
The first steps (numba compilation, warm-up) are excluded from timing.

Usage: python benchmarks/bench_crowd.py [--steps 200] [--agents 20 80 500] [--batch 1024]
Targets (2-core machine): continuum 500 agents >= 50 steps/s; social force 500 >= 500 steps/s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
from bench_args import non_negative_int, positive_int

from crowdpilot.crowd.registry import MODEL_NAMES, make_model
from crowdpilot.world import Region, Scenario, load_scenario

#: Widened spawn regions per mall group (west half, east half, south and north halls), metres.
_SPAWNS = {
    "west_to_east": Region((0.3, 4.3), (17.0, 25.7)),
    "east_to_west": Region((23.0, 4.3), (39.7, 25.7)),
    "south_shops_to_north_shops": Region((12.2, 0.3), (28.0, 12.0)),
    "north_shops_to_south_shops": Region((12.0, 18.0), (28.0, 29.7)),
}


def scaled_mall(agents: int) -> Scenario:
    base = load_scenario("mall")
    per = max(1, agents // len(base.groups))
    groups = tuple(
        dataclasses.replace(
            g, count=per, max_agents=per, inflow=max(1.0, per / 20.0), spawn=_SPAWNS[g.name]
        )
        for g in base.groups
    )
    return dataclasses.replace(base, groups=groups)


def bench(model_name: str, agents: int, steps: int, batch: int | None, warmup: int = 10) -> dict:
    sc = scaled_mall(agents)
    model = make_model(model_name)
    state = model.reset(sc, np.random.default_rng(0), batch_size=batch)
    dt = sc.time_step
    for _ in range(warmup):
        state = model.step(state, dt)
    active = []
    t0 = time.perf_counter()
    for _ in range(steps):
        state = model.step(state, dt)
        active.append(float(np.mean(state.num_active)))
    wall = time.perf_counter() - t0
    mean_active = float(np.mean(active))
    worlds = batch or 1
    return {
        "model": model_name.replace("-", "_"),
        "agents": agents,
        "batch": worlds,
        "steps_per_s": steps / wall,
        "agent_steps_per_s": steps * mean_active * worlds / wall,
        "mean_active": mean_active,
        "scenario": "mall",
        "groups": len(sc.groups),
        "steps": steps,
        "cell_size": getattr(getattr(model, "config", None), "cell_size", None),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=positive_int, default=200)
    ap.add_argument("--agents", type=positive_int, nargs="+", default=[20, 80, 500])
    ap.add_argument(
        "--batch",
        type=non_negative_int,
        default=1024,
        help="batch size for batched models (0 or 1: no batched record)",
    )
    ap.add_argument("--models", nargs="+", choices=MODEL_NAMES, default=list(MODEL_NAMES))
    args = ap.parse_args()
    records = []
    for name in args.models:
        for n in args.agents:
            records.append(bench(name, n, args.steps, None))
        if make_model(name).supports_batch and args.batch > 1:
            records.append(bench(name, 20, max(20, args.steps // 10), args.batch, warmup=3))
    print(json.dumps(records, indent=2))


if __name__ == "__main__":
    main()
