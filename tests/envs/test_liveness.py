from types import SimpleNamespace

import numpy as np
import pytest

from crowdpilot.navigation.liveness import StallClock


def _engine(x, steps, goal=(3.0, 0.0)):
    """A one-world stand-in with the fields the clock reads (robot at (x, 0), goal disc 0.3 m)."""
    return SimpleNamespace(
        num_envs=1,
        goal=np.array([goal]),
        robot=np.array([[x, 0.0, 0.0, 0.0, 0.0]]),
        steps=np.array([steps]),
        config=SimpleNamespace(goal_size=0.3),
    )


def test_the_clock_counts_steps_without_half_a_metre_of_progress():
    clock = StallClock()
    assert clock.update(_engine(0.0, 0))[0]  # a new episode
    for t, x in enumerate([0.1, 0.2, 0.3, 0.4], start=1):
        assert not clock.update(_engine(x, t))[0]
        assert clock.stalled[0] == t  # 0.4 m closer: not yet progress
    clock.update(_engine(0.55, 5))
    assert clock.stalled[0] == 0  # 0.55 m closer than the best (3.0 m): progress
    clock.update(_engine(0.0, 6))  # moving away does not count
    assert clock.stalled[0] == 1
    # Near the goal half the way left to its disc counts: best 2.45 m -> need 0.5 m, but
    # from 0.5 m away only (0.5 - 0.3) / 2 = 0.1 m.
    clock = StallClock()
    clock.update(_engine(2.5, 0))
    clock.update(_engine(2.62, 1))
    assert clock.stalled[0] == 0
    # A new goal restarts the record.
    assert clock.update(_engine(2.62, 2, goal=(-3.0, 0.0)))[0] and clock.stalled[0] == 0
    with pytest.raises(ValueError, match="progress_m"):
        StallClock(0.0)
