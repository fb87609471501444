import dataclasses

import numpy as np
import pytest

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.neighbors import neighbor_pairs
from crowdpilot.crowd.social_force import SocialForceConfig, SocialForceModel, clearance_field
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.world.scenario import Scenario, load_scenario, parse_scenario

CORRIDOR = """
name = "corridor"
[map]
width = 20.0
height = 8.0
[[groups]]
name = "east"
spawn = {{ min = [3.0, 3.5], max = [3.5, 4.5] }}
goal = {{ min = [16.5, 3.0], max = [17.5, 5.0] }}
count = {east}
speed = [1.2, 1.4]
radius = [0.22, 0.28]
[[groups]]
name = "west"
spawn = {{ min = [16.5, 3.5], max = [17.0, 4.5] }}
goal = {{ min = [2.5, 3.0], max = [3.5, 5.0] }}
count = {west}
max_agents = {west_max}
speed = [1.2, 1.4]
"""


def corridor(east: int = 1, west: int = 0) -> Scenario:
    return parse_scenario(CORRIDOR.format(east=east, west=west, west_max=max(west, 1)))


def world(state: CrowdState, b: int) -> CrowdState:
    """World ``b`` of a batched state as an unbatched state (copies)."""
    return CrowdState(**{k: np.array(v[b], copy=True) for k, v in state.__dict__.items()})


def no_inflow(s: Scenario) -> Scenario:
    groups = tuple(dataclasses.replace(g, inflow=0.0) for g in s.groups)
    return dataclasses.replace(s, groups=groups)


def test_protocol_and_attributes():
    m = SocialForceModel()
    assert isinstance(m, CrowdModel)
    assert m.name == "social-force"
    assert m.supports_batch is True


def test_single_agent_walks_straight_at_preferred_speed():
    sc = corridor(east=1)
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(3))
    i = int(np.flatnonzero(s.active)[0])
    start, goal, v0 = s.positions[i].copy(), s.goals[i].copy(), s.preferred_speeds[i]
    direction = (goal - start) / np.linalg.norm(goal - start)
    traj, speeds = [], []
    for _ in range(400):
        s = m.step(s, 0.1)
        if not s.active[i]:
            break
        traj.append(s.positions[i].copy())
        speeds.append(np.linalg.norm(s.velocities[i]))
    assert s.exited == 1 and not s.active.any()
    traj_a = np.array(traj)
    rel = traj_a - start
    lateral = rel[:, 0] * direction[1] - rel[:, 1] * direction[0]
    assert np.max(np.abs(lateral)) < 1e-9
    # After the relaxation transient (tau = 0.5 s) it walks at its preferred speed.
    assert np.allclose(speeds[30:], v0, rtol=1e-3)
    # Monotone progress along the line.
    assert np.all(np.diff(rel @ direction) > 0)


def test_head_on_agents_do_not_overlap_and_both_pass():
    sc = corridor(east=1, west=1)
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(0))
    s.positions[:] = [[4.0, 4.0], [16.0, 4.1]]
    s.goals[:] = [[17.0, 4.0], [3.0, 4.1]]
    s.radii[:] = 0.25
    s.preferred_speeds[:] = 1.3
    min_gap = np.inf
    for _ in range(300):
        s = m.step(s, 0.1)
        if s.active.all():
            d = np.linalg.norm(s.positions[0] - s.positions[1])
            min_gap = min(min_gap, d - 0.5)
        if not s.active.any():
            break
    assert min_gap > 0.0
    assert min_gap < 0.5  # they really met
    assert s.exited == 2


@pytest.mark.parametrize("name", ["mall", "intersection"])
def test_agents_stay_out_of_obstacles_and_inside_the_map(name):
    sc = load_scenario(name)
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(1))
    for _ in range(200):
        prev = s
        s = m.step(s, 0.1)
        a = s.active & prev.active  # agents that moved this step
        clearance = sc.map.clearance(s.positions[a])
        assert np.all(clearance >= s.radii[a] - 1e-9)
        assert np.all(np.isfinite(s.positions)) and np.all(np.isfinite(s.velocities))
        assert np.allclose(s.velocities[a], (s.positions[a] - prev.positions[a]) / 0.1)
    assert s.exited > 0 or name == "mall"  # the mall hall is 40 m long
    assert np.all(s.spawned - s.exited == s.num_active)


def test_same_seed_bit_identical():
    sc = load_scenario("intersection")  # has inflows, so spawning draws are exercised
    runs = []
    for _ in range(2):
        m = SocialForceModel()
        s = m.reset(sc, np.random.default_rng(42))
        for _ in range(60):
            s = m.step(s, 0.1)
        runs.append(s)
    for k in runs[0].__dict__:
        assert np.array_equal(getattr(runs[0], k), getattr(runs[1], k)), k
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(43))
    for _ in range(60):
        s = m.step(s, 0.1)
    assert not np.array_equal(s.positions, runs[0].positions)


