"""The safe-RL step convention ``(obs, reward, cost, terminated, truncated, info)``.

Safety-Gymnasium and OmniSafe return the cost as a separate value.
:class:`SafeNavigationWrapper` wraps a single env (``gymnasium.make``) or a vector env
(``gymnasium.make_vec``) and returns ``info["cost"]`` beside the reward (a float, or an array
of shape ``(num_envs,)``); ``info`` is passed through unchanged.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class SafeNavigationWrapper:
    """Give ``step`` the 6-tuple of Safety-Gymnasium / OmniSafe.

    Args:
        env: A crowdpilot navigation env (single or vector), possibly wrapped.
    """

    def __init__(self, env: gym.Env[Any, Any] | gym.vector.VectorEnv[Any, Any, Any]) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """``env.reset(**kwargs)``."""
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, Any, dict[str, Any]]:
        """``(obs, reward, cost, terminated, truncated, info)``."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        cost = info["cost"]
        if isinstance(cost, np.ndarray):
            cost = cost.astype(np.float64)
        else:
            cost = float(cost)
        return obs, reward, cost, terminated, truncated, info

    def close(self) -> None:
        """Close the wrapped env."""
        self.env.close()
