"""Tabular Q-learning with the seed's hyper-parameters (Bhargava & Bush, discrete stage).

Watkins' Q-learning on a ``Discrete`` observation space (the grid envs' flat encodings):

1. Q-table of zeros, shape ``(n_states, n_actions)``.
2. epsilon-greedy: explore with probability epsilon, else the greedy action with ties broken
   uniformly at random (``np.argmax`` would always pick action 0 on a fresh table).
3. ``Q[s, a] += lr * (r + gamma * max_a' Q[s', a'] * (1 - terminated) - Q[s, a])``; truncation
   (time limit) bootstraps, termination does not.
4. After each episode ``epsilon = max(epsilon - epsilon_decay, min_epsilon)``; once epsilon
   reaches 0 the learning rate drops to ``final_lr`` (the FrozenLake loop the seed's numbers
   come from, a widely copied ``FrozenLake-v1`` tutorial loop such as
   ``johnnycode8/gym_solutions``: lr 0.9, gamma 0.9, epsilon 1.0, decay 1e-4, lr 1e-4 once
   greedy).

Saved tables (:func:`save_qtable`) are ``.npz`` files holding the table and a JSON header with
the env id, its kwargs and the observation encoding; :func:`load_qtable` checks both and names
the problem when a file is corrupt or belongs to another env.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from crowdpilot.files import write_atomic
from crowdpilot.learning.common import load_npz

QTABLE_FORMAT = "crowdpilot.qtable/1"


@dataclass(frozen=True)
class QLearningConfig:
    """Q-learning hyper-parameters (defaults: the seed's)."""

    episodes: int = 15_000
    """Training episodes."""
    lr: float = 0.9
    """Learning rate alpha while exploring."""
    final_lr: float = 1e-4
    """Learning rate once epsilon has reached 0."""
    gamma: float = 0.9
    """Discount factor."""
    epsilon: float = 1.0
    """Initial exploration probability."""
    epsilon_decay: float = 1e-4
    """Subtracted from epsilon after every episode."""
    min_epsilon: float = 0.0
    """Floor of epsilon."""
    seed: int = 0
    """Seed of the env resets and of exploration."""

    def __post_init__(self) -> None:
        """Validate ranges; raise ValueError naming the field."""
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        for name in ("lr", "final_lr", "gamma", "epsilon", "min_epsilon"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not 0.0 <= self.epsilon_decay < float("inf"):
            raise ValueError(
                f"epsilon_decay must be a finite number >= 0, got {self.epsilon_decay}"
            )


@dataclass
class QLearningResult:
    """A trained table and its learning curve."""

    q: NDArray[np.float64]
    episode_returns: list[float] = field(default_factory=list)
    episode_success: list[bool] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    wall_time: float = 0.0


def greedy_action(q_row: NDArray[np.float64], rng: np.random.Generator) -> int:
    """Argmax of one Q-table row with uniformly random tie-breaking."""
    best = np.flatnonzero(q_row == q_row.max())
    return int(best[0] if best.size == 1 else rng.choice(best))


def train_qlearning(
    env: gym.Env[Any, Any],
    config: QLearningConfig,
    on_episode: Callable[[int, QLearningResult], None] | None = None,
    q_init: NDArray[np.float64] | None = None,
    start_episode: int = 0,
) -> QLearningResult:
    """Train a Q-table on ``env`` (``Discrete`` observations and actions).

    Args:
        env: The environment (a TimeLimit-wrapped gym env; truncation bootstraps).
        config: Hyper-parameters.
        on_episode: Called after each episode with its index and the running result.
        q_init: Table to continue from (resume); zeros if None.
        start_episode: Episodes already done (resume): epsilon continues from there.

    Returns:
        The table and per-episode returns, successes and lengths.
    """
    if not isinstance(env.observation_space, gym.spaces.Discrete):
        raise ValueError(
            f"Q-learning needs a Discrete observation space, got "
            f"{env.observation_space}; use obs_mode 'cell' or 'cell_heading_lidar'"
        )
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"Q-learning needs a Discrete action space, got {env.action_space}")
    n_s, n_a = int(env.observation_space.n), int(env.action_space.n)
    q = np.zeros((n_s, n_a)) if q_init is None else np.array(q_init, dtype=np.float64)
    if q.shape != (n_s, n_a):
        raise ValueError(f"Q-table shape {q.shape} does not match the env ({n_s}, {n_a})")
    rng = np.random.default_rng(config.seed + 7919 * start_episode)
    result = QLearningResult(q=q)
    eps = max(config.epsilon - config.epsilon_decay * start_episode, config.min_epsilon)
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=config.seed + start_episode)
    for ep in range(start_episode, config.episodes):
        if ep > start_episode:
            obs, _ = env.reset()
        lr = config.final_lr if eps <= 0.0 else config.lr
        total, steps, success = 0.0, 0, False
        s = int(obs)
        while True:
            a = int(rng.integers(n_a)) if rng.random() < eps else greedy_action(q[s], rng)
            obs, reward, terminated, truncated, info = env.step(a)
            s2 = int(obs)
            target = float(reward) + (0.0 if terminated else config.gamma * float(q[s2].max()))
            q[s, a] += lr * (target - q[s, a])
            total += float(reward)
            steps += 1
            s = s2
            if terminated or truncated:
                success = bool(info.get("is_success", False))
                break
        eps = max(eps - config.epsilon_decay, config.min_epsilon)
        result.episode_returns.append(total)
        result.episode_success.append(success)
        result.episode_lengths.append(steps)
        if on_episode is not None:
            on_episode(ep, result)
    result.wall_time = time.perf_counter() - t0
    return result


