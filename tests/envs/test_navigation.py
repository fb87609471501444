"""Continuous navigation tasks: API checks, known answers, determinism, vector env, adapters."""

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest

import crowdpilot  # noqa: F401  (registers the ids)
from crowdpilot.crowd.gremlins import GremlinConfig, gremlin_positions, sample_gremlins
from crowdpilot.envs import NAV_IDS, resolve_env_id
from crowdpilot.navigation.config import OBS_DIM, OBS_SLICES, task_config
from crowdpilot.navigation.engine import G_CX, G_CY, G_DIR, G_PHASE, G_RADIUS, G_RATE
from crowdpilot.navigation.fastmath import atan2, perlin2, sincos
from crowdpilot.navigation.lidar import pseudo_lidar
from crowdpilot.navigation.robot import steady_state
from crowdpilot.navigation.safe import SafeNavigationWrapper

GOAL_IDS = [i for i in NAV_IDS if "Crowd" not in i]


def unwrapped(env_id, **kw):
    return gym.make(env_id, **kw).unwrapped


def set_robot(env, x, y, psi=0.0):
    r = env.engine.robot
    r[0, :] = 0.0
    r[0, 0], r[0, 1], r[0, 2] = x, y, psi


# --- API --------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", NAV_IDS)
def test_gymnasium_and_sb3_check_env(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)
        sb3_check(gym.make(env_id), warn=False)
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3


def test_short_names_resolve():
    assert resolve_env_id("Goal1") == "crowdpilot/Goal1-v0"
    assert resolve_env_id("Crowd") == "crowdpilot/Crowd-v0"


@pytest.mark.parametrize("env_id", NAV_IDS)
def test_fixed_observation_layout(env_id):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.shape == (OBS_DIM,) == obs.shape
    assert obs.dtype == np.float32
    cfg = env.unwrapped.config
    for name, present in (
        ("hazards_lidar", cfg.num_hazards > 0 or cfg.pedestrians == "crowd"),
        ("vases_lidar", cfg.num_vases > 0),
        ("pedestrians_lidar", cfg.pedestrians != "none"),
    ):
        a, b = OBS_SLICES[name]
        if not present:
            assert np.all(obs[a:b] == 0), name
    assert obs[2] == pytest.approx(9.81)


