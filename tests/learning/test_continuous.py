import json

import numpy as np
import pytest
from run_interruptions import train_interrupted

from crowdpilot.cli import main
from crowdpilot.learning import continuous
from crowdpilot.learning.continuous import (
    ContinuousTrainConfig,
    evaluate_continuous_run,
    load_config_file,
    load_policy,
    train_continuous,
)

SMALL = {
    "num_envs": 4,
    "n_steps": 64,
    "batch_size": 128,
    "n_epochs": 2,
    "env_options": {"max_episode_steps": 60},
    "tensorboard": False,
    "sac_learning_starts": 100,
    "sac_buffer_size": 5000,
}


def _cfg(**kw):
    return ContinuousTrainConfig(**{"task": "Goal0", **SMALL, **kw})


@pytest.mark.parametrize("algo", ["ppo", "ppo-lag", "sac", "reinforce"])
def test_each_algorithm_trains_saves_and_evaluates(tmp_path, algo):
    steps = 300 if algo == "sac" else 512
    extra = {"lambda_init": 0.5} if algo == "ppo-lag" else {}
    m = train_continuous(_cfg(algo=algo, steps=steps, **extra), tmp_path, progress=False)
    assert m["steps"] >= steps
    for name in ("config.json", "metrics.json", "curve.json"):
        assert (tmp_path / name).is_file()
    assert (tmp_path / ("model.pt" if algo == "reinforce" else "model.zip")).is_file()
    r1 = evaluate_continuous_run(tmp_path, episodes=3, seed=5)
    r2 = evaluate_continuous_run(tmp_path, episodes=3, seed=5)
    assert r1 == r2  # deterministic for a seed
    for key in (
        "success_rate",
        "cost_per_episode",
        "collision_rate",
        "timeout_rate",
        "time_to_goal",
        "min_pedestrian_distance",
        "episodes",
    ):
        assert key in r1
    assert r1["episodes"] == 3
    if algo == "ppo-lag":  # Goal0 has no cost: below the limit, the multiplier falls
        assert 0.0 <= m["lagrange_multiplier"] < 0.5


def test_resume_after_interruption_continues_step_count(tmp_path, monkeypatch):
    cfg = _cfg(algo="ppo-lag", steps=1280, checkpoint_every=256)
    train_interrupted(cfg, tmp_path, monkeypatch)
    state = json.loads((tmp_path / "state.json").read_text())
    assert 600 - 256 <= state["num_timesteps"] <= 600  # at most one interval lost
    assert (tmp_path / "checkpoint.zip").is_file()
    with pytest.raises(ValueError, match="already holds a run"):
        train_continuous(cfg, tmp_path, progress=False)
    with pytest.raises(ValueError, match="different config"):
        train_continuous(_cfg(algo="ppo-lag", steps=1280, seed=3), tmp_path, resume=True)
    m = train_continuous(cfg, tmp_path, resume=True, progress=False)
    assert m["steps"] == 1280
    steps = [r["steps"] for r in json.loads((tmp_path / "curve.json").read_text())]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert not (tmp_path / "checkpoint.zip").exists()


def test_config_file_unknown_keys_and_yaml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('algo = "ppo"\nlearnin_rate = 0.1\n')
    with pytest.raises(ValueError, match=r"unknown config keys.*learnin_rate"):
        load_config_file(bad)
    good = tmp_path / "c.yaml"
    good.write_text("algo: ppo-lag\nlagrangian: pid\nenv_options:\n  goal_respawn: true\n")
    d = load_config_file(good)
    assert d["lagrangian"] == "pid" and d["env_options"] == {"goal_respawn": True}
    with pytest.raises(ValueError, match="algo"):
        ContinuousTrainConfig(task="Goal0", algo="dqn")


