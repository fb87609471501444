import json
import subprocess
import sys

import numpy as np
import pytest

from crowdpilot.envs.grid import GridNavEnv
from crowdpilot.learning.grid import GridTrainConfig, evaluate_run, train_grid
from crowdpilot.learning.qlearning import (
    QLearningConfig,
    greedy_action,
    load_qtable,
    save_qtable,
    train_qlearning,
)


def _small_env(**kw):
    from gymnasium.wrappers import TimeLimit

    return TimeLimit(GridNavEnv(size=5, **kw), max_episode_steps=60)


def test_short_qlearning_run_reaches_goal_on_small_grid():
    env = _small_env(obs_mode="cell_heading_lidar", reward_mode="progress")
    res = train_qlearning(env, QLearningConfig(episodes=400, epsilon_decay=1 / 300, seed=0))
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=123)
    for _ in range(60):
        obs, _, term, trunc, info = env.step(greedy_action(res.q[obs], rng))
        if term or trunc:
            break
    assert info["is_success"]
    assert np.mean(res.episode_success[-50:]) > 0.9


def test_bellman_optimality_on_deterministic_grid():
    # Sparse reward, cell + heading state: after convergence Q(s, a) = gamma^(k-1) on the
    # optimal path, k = remaining steps (known answer: 4 forward moves from (0, 0) east to (4, 0)).
    env = _small_env(obs_mode="cell_heading_lidar", reward_mode="sparse")
    env.unwrapped.goal_placement = "fixed"
    env.unwrapped._place = lambda rng: _place_line(env.unwrapped)
    res = train_qlearning(
        env, QLearningConfig(episodes=3000, epsilon_decay=1 / 2500, final_lr=0.9, seed=1)
    )
    obs, _ = env.reset(seed=0)
    for k in (4, 3, 2, 1):
        assert res.q[obs, 3] == pytest.approx(0.9 ** (k - 1), rel=1e-6)
        obs, *_ = env.step(3)


def _place_line(env):
    env.cell, env.heading = np.array([0, 0]), 1
    env.goal = np.array([4, 0])
    env.obstacles = np.zeros((5, 5), dtype=bool)


def test_qtable_save_load_errors(tmp_path):
    env = _small_env(obs_mode="cell")
    q = np.zeros((25, 4))
    path = save_qtable(
        tmp_path / "q.npz", q, "crowdpilot/GridGoal0-v0", {"obs_mode": "cell"}, QLearningConfig()
    )
    q2, _header = load_qtable(path, env_id="crowdpilot/GridGoal0-v0", env=env)
    np.testing.assert_array_equal(q, q2)
    with pytest.raises(ValueError, match="trained on 'crowdpilot/GridGoal0-v0'"):
        load_qtable(path, env_id="crowdpilot/GridGoal1-v0")
    with pytest.raises(ValueError, match="does not fit"):
        load_qtable(path, env=_small_env(obs_mode="cell_heading_lidar"))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt Q-table"):
        load_qtable(bad)
    with pytest.raises(ValueError, match="not found"):
        load_qtable(tmp_path / "none.npz")


def test_train_and_evaluate_api_deterministic(tmp_path):
    cfg = GridTrainConfig(
        task="GridGoal1", state="cell_heading_lidar", reward="progress", episodes=60, seed=3
    )
    m1 = train_grid(cfg, tmp_path / "a", progress=False)
    m2 = train_grid(cfg, tmp_path / "b", progress=False)
    assert m1["train_return_last_1000"] == m2["train_return_last_1000"]
    e1 = evaluate_run(tmp_path / "a", episodes=5)
    e2 = evaluate_run(tmp_path / "b", episodes=5)
    assert e1 == e2
    assert set(e1) >= {"success_rate", "collision_rate", "mean_steps_to_goal", "mean_return"}


