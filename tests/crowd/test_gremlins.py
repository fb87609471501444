import math

import numpy as np
import pytest

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.gremlins import (
    GremlinConfig,
    GremlinParams,
    GremlinsModel,
    GremlinsScenarioConfig,
    circle_positions,
    gremlin_positions,
    noise_angles,
    sample_gremlins,
)
from crowdpilot.crowd.registry import make_model
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.world.scenario import Scenario, load_scenario, parse_scenario


def params(seed: int = 0, batch: tuple[int, ...] = (4,), **kw: object) -> GremlinParams:
    cfg = GremlinConfig(**{"num_gremlins": 12, **kw})  # type: ignore[arg-type]
    return sample_gremlins(cfg, np.random.default_rng(seed), batch)


def rollout(p: GremlinParams, steps: int, dt: float = 0.04) -> np.ndarray:
    """Perlin rollout feeding back the previous positions, shape (steps + 1, ..., K, 2)."""
    t = np.zeros(p.batch_shape)
    out = [p.positions(t)]
    for _ in range(steps):
        t = t + dt
        out.append(p.positions(t, out[-1]))
    return np.stack(out)


# --------------------------------------------------------------------------- sampler, kernel


def test_sampler_ranges_and_determinism() -> None:
    cfg = GremlinConfig(num_gremlins=50, dim=2.0, radius_range=(0.5, 1.5))
    a = sample_gremlins(cfg, np.random.default_rng(3), (6,))
    b = sample_gremlins(cfg, np.random.default_rng(3), (6,))
    c = sample_gremlins(cfg, np.random.default_rng(4), (6,))
    for name in ("phase", "rate", "direction", "radius", "centre", "noise"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.phase, c.phase)
    assert a.phase.shape == (6, 50)
    assert a.centre.shape == (6, 50, 2)
    speed = a.rate * a.radius  # gamma_units "m/s": gamma is the walking speed
    assert np.all((speed >= 0.75 - 1e-12) & (speed <= 1.5 + 1e-12))
    assert set(np.unique(a.direction)) == {-1, 1}
    assert np.all((a.phase >= 0) & (a.phase < 2 * np.pi / a.rate))
    assert np.all((a.radius >= 0.5) & (a.radius <= 1.5))
    assert set(np.unique(a.centre)) == {-2.0, 2.0}
    # Each gremlin has its own parameters (unlike Safety-Gymnasium's in-phase gremlins).
    assert len(np.unique(a.rate)) == a.rate.size
    assert len(np.unique(a.phase)) == a.phase.size
    assert len(np.unique(a.centre.reshape(-1, 2), axis=0)) == 4
    assert a.noise is not None
    assert a.noise.shape[0] == 6
    assert sample_gremlins(GremlinConfig(noise=False), np.random.default_rng(0)).noise is None


def test_rollout_deterministic_by_seed() -> None:
    np.testing.assert_array_equal(rollout(params(5), 30), rollout(params(5), 30))
    assert not np.allclose(rollout(params(5), 30), rollout(params(6), 30))


def test_equation_2_literal_form() -> None:
    p = params(1, noise=False)
    t = np.full(p.batch_shape, 3.7)
    theta = 2 * np.pi * (1 + p.direction) - p.rate * p.direction * (t[:, None] + p.phase)
    expected = p.centre + p.radius[..., None] * np.stack([np.cos(theta), np.sin(theta)], -1)
    np.testing.assert_allclose(p.positions(t), expected, atol=1e-12)
    np.testing.assert_allclose(
        circle_positions(t, p.phase, p.rate, p.direction, p.radius, p.centre), expected, atol=1e-12
    )


def test_circular_gremlins_have_period_two_pi_over_gamma() -> None:
    p = params(2, noise=False)
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 20, p.phase.shape)  # per-gremlin times
    period = 2 * np.pi / p.rate
    now = p.positions(t)
    np.testing.assert_allclose(p.positions(t + period), now, atol=1e-9)
    np.testing.assert_allclose(p.positions(t + 3 * period), now, atol=1e-9)
    # ... and not before: half a period later each is on the opposite side of its circle.
    half = p.positions(t + period / 2)
    np.testing.assert_allclose(half - p.centre, -(now - p.centre), atol=1e-9)
    dist = np.linalg.norm(now - p.centre, axis=-1)
    np.testing.assert_allclose(dist, p.radius, rtol=1e-12)


