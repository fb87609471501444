"""Shared fixtures and the hypothesis profile."""

import os

import numpy as np
import pytest
from hypothesis import settings

from crowdpilot.crowd.gremlin_fit import CircleIdentifier
from crowdpilot.navigation.env import NavigationVectorEnv

# Property tests draw the same examples on every run (CI must not pass or fail by luck);
# HYPOTHESIS_PROFILE=explore draws fresh random examples to hunt for new failures.
settings.register_profile("crowdpilot", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "crowdpilot"))


@pytest.fixture
def watch_gremlins():
    """``watch(task, steps, seed, worlds, final=True, **options) -> (engine, identifier)``.

    Steps a task's worlds with the robot parked out of the way while a
    :class:`CircleIdentifier` observes the Gremlins every step (and, with ``final``, once
    more after the last step, so its history ends at the engine's present).
    """

    def watch(task, steps, seed, worlds, final=True, **options):
        v = NavigationVectorEnv(num_envs=worlds, task=task, **options)
        v.reset(seed=seed)
        e = v.engine
        dt = e.config.dt
        idf = CircleIdentifier.for_task(e.config, worlds, e.ped_pos.shape[1])
        for _ in range(steps):
            idf.observe(e.ped_pos, e.steps * dt)
            e.robot[:, 0] = 50.0  # keep the robot out of the way
            e.step(np.zeros((worlds, 2)))
        if final:
            idf.observe(e.ped_pos, e.steps * dt)
        return e, idf

    return watch