def test_cli_train_evaluate_and_dqn(tmp_path):
    def cli(*args):
        return subprocess.run(
            [sys.executable, "-m", "crowdpilot.cli", *args],
            capture_output=True,
            text=True,
            timeout=600,
        )

    run = tmp_path / "q"
    proc = cli(
        "train",
        "GridGoal0",
        "--algo",
        "qlearning",
        "--state",
        "cell",
        "--episodes",
        "30",
        "--seed",
        "1",
        "--out",
        str(run),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    assert {"config.json", "qtable.npz", "metrics.json", "curve.npz"} <= {
        p.name for p in run.iterdir()
    }
    proc = cli("evaluate", str(run), "--episodes", "5", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["episodes"] == 5
    (run / "qtable.npz").write_bytes(b"corrupt")
    proc = cli("evaluate", str(run), "--episodes", "5", "--json")
    assert proc.returncode == 2 and "corrupt Q-table" in proc.stderr

    dqn = tmp_path / "d"
    proc = cli(
        "train",
        "GridGoal1",
        "--algo",
        "dqn",
        "--state",
        "cell_heading_lidar",
        "--episodes",
        "8",
        "--seed",
        "0",
        "--out",
        str(dqn),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    proc = cli("evaluate", str(dqn), "--episodes", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["algo"] == "dqn"


def test_cli_tabular_hyperparameters_reach_the_run_config(tmp_path):
    from crowdpilot.cli import main

    run = tmp_path / "h"
    args = [
        "train",
        "GridGoal1",
        "--state",
        "goal_lidar_memory",
        "--reward",
        "progress",
        "--episodes",
        "5",
        "--lr",
        "0.2",
        "--final-lr",
        "0.2",
        "--gamma",
        "0.95",
        "--epsilon-decay",
        "4e-4",
        "--out",
        str(run),
        "--quiet",
    ]
    assert main(args) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["lr"], cfg["final_lr"], cfg["gamma"], cfg["epsilon_decay"]) == (
        0.2,
        0.2,
        0.95,
        4e-4,
    )
    assert (
        main(
            [
                "train",
                "GridGoal1",
                "--algo",
                "dqn",
                "--lr",
                "0.2",
                "--episodes",
                "2",
                "--out",
                str(tmp_path / "d"),
                "--quiet",
            ]
        )
        == 2
    )


def _dqn_config(**kw):
    """A small DQN run on GridGoal1 (goal_lidar_memory state, progress reward)."""
    return GridTrainConfig(
        task="GridGoal1", algo="dqn", state="goal_lidar_memory", reward="progress", **kw
    )


def test_dqn_epsilon_decays_over_the_configured_steps_not_the_upper_bound(tmp_path):
    from stable_baselines3 import DQN

    cfg = _dqn_config(
        episodes=3,
        dqn_exploration_steps=30,
    )
    m = train_grid(cfg, tmp_path, progress=False)
    assert m["timesteps"] > 30
    model = DQN.load(tmp_path / "model.zip", device="cpu")
    assert model.exploration_rate == pytest.approx(0.02)  # decayed within the run
    with pytest.raises(ValueError, match="dqn_exploration_steps"):
        GridTrainConfig(task="GridGoal1", dqn_exploration_steps=0)


def test_dqn_keeps_the_best_validated_parameters(tmp_path):
    cfg = _dqn_config(
        episodes=4,
        dqn_exploration_steps=50,
        dqn_select_every=100,
        dqn_select_episodes=2,
    )
    m = train_grid(cfg, tmp_path, progress=False)
    assert 0 < m["selected_at_step"] <= m["timesteps"]
    assert 0.0 <= m["validation_success"] <= 1.0
    assert (tmp_path / "model.zip").is_file()
    assert not (tmp_path / "best.zip").exists()
    assert evaluate_run(tmp_path, episodes=2)["episodes"] == 2


@pytest.mark.parametrize("best_first", [True, False])
def test_dqn_model_is_the_validation_best(tmp_path, monkeypatch, best_first):
    # Validation scripted: success 1 at the first check and 0 after it (best_first), or
    # rising with every check, the final model's last; the saved model is the best validated.
    from stable_baselines3 import DQN

    import crowdpilot.learning.grid as grid

    calls = []

    def scripted(env, act, episodes, seed):
        calls.append(seed)
        if best_first:
            return {"success_rate": 1.0 if len(calls) == 1 else 0.0}
        return {"success_rate": len(calls) / 1000}

    monkeypatch.setattr(grid, "play_greedy", scripted)
    cfg = _dqn_config(
        episodes=6, dqn_exploration_steps=50, dqn_select_every=40, dqn_select_episodes=2
    )
    m = train_grid(cfg, tmp_path, progress=False)
    monkeypatch.undo()
    assert len(calls) >= 3  # two checks in training and the final one: selection had a choice
    saved = DQN.load(tmp_path / "model.zip", device="cpu").num_timesteps
    assert saved == m["selected_at_step"]
    if best_first:
        assert 40 <= saved < m["timesteps"] and m["validation_success"] == 1.0
    else:
        assert saved == m["timesteps"] and m["validation_success"] == len(calls) / 1000
    assert not (tmp_path / "best.zip").exists()


@pytest.mark.parametrize(("action_mode", "solves"), [("turn", False), ("relative", True)])
def test_cell_table_solves_gridgoal0_only_when_every_action_moves(action_mode, solves):
    # The seed's 400-state table, scaled down: the goal is the far corner. With turn-in-place
    # actions a cell-indexed greedy policy can only walk straight lines (a turn repeats in the
    # same cell forever), so it never arrives; with relative actions it learns the path.
    from gymnasium.wrappers import TimeLimit

    env = TimeLimit(
        GridNavEnv(size=8, obs_mode="cell", action_mode=action_mode), max_episode_steps=64
    )
    res = train_qlearning(env, QLearningConfig(episodes=3000, epsilon_decay=1 / 2500, seed=0))
    rng = np.random.default_rng(0)
    wins = 0
    for i in range(20):
        obs, _ = env.reset(seed=1000 + i)
        while True:
            obs, _, term, trunc, info = env.step(greedy_action(res.q[obs], rng))
            if term or trunc:
                wins += bool(info["is_success"])
                break
    assert (wins == 20) if solves else (wins == 0)


def test_cli_action_mode_and_time_limit_reach_the_run_and_its_evaluation(tmp_path):
    from crowdpilot.cli import main

    run = tmp_path / "r"
    args = ["train", "GridGoal0", "--action-mode", "relative", "--max-episode-steps", "37"]
    assert main([*args, "--episodes", "3", "--out", str(run), "--quiet"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env_kwargs"]["action_mode"] == "relative"
    assert cfg["env_kwargs"]["max_episode_steps"] == 37
    from crowdpilot.learning.grid import make_grid_env

    env = make_grid_env(cfg["task"], cfg["env_kwargs"], cfg["algo"])
    assert env.spec.max_episode_steps == 37 and env.unwrapped.action_mode == "relative"
    assert evaluate_run(run, episodes=3)["episodes"] == 3
    with pytest.raises(ValueError, match="max_episode_steps"):
        GridTrainConfig(task="GridGoal0", max_episode_steps=0)
    with pytest.raises(ValueError, match="action_mode"):
        GridTrainConfig(task="GridGoal0", action_mode="diagonal")


def test_dqn_model_files_are_written_atomically(tmp_path, monkeypatch):
    from pathlib import Path

    from stable_baselines3 import DQN

    def broken_save(self, path, *args, **kwargs):
        Path(path).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(DQN, "save", broken_save)
    cfg = _dqn_config(
        episodes=3,
        dqn_exploration_steps=50,
        dqn_select_every=50,
        dqn_select_episodes=1,
    )
    with pytest.raises(OSError, match="disk full"):
        train_grid(cfg, tmp_path, progress=False)
    assert not (tmp_path / "model.zip").exists() and not (tmp_path / "best.zip").exists()
    assert not list(tmp_path.glob("*.tmp*"))
