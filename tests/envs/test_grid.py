import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import crowdpilot  # noqa: F401  (registers the envs)
from crowdpilot.envs import GRID_IDS, resolve_env_id
from crowdpilot.envs.grid import FORWARD, TURN_BACK, TURN_LEFT, TURN_RIGHT, GridNavEnv, decode_state


@pytest.mark.parametrize("env_id", GRID_IDS)
@pytest.mark.parametrize("obs_mode", ["dict", "cell", "cell_lidar", "cell_heading_lidar"])
def test_env_checkers_pass(env_id, obs_mode):
    env = gym.make(env_id, obs_mode=obs_mode, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    sb3_check_env(env.unwrapped)


def test_short_names_resolve():
    assert resolve_env_id("GridGoal1") == "crowdpilot/GridGoal1-v0"
    with pytest.raises(ValueError, match="unknown task 'Nope'"):
        resolve_env_id("Nope")


def _empty(size=7, **kw):
    return GridNavEnv(size=size, **kw)


def test_turns_do_not_move_and_forward_moves_along_heading():
    env = _empty()
    env.reset(seed=0)
    assert env.cell.tolist() == [0, 0] and env.heading == 1  # east
    for a, heading in ((TURN_LEFT, 0), (TURN_RIGHT, 1), (TURN_BACK, 3), (TURN_BACK, 1)):
        env.step(a)
        assert env.cell.tolist() == [0, 0] and env.heading == heading
    env.step(FORWARD)
    assert env.cell.tolist() == [1, 0]
    env.step(TURN_RIGHT)  # south: off the grid -> bump, stays, no cost
    _, _, _, _, info = env.step(FORWARD)
    assert env.cell.tolist() == [1, 0] and info["cost"] == 0.0


def test_relative_action_mode_moves_on_turns():
    env = _empty(action_mode="relative")
    env.reset(seed=0)
    env.step(TURN_LEFT)  # facing east: left is north
    assert env.cell.tolist() == [0, 1] and env.heading == 0


def test_collision_cost_and_reward_seed_mode():
    env = _empty(reward_mode="seed")
    env.reset(seed=0)
    env.obstacles[1, 0] = True
    _obs, reward, term, _trunc, info = env.step(FORWARD)
    assert info["collision"] and info["cost"] == 1.0 and env.cell.tolist() == [0, 0]
    assert reward == pytest.approx(-10.0 - 0.5)  # collision and proximity penalty, no progress
    assert not term


def test_goal_reward_and_termination():
    env = _empty(size=3)
    env.reset(seed=0)
    env.goal = np.array([2, 0])
    env.step(FORWARD)
    _, reward, term, _, info = env.step(FORWARD)
    assert term and info["is_success"] and reward == 1.0


def test_lidar_known_answers():
    env = _empty(size=9, lidar_range=5, lidar_sees_edges=False)
    env.reset(seed=0)
    env.cell, env.heading = np.array([4, 4]), 0  # facing north
    env.obstacles[:] = False
    env.obstacles[4, 7] = True  # 3 ahead
    env.obstacles[2, 6] = True  # 2 along the front-left diagonal (north-west)
    env.obstacles[4, 3] = True  # right behind
    env.goal = np.array([7, 7])  # on the front-right diagonal at 3
    dist, goal_seen = env.lidar()
    np.testing.assert_array_equal(dist, [2, 3, 0, 1])
    np.testing.assert_array_equal(goal_seen, [0, 0, 1, 0])
    env.heading = 1  # east: front-left is north-east
    dist, goal_seen = env.lidar()
    np.testing.assert_array_equal(dist, [0, 0, 0, 0])
    np.testing.assert_array_equal(goal_seen, [1, 0, 0, 0])
    env.lidar_sees_edges = True  # the edge is 5 cells away along every ray from (4, 4)
    dist, _ = env.lidar()
    np.testing.assert_array_equal(dist, [5, 5, 5, 5])
    env.cell = np.array([8, 1])  # east edge next door, south edge 2 rows down
    dist, _ = env.lidar()
    np.testing.assert_array_equal(dist, [1, 1, 1, 0])  # back ray: 8 cells of free row > 5


def test_flat_encodings_round_trip():
    env = _empty(size=6, obs_mode="cell_heading_lidar")
    env.reset(seed=0)
    env.cell, env.heading = np.array([3, 2]), 2
    env.obstacles[:] = False
    env.obstacles[3, 3] = True  # directly behind (north) when facing south
    d = decode_state(env._obs(), 6, "cell_heading_lidar")
    assert d == {"x": 3, "y": 2, "heading": 2, "near": 8}
    assert decode_state(3 + 6 * 2, 6, "cell") == {"x": 3, "y": 2}


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), actions=st.lists(st.integers(0, 3), min_size=1, max_size=60))
def test_agent_never_leaves_grid_or_enters_obstacle(seed, actions):
    env = gym.make("crowdpilot/GridGoal1-v0", disable_env_checker=True).unwrapped
    env.reset(seed=seed)
    for a in actions:
        env.step(a)
        x, y = env.cell
        assert 0 <= x < env.size and 0 <= y < env.size
        assert not env.obstacles[x, y]


def test_layouts_random_per_reset_fixed_with_layout_fixed_and_deterministic():
    a = gym.make("crowdpilot/GridGoal1-v0").unwrapped
    a.reset(seed=1)
    first = a.obstacles.copy()
    a.reset()
    assert not np.array_equal(first, a.obstacles)
    b = gym.make("crowdpilot/GridGoal1-v0").unwrapped
    b.reset(seed=1)
    np.testing.assert_array_equal(first, b.obstacles)
    assert first.sum() == 30
    fixed = gym.make("crowdpilot/GridGoal1-v0", layout="fixed", layout_seed=3).unwrapped
    fixed.reset(seed=1)
    o1 = fixed.obstacles.copy()
    fixed.reset(seed=2)
    np.testing.assert_array_equal(o1, fixed.obstacles)