def test_gamma_units_speed_versus_literal_angular_rate() -> None:
    """'m/s': speed along the circle is gamma; 'rad/s': the angular rate is (same draws)."""
    walk = GremlinConfig(num_gremlins=400, noise=False)
    literal = GremlinConfig(num_gremlins=400, noise=False, gamma_units="rad/s")
    a = sample_gremlins(walk, np.random.default_rng(5))
    b = sample_gremlins(literal, np.random.default_rng(5))
    np.testing.assert_array_equal(a.radius, b.radius)
    np.testing.assert_array_equal(a.direction, b.direction)
    np.testing.assert_allclose(a.rate * a.radius, b.rate, rtol=1e-12)  # same gamma draws
    dt = 0.01
    for p, lo, hi in ((a, 0.75, 1.5), (b, 0.75, 3.75)):
        step = np.linalg.norm(p.positions(dt) - p.positions(0.0), axis=-1) / dt
        assert lo - 1e-3 <= step.min() and step.max() <= hi + 1e-3
    # the literal reading is faster than walking for most Gremlins (radius 1-2.5 m)
    assert np.median(b.rate * b.radius) > 1.5 * np.median(a.rate * a.radius)


def test_direction_of_rotation_matches_delta() -> None:
    p = params(3, noise=False, gamma_range=(0.75, 1.5))
    t = np.full(p.batch_shape, 1.0)
    a = p.positions(t) - p.centre
    b = p.positions(t + 0.05) - p.centre
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    # delta = +1 turns clockwise (negative cross product), -1 counter-clockwise.
    np.testing.assert_array_equal(np.sign(cross), -p.direction)
    # Angular speed is gamma: the swept angle is gamma * dt.
    swept = np.arctan2(np.abs(cross), np.sum(a * b, axis=-1))
    np.testing.assert_allclose(swept, p.rate * 0.05, rtol=1e-9)


def test_noisy_distance_from_centre_within_r_plus_minus_sigma() -> None:
    for sigma in (0.2, 1.0):
        p = params(4, sigma=sigma)
        pos = rollout(p, 200)
        dist = np.linalg.norm(pos - p.centre, axis=-1)
        assert np.all(dist >= p.radius - sigma - 1e-9)
        assert np.all(dist <= p.radius + sigma + 1e-9)
        # The perturbation is real: distances are not all r.
        assert np.max(np.abs(dist - p.radius)) > 0.5 * sigma
        # Positional noise: offsets from the circle point are exactly of length sigma.
        t = np.arange(201)[:, None] * 0.04 + np.zeros(p.batch_shape)
        base = np.stack(
            [circle_positions(tt, p.phase, p.rate, p.direction, p.radius, p.centre) for tt in t]
        )
        np.testing.assert_allclose(np.linalg.norm(pos - base, axis=-1), sigma, rtol=1e-9)


def test_noise_angles_differ_between_gremlins() -> None:
    p = params(5, batch=(3,), num_gremlins=40)
    assert p.noise is not None
    pts = p.positions(np.zeros(3))
    rho = noise_angles(p.noise, pts, p.cells_per_metre, p.noise_origin, p.angle_gain)
    for b in range(3):
        u = np.stack([np.cos(rho[b]), np.sin(rho[b])], -1)
        assert np.std(rho[b]) > 0.5
        # Directions are spread over the circle: mean resultant length well below 1.
        assert np.linalg.norm(u.mean(axis=0)) < 0.6
        assert len(np.unique(np.round(rho[b], 6))) == 40
    # Sampling *analytic* Perlin at 10 * position on a 0.1 m grid would give all zeros;
    # the matrix is read on a non-lattice grid, so grid-aligned points also differ.
    grid_pts = np.round(pts * 10) / 10
    rho_grid = noise_angles(p.noise, grid_pts, p.cells_per_metre, p.noise_origin, p.angle_gain)
    assert np.std(rho_grid) > 0.5


def test_noise_angle_distribution_is_close_to_uniform() -> None:
    p = params(6, batch=(64,), num_gremlins=40)
    assert p.noise is not None
    rng = np.random.default_rng(1)
    pts = rng.uniform(-3, 3, (64, 500, 2))
    rho = noise_angles(p.noise, pts, p.cells_per_metre, p.noise_origin, p.angle_gain)
    near_plus_x = np.mean(np.abs(np.angle(np.exp(1j * rho))) < np.pi / 4)
    assert 0.2 < near_plus_x < 0.31  # uniform: 0.25; rho = 2 pi n would give ~0.36


