"""End-to-end ``crowdpilot train`` / ``evaluate`` input errors and run-directory rules."""

import io
import json
import zipfile

import pytest
import torch as th

from crowdpilot.cli import main
from crowdpilot.provenance import code_digest


def _conf(tmp_path):
    conf = tmp_path / "c.toml"
    conf.write_text(
        "n_steps = 64\nbatch_size = 128\nn_epochs = 1\ntensorboard = false\n"
        "[env_options]\nmax_episode_steps = 40\n"
    )
    return conf


def _weights(run):
    with zipfile.ZipFile(run / "model.zip") as z:
        return th.load(io.BytesIO(z.read("policy.pth")), weights_only=True)


@pytest.mark.parametrize(
    "flags",
    [
        ["--lr", "0.5", "--gamma", "0.1", "--state", "cell_lidar"],
        ["--episodes", "20"],
        ["--final-lr", "0.1"],
        ["--epsilon-decay", "0.001"],
        ["--reward", "progress"],
        ["--action-mode", "relative"],
        ["--max-episode-steps", "9"],
    ],
)
def test_grid_only_flags_are_errors_for_continuous_tasks(tmp_path, capsys, flags):
    out = tmp_path / "d"
    args = ["train", "Goal1", "--steps", "256", "--num-envs", "2", *flags, "--out", str(out)]
    assert main([*args, "--quiet"]) == 2
    err = capsys.readouterr().err
    for flag in flags[::2]:
        assert flag in err
    assert "continuous" in err and not out.exists()


