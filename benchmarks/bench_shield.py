"""Cost of the predictive safety shield per env step (not a test).

Prints a JSON list of records ``{"task", "num_envs", "num_pedestrians", "horizon_s",
"predictor", "env_steps_per_s_plain", "env_steps_per_s_shielded", "shield_ms_per_step"}``:
the batched engine stepped with random commands, alone and with :class:`PredictiveShield`
filtering the commands first, measured alternately in one run so the ratio is fair on a
shared machine.

Usage: ``python benchmarks/bench_shield.py [--seconds 2] [--num-envs 64] [--predictor P]``.
With ``--predictor circles|lattice`` (the Gremlins identified online) only the Gremlin tasks
are measured, Goal3 with its 20 and with 80 Gremlins.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.shield import PREDICTORS, PredictiveShield, ShieldConfig

CASES = [("Goal1", {}), ("Goal2", {}), ("Goal3", {"num_pedestrians": 80})]
#: The cases of an identifying predictor (it needs Gremlins).
IDENTIFIED_CASES = [("Goal2", {}), ("Goal3", {}), ("Goal3", {"num_pedestrians": 80})]


def _rate(venv: NavigationVectorEnv, shield: PredictiveShield | None, seconds: float) -> float:
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (16, venv.num_envs, 2))
    e = venv.engine
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = acts[n % 16]
        venv.step(a if shield is None else shield.filter_engine(e, a))
        n += 1
    return n * venv.num_envs / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--horizon", type=float, default=2.0, help="shield horizon, seconds")
    p.add_argument("--predictor", choices=PREDICTORS, default="track", help="pedestrian prediction")
    args = p.parse_args()
    out = []
    for task, kw in CASES if args.predictor == "track" else IDENTIFIED_CASES:
        venv = NavigationVectorEnv(num_envs=args.num_envs, task=task, **kw)
        venv.reset(seed=0)
        shield = PredictiveShield(ShieldConfig(horizon_s=args.horizon, predictor=args.predictor))
        _rate(venv, shield, 0.2)  # compile the kernel
        plain, shielded = [], []
        for _ in range(2):  # alternate, so both see the same machine load
            plain.append(_rate(venv, None, args.seconds / 2))
            shielded.append(_rate(venv, shield, args.seconds / 2))
        p_rate, s_rate = float(np.mean(plain)), float(np.mean(shielded))
        out.append(
            {
                "task": task,
                "num_envs": args.num_envs,
                "num_pedestrians": int(venv.engine.ped_pos.shape[1]),
                "horizon_s": args.horizon,
                "predictor": args.predictor,
                "env_steps_per_s_plain": round(p_rate),
                "env_steps_per_s_shielded": round(s_rate),
                "shield_ms_per_step": round(1e3 * args.num_envs * (1.0 / s_rate - 1.0 / p_rate), 3),
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
