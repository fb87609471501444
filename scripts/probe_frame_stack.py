"""Probe: does frame stacking (a crude form of anticipation) lower Gremlin contact on Goal2?

Trains SB3 PPO on Goal2 (64 worlds, the results table's PPO settings) for a wall-time budget,
with ``N`` stacked observations (SB3 ``VecFrameStack``; 1 = none), then plays the
deterministic policy for 100 episodes seeded from 10000 and prints JSON (cost per episode,
success rate, env steps trained).

    python scripts/probe_frame_stack.py N SECONDS      # e.g. 4 300
"""

import json
import sys
import time

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecFrameStack

from crowdpilot.learning.common.vecenv import CostSB3VecEnv

th.set_num_threads(1)
n_stack = int(sys.argv[1])
budget = float(sys.argv[2])
env = CostSB3VecEnv("Goal2", num_envs=64)
env.seed(0)
venv = VecFrameStack(env, n_stack) if n_stack > 1 else env
model = PPO(
    "MlpPolicy",
    venv,
    n_steps=256,
    batch_size=1024,
    n_epochs=10,
    seed=0,
    verbose=0,
    policy_kwargs={"net_arch": [64, 64]},
)
t0 = time.perf_counter()


class Stop(BaseCallback):
    """Stop at the wall-time budget."""

    def _on_step(self) -> bool:
        return time.perf_counter() - t0 < budget


model.learn(10**9, callback=Stop())
steps = model.num_timesteps
# evaluate: 100 episodes, deterministic
ev = CostSB3VecEnv("Goal2", num_envs=20)
ev.seed(10_000)
evs = VecFrameStack(ev, n_stack) if n_stack > 1 else ev
obs = evs.reset()
ep_cost = np.zeros(20)
costs, succ = [], []
while len(costs) < 100:
    a, _ = model.predict(obs, deterministic=True)
    obs, r, d, infos = evs.step(a)
    ep_cost += ev.step_costs
    for i in np.flatnonzero(d):
        costs.append(ep_cost[i])
        succ.append(bool(infos[i].get("is_success", False)))
        ep_cost[i] = 0
print(
    json.dumps(
        {
            "n_stack": n_stack,
            "steps": int(steps),
            "cost": float(np.mean(costs)),
            "success": float(np.mean(succ)),
        }
    )
)
