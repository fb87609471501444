"""The Stable-Baselines3 vector env the safe-RL learners train on.

:class:`CostSB3VecEnv` is :class:`~crowdpilot.navigation.sb3.NavigationSB3VecEnv`, which
exposes ``step_costs`` ``(num_envs,)``: the cost indicator ``info["cost"]`` of the last step of
every world, read *before* ended worlds are reset (the engine zeroes their costs on reset).
Safe-RL learners (:mod:`crowdpilot.learning.ppo_lagrangian`) read it after each ``step``; any
other VecEnv can offer the same attribute, or put ``"cost"`` into its infos.
"""

from __future__ import annotations

from crowdpilot.navigation.sb3 import NavigationSB3VecEnv

#: The adapter already carries ``step_costs``; kept as the learners' name for it.
CostSB3VecEnv = NavigationSB3VecEnv

__all__ = ["CostSB3VecEnv"]
