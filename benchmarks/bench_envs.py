"""Env-steps/s of the continuous navigation tasks (not a test).

Prints a JSON list of records ``{"task", "num_envs", "num_pedestrians", "env_steps_per_s",
...}``: every task at B = 1, 64, 1024 (Crowd only at 1 and 64 unless ``--full``), Goal3 also
with 80 pedestrians. Each step is the full step: dynamics, lidar for every kind,
collisions, rewards and SAME_STEP autoreset (random actions, so resets happen on arrival
and on truncation). B = 1 is measured through ``gymnasium.make(id)`` (with its wrappers),
B > 1 through ``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``.

Usage: ``python benchmarks/bench_envs.py [--seconds 2] [--full] [--only Goal3-80] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
from bench_args import positive_float, positive_int

import crowdpilot  # noqa: F401


def bench(task: str, num_envs: int, seconds: float, **kw: object) -> dict[str, object]:
    env_id = f"crowdpilot/{task}-v0"
    rng = np.random.default_rng(0)
    if num_envs == 1:
        env = gym.make(env_id, **kw)
        env.reset(seed=0)
        acts = rng.uniform(-1, 1, (4096, 2)).astype(np.float32)
        for i in range(50):  # compile / warm up
            _, _, te, tr, _ = env.step(acts[i])
            if te or tr:
                env.reset()
        n, resets = 0, 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(500):
                _, _, te, tr, _ = env.step(acts[n % 4096])
                n += 1
                if te or tr:
                    env.reset()
                    resets += 1
        dt = time.perf_counter() - t0
        npeds = int(env.unwrapped.engine.ped_pos.shape[1])
    else:
        venv = gym.make_vec(
            env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kw
        )
        venv.reset(seed=0)
        acts = rng.uniform(-1, 1, (16, num_envs, 2))
        for i in range(3):
            venv.step(acts[i])
        n, resets = 0, 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            _, _, te, tr, _ = venv.step(acts[n % 16])
            resets += int((te | tr).sum())
            n += 1
        dt = time.perf_counter() - t0
        n *= num_envs
        npeds = int(venv.unwrapped.engine.ped_pos.shape[1])
    return {
        "task": task,
        "num_envs": num_envs,
        "num_pedestrians": npeds,
        "env_steps_per_s": round(n / dt),
        "env_steps": n,
        "resets": resets,
        "seconds": round(dt, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=positive_float, default=2.0, help="time per record")
    parser.add_argument("--full", action="store_true", help="also Crowd at B = 1024")
    parser.add_argument(
        "--only", default=None, help="one record set: a task name, or Goal3-80 (80 pedestrians)"
    )
    parser.add_argument(
        "--repeat", type=positive_int, default=1, help="measure each record this often"
    )
    args = parser.parse_args()
    out = []
    for _ in range(args.repeat):
        for task in ("Goal0", "Goal1", "Goal2", "Goal3", "Crowd"):
            if args.only not in (None, task):
                continue
            for b in (1, 64, 1024):
                if task == "Crowd" and b == 1024 and not args.full:
                    continue
                out.append(bench(task, b, args.seconds))
        if args.only in (None, "Goal3-80"):
            for b in (1, 64, 1024):
                out.append(bench("Goal3", b, args.seconds, num_pedestrians=80))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
