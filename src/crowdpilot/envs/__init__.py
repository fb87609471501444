"""Gymnasium environments of crowdpilot, registered on ``import crowdpilot``.

======================================  ===============================================
id                                      what
======================================  ===============================================
``crowdpilot/GridGoal0-v0``             20 x 20 grid, reach the goal (sparse reward)
``crowdpilot/GridGoal1-v0``             + static obstacles drawn as pedestrians
``crowdpilot/GridGoal2-v0``             + moving pedestrians (social force crowd)
``crowdpilot/Goal0-v0``                 continuous: two-wheeled robot + goal
``crowdpilot/Goal1-v0``                 + 8 hazards and 1 pushable vase
``crowdpilot/Goal2-v0``                 + circular Gremlins
``crowdpilot/Goal3-v0``                 + Perlin-noise Gremlins
``crowdpilot/Crowd-v0``                 intersection scenario with a reactive crowd
======================================  ===============================================

The continuous tasks are documented in :mod:`crowdpilot.navigation.env`; they also have a
native vector env (``gymnasium.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``).

Short names (``GridGoal1``) resolve with :func:`resolve_env_id`.
"""

from __future__ import annotations

import gymnasium as gym

GRID_IDS = ("crowdpilot/GridGoal0-v0", "crowdpilot/GridGoal1-v0", "crowdpilot/GridGoal2-v0")
NAV_IDS = (
    "crowdpilot/Goal0-v0",
    "crowdpilot/Goal1-v0",
    "crowdpilot/Goal2-v0",
    "crowdpilot/Goal3-v0",
    "crowdpilot/Crowd-v0",
)


def register_envs() -> None:
    """Register every crowdpilot env id with Gymnasium (idempotent)."""
    specs = {
        "crowdpilot/GridGoal0-v0": {"num_obstacles": 0, "reward_mode": "sparse"},
        "crowdpilot/GridGoal1-v0": {"num_obstacles": 30, "reward_mode": "seed"},
        "crowdpilot/GridGoal2-v0": {"moving": True, "reward_mode": "seed"},
    }
    for env_id, kwargs in specs.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="crowdpilot.envs.grid:GridNavEnv",
                max_episode_steps=200,
                kwargs=kwargs,
            )
    for env_id in NAV_IDS:
        if env_id not in gym.registry:
            task = env_id.split("/")[1].split("-")[0]
            gym.register(
                id=env_id,
                entry_point="crowdpilot.navigation.env:NavigationEnv",
                vector_entry_point="crowdpilot.navigation.env:NavigationVectorEnv",
                max_episode_steps=2000 if task == "Crowd" else 1000,
                kwargs={"task": task},
            )


def resolve_env_id(name: str) -> str:
    """Map a short name (``GridGoal1``) or a full id to the registered full id.

    Raises:
        ValueError: no crowdpilot env has that name.
    """
    register_envs()
    if name in gym.registry:
        return name
    candidate = f"crowdpilot/{name}-v0"
    if candidate in gym.registry:
        return candidate
    known = sorted(k for k in gym.registry if k.startswith("crowdpilot/"))
    raise ValueError(f"unknown task {name!r}; known: {', '.join(known)}")