def test_noise_is_read_at_previous_position() -> None:
    p = params(7, batch=(2,))
    t = np.full(2, 0.8)
    rng = np.random.default_rng(2)
    prev_a = rng.uniform(-3, 3, (2, 12, 2))
    prev_b = rng.uniform(-3, 3, (2, 12, 2))
    a, b = p.positions(t, prev_a), p.positions(t, prev_b)
    assert not np.allclose(a, b)
    assert p.noise is not None
    rho = noise_angles(p.noise, prev_a, p.cells_per_metre, p.noise_origin, p.angle_gain)
    base = circle_positions(t, p.phase, p.rate, p.direction, p.radius, p.centre)
    expected = base + p.sigma * np.stack([np.cos(rho), np.sin(rho)], -1)
    np.testing.assert_allclose(a, expected, atol=1e-12)  # compiled kernel == numpy reference
    # Without previous positions the noiseless circle point is the probe.
    rho0 = noise_angles(p.noise, base, p.cells_per_metre, p.noise_origin, p.angle_gain)
    expected0 = base + p.sigma * np.stack([np.cos(rho0), np.sin(rho0)], -1)
    np.testing.assert_allclose(p.positions(t), expected0, atol=1e-12)


def test_perlin_walking_speeds_do_not_depend_on_the_time_step() -> None:
    # Reading the noise at the previous *noisy* position feeds back; with the default sigma
    # that feedback must not make the motion a property of the step (no step-to-step
    # chatter): the speed distribution over 0.2 s windows is the same at 0.04 s and 0.01 s.
    p = params(3, batch=(8,), num_gremlins=20)
    speeds = {}
    for dt in (0.04, 0.01):
        steps = round(12.0 / dt)
        tr = rollout(p, steps, dt)
        w = round(0.2 / dt)
        speeds[dt] = np.linalg.norm(tr[w:] - tr[:-w], axis=-1) / (w * dt)
    for q in (0.5, 0.9):
        a, b = (float(np.quantile(speeds[dt], q)) for dt in (0.04, 0.01))
        assert abs(a - b) < 0.05 * b, (q, a, b)
    # ... and the walking speed is gamma's (0.75-1.5 m/s) on the median, faster at times.
    assert 0.9 < float(np.median(speeds[0.04])) < 1.4


def test_noise_angles_bilinear_and_clamped() -> None:
    noise = np.array([[0.0, 0.1], [0.2, 0.3]])
    # Cell centres at 0.05 and 0.15 m with 10 cells per metre.
    pts = np.array([[[0.05, 0.05], [0.15, 0.15], [0.10, 0.10], [-5.0, 9.0]]])
    rho = noise_angles(noise, pts, 10.0, (0.0, 0.0), angle_gain=1 / (2 * np.pi))
    np.testing.assert_allclose(rho[0], [0.0, 0.3, 0.15, 0.2], atol=1e-12)


def test_batch_kernel_equals_per_world_evaluation() -> None:
    p = params(8, batch=(5,))
    assert p.noise is not None
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 10, 5)
    prev = rng.uniform(-3, 3, (5, 12, 2))
    sigma = rng.uniform(0.1, 0.5, (5, 12))
    both = gremlin_positions(
        t,
        p.phase,
        p.rate,
        p.direction,
        p.radius,
        p.centre,
        p.noise,
        prev,
        sigma,
        p.cells_per_metre,
        p.noise_origin,
        p.angle_gain,
    )
    for b in range(5):
        one = gremlin_positions(
            t[b],
            p.phase[b],
            p.rate[b],
            p.direction[b],
            p.radius[b],
            p.centre[b],
            p.noise[b],
            prev[b],
            sigma[b],
            p.cells_per_metre,
            p.noise_origin,
            p.angle_gain,
        )
        np.testing.assert_array_equal(both[b], one)
    # A shared (2-D) matrix equals giving every world that same matrix.
    shared = gremlin_positions(
        t, p.phase, p.rate, p.direction, p.radius, p.centre, p.noise[0], prev, sigma
    )
    stacked = gremlin_positions(
        t,
        p.phase,
        p.rate,
        p.direction,
        p.radius,
        p.centre,
        np.broadcast_to(p.noise[0], p.noise.shape),
        prev,
        sigma,
    )
    np.testing.assert_array_equal(shared, stacked)


def test_params_where_takes_selected_worlds() -> None:
    a, b = params(9, batch=(4,)), params(10, batch=(4,))
    mask = np.array([True, False, True, False])
    m = a.where(mask, b)
    np.testing.assert_array_equal(m.phase[mask], b.phase[mask])
    np.testing.assert_array_equal(m.centre[~mask], a.centre[~mask])
    assert m.noise is not None
    assert b.noise is not None
    np.testing.assert_array_equal(m.noise[0], b.noise[0])


