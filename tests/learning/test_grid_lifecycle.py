"""A grid run's life as a user drives it: refused input leaves nothing, a resume takes the
run's recorded config and never silently starts over."""

import json

import numpy as np
import pytest

from crowdpilot.cli import main


def _train(out, *flags):
    return main(["train", "GridGoal0", *flags, "--out", str(out), "--quiet"])


@pytest.mark.parametrize(
    ("flag", "value", "problem"),
    [
        ("--lr", "nan", "lr must be in [0, 1], got nan"),
        ("--gamma", "1.01", "gamma must be in [0, 1], got 1.01"),
        ("--gamma", "-1", "gamma must be in [0, 1], got -1"),
        ("--final-lr", "inf", "final_lr must be in [0, 1], got inf"),
        ("--epsilon-decay", "nan", "epsilon_decay"),
        ("--epsilon-decay", "-0.1", "epsilon_decay"),
    ],
)
def test_bad_hyper_parameters_are_refused_before_anything_is_written(
    tmp_path, capsys, flag, value, problem
):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "5", flag, value) == 2
    assert problem in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("make", [False, True])
def test_resume_of_a_missing_or_empty_directory_is_an_error(tmp_path, capsys, make):
    out = tmp_path / "g"
    if make:
        out.mkdir()
    assert _train(out, "--episodes", "5", "--resume") == 2
    assert "no run to resume" in capsys.readouterr().err
    assert not out.exists() or not list(out.iterdir())


def test_resume_of_a_finished_run_without_its_table_is_an_error(tmp_path, capsys):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "20") == 0
    curve = (out / "curve.npz").read_bytes()
    (out / "qtable.npz").unlink()
    assert _train(out, "--episodes", "30", "--resume") == 2
    assert "qtable.npz: missing beside metrics.json" in capsys.readouterr().err
    assert (out / "curve.npz").read_bytes() == curve


def test_resume_takes_the_recorded_config_and_budget(tmp_path, capsys):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "20", "--lr", "0.5", "--seed", "3") == 0
    # no --episodes: the run's own 20, so there is nothing left to train (not 15000)
    assert _train(out, "--resume") == 2
    assert "already" in capsys.readouterr().err
    # no --lr / --seed: the recorded ones, so raising the budget is no change of config
    assert _train(out, "--resume", "--episodes", "30") == 0
    config = json.loads((out / "config.json").read_text())
    assert (config["episodes"], config["lr"], config["seed"]) == (30, 0.5, 3)
    with np.load(out / "curve.npz") as z:
        assert len(z["returns"]) == 30
    # a flag that differs from the recorded one is still refused
    assert _train(out, "--resume", "--episodes", "40", "--lr", "0.7") == 2
    assert "different config" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("env_kwargs", {"max_episode_steps": "abc"}),
        ("env_kwargs", {"foo": 1}),
        ("task", "crowdpilot/Nope-v0"),
    ],
)
def test_evaluate_names_a_corrupt_env_in_the_run_config(tmp_path, capsys, field, value):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "5") == 0
    cfg = json.loads((out / "config.json").read_text())
    cfg[field] = value
    (out / "config.json").write_text(json.dumps(cfg))
    assert main(["evaluate", str(out), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "config.json: corrupt run config" in err and "Traceback" not in err


def test_evaluate_refuses_a_config_that_disagrees_with_its_q_table(tmp_path, capsys):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "5") == 0
    cfg = json.loads((out / "config.json").read_text())
    cfg["env_kwargs"]["action_mode"] = "relative"  # edited: the table learnt turn-in-place
    (out / "config.json").write_text(json.dumps(cfg))
    assert main(["evaluate", str(out), "--episodes", "2"]) == 2
    assert "Q-table was trained with env settings" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("seed", 2.5, "seed must be an integer, got 2.5"),
        ("episodes", "50", "episodes must be an integer, got '50'"),
        ("state", 3, "state must be a string, got 3"),
    ],
)
def test_resume_names_a_corrupt_recorded_value_before_writing(
    tmp_path, capsys, field, value, problem
):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "20") == 0
    cfg = json.loads((out / "config.json").read_text())
    cfg[field] = value
    (out / "config.json").write_text(json.dumps(cfg))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    flags = [] if field == "episodes" else ["--episodes", "40"]
    assert _train(out, "--resume", *flags) == 2
    err = capsys.readouterr().err
    assert "config.json: corrupt run config" in err and problem in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_resume_fills_the_state_and_time_limit_and_dqn_keeps_its_own_message(tmp_path, capsys):
    out = tmp_path / "g"
    assert _train(out, "--episodes", "10", "--state", "cell_lidar", "--gamma", "0.5") == 0
    assert _train(out, "--resume", "--episodes", "15") == 0
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["state"], cfg["gamma"], cfg["episodes"]) == ("cell_lidar", 0.5, 15)
    assert _train(out, "--resume", "--episodes", "20", "--algo", "dqn") == 2
    assert "--resume is not supported for --algo dqn" in capsys.readouterr().err