def test_batched_equals_unbatched():
    sc = no_inflow(load_scenario("lanes"))
    batch = SocialForceModel()
    sb = batch.reset(sc, np.random.default_rng(5), batch_size=3)
    assert sb.positions.shape == (3, sc.capacity, 2)
    assert not np.array_equal(sb.positions[0], sb.positions[1])
    b = 1
    single = SocialForceModel()
    single.reset(sc, np.random.default_rng(0))
    s1 = world(sb, b)
    robot_p = np.array([[[15.0, 3.0]], [[14.0, 2.5]], [[16.0, 3.5]]])
    ext_b = ExternalAgents(robot_p, np.zeros_like(robot_p), np.full((3, 1), 0.3))
    ext_1 = ExternalAgents(robot_p[b], np.zeros_like(robot_p[b]), np.full(1, 0.3))
    for _ in range(250):
        sb = batch.step(sb, 0.1, ext_b)
        s1 = single.step(s1, 0.1, ext_1)
    assert sb.exited[b] > 0
    for k, v in s1.__dict__.items():
        assert np.array_equal(getattr(sb, k)[b], v), k


def test_crowd_deviates_around_static_robot():
    sc = corridor(east=6)
    robot_xy = np.array([10.0, 4.0])
    ext = ExternalAgents.single(robot_xy, (0.0, 0.0), 0.3)
    min_dist = {}
    for with_robot in (False, True):
        m = SocialForceModel()
        s = m.reset(sc, np.random.default_rng(7))
        s.goals[s.active] = [17.0, 4.0]  # everyone aims straight through the robot's spot
        closest = np.inf
        for _ in range(250):
            s = m.step(s, 0.1, ext if with_robot else None)
            if s.active.any():
                d = np.linalg.norm(s.positions[s.active] - robot_xy, axis=1) - s.radii[s.active]
                closest = min(closest, float(d.min()))
        min_dist[with_robot] = closest
        assert s.exited == 6  # all get past (the robot is not moved and does not block)
    assert min_dist[False] < 0.1  # without the robot, someone walks right over its spot
    assert min_dist[True] > 0.3  # with it, nobody touches it (robot radius 0.3 m)


def reference_accelerations(s: CrowdState, cfg: SocialForceConfig, ext_p, ext_r) -> np.ndarray:
    """Brute-force numpy social force (driving + pedestrians + external), no obstacle term."""
    n = s.capacity
    acc = np.zeros((n, 2))
    for i in np.flatnonzero(s.active):
        to_goal = s.goals[i] - s.positions[i]
        e = to_goal / np.linalg.norm(to_goal)
        f = (s.preferred_speeds[i] * e - s.velocities[i]) / cfg.tau
        others = [(s.positions[j], s.radii[j]) for j in np.flatnonzero(s.active) if j != i]
        others += list(zip(ext_p, ext_r, strict=True))
        for pj, rj in others:
            diff = s.positions[i] - pj
            d = np.linalg.norm(diff)
            if d >= cfg.cutoff:
                continue
            nij = diff / d
            w = cfg.anisotropy + (1 - cfg.anisotropy) * 0.5 * (1 - nij @ e)
            mag = w * cfg.repulsion_strength * np.exp((s.radii[i] + rj - d) / cfg.repulsion_range)
            mag += cfg.body_stiffness * max(0.0, s.radii[i] + rj - d)
            f = f + mag * nij
        acc[i] = f
    return acc


BIG_OPEN = """
name = "big"
[map]
width = 100.0
height = 100.0
[[groups]]
name = "g"
spawn = { min = [1.0, 1.0], max = [5.0, 5.0] }
goal = { min = [90.0, 90.0], max = [99.0, 99.0] }
count = 0
max_agents = 60
speed = [1.2, 1.4]
"""


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_force_kernel_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    sc = parse_scenario(BIG_OPEN)
    cfg = SocialForceConfig(
        anisotropy=float(rng.uniform(0.1, 0.9)),
        body_stiffness=50.0,
        cutoff=float(rng.uniform(1.0, 3.0)),
    )
    m = SocialForceModel(cfg)
    m.reset(sc, rng)
    n = sc.capacity
    s = CrowdState.empty(n)
    s.positions[:] = rng.uniform(44.0, 56.0, (n, 2))  # far from the edges: no obstacle term
    s.positions[1] = s.positions[0] + [0.1, 0.05]  # a deep overlap (body term active)
    s.velocities[:] = rng.normal(0.0, 0.7, (n, 2))
    s.goals[:] = rng.uniform(0.0, 100.0, (n, 2))
    s.radii[:] = rng.uniform(0.2, 0.3, n)
    s.preferred_speeds[:] = rng.uniform(1.0, 1.5, n)
    s.active[:] = rng.random(n) < 0.8
    s.active[:2] = True
    ext_p = rng.uniform(45.0, 55.0, (3, 2))
    ext_r = np.array([0.3, 0.25, 0.4])
    ext = ExternalAgents(ext_p, np.zeros_like(ext_p), ext_r)
    got = m.accelerations(s, ext)
    want = reference_accelerations(s, cfg, ext_p, ext_r)
    assert np.any(np.abs(want[s.active]) > 1.0)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    assert np.all(got[~s.active] == 0.0)
    # Batched call on a stack of the same world gives the same numbers.
    sb = CrowdState(**{k: np.stack([v, v]) for k, v in s.__dict__.items()})
    extb = ExternalAgents(np.stack([ext_p] * 2), np.zeros((2, 3, 2)), np.stack([ext_r] * 2))
    assert np.array_equal(m.accelerations(sb, extb)[1], got)