def test_kernel_and_config_validation() -> None:
    p = params(11, batch=(2,))
    with pytest.raises(ValueError, match="time"):
        p.positions(np.zeros(3))
    with pytest.raises(ValueError, match="prev_positions"):
        p.positions(np.zeros(2), np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="noise batch"):
        gremlin_positions(
            0.0, p.phase, p.rate, p.direction, p.radius, p.centre, np.zeros((3, 4, 4))
        )
    for field, value in [
        ("num_gremlins", 0),
        ("dim", -1.0),
        ("radius_range", (2.0, 1.0)),
        ("gamma_range", (0.0, 1.0)),
        ("gamma_units", "steps"),
        ("body_radius", 0.0),
        ("sigma", -0.1),
        ("cells_per_metre", 0.0),
        ("noise_scale", 0.05),
        ("angle_gain", 0.0),
        ("noise_octaves", 0),
    ]:
        with pytest.raises(ValueError, match=field):
            GremlinConfig(**{field: value})  # type: ignore[arg-type]
    for field, value in [("arc_sweep", 0.0), ("arc_sweep", 7.0), ("side", "up"), ("sigma", -1.0)]:
        with pytest.raises(ValueError, match=field):
            GremlinsScenarioConfig(**{field: value})  # type: ignore[arg-type]


# --------------------------------------------------------------------------- scenario model

ONE_WALKER = """
name = "one"
time_step = 0.1
[map]
width = 20.0
height = 6.0
[[groups]]
name = "walker"
spawn = { min = [1.0, 2.9], max = [1.2, 3.1] }
goal = { min = {GOAL_MIN}, max = {GOAL_MAX} }
count = 1
speed = [1.3, 1.3]
"""


def one_walker(goal_min: str = "[17.0, 2.0]", goal_max: str = "[19.0, 4.0]") -> Scenario:
    return parse_scenario(
        ONE_WALKER.replace("{GOAL_MIN}", goal_min).replace("{GOAL_MAX}", goal_max)
    )


def run_until_exit(
    model: GremlinsModel, scenario: Scenario, seed: int = 0, max_steps: int = 400
) -> tuple[list[CrowdState], CrowdState]:
    state = model.reset(scenario, np.random.default_rng(seed))
    states = [state]
    for _ in range(max_steps):
        state = model.step(state, 0.1)
        states.append(state)
        if state.exited.sum() > 0:
            break
    return states, state


def test_model_is_a_crowd_model() -> None:
    model = make_model("gremlins")
    assert isinstance(model, GremlinsModel)
    assert isinstance(model, CrowdModel)
    assert GremlinsModel.name == "gremlins"
    assert GremlinsModel.supports_batch


