"""Cost of the predictive safety shield per env step (not a test).

Prints a JSON list of records ``{"task", "num_envs", "num_pedestrians", "horizon_s",
"predictor", "switch_s", "recover_s", "policy", "env_steps_per_s_plain",
"env_steps_per_s_shielded", "shield_ms_per_step"}``: the batched engine stepped with random
commands, alone and with :class:`PredictiveShield` filtering the commands first, measured
alternately in one run so the ratio is fair on a shared machine.

Usage: ``python benchmarks/bench_shield.py [--seconds 2] [--num-envs 64] [--predictor P]
[--policy RUN] [--switch S] [--recover R]``. With ``--predictor circles|lattice`` (the
Gremlins identified online) only the Gremlin tasks are measured, Goal3 with its 20 and with
80 Gremlins. ``--policy RUN`` drives the robots with a trained run's deterministic policy
instead of random commands, so episodes end and restart as in training (an episode's first
steps are the identifying shield's dearest); its inference is in both rates. ``--switch`` /
``--recover`` set the shield's two-segment candidates and liveness rule
(``ShieldConfig.switch_s`` / ``recover_s``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np
from bench_args import positive_float, positive_int

from crowdpilot.learning.continuous import load_policy
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.shield import PREDICTORS, PredictiveShield, ShieldConfig

CASES = [("Goal1", {}), ("Goal2", {}), ("Goal3", {"num_pedestrians": 80})]
#: The cases of an identifying predictor (it needs Gremlins).
IDENTIFIED_CASES = [("Goal2", {}), ("Goal3", {}), ("Goal3", {"num_pedestrians": 80})]


def _rate(
    venv: NavigationVectorEnv,
    shield: PredictiveShield | None,
    seconds: float,
    policy: Callable[[np.ndarray], np.ndarray] | None = None,
) -> float:
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (16, venv.num_envs, 2))
    e = venv.engine
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a = acts[n % 16] if policy is None else policy(e.obs)
        venv.step(a if shield is None else shield.filter_engine(e, a))
        n += 1
    return n * venv.num_envs / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=positive_float, default=2.0, help="time per measurement")
    p.add_argument("--num-envs", type=positive_int, default=64)
    p.add_argument("--horizon", type=positive_float, default=2.0, help="shield horizon, seconds")
    p.add_argument("--predictor", choices=PREDICTORS, default="track", help="pedestrian prediction")
    p.add_argument("--policy", default=None, help="run directory whose policy drives the robots")
    p.add_argument("--switch", type=float, default=0.0, help="ShieldConfig.switch_s, seconds")
    p.add_argument("--recover", type=float, default=0.0, help="ShieldConfig.recover_s, seconds")
    args = p.parse_args()
    policy = None if args.policy is None else load_policy(args.policy)
    out = []
    for task, kw in CASES if args.predictor == "track" else IDENTIFIED_CASES:
        # Separate worlds for the two: an identifying shield needs every step of its worlds'
        # history (steps it did not see would look like jumps and force refits).
        venv = NavigationVectorEnv(num_envs=args.num_envs, task=task, **kw)
        venv.reset(seed=0)
        svenv = NavigationVectorEnv(num_envs=args.num_envs, task=task, **kw)
        svenv.reset(seed=0)
        config = ShieldConfig(
            horizon_s=args.horizon,
            predictor=args.predictor,
            switch_s=args.switch,
            recover_s=args.recover,
        )
        shield = PredictiveShield(config)
        _rate(svenv, shield, 0.2, policy)  # compile the kernel
        plain, shielded = [], []
        for _ in range(2):  # alternate, so both see the same machine load
            plain.append(_rate(venv, None, args.seconds / 2, policy))
            shielded.append(_rate(svenv, shield, args.seconds / 2, policy))
        p_rate, s_rate = float(np.mean(plain)), float(np.mean(shielded))
        out.append(
            {
                "task": task,
                "num_envs": args.num_envs,
                "num_pedestrians": int(venv.engine.ped_pos.shape[1]),
                "horizon_s": args.horizon,
                "predictor": args.predictor,
                "switch_s": args.switch,
                "recover_s": args.recover,
                "policy": args.policy,
                "env_steps_per_s_plain": round(p_rate),
                "env_steps_per_s_shielded": round(s_rate),
                "shield_ms_per_step": round(1e3 * args.num_envs * (1.0 / s_rate - 1.0 / p_rate), 3),
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