def test_obstacle_force_matches_exponential_wall_law():
    cfg = SocialForceConfig(obstacle_strength=3.0, obstacle_range=0.25)
    m = SocialForceModel(cfg)
    sc = corridor(east=1)
    s = m.reset(sc, np.random.default_rng(0))
    i = int(np.flatnonzero(s.active)[0])
    for y, normal in ((0.63, 1.0), (7.2, -1.0)):
        s.positions[i] = [10.0, y]
        s.goals[i] = [12.0, y]
        s.velocities[i] = [s.preferred_speeds[i], 0.0]  # driving term vanishes
        acc = m.accelerations(s)[i]
        gap = min(y, 8.0 - y)
        expected = 3.0 * np.exp((s.radii[i] - gap) / 0.25) * normal
        np.testing.assert_allclose(acc, [0.0, expected], atol=1e-9)


def test_clearance_field_interpolation_error_bound():
    sc = load_scenario("mall")
    field = clearance_field(sc.map, 0.1)
    pts = np.random.default_rng(0).uniform([0, 0], [40, 30], (4000, 2))
    c, g = field.interpolate(pts)
    exact = sc.map.clearance(pts)
    assert np.max(np.abs(c - exact)) <= field.error_bound
    assert g.shape == (4000, 2)
    assert clearance_field(sc.map, 0.1) is field  # cached


def test_step_leaves_input_unchanged_and_inactive_slots_untouched():
    sc = load_scenario("lanes")
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(2))
    s.positions[~s.active] = [7.0, 1.0]
    before = s.copy()
    out = m.step(s, 0.1)
    for k in s.__dict__:
        assert np.array_equal(getattr(s, k), getattr(before, k)), k
    assert out is not s and out.positions is not s.positions
    free = ~before.active & ~out.active
    assert np.all(out.positions[free] == before.positions[free])
    assert out.time == pytest.approx(0.1)


def test_validation_errors():
    for field, value in [
        ("tau", 0.0),
        ("repulsion_range", -1.0),
        ("anisotropy", 1.5),
        ("cutoff", float("nan")),
        ("substeps", 0),
        ("integrator", "rk4"),
        ("obstacle_strength", -1.0),
        ("parallel", 1),
    ]:
        with pytest.raises(ValueError, match=field):
            SocialForceConfig(**{field: value})
    m = SocialForceModel()
    sc = corridor(east=2)
    with pytest.raises(RuntimeError, match="reset"):
        m.step(CrowdState.empty(3), 0.1)
    s = m.reset(sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt"):
        m.step(s, 0.0)
    bad = ExternalAgents(np.zeros((2, 1, 2)), np.zeros((2, 1, 2)), np.ones((2, 1)))
    with pytest.raises(ValueError, match="batch shape"):
        m.step(s, 0.1, bad)
    with pytest.raises(ValueError, match="slots"):
        m.step(CrowdState.empty(sc.capacity + 1), 0.1)
    with pytest.raises(ValueError, match="batch_size"):
        m.reset(sc, np.random.default_rng(0), batch_size=0)


def test_dense_crowd_keeps_overlaps_small():
    sc = load_scenario("lanes")
    m = SocialForceModel()
    s = m.reset(sc, np.random.default_rng(4), batch_size=2)
    worst = 0.0
    for _ in range(450):
        s = m.step(s, 0.1)
        for b in range(2):
            pairs = neighbor_pairs(s.positions[b], s.active[b], 0.6)
            if len(pairs):
                p, r = s.positions[b], s.radii[b]
                d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
                worst = max(worst, float(np.max(r[pairs[:, 0]] + r[pairs[:, 1]] - d)))
    assert worst < 0.1  # metres of overlap at most (no pile-ups)
    assert np.all(s.exited > 15), s.exited  # counter-flows get through (no deadlock)