@pytest.mark.parametrize(
    "flags",
    [
        ["--num-envs", "0", "--steps", "999", "--config", "nonexist.toml"],
        ["--cost-limit", "1"],
        ["--curriculum"],
        ["--max-wall-s", "5"],
    ],
)
def test_continuous_only_flags_are_errors_for_grid_tasks(tmp_path, capsys, flags):
    out = tmp_path / "d"
    args = ["train", "GridGoal1", "--episodes", "2", *flags, "--out", str(out), "--quiet"]
    assert main(args) == 2
    err = capsys.readouterr().err
    for flag in (f for f in flags if f.startswith("--")):
        assert flag in err
    assert "grid" in err and not out.exists()
    # without them the grid defaults still apply
    assert main(["train", "GridGoal1", "--episodes", "2", "--out", str(out), "--quiet"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["state"], cfg["reward"], cfg["action_mode"]) == ("cell", "default", "turn")


def test_finished_continuous_run_resumes_from_its_model_and_is_never_overwritten(tmp_path, capsys):
    base = ["train", "Goal1", "--num-envs", "2", "--config", str(_conf(tmp_path)), "--quiet"]
    done = tmp_path / "done"
    assert main([*base, "--steps", "256", "--out", str(done)]) == 0
    first = (done / "model.zip").read_bytes()
    capsys.readouterr()
    assert main([*base, "--steps", "512", "--out", str(done)]) == 2
    err = capsys.readouterr().err
    assert str(done) in err and "--resume" in err and "another --out" in err
    assert (done / "model.zip").read_bytes() == first
    assert main([*base, "--steps", "256", "--out", str(done), "--resume"]) == 2
    assert "already complete" in capsys.readouterr().err
    assert json.loads((done / "config.json").read_text())["steps"] == 256

    digest = json.loads((done / "metrics.json").read_text())["code_digest"]
    assert digest == code_digest()
    # A resume by other code is recorded: the run then names both and matches neither.
    (done / "code.json").write_text('{"code_digests": ["0123456789ab"]}', encoding="utf-8")
    assert main([*base, "--steps", "512", "--out", str(done), "--resume"]) == 0
    metrics = json.loads((done / "metrics.json").read_text())
    assert metrics["steps"] == 512 and metrics["code_digest"] == f"0123456789ab+{digest}"
    steps = [r["steps"] for r in json.loads((done / "curve.json").read_text())]
    assert steps == sorted(steps) and len(set(steps)) == len(steps) and steps[-1] <= 512
    fresh = tmp_path / "fresh"
    assert main([*base, "--steps", "512", "--out", str(fresh)]) == 0
    a, b = _weights(done), _weights(fresh)
    assert any(not th.equal(a[k], b[k]) for k in a)  # continued, not retrained from scratch

    (done / "model.zip").write_bytes(b"not a zip")
    capsys.readouterr()
    assert main([*base, "--steps", "1024", "--out", str(done), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "model.zip" in err and "corrupt" in err


def test_finished_grid_run_resumes_to_more_episodes_and_is_never_overwritten(tmp_path, capsys):
    run = tmp_path / "g"
    base = ["train", "GridGoal0", "--seed", "1", "--out", str(run), "--quiet"]
    assert main([*base, "--episodes", "20"]) == 0
    table = (run / "qtable.npz").read_bytes()
    capsys.readouterr()
    assert main([*base, "--episodes", "30"]) == 2
    err = capsys.readouterr().err
    assert str(run) in err and "--resume" in err
    assert (run / "qtable.npz").read_bytes() == table
    assert main([*base, "--episodes", "20", "--resume"]) == 2
    assert "already complete" in capsys.readouterr().err
    (run / "code.json").unlink()  # a run trained before runs recorded their code
    assert main([*base, "--episodes", "35", "--resume"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["episodes"] == 35 and metrics["code_digest"] == f"unknown+{code_digest()}"
    from crowdpilot.learning.qlearning import load_qtable

    assert load_qtable(run / "qtable.npz")[1]["episodes_done"] == 35
    import numpy as np

    with np.load(run / "curve.npz") as z:
        assert len(z["returns"]) == 35


def test_per_episode_is_for_continuous_runs_only(tmp_path, capsys):
    run = tmp_path / "g"
    assert main(["train", "GridGoal0", "--episodes", "3", "--out", str(run), "--quiet"]) == 0
    assert main(["evaluate", str(run), "--episodes", "2", "--per-episode"]) == 2
    assert "--per-episode" in capsys.readouterr().err
    assert not (run / "eval.json").exists()


def test_dqn_resume_is_a_clear_error(tmp_path, capsys):
    out = tmp_path / "d"
    args = ["train", "GridGoal1", "--algo", "dqn", "--episodes", "2", "--out", str(out)]
    assert main([*args, "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--resume" in err and "dqn" in err
    assert not (out / "model.zip").exists()


@pytest.mark.parametrize("episodes", ["0", "-3"])
def test_grid_evaluate_rejects_fewer_than_one_episode(tmp_path, capsys, episodes):
    run = tmp_path / "g"
    assert main(["train", "GridGoal0", "--episodes", "3", "--out", str(run), "--quiet"]) == 0
    assert main(["evaluate", str(run), "--episodes", episodes, "--json"]) == 2
    assert "--episodes" in capsys.readouterr().err
    assert not (run / "eval.json").exists()
    from crowdpilot.learning.grid import evaluate_run

    with pytest.raises(ValueError, match="episodes"):
        evaluate_run(run, episodes=0)


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ("gamma = 3.0", "gamma"),
        ("net_arch = [0]", "net_arch"),
        ("learning_rate = nan", "learning_rate"),
        ('n_epochs = "ten"', "n_epochs"),
    ],
)
def test_bad_config_values_are_named_before_anything_is_written(tmp_path, capsys, toml, key):
    conf = tmp_path / "c.toml"
    conf.write_text(f"{toml}\ntensorboard = false\n")
    out = tmp_path / "d"
    args = ["train", "Goal1", "--steps", "256", "--num-envs", "2", "--config", str(conf)]
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert key in err and "invalid literal" not in err
    assert not out.exists()


def test_nan_cost_limit_flag_is_an_error(tmp_path, capsys):
    out = tmp_path / "d"
    args = ["train", "Goal1", "--algo", "ppo-lag", "--steps", "256", "--cost-limit", "nan"]
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    assert "cost_limit" in capsys.readouterr().err and not out.exists()


def _damage(run, name, content):
    if content is None:
        (run / name).unlink()
    else:
        (run / name).write_bytes(content)


@pytest.mark.parametrize(
    ("name", "content", "problem"),
    [
        ("curve.npz", None, "learning curve missing"),
        ("curve.npz", b"garbage", "not an .npz archive"),
        ("config.json", b"{not json", "not valid JSON"),
        ("config.json", b"[]", "expected a JSON object"),
        ("config.json", b"\xff\xfe", "not UTF-8"),
        ("checkpoint.npz", b"garbage", "not an .npz archive"),
    ],
)
def test_damaged_grid_run_resume_names_the_file(tmp_path, capsys, name, content, problem):
    run = tmp_path / "g"
    base = ["train", "GridGoal0", "--out", str(run), "--quiet"]
    assert main([*base, "--episodes", "5"]) == 0
    (run / "qtable.npz").rename(run / "checkpoint.npz")  # as if interrupted
    _damage(run, name, content)
    capsys.readouterr()
    assert main([*base, "--episodes", "8", "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"{run / name}: " in err and problem in err
    assert "pickled" not in err and "allow_pickle" not in err
    if name == "config.json":
        capsys.readouterr()
        assert main(["evaluate", str(run), "--episodes", "1"]) == 2
        err = capsys.readouterr().err
        assert f"{run / name}: corrupt run config" in err and problem in err


def test_grid_curve_shorter_than_its_checkpoint_is_an_error(tmp_path, capsys):
    import numpy as np

    run = tmp_path / "g"
    base = ["train", "GridGoal0", "--out", str(run), "--quiet"]
    assert main([*base, "--episodes", "5"]) == 0
    (run / "qtable.npz").rename(run / "checkpoint.npz")
    np.savez(run / "curve.npz", returns=np.zeros(3), success=np.zeros(3), lengths=np.ones(3))
    assert main([*base, "--episodes", "8", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "curve.npz" in err and "the run has 5" in err


def test_damaged_continuous_run_resume_and_evaluate_name_the_file(tmp_path, capsys):
    base = ["train", "Goal1", "--num-envs", "2", "--config", str(_conf(tmp_path)), "--quiet"]
    run = tmp_path / "c"
    assert main([*base, "--steps", "256", "--out", str(run)]) == 0
    good = json.loads((run / "state.json").read_text())
    config = (run / "config.json").read_bytes()
    resume = [*base, "--steps", "512", "--out", str(run), "--resume"]
    for name, content, problem in [
        ("state.json", b"[]", "expected a JSON object"),
        ("state.json", b"{bad", "not valid JSON"),
        ("state.json", json.dumps({**good, "num_timesteps": "abc"}).encode(), "num_timesteps"),
        ("state.json", json.dumps({**good, "stage": 4}).encode(), "stage"),
        ("state.json", json.dumps({**good, "curve": [3]}).encode(), "curve[0]"),
        ("state.json", None, "missing"),
        ("config.json", b"{bad", "not valid JSON"),
        ("config.json", b"\xff", "not UTF-8"),
    ]:
        _damage(run, name, content)
        capsys.readouterr()
        assert main(resume) == 2, name
        err = capsys.readouterr().err
        assert f"{run / name}: " in err and problem in err, err
        assert "invalid literal" not in err and "Traceback" not in err
        if name == "config.json":
            for extra in ([], ["--task", "Goal1"]):
                assert main(["evaluate", str(run), "--episodes", "1", *extra]) == 2
                err = capsys.readouterr().err
                assert f"{run / name}: corrupt run config" in err and problem in err, err
        (run / "state.json").write_text(json.dumps(good))
        (run / "config.json").write_bytes(config)
    assert json.loads((run / "metrics.json").read_text())["steps"] == 256