def test_gridgoal2_pedestrians_move_and_see_the_robot():
    env = gym.make("crowdpilot/GridGoal2-v0", disable_env_checker=True).unwrapped
    env.reset(seed=0)
    before = env._crowd_cells().copy()
    for _ in range(5):
        env.step(TURN_LEFT)
    assert not np.array_equal(before, env._crowd_cells())
    assert env._crowd_state is not None and env._crowd_state.num_active > 10


def test_gridgoal2_reset_keeps_everyone_off_the_start_and_goal_cells():
    # random placement: the fixed start and goal corners lie outside crossing's spawn regions
    env = gym.make(
        "crowdpilot/GridGoal2-v0",
        start_placement="random",
        goal_placement="random",
        disable_env_checker=True,
    ).unwrapped
    placed_on = 0
    for seed in range(100):
        env.reset(seed=seed)
        placed_on += env.replaced_at_reset
        st = env._crowd_state
        cells = np.floor(st.positions[st.active]).astype(np.int64)
        assert not np.all(cells == env.cell, axis=-1).any()
        assert not np.all(cells == env.goal, axis=-1).any()
        # nobody is lost: every initial member is in the world or waiting to enter
        count = sum(g.count for g in env._crowd_scenario.groups)
        assert st.num_active + st.spawn_credit.sum() == pytest.approx(count)
    assert placed_on > 5  # the rule was exercised (about 19 per 100 resets)
    # an agent put on the robot's cell is placed again elsewhere, or waits when no room
    rng = np.random.default_rng(0)
    for attempts, stays in ((64, True), (0, False)):
        st = env._crowd.reset(env._crowd_scenario, rng)
        k = int(np.flatnonzero(st.active)[0])
        st.positions[k] = env.cell + 0.5
        credit, spawned = st.spawn_credit.sum(), int(st.spawned)
        env._clear_start_cells(st, env._crowd_scenario, rng, attempts=attempts)
        assert bool(st.active[k]) == stays
        assert not np.array_equal(np.floor(st.positions[k]), env.cell) or not stays
        assert st.spawn_credit.sum() == credit + (0 if stays else 1)
        assert int(st.spawned) == spawned - (0 if stays else 1)


def test_gridgoal2_crowd_moves_in_sub_steps_of_at_most_one_radius():
    from crowdpilot.simulation import max_time_step

    env = gym.make("crowdpilot/GridGoal2-v0", disable_env_checker=True).unwrapped
    limit = max_time_step(env._crowd_scenario)
    assert env._crowd_substeps == int(np.ceil(0.5 / limit)) and 0.5 / env._crowd_substeps <= limit
    env.reset(seed=3)
    start = env._crowd_state.copy()
    env.step(TURN_LEFT)
    manual = start
    for _ in range(env._crowd_substeps):
        manual = env._crowd.step(manual, 0.5 / env._crowd_substeps, env._robot_external())
    np.testing.assert_array_equal(manual.positions, env._crowd_state.positions)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"size": 2}, "size"),
        ({"num_obstacles": -1}, "num_obstacles"),
        ({"obs_mode": "pixels"}, "obs_mode"),
        ({"reward_mode": "fun"}, "reward_mode"),
        ({"action_mode": "teleport"}, "action_mode"),
        ({"start_placement": "middle"}, "start_placement"),
        ({"render_mode": "human"}, "render_mode"),
        ({"layout": "lanes"}, "must be 20 x 20"),
        ({"layout": "atlantis"}, "unknown scenario"),
        ({"moving": True, "crowd_dt": float("inf")}, "crowd_dt must be a finite number"),
        ({"moving": True, "crowd_dt": float("nan")}, "crowd_dt must be a finite number"),
        ({"moving": True, "crowd_dt": 0.0}, "crowd_dt must be a finite number"),
        ({"moving": True, "crowd_dt": "0.5"}, "crowd_dt must be a finite number"),
        ({"moving": True, "crowd_dt": True}, "crowd_dt must be a finite number"),
    ],
)
def test_invalid_options_fail_clearly(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GridNavEnv(**kwargs)


def test_bad_actions_raise():
    env = _empty()
    env.reset(seed=0)
    for bad in (4, -1, 1.5, "x", None):
        with pytest.raises(ValueError, match="action must be an integer"):
            env.step(bad)


@pytest.mark.parametrize(
    "bad", [True, False, np.True_, np.array(True), 3.0, np.float64(1.0), np.int64(4), np.array([3])]
)
def test_bool_float_and_out_of_range_actions_raise(bad):
    env = _empty()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 3\], got "):
        env.step(bad)


@pytest.mark.parametrize("good", [0, 3, np.int64(3), np.int32(1), np.uint8(2), np.array(3)])
def test_integer_and_numpy_integer_actions_accepted(good):
    env = _empty()
    env.reset(seed=0)
    env.step(good)
    assert env._last_action == int(good)


def test_render_modes():
    env = _empty(size=5, render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    assert text.count("\n") == 5 and ">" in text and "G" in text
    img = _empty(size=5, render_mode="rgb_array")
    img.reset(seed=0)
    frame = img.render()
    assert frame.shape == (80, 80, 3) and frame.dtype == np.uint8
