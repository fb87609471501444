"""The planner-based safety filter: minimal intervention, fewer contacts, clear errors."""

import numpy as np
import pytest

from crowdpilot.evaluation.metrics import longest_stall
from crowdpilot.evaluation.runner import record_episodes
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.planner import PRIMITIVES, PlannerConfig, SpaceTimePlanner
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


def _start(task, worlds, seed):
    env = NavigationVectorEnv(num_envs=worlds, task=task)
    env.seed_worlds(seed)
    env.engine.reset_worlds()
    return env.engine


def test_forced_search_starts_every_sequence_with_the_given_command():
    e = _start("Goal3", 2, 7)
    p = SpaceTimePlanner()
    prepared = p._prepare(e, p.observe(e))
    everyone = np.ones(2, dtype=bool)
    seq, _ = p._search(e, everyone, prepared)
    # forcing the free plan's own first primitive finds a continuation; forcing each of two
    # different commands gives two different continuations' contacts or sequences
    forced, forced_hits = p._search(e, everyone, prepared, first=PRIMITIVES[seq[:, 0]])
    assert (forced[:, 0] == 0).all() and (forced[:, 1] >= 0).all()
    spin, spin_hits = p._search(e, everyone, prepared, first=np.tile([1.0, -1.0], (2, 1)))
    assert not (np.array_equal(spin, forced) and np.array_equal(spin_hits, forced_hits))
    assert p.plans == 0  # searching does not change the planner's plan


def test_lattice_read_later_by_its_age_equals_a_shifted_lattice():
    e = _start("Goal3", 2, 3)
    p = SpaceTimePlanner()
    prepared = p._prepare(e, p.observe(e))
    everyone = np.ones(2, dtype=bool)
    value = prepared[-2]
    u = np.tile([0.5, 0.5], (2, 1))
    fresh = p._search(e, everyone, prepared, first=u)
    for layers in (1, 2, 5):
        shifted = np.concatenate([value[:, layers:], np.repeat(value[:, -1:], layers, 1)], 1)
        age = np.full(2, layers * p.config.value_sub, dtype=np.int64)
        a = p._search(e, everyone, prepared, first=u, age=age)
        b = p._search(e, everyone, (*prepared[:-2], shifted, prepared[-1]), first=u)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], fresh[0])  # the age matters (here with 5 layers)


def test_filter_rejects_bad_commands_and_options():
    e = _start("Goal2", 2, 1)
    f = PlannerFilter()
    with pytest.raises(ValueError, match=r"worlds \[1\]"):
        f.filter_engine(e, np.array([[0.5, 0.5], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"\(B=2, 2\)"):
        f.filter_engine(e, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="tolerance"):
        PlannerFilter(tolerance=-0.1)
    with pytest.raises(ValueError, match="check_beam"):
        PlannerFilter(check_beam=0)


def test_hold_keeps_the_planner_driving_after_an_override():
    def overrides_per_step(hold):
        env = NavigationVectorEnv(num_envs=1, task="Goal3")
        obs, _ = env.reset(seed=10)
        f = PlannerFilter(hold_steps=hold, stall_s=0.0)
        taken = []
        for _ in range(150):
            before = f.overrides
            obs, _, term, trunc, _ = env.step(f.filter_engine(env.engine, seek_goal(obs)))
            taken.append(f.overrides - before)
            if term[0] or trunc[0]:
                break
        return np.array(taken)

    free, held = overrides_per_step(0), overrides_per_step(10)
    first = int(np.argmax(held))
    assert free.sum() > 0 and held[first] == 1
    assert held[first : first + 11].all()  # the override and the 10 held steps after it
    assert held.sum() > free.sum()
    with pytest.raises(ValueError, match="hold_steps"):
        PlannerFilter(hold_steps=-1)


#: A small search for Goal0, where nothing is in the way (beam 32 and 6 layers, not 256 and 12).
SMALL = PlannerConfig(beam=32, layers=6, value_layers=30)


def test_a_stalled_policy_is_handed_to_the_planner_for_the_rest_of_the_episode():
    def idle(obs):
        return np.zeros((obs.shape[0], 2))

    def drive(f, steps):
        env = NavigationVectorEnv(num_envs=1, task="Goal0")
        obs, _ = env.reset(seed=4)
        taken, done = [], False
        for _ in range(steps):
            before = f.overrides
            obs, _, term, trunc, _ = env.step(f.filter_engine(env.engine, idle(obs)))
            taken.append(f.overrides - before)
            if term[0] or trunc[0]:
                done = bool(term[0])
                break
        return np.array(taken), done, env

    # nothing is in Goal0's way: without the liveness rule a standing robot is never
    # overridden, however long it stands
    free, reached, _ = drive(PlannerFilter(SMALL, stall_s=0.0), 100)
    assert free.sum() == 0 and not reached
    f = PlannerFilter(SMALL, stall_s=1.0)
    taken, reached, env = drive(f, 1000)
    limit = round(1.0 / f.planner.dt)  # 25 steps of 0.04 s
    assert not taken[:limit].any() and taken[limit:].all()
    assert reached and f.handovers == 1
    assert f.handed.all()
    f.filter_engine(env.engine, np.zeros((1, 2)))  # the next episode: the policy drives
    assert not f.handed.any()
    d = f.describe()
    assert (d["stall_s"], d["progress_m"], d["handovers"]) == (1.0, 0.5, 1)
    # the evaluation records the same per episode: when the planner replaced the commands
    # and that it took the episode over (the standing policy alone: no intervention)
    (rec,) = record_episodes(
        "Goal0", idle, 1, seed=4, num_envs=1, shield=PlannerFilter(SMALL, stall_s=1.0)
    )
    assert rec.success and rec.handed_over and len(rec.interventions) == len(taken)
    np.testing.assert_array_equal(rec.interventions, taken > 0)
    (alone,) = record_episodes(
        "Goal0", idle, 1, seed=4, num_envs=1, shield=PlannerFilter(SMALL, stall_s=0)
    )
    assert not alone.handed_over and not alone.interventions.any() and alone.truncated
    # the evaluation's stall metric runs the rule's clock: standing for the whole episode,
    # it counts the 999 steps after the first state at which a command was chosen
    stood = longest_stall(alone.positions, alone.goal, alone.goal_radius, alone.dt)
    assert stood == pytest.approx(999 * alone.dt)
    assert longest_stall(rec.positions, rec.goal, rec.goal_radius, rec.dt) >= 1.0
    with pytest.raises(ValueError, match="stall_s"):
        PlannerFilter(SMALL, stall_s=float("nan"))
    with pytest.raises(ValueError, match="progress_m"):
        PlannerFilter(progress_m=0.0)