def test_corrupt_model_and_other_layout_give_clear_errors(tmp_path):
    train_continuous(_cfg(algo="ppo", steps=256), tmp_path, progress=False)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["observation"]["dim"] = 60
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="observation layout"):
        load_policy(tmp_path)
    cfg["observation"]["dim"] = 108
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    load_policy(tmp_path)
    (tmp_path / "model.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="corrupt"):
        load_policy(tmp_path)


def test_cli_train_evaluate_render(tmp_path, capsys):
    conf = tmp_path / "c.toml"
    conf.write_text(
        "n_steps = 64\nbatch_size = 128\nn_epochs = 1\ntensorboard = false\n"
        "[env_options]\nmax_episode_steps = 40\n"
    )
    run = tmp_path / "run"
    code = main(
        [
            "train",
            "Goal1",
            "--algo",
            "ppo-lag",
            "--steps",
            "512",
            "--num-envs",
            "4",
            "--cost-limit",
            "2",
            "--seed",
            "1",
            "--out",
            str(run),
            "--config",
            str(conf),
            "--quiet",
        ]
    )
    assert code == 0
    cfg = json.loads((run / "config.json").read_text())
    assert (
        cfg["cost_limit"] == 2.0 and cfg["n_steps"] == 64 and cfg["task"] == "crowdpilot/Goal1-v0"
    )
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "2", "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["task"] == "crowdpilot/Goal1-v0" and out["episodes"] == 2
    assert main(["evaluate", str(run), "--task", "Goal2", "--episodes", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["task"] == "crowdpilot/Goal2-v0"
    args = ["evaluate", str(run), "--episodes", "3", "--seed", "3", "--per-episode", "--json"]
    assert main(args) == 0
    per = json.loads(capsys.readouterr().out)
    rows = per["per_episode"]
    assert [r["seed"] for r in rows] == [3, 4, 5]
    for key in ("cost_per_episode", "success_rate", "episode_length"):
        assert per[key] == pytest.approx(sum(r[key] for r in rows) / 3)
    assert sum(per["cost_by_second"]) == pytest.approx(per["cost_per_episode"])
    gif = tmp_path / "p.gif"
    assert (
        main(
            [
                "render",
                "--task",
                "Goal1",
                "--policy",
                str(run),
                "--gif",
                str(gif),
                "--steps",
                "10",
                "--quiet",
            ]
        )
        == 0
    )
    assert gif.stat().st_size > 0
    bad = tmp_path / "bad.toml"
    bad.write_text("nonsense = 1\n")
    assert main(["train", "Goal1", "--out", str(tmp_path / "x"), "--config", str(bad)]) == 2


def _weights(model):
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


@pytest.mark.parametrize(("src_algo", "algo"), [("ppo", "ppo-lag"), ("reinforce", "reinforce")])
def test_init_from_copies_the_source_policy_into_a_fresh_model(tmp_path, src_algo, algo):
    src = tmp_path / "src"
    m_src = train_continuous(_cfg(algo=src_algo, steps=256), src, progress=False)
    cfg = _cfg(algo=algo, steps=256, seed=7, task="Goal2", init_from=str(src))
    record, load = continuous._init_source(cfg)
    assert record == {
        "run": str(src),
        "algo": src_algo,
        "steps": m_src["steps"],
        "wall_time_s": m_src["wall_time_s"],
        "code_digest": m_src["code_digest"],
    }
    env = continuous._make_env(cfg, "Goal2", cfg.seed)
    fresh = continuous._new_model(cfg, env, tmp_path / "new")
    before = _weights(fresh)
    load(fresh)
    after = _weights(fresh)
    if src_algo == "reinforce":
        from crowdpilot.learning.reinforce import Reinforce

        want = _weights(Reinforce.load(src / "model.pt"))
    else:
        want = continuous._policy_weights(src / "model.zip")
    assert after.keys() == want.keys()
    assert all(np.array_equal(after[k].numpy(), want[k].numpy()) for k in want)
    assert any(not np.array_equal(before[k].numpy(), want[k].numpy()) for k in want)


def test_init_from_trains_a_fine_tuned_run_behind_a_shield(tmp_path, capsys):
    src = tmp_path / "src"
    assert main(["train", "Goal0", "--algo", "ppo", "--steps", "256", "--num-envs", "4",
                 "--out", str(src), "--quiet"]) == 0  # fmt: skip
    out = tmp_path / "tuned"
    args = ["train", "Goal2", "--algo", "ppo", "--steps", "256", "--num-envs", "4", "--shield",
            "--init-from", str(src), "--out", str(out), "--quiet"]  # fmt: skip
    assert main(args) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    src_metrics = json.loads((src / "metrics.json").read_text())
    assert metrics["init_from"]["run"] == str(src)
    assert metrics["init_from"]["steps"] == src_metrics["steps"]
    assert 256 <= metrics["steps"] < 256 + src_metrics["steps"]  # its own steps, from zero
    assert json.loads((out / "config.json").read_text())["init_from"] == str(src)
    assert main(["evaluate", str(out), "--episodes", "2", "--json"]) == 0


def test_an_interrupted_fine_tuned_run_resumes_without_its_source(tmp_path, monkeypatch):
    import shutil

    src = tmp_path / "src"
    train_continuous(_cfg(algo="ppo", steps=256), src, progress=False)
    cfg = _cfg(algo="ppo", steps=1024, checkpoint_every=256, init_from=str(src))
    out = tmp_path / "tuned"
    train_interrupted(cfg, out, monkeypatch)
    record = json.loads((out / "init_from.json").read_text())
    assert record["run"] == str(src) and record["steps"] >= 256
    shutil.rmtree(src)  # its own checkpoint carries the weights on
    m = train_continuous(cfg, out, resume=True, progress=False)
    assert m["steps"] == 1024 and m["init_from"] == record


def test_init_from_problems_are_errors_naming_the_source(tmp_path):
    src = tmp_path / "src"
    train_continuous(_cfg(algo="ppo", steps=256), src, progress=False)
    with pytest.raises(ValueError, match=r"'ppo' run cannot initialise a 'sac'"):
        train_continuous(_cfg(algo="sac", steps=256, init_from=str(src)), tmp_path / "a")
    with pytest.raises(ValueError, match=r"net_arch \[64, 64\].*\[32\]"):
        train_continuous(_cfg(steps=256, net_arch=(32,), init_from=str(src)), tmp_path / "b")
    with pytest.raises(ValueError, match="not a run directory"):
        train_continuous(_cfg(steps=256, init_from=str(tmp_path / "none")), tmp_path / "c")
    with pytest.raises(ValueError, match="init_from and curriculum"):
        _cfg(task="Goal2", curriculum=True, init_from=str(src))
    good = (src / "config.json").read_text()
    other = json.loads(good)
    other["observation"]["dim"] = 60
    (src / "config.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match=r"another observation layout.*cannot be used to init"):
        train_continuous(_cfg(steps=256, init_from=str(src)), tmp_path / "f")
    (src / "config.json").write_text(good)
    (src / "model.zip").rename(src / "kept.zip")  # an unfinished run has no final model
    with pytest.raises(ValueError, match="needs a finished run"):
        train_continuous(_cfg(steps=256, init_from=str(src)), tmp_path / "d")
    (src / "kept.zip").rename(src / "model.zip")
    (src / "model.zip").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"model\.zip: corrupt"):
        train_continuous(_cfg(steps=256, init_from=str(src)), tmp_path / "e")
    assert not (tmp_path / "e" / "config.json").exists()  # refused before writing the run


def test_curriculum_promotes_through_stages(tmp_path):
    cfg = _cfg(task="Goal2", algo="ppo", steps=768, curriculum=True, promote_window=5)
    m = train_continuous(cfg, tmp_path, progress=False)
    assert m["stages"] == ["Goal0", "Goal1", "Goal2"]
    assert (tmp_path / "stage_0.zip").is_file() and (tmp_path / "stage_1.zip").is_file()
    tasks = [r["task"] for r in json.loads((tmp_path / "curve.json").read_text())]
    assert tasks == sorted(tasks)  # Goal0 rows, then Goal1, then Goal2
    assert m["steps"] >= 768
    assert np.isfinite(m["wall_time_s"])


def _curriculum(task, steps, **kw):
    """A PPO curriculum run up to ``task`` whose cost never blocks a promotion."""
    return _cfg(task=task, algo="ppo", steps=steps, curriculum=True, cost_limit=1e6, **kw)


def test_curriculum_promotes_early_when_the_window_meets_the_rule(tmp_path):
    # A goal disc wider than the layout: every episode succeeds on its first step, so each
    # stage is left once its window (1 episode) is full, long before its budget of
    # steps * (k + 1) / 3 env steps.
    from stable_baselines3 import PPO

    goal_everywhere = {"max_episode_steps": 60, "goal_size": 3.0}
    cfg = _curriculum("Goal2", 3 * 512, promote_window=1, env_options=goal_everywhere)
    m = train_continuous(cfg, tmp_path, progress=False)
    ends = [PPO.load(tmp_path / f"stage_{k}.zip", device="cpu").num_timesteps for k in (0, 1)]
    assert 0 < ends[0] <= 8 and ends[0] < ends[1] <= ends[0] + 8  # a step or two of 4 worlds
    assert m["stages"] == ["Goal0", "Goal1", "Goal2"]
    assert m["steps"] >= 3 * 512  # the last stage trains the steps the others left


def test_curriculum_stage_waits_for_its_success_threshold(tmp_path):
    # a success threshold the untrained policy cannot meet: each stage runs to its budget
    cfg = _curriculum("Goal1", 2 * 512, promote_window=4, promote_success=1.0)
    train_continuous(cfg, tmp_path, progress=False)
    rows = json.loads((tmp_path / "curve.json").read_text())
    goal1 = [r["steps"] for r in rows if r["task"] == "Goal1"]
    last_goal0 = max(r["steps"] for r in rows if r["task"] == "Goal0")
    assert last_goal0 >= 512 - 64 and min(goal1) > 512


@pytest.mark.parametrize("algo", ["ppo", "reinforce"])
def test_wall_time_budget_stops_training_before_the_step_budget(tmp_path, algo):
    m = train_continuous(_cfg(algo=algo, steps=10**9, max_wall_s=2.0), tmp_path, progress=False)
    assert m["stopped_by"] == "wall_time"
    assert 0 < m["steps"] < 10**9
    assert m["wall_time_s"] >= 2.0
    assert (tmp_path / ("model.pt" if algo == "reinforce" else "model.zip")).is_file()
    with pytest.raises(ValueError, match="max_wall_s"):
        _cfg(max_wall_s=0.0)


def test_shielded_training_and_its_evaluation(tmp_path, capsys, monkeypatch):
    import crowdpilot.learning.continuous as continuous

    made = []
    real = continuous.make_shield
    monkeypatch.setattr(continuous, "make_shield", lambda o: made.append(real(o)) or made[-1])
    cfg = _cfg(algo="ppo", steps=256, task="Goal2", shield=True, shield_options={"horizon_s": 1.0})
    train_continuous(cfg, tmp_path, progress=False)
    # the training env's shield (the config check builds one too) filtered every command
    assert max(s.steps for s in made) >= 256 and all(s.config.horizon_s == 1.0 for s in made)
    monkeypatch.undo()
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["shield"] is True and saved["shield_options"] == {"horizon_s": 1.0}
    r = evaluate_continuous_run(tmp_path, episodes=2, seed=5)
    assert r["shield"]["horizon_s"] == 1.0  # the run's own shield, by default
    assert 0.0 <= r["shield"]["override_rate"] <= 1.0
    args = ["evaluate", str(tmp_path), "--episodes", "2", "--shield-horizon", "1.5", "--json"]
    assert main([*args, "--shield-switch", "0.24", "--shield-recover", "4"]) == 0
    shield = json.loads((tmp_path / "eval_shield.json").read_text())["shield"]
    assert shield["horizon_s"] == 1.5 and shield["switch_s"] == 0.24
    assert shield["recover_s"] == 4.0
    assert main([*args, "--shield-switch", "1.5"]) == 2  # not below the horizon
    assert "switch_s" in capsys.readouterr().err
    gif = tmp_path / "s.gif"
    render = ["render", "--task", "Goal2", "--policy", str(tmp_path), "--gif", str(gif)]
    assert main([*render, "--steps", "5", "--quiet"]) == 0 and gif.stat().st_size > 0
    with pytest.raises(ValueError, match="shield_options"):
        _cfg(shield=True, shield_options={"horizon": 1.0})
    with pytest.raises(ValueError, match="margin_m"):
        _cfg(shield=True, shield_options={"margin_m": -1.0})
    assert (
        main(["train", "GridGoal0", "--shield", "--episodes", "1", "--out", str(tmp_path / "g")])
        == 2
    )
    # the identification predictor, at evaluation and for training (shield_options.predictor)
    args = ["evaluate", str(tmp_path), "--episodes", "2", "--shield-predictor", "circles"]
    assert main([*args, "--json"]) == 0
    assert json.loads((tmp_path / "eval_shield.json").read_text())["shield"]["predictor"] == (
        "circles"
    )
    with pytest.raises(SystemExit):
        main([*args[:4], "--shield-predictor", "oracle"])  # argparse: not one of the choices
    train = ["train", "Goal2", "--algo", "ppo", "--steps", "64", "--num-envs", "4", "--quiet"]
    assert main([*train, "--shield-predictor", "circles", "--out", str(tmp_path / "x")]) == 2
    out = tmp_path / "c"
    assert main([*train, "--shield", "--shield-predictor", "circles", "--out", str(out)]) == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["shield_options"] == {"predictor": "circles"}


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("cost_limit", float("nan")),
        ("gamma", 3.0),
        ("gamma", 0.0),
        ("net_arch", [0]),
        ("net_arch", "64"),
        ("learning_rate", float("nan")),
        ("learning_rate", 0.0),
        ("n_epochs", "ten"),
        ("n_epochs", 2.5),
        ("gae_lambda", 1.5),
        ("target_kl", float("inf")),
        ("lambda_lr", 0.0),
        ("torch_threads", 0),
        ("seed", -1),
        ("tensorboard", "no"),
    ],
)
def test_config_values_are_validated_naming_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        ContinuousTrainConfig(task="Goal1", **{key: value})


def test_valid_config_edge_values_are_accepted():
    c = ContinuousTrainConfig(
        task="Goal1", gamma=1, net_arch=[], target_kl=0.02, sac_gradient_steps=-1, cost_limit=0
    )
    assert c.net_arch == () and c.gamma == 1


def test_evaluation_behind_the_planner_filter(tmp_path):
    train_continuous(_cfg(algo="ppo", steps=256, task="Goal2"), tmp_path, progress=False)
    args = ["evaluate", str(tmp_path), "--episodes", "2", "--planner-filter", "--json"]
    assert main(args) == 0
    r = json.loads((tmp_path / "eval_planner_filter.json").read_text())
    assert r["episodes"] == 2 and r["shield"]["filter"] == "planner"
    assert r["shield"]["tolerance"] == 0.05 and 0.0 <= r["shield"]["override_rate"] <= 1.0
    assert main([*args[:4], "--shield", "--planner-filter"]) == 2
    assert main([*args[:4], "--filter-tolerance", "-1"]) == 2
    assert main([*args[:4], "--filter-stall-s", "nan"]) == 2
    assert main([*args[:4], "--filter-stall-s", "0", "--json"]) == 0
    r = json.loads((tmp_path / "eval_planner_filter.json").read_text())
    assert r["shield"]["stall_s"] == 0.0 and r["shield"]["handovers"] == 0


@pytest.fixture(scope="module")
def trained_runs(tmp_path_factory):
    """A tiny PPO run, a tiny REINFORCE run (Goal0) and a Q-learning grid run."""
    root = tmp_path_factory.mktemp("runs")
    train_continuous(_cfg(algo="ppo", steps=256), root / "ppo", progress=False)
    train_continuous(_cfg(algo="reinforce", steps=256), root / "reinforce", progress=False)
    grid = ["train", "GridGoal0", "--episodes", "3", "--out", str(root / "grid"), "--quiet"]
    assert main(grid) == 0
    return root


def _broken_run(root, tmp_path, case):
    """A run directory (or path) broken in the way ``case`` names."""
    import shutil
    import zipfile

    if case == "missing":
        return tmp_path / "no_such_run"
    if case == "model_file":
        return root / "ppo" / "model.zip"
    if case == "grid_run":
        return root / "grid"
    run = tmp_path / case
    if case == "empty_dir":
        run.mkdir()
        return run
    src = root / ("reinforce" if case == "corrupt_pt" else "ppo")
    shutil.copytree(src, run)
    if case == "no_model":
        (run / "model.zip").unlink()
    elif case == "other_layout":
        cfg = json.loads((run / "config.json").read_text())
        cfg["observation"]["dim"] = 60
        del cfg["observation"]["slices"]["gyro"]
        (run / "config.json").write_text(json.dumps(cfg))
    elif case == "other_arch":
        cfg = json.loads((run / "config.json").read_text())
        cfg["net_arch"] = [32]
        (run / "config.json").write_text(json.dumps(cfg))
    elif case == "corrupt_zip":
        (run / "model.zip").write_bytes(b"not a zip")
    elif case == "corrupt_weights":
        with zipfile.ZipFile(run / "model.zip", "w") as z:
            z.writestr("policy.pth", b"garbage" * 10)
    elif case == "corrupt_pt":
        (run / "model.pt").write_bytes(b"garbage" * 10)
    return run


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing", "unknown policy '{run}': not 'random' or 'seek', and no run directory"),
        ("model_file", "--policy '{run}' is a file, not a run directory"),
        ("empty_dir", "{run}: not a run directory (no config.json)"),
        ("no_model", "{run}/model.zip: model file not found"),
        ("grid_run", "{run}: not a continuous-task run (its config.json names task "),
        ("other_layout", "{run}/config.json: the run was trained with another observation layout"),
        ("other_arch", "{run}/model.zip: weights do not fit a policy for crowdpilot/Goal0-v0"),
        ("corrupt_zip", "{run}/model.zip: corrupt or unreadable model file (File is not a zip"),
        (
            "corrupt_weights",
            "{run}/model.zip: corrupt model file: its policy.pth does not load as torch weights",
        ),
        ("corrupt_pt", "{run}/model.pt: not a readable REINFORCE model (not a torch weights"),
    ],
)
def test_render_policy_dir_problems_are_one_line_errors(
    trained_runs, tmp_path, capsys, case, expected
):
    run = _broken_run(trained_runs, tmp_path, case)
    gif = tmp_path / "out.gif"
    args = ["render", "--task", "Goal0", "--policy", str(run), "--gif", str(gif), "--quiet"]
    assert main([*args, "--steps", "3"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("crowdpilot: error: " + expected.format(run=run)), err
    assert len(err.strip().splitlines()) == 1 and len(err) < 400, err
    assert not gif.exists()
