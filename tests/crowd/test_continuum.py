"""Tests of the Continuum Crowds model."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.continuum import (
    ContinuumConfig,
    ContinuumCrowdsModel,
    _separate,
    splat_density_velocity,
)
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.world.scenario import Scenario, load_scenario, parse_scenario


def _corridor(
    spawn: str,
    goal: str,
    speed: str = "1.3",
    count: int = 1,
    width: float = 20.0,
    height: float = 20.0,
    extra: str = "",
) -> Scenario:
    text = f"""
name = "test"
[map]
width = {width}
height = {height}
[[groups]]
name = "g"
spawn = {spawn}
goal = {goal}
count = {count}
speed = {speed}
{extra}
"""
    return parse_scenario(text)


def _run(
    model: ContinuumCrowdsModel,
    scenario: Scenario,
    steps: int,
    seed: int = 0,
    external: ExternalAgents | None = None,
) -> list[CrowdState]:
    state = model.reset(scenario, np.random.default_rng(seed))
    out = [state]
    for _ in range(steps):
        state = model.step(state, scenario.time_step, external)
        out.append(state)
    return out


# ---------------------------------------------------------------------------- density splat


def test_density_at_cell_centre_and_corner() -> None:
    shape, h = (6, 8), 0.5
    centre = np.array([[0.5 * h + 3 * h, 0.5 * h + 2 * h]])  # centre of cell (iy=2, ix=3)
    rho, vbar = splat_density_velocity(
        centre, np.array([[1.0, -0.5]]), None, (0.0, 0.0), h, shape, rho_bar=0.5
    )
    expected = np.zeros(shape)
    expected[2, 3] = 1.0
    np.testing.assert_allclose(rho, expected, atol=1e-12)
    np.testing.assert_allclose(vbar[2, 3], [1.0, -0.5])
    assert np.all(vbar[rho == 0] == 0)
    for rho_bar in (0.5, 0.7):
        corner = np.array([[4 * h, 3 * h]])  # corner shared by cells (2..3, 3..4)
        rho, _ = splat_density_velocity(
            corner, np.zeros((1, 2)), None, (0.0, 0.0), h, shape, rho_bar=rho_bar
        )
        np.testing.assert_allclose(rho[2:4, 3:5], rho_bar, atol=1e-12)
        assert rho.sum() == pytest.approx(4 * rho_bar)


def test_density_bounds_mask_velocity_average_and_outside() -> None:
    rng = np.random.default_rng(0)
    shape, h, origin = (10, 12), 0.5, (-1.0, 2.0)
    pts = np.column_stack([rng.uniform(-1.0, 5.0, 200), rng.uniform(2.0, 7.0, 200)])
    for rho_bar in (0.5, 0.7):
        # One person: own cell >= rho_bar, every other cell <= rho_bar.
        for p in pts[:50]:
            rho, _ = splat_density_velocity(
                p[None], np.zeros((1, 2)), None, origin, h, shape, rho_bar
            )
            ix = int((p[0] - origin[0]) / h)
            iy = int((p[1] - origin[1]) / h)
            assert rho[iy, ix] >= rho_bar - 1e-12
            others = rho.copy()
            others[iy, ix] = 0
            assert others.max() <= rho_bar + 1e-12
    # Everyone moving with the same velocity: the average velocity is that velocity.
    vel = np.tile([0.3, -1.1], (200, 1))
    mask = rng.random(200) < 0.5
    rho, vbar = splat_density_velocity(pts, vel, mask, origin, h, shape)
    rho_m, _ = splat_density_velocity(pts[mask], vel[mask], None, origin, h, shape)
    np.testing.assert_allclose(rho, rho_m)
    np.testing.assert_allclose(vbar[rho > 0], np.tile([0.3, -1.1], ((rho > 0).sum(), 1)))
    # People outside the grid add nothing.
    far = np.array([[100.0, 100.0], [-50.0, 3.0]])
    rho, _ = splat_density_velocity(far, np.zeros((2, 2)), None, origin, h, shape)
    assert rho.sum() == 0


# ---------------------------------------------------------------------------- single walker


@pytest.mark.parametrize(
    ("spawn", "goal", "target"),
    [
        (
            "{ min = [2.9, 9.9], max = [3.1, 10.1] }",
            "{ min = [17.0, 0.0], max = [20.0, 20.0] }",
            (17.0, 10.0),
        ),
        (
            "{ min = [2.9, 9.9], max = [3.1, 10.1] }",
            "{ min = [16.0, 9.0], max = [18.0, 11.0] }",
            (16.0, 10.0),
        ),
        (
            "{ min = [2.9, 2.9], max = [3.1, 3.1] }",
            "{ min = [16.0, 16.0], max = [18.0, 18.0] }",
            (16.0, 16.0),
        ),
    ],
)
def test_lone_agent_walks_straight_at_preferred_speed(
    spawn: str, goal: str, target: tuple[float, float]
) -> None:
    sc = _corridor(spawn, goal, speed="[1.0, 1.5]")
    model = ContinuumCrowdsModel()
    states = _run(model, sc, 200, seed=5)
    s0 = states[0]
    start, pref = s0.positions[0].copy(), float(s0.preferred_speeds[0])
    traj = np.array([s.positions[0] for s in states if s.active[0]])
    speeds = np.array([np.linalg.norm(s.velocities[0]) for s in states[1:] if s.active[0]])
    assert not states[-1].active[0]  # it arrived and left
    # Lateral deviation from the straight line start -> target.
    d = np.asarray(target) - start
    d /= np.linalg.norm(d)
    lateral = np.abs((traj - start) @ np.array([-d[1], d[0]]))
    assert lateral.max() < 0.1
    # Speed equals the preferred speed away from the goal (first ~70 % of the way).
    n_far = int(0.7 * len(speeds))
    np.testing.assert_allclose(speeds[:n_far], pref, rtol=0.02)
    # Arrival time ~ distance / speed (+- a couple of steps).
    dist = float(np.linalg.norm(np.asarray(target) - start))
    n_steps = len(traj) - 1
    assert abs(n_steps * sc.time_step - dist / pref) < 0.35


def test_potential_of_empty_map_is_cost_times_distance() -> None:
    sc = _corridor(
        "{ min = [2.9, 9.9], max = [3.1, 10.1] }",
        "{ min = [0.0, 0.0], max = [1.0, 20.0] }",
        speed="1.25",
    )
    model = ContinuumCrowdsModel(ContinuumConfig(alpha=2.0, beta=1.5))
    state = model.reset(sc, np.random.default_rng(0))
    model.step(state, 0.1)
    fields = model.last_fields
    assert fields is not None
    phi = fields.potentials[0]
    assert phi.shape == (40, 40)
    c = 2.0 + 1.5 / 1.25
    x = (np.arange(40) + 0.5) * 0.5
    # Goal cells: x < 1 (two columns); beyond, phi = C * (x - x_last_goal_centre).
    np.testing.assert_allclose(phi[0, 2:], c * (x[2:] - 0.75), rtol=1e-9)
    np.testing.assert_allclose(fields.directions[0, 5, 10], [-1.0, 0.0])


# ---------------------------------------------------------------------------- emergent behaviour


def _same_group_fraction(pos: np.ndarray, grp: np.ndarray, radius: float = 1.5) -> float:
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return float("nan")
    same = (grp[pairs[:, 0]] == grp[pairs[:, 1]]).astype(float)
    num = np.zeros(len(pos))
    den = np.zeros(len(pos))
    for col in (0, 1):
        np.add.at(num, pairs[:, col], same)
        np.add.at(den, pairs[:, col], 1.0)
    ok = den > 0
    return float(np.mean(num[ok] / den[ok]))


def test_lanes_form_in_opposing_flows() -> None:
    sc = load_scenario("lanes")
    model = ContinuumCrowdsModel()
    state = model.reset(sc, np.random.default_rng(1))
    shuffle_rng = np.random.default_rng(123)
    ordered, shuffled = [], []
    for i in range(450):
        state = model.step(state, sc.time_step)
        if i >= 250 and i % 10 == 0:  # t = 25 .. 45 s, after the flows have met
            a = state.active
            p, g = state.positions[a], state.groups[a]
            mid = (p[:, 0] > 4.0) & (p[:, 0] < 26.0)
            p, g = p[mid], g[mid]
            ordered.append(_same_group_fraction(p, g))
            shuffled.append(_same_group_fraction(p, shuffle_rng.permutation(g)))
    order, base = float(np.nanmean(ordered)), float(np.nanmean(shuffled))
    assert base < 0.55
    assert order > base + 0.15, (order, base)
    assert order > 0.65
    assert state.exited >= 60  # both flows got through the corridor
    assert np.all(np.isin([0, 1], state.groups[state.active]))


def test_crossing_flows_both_get_through() -> None:
    sc = load_scenario("crossing")
    model = ContinuumCrowdsModel()
    state = model.reset(sc, np.random.default_rng(2))
    seen: dict[int, set[int]] = {0: set(), 1: set()}
    for _ in range(600):
        for g in (0, 1):
            seen[g].update(state.ids[state.active & (state.groups == g)].tolist())
        state = model.step(state, sc.time_step)
    # Agents only leave through their goal, so those seen but no longer active have exited.
    now = set(state.ids[state.active].tolist())
    exited = {g: seen[g] - now for g in (0, 1)}
    assert len(exited[0]) >= 20
    assert len(exited[1]) >= 20
    assert int(state.exited) == len(exited[0]) + len(exited[1])


def test_no_agent_inside_obstacles_in_mall_and_invariants() -> None:
    sc = load_scenario("mall")
    model = ContinuumCrowdsModel()
    state = model.reset(sc, np.random.default_rng(4))
    for _ in range(150):
        prev = state
        snapshot = prev.copy()
        state = model.step(prev, sc.time_step)
        # Input unchanged.
        for k, v in snapshot.__dict__.items():
            np.testing.assert_array_equal(getattr(prev, k), v)
        a = state.active
        p, r = state.positions[a], state.radii[a]
        assert np.all(sc.map.obstacle_distance(p) > r - 0.02)
        assert np.all(sc.map.boundary_distance(p) >= r - 1e-9)
        assert np.all(np.isfinite(state.positions))
        # People count conserved.
        assert int(state.spawned - state.exited) == int(a.sum())
        # Velocities are displacement / dt for agents that stayed.
        stay = prev.active & state.active & (prev.ids == state.ids)
        np.testing.assert_allclose(
            state.velocities[stay], (state.positions[stay] - prev.positions[stay]) / 0.1, atol=1e-9
        )
        # Inactive slots untouched.
        idle = ~prev.active & ~state.active
        np.testing.assert_array_equal(state.positions[idle], prev.positions[idle])
    assert state.time == pytest.approx(15.0)
    fields = model.last_fields
    assert fields is not None
    g = len(sc.groups)
    assert fields.density.shape == (60, 80)
    assert fields.potentials.shape == (g, 60, 80)
    assert fields.mean_velocity.shape == (60, 80, 2)
    assert np.all(np.isinf(fields.potentials[:, fields.blocked]))


def test_determinism_same_seed_identical() -> None:
    sc = load_scenario("crossing")
    robot = ExternalAgents.single((10.0, 10.0), (0.3, 0.3), 0.3)
    a = _run(ContinuumCrowdsModel(), sc, 60, seed=9, external=robot)[-1]
    b = _run(ContinuumCrowdsModel(), sc, 60, seed=9, external=robot)[-1]
    for k, v in a.__dict__.items():
        np.testing.assert_array_equal(getattr(b, k), v)
    c = _run(ContinuumCrowdsModel(), sc, 60, seed=10, external=robot)[-1]
    assert not np.array_equal(a.positions, c.positions)


def test_crowd_reacts_to_external_robot() -> None:
    sc = _corridor(
        "{ min = [1.0, 4.0], max = [3.0, 6.0] }",
        "{ min = [18.5, 0.0], max = [20.0, 10.0] }",
        count=6,
        width=20.0,
        height=10.0,
        extra="radius = 0.25",
    )
    robot = ExternalAgents.single((10.0, 5.0), (0.0, 0.0), 0.3)
    gaps, deviations = [], []
    for seed in range(4):
        free = _run(ContinuumCrowdsModel(), sc, 140, seed=seed)
        with_robot = _run(ContinuumCrowdsModel(), sc, 140, seed=seed, external=robot)
        ids = free[0].ids[free[0].active]
        min_gap, deviation = np.inf, 0.0
        for s_free, s_rob in zip(free, with_robot, strict=True):
            for i in ids:
                slot_f = np.flatnonzero(s_free.ids == i)
                slot_r = np.flatnonzero(s_rob.ids == i)
                if slot_r.size:
                    p = s_rob.positions[slot_r[0]]
                    min_gap = min(min_gap, float(np.linalg.norm(p - [10.0, 5.0])))
                    if slot_f.size and 7.0 < p[0] < 9.0:  # before any contact (x = 9.45)
                        deviation = max(deviation, abs(p[1] - s_free.positions[slot_f[0], 1]))
        assert min_gap >= 0.25 + 0.3 - 1e-6  # nobody overlaps the robot
        assert with_robot[-1].exited == 6  # and everyone still reaches the goal
        gaps.append(min_gap)
        deviations.append(deviation)
    assert np.mean(gaps) > 0.6  # they keep clear of it on average, not just touching
    assert np.mean(deviations) > 0.3  # and steer around it before reaching it (blind: 0.006)


def test_minimum_distance_enforcement_kernel() -> None:
    rng = np.random.default_rng(7)
    n = 120
    pos = rng.uniform(0.0, 6.0, size=(n, 2))
    radii = rng.uniform(0.2, 0.3, size=n)
    fixed = np.array([[3.0, 3.0]])
    allp = np.ascontiguousarray(np.concatenate([pos, fixed]))
    allr = np.concatenate([radii, [0.4]])
    _separate(allp, allr, n, 0.0, 200, -10.0, -10.0, 16.0, 16.0)
    np.testing.assert_array_equal(allp[n], [3.0, 3.0])  # the external agent never moves
    d = np.linalg.norm(allp[:, None] - allp[None], axis=-1)
    need = allr[:, None] + allr[None]
    np.fill_diagonal(d, np.inf)
    assert np.all(d >= need * (1 - 1e-3))


def test_protocol_and_validation() -> None:
    model = ContinuumCrowdsModel()
    assert isinstance(model, CrowdModel)
    assert ContinuumCrowdsModel.name == "continuum"
    assert ContinuumCrowdsModel.supports_batch is False
    sc = load_scenario("open")
    with pytest.raises(RuntimeError, match="reset"):
        model.step(CrowdState.empty(sc.capacity), 0.1)
    with pytest.raises(ValueError, match="batch"):
        model.reset(sc, np.random.default_rng(0), batch_size=2)
    state = model.reset(sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt"):
        model.step(state, 0.0)
    with pytest.raises(ValueError, match="capacity"):
        model.step(CrowdState.empty(sc.capacity + 1), 0.1)
    for field, value in [
        ("cell_size", 0.0),
        ("rho_bar", 1.0),
        ("rho_max", 0.5),
        ("f_min", -1.0),
        ("alpha", -1.0),
        ("cfl", 2.0),
        ("min_distance_iterations", -1),
        ("predictive_samples", 0),
    ]:
        with pytest.raises(ValueError, match=field):
            ContinuumConfig(**{field: value})
    assert ContinuumConfig(rho_bar=0.7).density_exponent == pytest.approx(0.5146, abs=1e-4)
