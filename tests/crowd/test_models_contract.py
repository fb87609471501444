"""Behaviour every crowd model must share (parametrized over the registry)."""

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from crowdpilot.crowd.registry import MODEL_NAMES, make_model
from crowdpilot.crowd.state import ExternalAgents
from crowdpilot.world import load_scenario, parse_scenario
from crowdpilot.world.scenario import ScenarioError

MODELS = list(MODEL_NAMES)


def _run(model_name, scenario, steps, seed, external=None):
    model = make_model(model_name)
    rng = np.random.default_rng(seed)
    state = model.reset(scenario, rng)
    states = [state]
    for _ in range(steps):
        state = model.step(state, scenario.time_step, external)
        states.append(state)
    return states


def _assert_valid(scenario, state):
    a = state.active
    p, r = state.positions[a], state.radii[a]
    assert np.all(np.isfinite(state.positions)) and np.all(np.isfinite(state.velocities))
    # Nobody ends a step inside an obstacle or outside the map (1 mm tolerance).
    assert np.all(scenario.map.obstacle_distance(p) >= -1e-3), "agent inside an obstacle"
    assert np.all(scenario.map.boundary_distance(p) >= -1e-3), "agent outside the map"
    assert np.all(scenario.map.clearance(p) >= r - 0.05)
    # Conservation: agents enter only by spawning and leave only through goals.
    np.testing.assert_array_equal(state.spawned - state.exited, state.num_active)
    assert np.all(state.ids[~a] == -1)


@pytest.mark.parametrize("model_name", MODELS)
def test_same_seed_same_trajectories_bit_for_bit(model_name):
    sc = load_scenario("intersection")
    a = _run(model_name, sc, 25, seed=7)
    b = _run(model_name, sc, 25, seed=7)
    c = _run(model_name, sc, 25, seed=8)
    for sa, sb in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa.positions, sb.positions)
        np.testing.assert_array_equal(sa.active, sb.active)
        np.testing.assert_array_equal(sa.ids, sb.ids)
    assert not np.array_equal(a[-1].positions, c[-1].positions)


@pytest.mark.parametrize("model_name", MODELS)
def test_step_leaves_input_state_unchanged_and_advances_time(model_name):
    sc = load_scenario("open")
    model = make_model(model_name)
    s0 = model.reset(sc, np.random.default_rng(0))
    snapshot = s0.copy()
    s1 = model.step(s0, 0.1)
    for k, v in snapshot.__dict__.items():
        np.testing.assert_array_equal(getattr(s0, k), v, err_msg=k)
    assert float(s1.time) == pytest.approx(0.1)
    assert s1.capacity == s0.capacity


@pytest.mark.parametrize("model_name", MODELS)
@pytest.mark.parametrize("scenario_name", ["open", "lanes", "crossing", "intersection", "mall"])
def test_builtin_scenarios_stay_valid(model_name, scenario_name):
    sc = load_scenario(scenario_name)
    states = _run(model_name, sc, 40, seed=1)
    for s in states[::5]:
        _assert_valid(sc, s)
    moved = np.linalg.norm(states[-1].velocities[states[-1].active], axis=-1)
    assert moved.mean() > 0.3  # people walk


@pytest.mark.parametrize("model_name", MODELS)
@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")])
def test_bad_dt_raises(model_name, dt):
    sc = load_scenario("open")
    model = make_model(model_name)
    s = model.reset(sc, np.random.default_rng(0))
    with pytest.raises(ValueError, match="dt"):
        model.step(s, dt)


@pytest.mark.parametrize("model_name", MODELS)
def test_external_agents_with_nan_rejected(model_name):
    with pytest.raises(ValueError, match="NaN"):
        ExternalAgents.single((np.nan, 1.0), (0.0, 0.0), 0.3)


_SCENARIO_TEMPLATE = """
name = "random"
[map]
width = {w}
height = {h}
{obstacles}
[[groups]]
name = "a"
spawn = {{ min = [0.2, 0.2], max = [{sx}, {hh}] }}
goal = {{ min = [{gx}, 0.0], max = [{w}, {h}] }}
count = {n}
inflow = 0.5
speed = [0.8, 1.6]
radius = [0.2, 0.3]
[[groups]]
name = "b"
spawn = {{ min = [{gx}, 0.2], max = [{wm}, {hh}] }}
goal = {{ min = [0.0, 0.0], max = [{sx}, {h}] }}
count = {n}
speed = [0.8, 1.6]
"""


@st.composite
def random_scenarios(draw):
    w = draw(st.floats(8.0, 20.0))
    h = draw(st.floats(4.0, 12.0))
    obstacles = []
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["rect", "circle", "polygon"]))
        cx = draw(st.floats(0.3 * w, 0.7 * w))
        cy = draw(st.floats(0.1 * h, 0.9 * h))
        s = draw(st.floats(0.3, 1.2))
        if kind == "rect":
            obstacles.append(
                f'[[obstacles]]\ntype = "rect"\nmin = [{cx - s}, {cy - s}]\n'
                f"max = [{cx + s}, {cy + 0.5 * s}]"
            )
        elif kind == "circle":
            obstacles.append(f'[[obstacles]]\ntype = "circle"\ncenter = [{cx}, {cy}]\nradius = {s}')
        else:
            obstacles.append(
                f'[[obstacles]]\ntype = "polygon"\npoints = [[{cx - s}, {cy - s}], '
                f"[{cx + s}, {cy - s}], [{cx}, {cy + s}]]"
            )
    text = _SCENARIO_TEMPLATE.format(
        w=w,
        h=h,
        hh=h - 0.2,
        wm=w - 0.2,
        sx=0.2 * w,
        gx=0.8 * w,
        n=draw(st.integers(1, 12)),
        obstacles="\n".join(obstacles),
    )
    try:
        return parse_scenario(text, source="hypothesis")
    except ScenarioError as exc:  # obstacles closing the map are refused, as they should be
        assume("cannot be reached" not in str(exc))
        raise


@pytest.mark.parametrize("model_name", MODELS)
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario=random_scenarios(), seed=st.integers(0, 2**16))
def test_random_scenarios_no_agent_in_obstacles_and_conserved(model_name, scenario, seed):
    for s in _run(model_name, scenario, 15, seed=seed):
        _assert_valid(scenario, s)


@pytest.mark.parametrize("model_name", MODELS)
def test_crowd_sees_the_robot(model_name):
    """A robot standing in the flow changes pedestrian paths (except scripted Gremlins)."""
    sc = load_scenario("lanes")
    robot = ExternalAgents.single((15.0, 3.0), (0.0, 0.0), 0.4)
    with_robot = _run(model_name, sc, 80, seed=3, external=robot)[-1]
    without = _run(model_name, sc, 80, seed=3)[-1]
    if model_name == "gremlins":
        np.testing.assert_array_equal(with_robot.positions, without.positions)
        return
    assert not np.allclose(with_robot.positions, without.positions)
    a = with_robot.active
    gap = np.linalg.norm(with_robot.positions[a] - [15.0, 3.0], axis=-1) - with_robot.radii[a]
    assert gap.min() > 0.4 - 0.1  # nobody walks through the robot