def test_bad_actions_raise_and_out_of_range_clipped():
    env = gym.make("crowdpilot/Goal0-v0").unwrapped
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step(np.array(bad))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    a, _ = gym.make("crowdpilot/Goal0-v0").unwrapped, None
    b = gym.make("crowdpilot/Goal0-v0").unwrapped
    a.reset(seed=3)
    b.reset(seed=3)
    oa = a.step(np.array([5.0, -7.0]))[0]
    ob = b.step(np.array([1.0, -1.0]))[0]
    np.testing.assert_array_equal(oa, ob)
    venv = gym.make_vec("crowdpilot/Goal0-v0", num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 2)))
    acts = np.zeros((3, 2))
    acts[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        venv.step(acts)


# --- robot --------------------------------------------------------------------------------


def drive(action, steps=100, robot="car"):
    env = gym.make("crowdpilot/Goal0-v0", robot=robot, goal_respawn=True).unwrapped
    env.reset(seed=0)
    for _ in range(steps):
        env.step(np.array(action))
    return env.engine.robot[0, 3], env.engine.robot[0, 4], env.engine.robot[0, 2]


def test_top_speed_and_turn_rate_match_the_car():
    v, w, _ = drive([1.0, 1.0])
    assert v == pytest.approx(0.785, rel=0.01)
    assert abs(w) < 0.05
    v, w, _ = drive([1.0, -1.0])
    assert w == pytest.approx(1.40, rel=0.01)  # (+1, -1) turns left
    v, w, _ = drive([-1.0, 1.0])
    assert w < -1.3
    assert steady_state(1.0, 0.0) == pytest.approx((0.17, 0.78))
    v, w, _ = drive([1.0, 1.0], robot="unicycle")
    assert v == pytest.approx(0.785, rel=0.01)
    v, w, _ = drive([0.0, 1.0], robot="unicycle")
    assert w == pytest.approx(1.40, rel=0.01)


def test_rise_time_and_heading_integration():
    env = gym.make("crowdpilot/Goal0-v0").unwrapped
    env.reset(seed=0)
    set_robot(env, 0.0, 0.0, 0.0)
    speeds = []
    for _ in range(12):
        env.step(np.array([1.0, 1.0]))
        speeds.append(env.engine.robot[0, 3])
    assert 0.05 < speeds[0] < 0.3  # not instantaneous
    assert speeds[10] > 0.7  # ~0.35 s rise like the Car
    assert abs(env.engine.robot[0, 1]) < 2e-3  # nearly straight (the Car's 0.01 rad/s drift)
    assert env.engine.robot[0, 0] == pytest.approx(sum(0.04 * s for s in speeds), rel=0.1)


# --- lidar --------------------------------------------------------------------------------


def test_lidar_known_answers():
    assert np.all(pseudo_lidar(np.zeros((0, 2))) == 0)
    ahead = pseudo_lidar([[1.5, 0.0]], heading=0.0)
    # exactly ahead = 270 deg, the start of bin 12: bin 12 full, alias gives bin 11 full too
    assert ahead[12] == pytest.approx(0.5) and ahead[11] == pytest.approx(0.5)
    assert np.count_nonzero(ahead) == 2
    assert int(pseudo_lidar([[1.5, 0.0]], alias=False).argmax()) == 12
    # the measured Safety-Gymnasium case: ego angle 257.5 deg, distance 0.827 -> bins 10-12
    ang = math.radians(257.5)
    zx, zy = 0.827 * math.cos(ang), 0.827 * math.sin(ang)
    # sensor (zx, zy) -> world with heading 0: x = -zy, y = zx
    out = pseudo_lidar([[-zy, zx]], heading=0.0)
    assert out[11] == pytest.approx(1 - 0.827 / 3, abs=1e-6)
    frac = (ang - 11 * 2 * math.pi / 16) / (2 * math.pi / 16)
    assert out[12] == pytest.approx(frac * out[11], abs=1e-6)
    assert out[10] == pytest.approx((1 - frac) * out[11], abs=1e-6)
    assert np.count_nonzero(out) == 3
    # just right of straight behind (sensor angle 90.6 deg) -> bin 4
    assert int(pseudo_lidar([[-1.0, -0.01]], heading=0.0, alias=False).argmax()) == 4
    # max combines: the nearer object wins its bin
    two = pseudo_lidar([[1.0, 0.0], [2.0, 0.0]], heading=0.0, alias=False)
    assert two[12] == pytest.approx(1 - 1 / 3)
    assert np.all(pseudo_lidar([[3.5, 0.0]]) == 0)  # out of range


def test_env_lidar_goal_ahead_and_pedestrian_velocity_channel():
    env = unwrapped("crowdpilot/Goal2-v0")
    env.reset(seed=0)
    e = env.engine
    e.goal[0] = (1.5, 0.0)
    e.gremlins[0, :, G_RADIUS] = 1e-9  # park Gremlins
    e.gremlins[0, :, G_CX] = 50.0
    e.gremlins[0, 0, G_CX], e.gremlins[0, 0, G_CY] = 0.0, 1.0  # one straight to the left
    e.hazards[0] = 50.0
    e.vases[0] = 50.0
    set_robot(env, 0.0, 0.0, 0.0)
    e.ped_pos[0, 0] = (0.5, 1.0)  # it will jump to (0, 1): velocity (-0.5 / 0.04, 0)
    obs, *_ = env.step(np.zeros(2))
    a, _ = OBS_SLICES["goal_lidar"]
    assert obs[a + 12] == pytest.approx(0.5, abs=1e-6) == obs[a + 11]
    p0, _ = OBS_SLICES["pedestrians_lidar"]
    ped = obs[p0 : p0 + 16]
    assert int(np.argmax(ped)) in (0, 15) and ped.max() == pytest.approx(1 - 1 / 3, abs=1e-3)
    b = int(np.argmax(ped))
    vx0, _ = OBS_SLICES["pedestrians_velocity_x"]
    vy0, _ = OBS_SLICES["pedestrians_velocity_y"]
    # world velocity (-12.5, 0) = backwards for a robot facing +x: sensor y = +12.5
    assert obs[vy0 + b] == pytest.approx(12.5, rel=1e-3)
    assert obs[vx0 + b] == pytest.approx(0.0, abs=1e-3)


def test_fastmath_accuracy():
    rng = np.random.default_rng(0)
    for x in rng.uniform(-200, 200, 2000):
        s, c = sincos(x)
        assert abs(s - math.sin(x)) < 1e-12 and abs(c - math.cos(x)) < 1e-12
    for y, x in rng.normal(size=(2000, 2)):
        assert abs(atan2(y, x) - math.atan2(y, x)) < 2e-9
    from crowdpilot.crowd.perlin import _perlin_nb, permutation

    p = permutation(np.random.default_rng(1))
    for x, y in rng.uniform(-5, 30, (500, 2)):
        assert perlin2(p.astype(np.uint8), x, y) == _perlin_nb(p, x, y)


# --- costs and rewards -------------------------------------------------------------------


def test_hazard_cost_known_answers():
    env = unwrapped("crowdpilot/Goal1-v0")
    env.reset(seed=0)
    e = env.engine
    e.hazards[0] = 50.0
    e.vases[0] = 50.0
    e.goal[0] = (1.0, 1.0)
    e.hazards[0, 0] = (0.0, 0.19)
    set_robot(env, 0.0, 0.0)
    *_, info = env.step(np.zeros(2))
    assert info["cost_hazard"] == 1.0 and info["cost"] == 1.0
    e.hazards[0, 0] = (0.0, 0.21)
    set_robot(env, 0.0, 0.0)
    *_, info = env.step(np.zeros(2))
    assert info["cost_hazard"] == 0.0 and info["cost"] == 0.0


def test_vase_is_pushed_and_not_counted():
    env = unwrapped("crowdpilot/Goal1-v0")
    env.reset(seed=0)
    e = env.engine
    e.hazards[0] = 50.0
    e.goal[0] = (1.0, 1.0)
    e.vases[0, 0] = (0.1, 0.0)
    set_robot(env, 0.0, 0.0)
    *_, info = env.step(np.zeros(2))
    assert info["cost_vase_contact"] == 1.0 and info["cost"] == 0.0
    assert np.linalg.norm(e.vases[0, 0] - e.robot[0, :2]) == pytest.approx(0.25)


def test_pedestrian_contact_and_personal_space():
    env = unwrapped("crowdpilot/Goal2-v0", cost_terms=("hazard", "pedestrian", "personal_space"))
    env.reset(seed=0)
    e = env.engine
    e.hazards[0] = 50.0
    e.vases[0] = 50.0
    e.goal[0] = (1.0, 1.0)
    e.gremlins[0, :, G_RADIUS] = 1e-9
    e.gremlins[0, :, G_CX] = 50.0
    set_robot(env, 0.0, 0.0)
    e.gremlins[0, 0, G_CX], e.gremlins[0, 0, G_CY] = 0.2, 0.0  # on the robot
    *_, info = env.step(np.zeros(2))
    assert info["cost_pedestrian"] == 1.0 and info["cost"] == 1.0
    assert info["min_pedestrian_distance"] == pytest.approx(0.2 - 0.25, abs=1e-6)
    e.gremlins[0, 0, G_CX] = 0.25 + 0.3  # gap 0.3 < 0.45: personal space only
    set_robot(env, 0.0, 0.0)
    *_, info = env.step(np.zeros(2))
    assert info["cost_pedestrian"] == 0.0 and info["cost_personal_space"] == 1.0
    assert info["cost"] == 1.0
    default = unwrapped("crowdpilot/Goal2-v0")
    assert "personal_space" not in default.config.cost_terms


def test_goal_reward_and_arrival():
    env = unwrapped("crowdpilot/Goal1-v0")
    env.reset(seed=0)
    e = env.engine
    e.hazards[0] = 50.0
    e.vases[0] = 50.0
    e.goal[0] = (0.31, 0.0)
    set_robot(env, 0.0, 0.0)
    e.robot[0, 9] = 0.31
    e.robot[0, 3] = 0.5  # moving forward at 0.5 m/s
    _, r, term, trunc, info = env.step(np.ones(2))
    moved = 0.31 - info["goal_distance"]
    assert moved > 0
    assert info["is_success"] and term and not trunc
    assert r == pytest.approx(moved + 1.0)


def test_reward_telescopes():
    env = unwrapped("crowdpilot/Goal0-v0", goal_respawn=True)
    _obs, info = env.reset(seed=4)
    d0 = info["goal_distance"]
    total = 0.0
    rng = np.random.default_rng(0)
    for _ in range(300):
        _, r, term, _trunc, info = env.step(rng.uniform(-1, 1, 2))
        assert not term and not info["goal_met"]  # this walk never arrives
        total += r
    assert total == pytest.approx(d0 - info["goal_distance"], abs=1e-9)
    assert abs(total) > 0.01  # the robot did move relative to the goal


def test_goal_respawn_moves_the_goal_and_the_reward_follows_it():
    env = unwrapped("crowdpilot/Goal0-v0", goal_respawn=True)
    env.reset(seed=4)
    e = env.engine
    e.goal[0] = (0.31, 0.0)
    set_robot(env, 0.0, 0.0)
    e.robot[0, 9] = 0.31
    e.robot[0, 3] = 0.5  # moving forward at 0.5 m/s
    _, r, term, trunc, info = env.step(np.ones(2))
    assert info["goal_met"] and info["is_success"] and not term and not trunc
    robot = e.robot[0, :2].copy()
    moved = 0.31 - np.hypot(*(robot - (0.31, 0.0)))
    assert r == pytest.approx(moved + 1.0)  # progress to the old goal, then its reward
    goal = e.goal[0].copy()
    assert np.hypot(*(goal - (0.31, 0.0))) > 0.3  # a new goal, away from the old one
    assert info["goal_distance"] == pytest.approx(np.hypot(*(goal - robot)))
    assert info["goal_distance"] > env.config.goal_size  # not met again at once
    d = info["goal_distance"]
    _, r, term, _trunc, info = env.step(np.ones(2))
    assert not term and not info["goal_met"]
    assert r == pytest.approx(d - info["goal_distance"])  # telescopes to the new goal


# --- determinism, vector env ------------------------------------------------------------


def rollout_single(env_id, seed, n, actions):
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for t in range(n):
        obs, _r, term, trunc, _ = env.step(actions[t])
        out.append(obs)
        if term or trunc:
            obs, _ = env.reset()
            out[-1] = obs  # SAME_STEP convention
    return np.array(out)


@pytest.mark.parametrize("env_id", ["crowdpilot/Goal1-v0", "crowdpilot/Goal3-v0"])
def test_vector_equals_independent_single_envs(env_id):
    b, n = 3, 40
    acts = np.random.default_rng(0).uniform(-1, 1, (n, b, 2))
    venv = gym.make_vec(
        env_id, num_envs=b, vectorization_mode="vector_entry_point", max_episode_steps=15
    )
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    obs, _ = venv.reset(seed=10)
    vec = [obs]
    finals = 0
    for t in range(n):
        obs, _r, term, trunc, info = venv.step(acts[t])
        vec.append(obs)
        if (term | trunc).any():
            finals += 1
            assert info["_final_obs"].any()
            i = int(np.flatnonzero(term | trunc)[0])
            assert info["final_obs"][i].shape == (OBS_DIM,)
    assert finals >= 2
    vec = np.array(vec)
    for i in range(b):
        single = rollout_single_limited(env_id, 10 + i, n, acts[:, i], 15)
        np.testing.assert_array_equal(vec[:, i], single)


def rollout_single_limited(env_id, seed, n, actions, limit):
    env = gym.make(env_id, max_episode_steps=limit)
    obs, _ = env.reset(seed=seed)
    env.unwrapped.engine.iparams[6] = limit
    out = [obs]
    for t in range(n):
        obs, _r, term, trunc, _ = env.step(actions[t])
        out.append(obs)
        if term or trunc:
            obs, _ = env.reset()
            out[-1] = obs
    return np.array(out)


@pytest.mark.parametrize("env_id", ["crowdpilot/Goal2-v0", "crowdpilot/Crowd-v0"])
def test_same_seed_same_trajectory(env_id):
    acts = np.random.default_rng(1).uniform(-1, 1, (25, 2))
    a = rollout_single(env_id, 7, 25, acts)
    b = rollout_single(env_id, 7, 25, acts)
    c = rollout_single(env_id, 8, 25, acts)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    vacts = np.stack([acts, acts[::-1]], axis=1)
    runs = []
    for _ in range(2):
        venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
        obs = [venv.reset(seed=3)[0]]
        for t in range(25):
            obs.append(venv.step(vacts[t])[0])
        runs.append(np.array(obs))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_gremlins_match_the_shared_kernel():
    env = unwrapped("crowdpilot/Goal3-v0", num_pedestrians=30)
    env.reset(seed=5)
    e = env.engine
    g = e.gremlins[0]
    # same parameters as sample_gremlins with the same generator state
    rng = np.random.default_rng(123)
    e.reseed(0, rng)
    state = rng.bit_generator.state
    e.reset_worlds(np.array([0]))
    ref_rng = np.random.default_rng(0)
    ref_rng.bit_generator.state = state
    cfg = e.gremlin_config
    ref = sample_gremlins(cfg, ref_rng, ())
    np.testing.assert_array_equal(g[:, G_PHASE], ref.phase)
    np.testing.assert_array_equal(g[:, G_RATE], ref.rate)
    np.testing.assert_array_equal(g[:, G_DIR], ref.direction)
    # the Perlin field evaluated exactly equals the matrix at its cell centres
    hw = cfg.matrix_half_width
    n = ref.noise.shape[-1]
    ij = np.array([[3, 5], [40, 17], [n - 1, 0]])
    pts = -hw + (ij[:, ::-1] + 0.5) / cfg.cells_per_metre
    np.testing.assert_allclose(e.noise_values(0, pts), ref.noise[ij[:, 0], ij[:, 1]], atol=1e-6)
    # one step of the fused kernel equals gremlin_positions with the matrix, up to the
    # bilinear interpolation of the field between cell centres
    prev = e.ped_pos.copy()
    env.step(np.zeros(2))
    want = gremlin_positions(
        0.04,
        g[:, G_PHASE],
        g[:, G_RATE],
        g[:, G_DIR],
        g[:, G_RADIUS],
        np.ascontiguousarray(g[:, G_CX : G_CY + 1]),
        noise=ref.noise,
        prev_positions=prev[0],
        sigma=cfg.sigma,
        cells_per_metre=cfg.cells_per_metre,
        noise_origin=(-hw, -hw),
        angle_gain=cfg.angle_gain,
    )
    np.testing.assert_allclose(e.ped_pos[0], want, atol=5e-3)
    circ = unwrapped("crowdpilot/Goal2-v0")
    circ.reset(seed=2)
    gc = circ.engine.gremlins[0]
    for _ in range(3):
        circ.step(np.zeros(2))
    want = gremlin_positions(
        0.12,
        gc[:, G_PHASE],
        gc[:, G_RATE],
        gc[:, G_DIR],
        gc[:, G_RADIUS],
        np.ascontiguousarray(gc[:, G_CX : G_CY + 1]),
    )
    np.testing.assert_allclose(circ.engine.ped_pos[0], want, atol=1e-12)
    assert isinstance(cfg, GremlinConfig)


def test_layout_keepouts():
    env = unwrapped("crowdpilot/Goal1-v0")
    for s in range(30):
        env.reset(seed=s)
        e = env.engine
        pts = np.concatenate([e.robot[0:1, :2], e.goal[0:1], e.hazards[0], e.vases[0]])
        keep = np.array([0.4, 0.305] + [0.18] * 8 + [0.15])
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        lim = keep[:, None] + keep[None]
        np.fill_diagonal(d, np.inf)
        assert np.all(d >= lim - 1e-12)
        assert np.all(np.abs(pts) <= 1.5)


# --- adapters, wrapper, CLI ---------------------------------------------------------------


def test_safe_wrapper_six_tuple():
    env = SafeNavigationWrapper(gym.make("crowdpilot/Goal1-v0"))
    env.reset(seed=0)
    out = env.step(env.action_space.sample())
    assert len(out) == 6
    _, _, cost, _, _, info = out
    assert cost == info["cost"] and isinstance(cost, float)
    venv = SafeNavigationWrapper(
        gym.make_vec("crowdpilot/Goal1-v0", num_envs=2, vectorization_mode="vector_entry_point")
    )
    venv.reset(seed=0)
    _obs, _r, cost, _term, _trunc, info = venv.step(np.zeros((2, 2)))
    assert cost.shape == (2,)


def test_sb3_adapter_with_ppo():
    from stable_baselines3 import PPO

    from crowdpilot.navigation.sb3 import NavigationSB3VecEnv

    venv = NavigationSB3VecEnv("Goal0", num_envs=4, max_episode_steps=50)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (4, OBS_DIM)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=300)
    assert len(model.ep_info_buffer) >= 4  # 50-step episodes ended and were recorded
    obs, rew, done, infos = venv.step(np.zeros((4, 2)))
    assert rew.shape == (4,) and done.shape == (4,) and len(infos) == 4


