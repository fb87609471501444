"""Policies for ``crowdpilot render --policy``: ``random``, ``seek`` (scripted), run directories.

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


def seek_goal(obs: np.ndarray) -> np.ndarray:
    """Scripted Car baseline ``(B, 108) -> (B, 2)``: steer at the goal lidar's strongest bin.

    It drives forward (command 0.8) once that bin is within 0.6 rad of straight ahead. Blind
    to everything else (hazards, pedestrians): the reference "shortest path" driver.
    """
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    k = o[:, 12:28].argmax(axis=1)
    ang = ((k + 0.5) * 2 * np.pi / 16 - 0.5 * np.pi) % (2 * np.pi) - np.pi
    s = np.clip(2.0 * ang, -1, 1)
    f = np.where(np.abs(ang) < 0.6, 0.8, 0.0)
    return np.stack([np.clip(f + s, -1, 1), np.clip(f - s, -1, 1)], axis=1)


def make_policy(spec: str, env: gym.Env[Any, Any], seed: int = 0) -> Policy:
    """The policy named by ``spec`` for ``env``.

    Raises:
        ValueError: unknown policy, or a run directory no loader handles yet.
    """
    if spec == "random":
        return random_policy(env, seed)
    if spec == "seek":
        return lambda obs: seek_goal(obs)[0]
    for matches, loader in POLICY_LOADERS:
        if matches(spec):
            return loader(spec, env, seed)
    if Path(spec).is_dir():
        raise ValueError(
            f"--policy {spec!r} is a directory, but no run-directory loader is registered "
            "(crowdpilot.learning.cli registers it); use --policy random or seek"
        )
    if Path(spec).exists():
        raise ValueError(
            f"--policy {spec!r} is a file, not a run directory; give the directory that "
            "`crowdpilot train --out` wrote"
        )
    raise ValueError(
        f"unknown policy {spec!r}: not 'random' or 'seek', and no run directory of that name exists"
    )