@pytest.mark.parametrize("side", ["left", "right"])
def test_small_sweep_walks_straight_to_goal_at_preferred_speed(side: str) -> None:
    sweep = 0.05
    model = GremlinsModel(GremlinsScenarioConfig(arc_sweep=sweep, noise=False, side=side))
    # A small goal region, so the member reaches it only near the end of its arc.
    scenario = one_walker("[18.9, 2.9]", "[19.0, 3.0]")
    states, last = run_until_exit(model, scenario)
    start, goal = states[0].positions[0].copy(), states[0].goals[0].copy()
    walking = [s for s in states[1:] if s.active[0]]
    path = np.array([start] + [s.positions[0] for s in walking] + [last.positions[0]])
    chord = goal - start
    d = float(np.linalg.norm(chord))
    unit = chord / d
    offset = (path - start) @ np.array([-unit[1], unit[0]])  # + is left of start -> goal
    bow = d / 2 * math.tan(sweep / 4)  # sagitta of the arc
    assert np.max(np.abs(offset)) <= bow + 1e-9
    assert np.max(np.abs(offset)) > 0.5 * bow
    # Centre on the left (counter-clockwise) -> the arc bulges to the right, and vice versa.
    assert np.sign(offset[len(offset) // 2]) == (-1 if side == "left" else 1)
    speeds = np.array([np.linalg.norm(s.velocities[0]) for s in walking])
    # Arc speed equals the preferred speed; the chord of one step is shorter by a factor
    # sinc(gamma dt / 2), negligible here.
    np.testing.assert_allclose(speeds, 1.3, rtol=1e-4)
    step = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    assert np.all(step <= 1.3 * 0.1 + 1e-9)
    # It leaves through the exit rule once inside the goal region, at most one step before
    # the arc ends at the goal point.
    arc_time = sweep * (d / (2 * math.sin(sweep / 2))) / 1.3
    assert last.exited[()] == 1
    assert not last.active[0]
    assert scenario.groups[0].goal.contains(last.positions[0])
    assert np.linalg.norm(last.positions[0] - goal) <= 1.3 * 0.1 + 1e-9
    assert arc_time - 0.1 - 1e-9 <= last.time[()] <= arc_time + 0.1 + 1e-9


def test_member_at_end_of_arc_is_exactly_at_goal_point() -> None:
    # Untapered noise would leave the arc's end sigma away from the goal point; the model puts
    # members whose arc has ended exactly on it (then the exit rule removes them).
    model = GremlinsModel(GremlinsScenarioConfig(sigma=0.5, taper=False, side="left"))
    state = model.reset(one_walker(), np.random.default_rng(2))
    goal = state.goals[0].copy()
    late = state.copy()
    late.time = late.time + 1000.0  # far beyond the arc's duration
    after = model.step(late, 0.1)
    np.testing.assert_array_equal(after.positions[0], goal)
    assert after.exited[()] == 1
    # Mid-way, the untapered perturbation has length sigma around the arc point.
    quiet = GremlinsModel(GremlinsScenarioConfig(noise=False, side="left"))
    q_state = quiet.reset(one_walker(), np.random.default_rng(2))
    a, b = model.step(state, 0.1), quiet.step(q_state, 0.1)
    assert np.linalg.norm(a.positions[0] - b.positions[0]) == pytest.approx(0.5)


def test_noisy_member_starts_at_spawn_and_leaves_at_goal() -> None:
    model = GremlinsModel(GremlinsScenarioConfig(sigma=0.3, side="left"))
    states, last = run_until_exit(model, one_walker(), seed=3)
    assert last.exited[()] == 1
    assert one_walker().groups[0].goal.contains(last.positions[0])
    path = np.array([s.positions[0] for s in states[1:] if s.active[0]])
    # The first step starts at the spawn point: taper makes the perturbation 0 there.
    assert np.linalg.norm(path[0] - states[0].positions[0]) <= 1.3 * 0.1 * 1.5
    # The perturbation is visible mid-way (compare with the noiseless run of the same seed).
    quiet = GremlinsModel(GremlinsScenarioConfig(noise=False, side="left"))
    q_states, _ = run_until_exit(quiet, one_walker(), seed=3)
    q_path = np.array([s.positions[0] for s in q_states[1:] if s.active[0]])
    n = min(len(q_path), len(path))
    gap = np.linalg.norm(path[:n] - q_path[:n], axis=-1)
    assert gap.max() > 0.1
    assert gap.max() <= 0.3 + 1e-9


def test_intersection_agents_stay_in_map_and_out_of_obstacles() -> None:
    sc = load_scenario("intersection")
    model = GremlinsModel()
    state = model.reset(sc, np.random.default_rng(11), batch_size=2)
    total_seen = 0
    for _ in range(150):
        before = state.copy()
        new = model.step(state, sc.time_step)
        for name, value in before.__dict__.items():  # input left unchanged
            np.testing.assert_array_equal(getattr(state, name), value)
        state = new
        p, r = state.positions[state.active], state.radii[state.active]
        total_seen += len(p)
        assert np.all(sc.map.obstacle_distance(p) >= r - 1e-6)
        assert np.all(sc.map.boundary_distance(p) >= r - 1e-6)
        assert np.all(np.isfinite(state.positions))
        np.testing.assert_array_equal(state.spawned - state.exited, state.num_active)
    assert total_seen > 0
    assert np.all(state.exited > 10)  # members reach their goals and leave
    np.testing.assert_allclose(state.time, 150 * sc.time_step)


def test_model_deterministic_and_ignores_external_agents() -> None:
    sc = load_scenario("crossing")

    def run(ext: bool, seed: int) -> CrowdState:
        model = GremlinsModel()
        state = model.reset(sc, np.random.default_rng(seed))
        robot = ExternalAgents.single((10.0, 10.0), (0.5, 0.0), 0.3)
        for _ in range(40):
            state = model.step(state, 0.1, robot if ext else None)
        return state

    a, b, c = run(False, 1), run(True, 1), run(False, 2)
    for name in ("positions", "velocities", "ids", "active"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.positions, c.positions)


def test_model_step_validation() -> None:
    model = GremlinsModel()
    sc = one_walker()
    with pytest.raises(ValueError, match="reset"):
        model.step(CrowdState.empty(1), 0.1)
    state = model.reset(sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt"):
        model.step(state, 0.0)
    with pytest.raises(ValueError, match="slots"):
        model.step(CrowdState.empty(3), 0.1)
    with pytest.raises(ValueError, match="batch"):
        model.reset(sc, np.random.default_rng(0), batch_size=0)
