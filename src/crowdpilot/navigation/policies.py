"""Policies for ``crowdpilot render --policy``: ``random`` now, trained runs later.

Extension point: :data:`POLICY_LOADERS` maps a predicate on the ``--policy`` string to a
loader ``(spec, env, seed) -> Policy``. The safe-RL issue registers a loader for run
directories (``--policy RUN_DIR``) with :func:`register_policy_loader`; until then a
directory raises a clear ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

#: A policy maps an observation ``(108,)`` to an action ``(2,)``.
Policy = Callable[[np.ndarray], np.ndarray]
Loader = Callable[[str, gym.Env[Any, Any], int], Policy]

#: ``(matches(spec), loader)`` pairs, tried in order after the built-in names.
POLICY_LOADERS: list[tuple[Callable[[str], bool], Loader]] = []


def register_policy_loader(matches: Callable[[str], bool], loader: Loader) -> None:
    """Add a loader for ``--policy`` values ``matches`` accepts (e.g. run directories)."""
    POLICY_LOADERS.insert(0, (matches, loader))


def random_policy(env: gym.Env[Any, Any], seed: int) -> Policy:
    """Uniform random actions from the env's action space, seeded."""
    space = env.action_space
    space.seed(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(space.sample())

    return act


def make_policy(spec: str, env: gym.Env[Any, Any], seed: int = 0) -> Policy:
    """The policy named by ``spec`` for ``env``.

    Raises:
        ValueError: unknown policy, or a run directory no loader handles yet.
    """
    if spec == "random":
        return random_policy(env, seed)
    for matches, loader in POLICY_LOADERS:
        if matches(spec):
            return loader(spec, env, seed)
    if Path(spec).is_dir():
        raise ValueError(
            f"--policy {spec!r} is a directory, but loading trained policies from a run "
            "directory is not available yet; use --policy random"
        )
    raise ValueError(f"unknown policy {spec!r}; use 'random' (or a run directory, later)")
