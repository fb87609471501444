"""Continuous safe-navigation tasks on a fast batched 2-D engine.

Modules (one concept each):

* :mod:`~crowdpilot.navigation.config`: options (:class:`NavConfig`), task presets, the fixed
  observation layout;
* :mod:`~crowdpilot.navigation.robot`: Car (differential drive) and unicycle dynamics;
* :mod:`~crowdpilot.navigation.lidar`: Safety-Gymnasium's pseudo-lidar, wall ray-casts;
* :mod:`~crowdpilot.navigation.fastmath`: polynomial sincos/atan2/Perlin for the hot loops;
* :mod:`~crowdpilot.navigation.engine`: the batched engine (state arrays ``(B, ...)``);
* :mod:`~crowdpilot.navigation.env`: Gymnasium env (B = 1 view) and native vector env;
  the design doc (spaces, rewards, costs, info keys) is its module docstring;
* :mod:`~crowdpilot.navigation.sb3`: Stable-Baselines3 ``VecEnv`` adapter;
* :mod:`~crowdpilot.navigation.safe`: the ``(obs, reward, cost, terminated, truncated, info)``
  wrapper;
* :mod:`~crowdpilot.navigation.rendering`: top-down RGB frames;
* :mod:`~crowdpilot.navigation.policies`: ``--policy`` loaders of ``crowdpilot render``.
"""

from crowdpilot.navigation.config import OBS_DIM, OBS_SLICES, TASK_PRESETS, NavConfig, task_config

NAV_TASKS = tuple(TASK_PRESETS)

__all__ = ["NAV_TASKS", "OBS_DIM", "OBS_SLICES", "TASK_PRESETS", "NavConfig", "task_config"]
