"""Stable-Baselines3 ``VecEnv`` over the batched engine (no per-env Python loop per step).

:class:`NavigationSB3VecEnv` steps a :class:`~crowdpilot.navigation.env.NavigationVectorEnv`
and converts its results to SB3's convention: ``dones = terminated | truncated``, per-env
``infos`` list with ``terminal_observation`` and ``TimeLimit.truncated`` for ended envs and an
``episode`` record ``{"r", "l", "t"}`` (as ``VecMonitor`` writes it), plus ``is_success`` and
``cost``. Episode returns, costs and lengths accumulate in numpy arrays; the only Python
loop runs over the envs that ended this step.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

from crowdpilot.navigation.engine import C_COST, F_GOAL, F_TERM, F_TRUNC
from crowdpilot.navigation.env import NavigationVectorEnv


class NavigationSB3VecEnv(VecEnv):
    """SB3 view of a navigation vector env.

    Args:
        env: A :class:`NavigationVectorEnv`, or a task name (``"Goal1"``) to build one.
        num_envs: Worlds when ``env`` is a task name.
        **options: Task options when ``env`` is a task name.
    """

    def __init__(self, env: NavigationVectorEnv | str, num_envs: int = 1, **options: Any) -> None:
        if isinstance(env, str):
            env = NavigationVectorEnv(num_envs=num_envs, task=env, **options)
        self.venv = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions = np.zeros((env.num_envs, 2))
        self._ep_ret = np.zeros(env.num_envs)
        self._ep_cost = np.zeros(env.num_envs)
        self._ep_len = np.zeros(env.num_envs, dtype=np.int64)
        self.step_costs = np.zeros(env.num_envs)
        self._t0 = time.time()
        self.render_mode = env.render_mode
        #: Optional :class:`~crowdpilot.navigation.shield.PredictiveShield` applied to the
        #: actions before the physics (the learner still sees its own actions).
        self.shield: Any = None

    def reset(self) -> VecEnvObs:
        """Reset all worlds (with the seeds given to :meth:`seed`, if any)."""
        seeds = self._seeds
        if any(s is not None for s in seeds):
            obs, _ = self.venv.reset(seed=[None if s is None else int(s) for s in seeds])
        else:
            obs, _ = self.venv.reset()
        self._reset_seeds()
        self._reset_options()
        self._ep_ret[:] = 0.0
        self._ep_cost[:] = 0.0
        self._ep_len[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions ``(num_envs, 2)``."""
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every world; SB3 conventions for ended episodes.

        ``self.step_costs`` ``(num_envs,)`` holds the cost indicator of the last step of every
        world, read before ended worlds are reset (safe-RL learners read it after each step).
        ``is_success`` is False in ``goal_respawn`` mode, where an episode never ends on arrival.
        """
        venv = self.venv
        e = venv.engine
        acts = self._actions if self.shield is None else self.shield.filter_engine(e, self._actions)
        e.step(acts)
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
            respawn = bool(venv.config.goal_respawn)
            for i in idx:
                infos[i] = {
                    "terminal_observation": e.obs[i].copy(),
                    "TimeLimit.truncated": bool(trunc[i] and not term[i]),
                    "is_success": bool(e.flags[i, F_GOAL]) and not respawn,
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

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """Attribute of the underlying vector env, repeated per selected env."""
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """Set an attribute on the underlying vector env."""
        setattr(self.venv, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of the underlying vector env once per selected env."""
        fn = getattr(self.venv, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """No env is wrapped by a gymnasium wrapper."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One image per world."""
        from crowdpilot.navigation.rendering import render_world

        return [render_world(self.venv.engine, i) for i in range(self.num_envs)]

    def _get_indices(self, indices: Any) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)
