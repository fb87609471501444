"""REINFORCE exactly as the seed: a Gaussian policy updated once per episode (PyTorch).

Network (the seed's "132-100-64-32 tanh MLP", the Gymnasium REINFORCE tutorial's structure):
a shared trunk of 4 tanh hidden layers ``obs -> 132 -> 100 -> 64 -> 32`` and two separate
linear heads, the mean and the standard deviation (softplus, plus 1e-6). Actions are sampled
from ``Normal(mean, std)`` and sent unclipped (the env clips them); the log-probability sums
over the action dimensions. Update once per finished episode: returns-to-go
``G_t = r_t + gamma G_{t+1}`` (gamma 0.99), no baseline, no normalisation, loss
``-sum_t log pi(a_t | s_t) G_t``, AdamW with learning rate 1e-4.

With ``num_envs > 1`` the worlds run in one batched engine; each finished episode is one
update, its log-probabilities recomputed under the current parameters at update time (with
one world this is the seed's algorithm; with several, an episode may have been collected
with parameters a few updates older).

Files: :meth:`Reinforce.save` writes a torch state dict (policy, optimiser, step count);
:meth:`Reinforce.load` reads it with ``torch.load(weights_only=True)`` (no pickled code).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from torch import nn

from crowdpilot.learning.common import load_error_reason

#: Hidden widths of the seed's network.
SEED_HIDDEN = (132, 100, 64, 32)


class GaussianPolicy(nn.Module):
    """Shared tanh trunk with separate linear mean and softplus standard-deviation heads.

    Args:
        obs_dim: Observation length.
        act_dim: Action length.
        hidden: Hidden widths of the trunk.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = SEED_HIDDEN):
        super().__init__()
        layers: list[nn.Module] = []
        n = obs_dim
        for w in hidden:
            layers += [nn.Linear(n, w), nn.Tanh()]
            n = w
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(n, act_dim)
        self.std = nn.Linear(n, act_dim)
        self.obs_dim = obs_dim
        self.act_dim = act_dim

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Mean and standard deviation ``(N, act_dim)`` of the action distribution."""
        h = self.trunk(obs)
        return self.mean(h), nn.functional.softplus(self.std(h)) + 1e-6

    def distribution(self, obs: th.Tensor) -> th.distributions.Normal:
        """``Normal(mean, std)`` for ``obs`` ``(N, obs_dim)``."""
        mu, sd = self(obs)
        return th.distributions.Normal(mu, sd)


class Reinforce:
    """The seed's REINFORCE learner.

    Args:
        obs_dim: Observation length (108 for the navigation tasks).
        act_dim: Action length (2).
        lr: AdamW learning rate (the seed's 1e-4).
        gamma: Discount (0.99).
        seed: Torch and sampling seed.
        hidden: Trunk widths (the seed's 132-100-64-32).
    """

    def __init__(
        self,
        obs_dim: int = 108,
        act_dim: int = 2,
        lr: float = 1e-4,
        gamma: float = 0.99,
        seed: int = 0,
        hidden: tuple[int, ...] = SEED_HIDDEN,
    ) -> None:
        if lr <= 0:
            raise ValueError(f"lr must be > 0, got {lr}")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        th.manual_seed(seed)
        self.policy = GaussianPolicy(obs_dim, act_dim, tuple(hidden))
        self.optimizer = th.optim.AdamW(self.policy.parameters(), lr=lr)
        self.lr, self.gamma, self.hidden = lr, gamma, tuple(hidden)
        self.generator = th.Generator().manual_seed(seed)
        self.num_timesteps = 0
        self.updates = 0

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions ``(N, act_dim)`` for observations ``(N, obs_dim)`` (sampled or the mean)."""
        with th.no_grad():
            x = th.as_tensor(np.asarray(obs, dtype=np.float32).reshape(-1, self.policy.obs_dim))
            mu, sd = self.policy(x)
            if deterministic:
                return mu.numpy().astype(np.float64)
            eps = th.randn(mu.shape, generator=self.generator)
            return (mu + sd * eps).numpy().astype(np.float64)

    def returns_to_go(self, rewards: np.ndarray) -> np.ndarray:
        """``G_t = r_t + gamma G_{t+1}`` for one episode's rewards ``(T,)``."""
        g = np.zeros(len(rewards))
        acc = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            acc = float(rewards[t]) + self.gamma * acc
            g[t] = acc
        return g

    def update(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> float:
        """One gradient step on one episode (``(T, obs_dim)``, ``(T, act_dim)``, ``(T,)``)."""
        g = th.as_tensor(self.returns_to_go(rewards), dtype=th.float32)
        dist = self.policy.distribution(th.as_tensor(obs, dtype=th.float32))
        logp = dist.log_prob(th.as_tensor(actions, dtype=th.float32)).sum(-1)
        loss = -(logp * g).sum()
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        return float(loss.detach())

    def learn(
        self,
        env: Any,
        total_timesteps: int,
        max_episode_steps: int,
        on_step: Callable[[int, np.ndarray, list[dict[str, Any]]], bool] | None = None,
    ) -> None:
        """Train on an SB3-style VecEnv until ``num_timesteps >= total_timesteps``.

        Args:
            env: VecEnv (``reset() -> obs``, ``step(a) -> obs, rew, dones, infos``).
            total_timesteps: Target of the global env-step counter (counts all worlds).
            max_episode_steps: Upper bound of an episode's length (buffer size).
            on_step: Called after every vector step with ``(num_timesteps, dones, infos)``;
                returning False stops training.
        """
        b = env.num_envs
        obs = env.reset()
        buf_o = np.zeros((max_episode_steps + 1, b, self.policy.obs_dim), dtype=np.float32)
        buf_a = np.zeros((max_episode_steps + 1, b, self.policy.act_dim), dtype=np.float32)
        buf_r = np.zeros((max_episode_steps + 1, b))
        lens = np.zeros(b, dtype=np.int64)
        cols = np.arange(b)
        while self.num_timesteps < total_timesteps:
            act = self.act(obs)
            new_obs, rew, dones, infos = env.step(act)
            k = np.minimum(lens, max_episode_steps)
            buf_o[k, cols] = obs
            buf_a[k, cols] = act
            buf_r[k, cols] = rew
            lens += 1
            self.num_timesteps += b
            for i in np.flatnonzero(dones):
                n = int(min(lens[i], max_episode_steps + 1))
                self.update(buf_o[:n, i], buf_a[:n, i], buf_r[:n, i])
                lens[i] = 0
            obs = new_obs
            if on_step is not None and not on_step(self.num_timesteps, dones, infos):
                break

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Batched actions for evaluation (the mean by default)."""
        return self.act(obs, deterministic=deterministic)

    def save(self, path: str | Path) -> None:
        """Write policy, optimiser and counters as a torch state dict (no pickled code)."""
        th.save(
            {
                "policy": self.policy.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "num_timesteps": self.num_timesteps,
                "updates": self.updates,
                "generator": self.generator.get_state(),
                "obs_dim": self.policy.obs_dim,
                "act_dim": self.policy.act_dim,
                "hidden": list(self.hidden),
                "lr": self.lr,
                "gamma": self.gamma,
            },
            str(path),
        )

    @classmethod
    def load(cls, path: str | Path, seed: int = 0) -> Reinforce:
        """Read a file written by :meth:`save` (``weights_only=True``).

        Raises:
            ValueError: the file is missing, corrupt or not a REINFORCE checkpoint.
        """
        try:
            d = th.load(str(path), map_location="cpu", weights_only=True)
            model = cls(
                int(d["obs_dim"]),
                int(d["act_dim"]),
                lr=float(d["lr"]),
                gamma=float(d["gamma"]),
                seed=seed,
                hidden=tuple(int(w) for w in d["hidden"]),
            )
            model.policy.load_state_dict(d["policy"])
            model.optimizer.load_state_dict(d["optimizer"])
            model.generator.set_state(d["generator"])
        except (
            OSError,
            RuntimeError,
            KeyError,
            TypeError,
            EOFError,
            ValueError,
            pickle.UnpicklingError,
        ) as exc:
            raise ValueError(
                f"{path}: not a readable REINFORCE model ({load_error_reason(exc)})"
            ) from exc
        model.num_timesteps = int(d["num_timesteps"])
        model.updates = int(d["updates"])
        return model