def save_qtable(
    path: str | Path,
    q: NDArray[np.float64],
    env_id: str,
    env_kwargs: dict[str, Any],
    config: QLearningConfig,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a Q-table with its env header to ``path`` atomically."""
    path = Path(path)
    header = {
        "format": QTABLE_FORMAT,
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "config": asdict(config),
        **(extra or {}),
    }
    text = np.asarray(json.dumps(header))
    write_atomic(path, lambda f: np.savez_compressed(f, q=q, header=text), "wb")
    return path


def load_qtable(
    path: str | Path,
    env_id: str | None = None,
    env: gym.Env[Any, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """Load a Q-table; check its header and, if given, that it fits ``env_id`` / ``env``.

    ``env_kwargs`` (the run config's: state, reward, actions, time limit), if given, must be
    what the table was trained with.

    Raises:
        ValueError: missing or corrupt file, unknown format, other env id or env kwargs, or
            a table whose shape does not match the env's spaces.
    """
    path = Path(path)
    arrays = load_npz(path, "Q-table file")
    try:
        q = np.asarray(arrays["q"], dtype=np.float64)
        header = json.loads(str(arrays["header"]))
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{path}: corrupt Q-table file ({exc})") from exc
    if not isinstance(header, dict):
        raise ValueError(f"{path}: corrupt Q-table file (its header is not a JSON object)")
    if header.get("format") != QTABLE_FORMAT:
        raise ValueError(f"{path}: not a crowdpilot Q-table (format {header.get('format')!r})")
    if q.ndim != 2 or not np.all(np.isfinite(q)):
        raise ValueError(f"{path}: Q-table must be a finite 2-D array, got shape {q.shape}")
    if env_id is not None and header.get("env_id") != env_id:
        raise ValueError(f"{path}: Q-table was trained on {header.get('env_id')!r}, not {env_id!r}")
    if env_kwargs is not None and "env_kwargs" in header and header["env_kwargs"] != env_kwargs:
        raise ValueError(
            f"{path}: Q-table was trained with env settings {header['env_kwargs']!r}, not the "
            f"run config's {env_kwargs!r}"
        )
    if env is not None:
        n_s = getattr(env.observation_space, "n", None)
        n_a = getattr(env.action_space, "n", None)
        if (n_s, n_a) != q.shape:
            raise ValueError(
                f"{path}: Q-table shape {q.shape} does not fit the env's spaces ({n_s}, {n_a})"
            )
    return q, header
