import numpy as np

from crowdpilot.crowd import Population
from crowdpilot.world import load_scenario, parse_scenario


def test_initial_placement_no_overlap_free_space():
    sc = load_scenario("mall")
    s = Population(sc).initial_state(np.random.default_rng(1))
    a = s.active
    assert s.num_active == sum(g.count for g in sc.groups)
    p, r = s.positions[a], s.radii[a]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
    assert np.all(d >= r[:, None] + r[None] - 1e-9)
    assert np.all(sc.map.is_free(p, r))
    for g, spec in enumerate(sc.groups):
        members = a & (s.groups == g)
        assert np.all(spec.spawn.contains(s.positions[members]))
        assert np.all(spec.goal.contains(s.goals[members]))
    assert len(np.unique(s.ids[a])) == a.sum()


def test_batched_initial_state_differs_per_world_and_is_deterministic():
    sc = load_scenario("lanes")
    s1 = Population(sc).initial_state(np.random.default_rng(3), (4,))
    s2 = Population(sc).initial_state(np.random.default_rng(3), (4,))
    np.testing.assert_array_equal(s1.positions, s2.positions)
    assert not np.allclose(s1.positions[0], s1.positions[1])
    np.testing.assert_array_equal(s1.num_active, [40, 40, 40, 40])


def test_exit_inflow_and_conservation():
    sc = load_scenario("lanes")
    pop = Population(sc)
    rng = np.random.default_rng(0)
    s = pop.initial_state(rng)
    # Teleport three eastbound agents into their goal region.
    east = np.flatnonzero(s.active & (s.groups == 0))[:3]
    s.positions[east] = [29.0, 3.0]
    pop.exit_and_spawn(s, 0.1, rng)
    assert int(s.exited) == 3
    assert int(s.spawned) - int(s.exited) == int(s.num_active)
    for _ in range(20):  # 2 s at 1.2 agents/s per group -> 2 new agents each
        pop.exit_and_spawn(s, 0.1, rng)
    assert int(s.spawned) == 40 + 4
    assert int(s.spawned) - int(s.exited) == int(s.num_active)


def test_crowded_spawn_defers_instead_of_dropping():
    text = """
name = "tight"
[map]
width = 4.0
height = 4.0
[[groups]]
name = "g"
spawn = { min = [0.0, 0.0], max = [1.0, 1.0] }
goal = { min = [3.0, 3.0], max = [4.0, 4.0] }
count = 30
speed = 1.0
radius = 0.25
"""
    sc = parse_scenario(text)
    s = Population(sc).initial_state(np.random.default_rng(0))
    placed = int(s.num_active)
    assert 0 < placed < 30
    assert int(np.floor(s.spawn_credit.sum() + 1e-9)) == 30 - placed
