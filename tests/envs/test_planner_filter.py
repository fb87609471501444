"""The planner-based safety filter: minimal intervention, fewer contacts, clear errors."""

import numpy as np
import pytest

from crowdpilot.evaluation.runner import record_episodes
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.planner import PRIMITIVES, SpaceTimePlanner
from crowdpilot.navigation.planner_filter import PlannerFilter
from crowdpilot.navigation.policies import seek_goal


def test_filter_keeps_every_command_where_nothing_is_in_the_way():
    plain = record_episodes("Goal0", seek_goal, 2, seed=3, num_envs=2)
    f = PlannerFilter()
    filtered = record_episodes("Goal0", seek_goal, 2, seed=3, num_envs=2, shield=f)
    assert f.checks > 0 and f.overrides == 0
    for a, b in zip(plain, filtered, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)


def test_filter_removes_a_blind_policys_gremlin_contacts():
    # seek_goal drives straight at the goal, blind to the Gremlins: episodes 10 and 11 of
    # Goal3 cost it 11 and 8 contact steps.
    plain = record_episodes("Goal3", seek_goal, 2, seed=10, num_envs=2)
    assert [float(r.costs.sum()) for r in plain] == [11.0, 8.0]
    f = PlannerFilter()
    filtered = record_episodes("Goal3", seek_goal, 2, seed=10, num_envs=2, shield=f)
    assert all(r.success for r in filtered)
    assert sum(float(r.costs.sum()) for r in filtered) <= 1.0
    assert 0.0 < f.override_rate < 0.6  # it intervenes, but the policy still drives mostly
    d = f.describe()
    assert d["filter"] == "planner" and d["planner"]["plans"] > 0


def test_forced_search_continues_the_given_command():
    env = NavigationVectorEnv(num_envs=2, task="Goal2")
    env.seed_worlds(7)
    e = env.engine
    e.reset_worlds()
    p = SpaceTimePlanner()
    due = p.observe(e)
    prepared = p._prepare(e, due)
    everyone = np.ones(2, dtype=bool)
    seq, hits = p._search(e, everyone, prepared)
    first = PRIMITIVES[seq[:, 0]]
    forced_seq, forced_hits = p._search(e, everyone, prepared, first=first)
    assert (forced_seq[:, 0] == 0).all()  # the forced layer's entry
    rest = forced_seq[:, 1:]
    assert ((rest >= -1) & (rest < len(PRIMITIVES))).all() and (rest[:, 0] >= 0).all()
    assert (forced_hits >= 0).all() and (hits >= 0).all()
    # the forced search leaves the planner's plan alone
    assert p.plans == 0 and (p.continuation == -1).all()


def test_filter_rejects_bad_commands_and_options():
    env = NavigationVectorEnv(num_envs=2, task="Goal2")
    env.seed_worlds(1)
    env.engine.reset_worlds()
    f = PlannerFilter()
    with pytest.raises(ValueError, match=r"worlds \[1\]"):
        f.filter_engine(env.engine, np.array([[0.5, 0.5], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"\(B=2, 2\)"):
        f.filter_engine(env.engine, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="tolerance"):
        PlannerFilter(tolerance=-0.1)
    with pytest.raises(ValueError, match="check_beam"):
        PlannerFilter(check_beam=0)