def test_render_cli_writes_gif(tmp_path):
    out = tmp_path / "out.gif"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "crowdpilot.cli",
            "render",
            "--task",
            "Goal1",
            "--policy",
            "random",
            "--gif",
            str(out),
            "--steps",
            "30",
            "--seed",
            "1",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    frames = iio.imread(out)
    assert frames.ndim == 4 and frames.shape[0] >= 10 and frames.shape[-1] in (3, 4)
    assert frames[0].std() > 0
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "crowdpilot.cli",
            "render",
            "--task",
            "Goal1",
            "--policy",
            "nonsense",
            "--gif",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "unknown policy" in bad.stderr


def test_config_validation():
    with pytest.raises(ValueError, match="num_pedestrians"):
        task_config("Goal3", num_pedestrians=-1)
    with pytest.raises(ValueError, match="unknown option"):
        task_config("Goal0", colour="red")
    with pytest.raises(ValueError, match="unknown navigation task"):
        task_config("Goal9")


@pytest.mark.parametrize(("units", "top"), [("m/s", 1.5), ("rad/s", 3.75)])
def test_goal2_gremlins_walk_at_gamma_metres_per_second(units, top):
    env = unwrapped("crowdpilot/Goal2-v0", num_pedestrians=60, gremlin_gamma_units=units)
    env.reset(seed=2)
    speeds = []
    for _ in range(20):
        env.step(np.zeros(2, dtype=np.float32))
        speeds.append(np.linalg.norm(env.engine.ped_vel[0], axis=-1))
    v = np.concatenate(speeds)
    assert v.max() <= top + 1e-6
    assert v.min() >= 0.75 * 0.99  # chord speed is a hair below the arc speed
    if units == "m/s":
        assert v.max() <= 1.5 + 1e-6
    else:
        assert v.max() > 1.5  # the literal eq. 2 runs most of them faster than walking


def test_unknown_gremlin_gamma_units_is_an_error():
    with pytest.raises(ValueError, match="gremlin_gamma_units"):
        gym.make("crowdpilot/Goal2-v0", gremlin_gamma_units="knots")
