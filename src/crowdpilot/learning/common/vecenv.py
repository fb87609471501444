"""A Stable-Baselines3 vector env that also exposes the per-step cost of every world.

:class:`CostSB3VecEnv` is :class:`~crowdpilot.navigation.sb3.NavigationSB3VecEnv` plus
``step_costs`` ``(num_envs,)``: the cost indicator ``info["cost"]`` of the last step of every
world, read *before* ended worlds are reset (the engine zeroes their costs on reset). Safe-RL
learners (:mod:`crowdpilot.learning.ppo_lagrangian`) read it after each ``step``; any other
VecEnv can offer the same attribute, or put ``"cost"`` into its infos.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from crowdpilot.navigation.engine import C_COST, F_GOAL, F_TERM, F_TRUNC
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.sb3 import NavigationSB3VecEnv


class CostSB3VecEnv(NavigationSB3VecEnv):
    """:class:`NavigationSB3VecEnv` with ``step_costs`` and episode success in the info.

    Args:
        env: A :class:`NavigationVectorEnv`, or a task name (``"Goal1"``) to build one.
        num_envs: Worlds when ``env`` is a task name.
        **options: Task options when ``env`` is a task name.
    """

    def __init__(self, env: NavigationVectorEnv | str, num_envs: int = 1, **options: Any) -> None:
        super().__init__(env, num_envs=num_envs, **options)
        self.step_costs = np.zeros(self.num_envs)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every world; SB3 conventions for ended episodes; costs in ``step_costs``."""
        e = self.venv.engine
        e.step(self._actions)
        rew = e.reward.astype(np.float32)
        term = e.flags[:, F_TERM].copy()
        trunc = e.flags[:, F_TRUNC].copy()
        done = term | trunc
        self.step_costs = e.costs[:, C_COST].copy()
        self._ep_ret += e.reward
        self._ep_cost += self.step_costs
        self._ep_len += 1
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done.any():
            idx = np.flatnonzero(done)
            now = round(time.time() - self._t0, 6)
            for i in idx:
                infos[i] = {
                    "terminal_observation": e.obs[i].copy(),
                    "TimeLimit.truncated": bool(trunc[i] and not term[i]),
                    "is_success": bool(e.flags[i, F_GOAL]) and not self.venv.config.goal_respawn,
                    "episode": {
                        "r": float(self._ep_ret[i]),
                        "l": int(self._ep_len[i]),
                        "t": now,
                        "cost": float(self._ep_cost[i]),
                    },
                }
            self._ep_ret[idx] = 0.0
            self._ep_cost[idx] = 0.0
            self._ep_len[idx] = 0
            e.reset_worlds(idx)
        return e.obs.copy(), rew, done, infos
