"""A continuous run's life as a user drives it: what is refused before anything is written,
what a resume takes from the run, how a run finishes, and what evaluation reports of it."""

import json

import pytest
from run_interruptions import interrupt_after, train_interrupted, train_killed_at

from crowdpilot.cli import main
from crowdpilot.learning import continuous
from crowdpilot.learning.continuous import ContinuousTrainConfig, train_continuous

SMALL = {
    "num_envs": 4,
    "n_steps": 64,
    "batch_size": 128,
    "n_epochs": 1,
    "env_options": {"max_episode_steps": 40},
    "tensorboard": False,
}
CONF = (
    "num_envs = 4\nn_steps = 64\nbatch_size = 128\nn_epochs = 1\ntensorboard = false\n"
    "checkpoint_every = 256\n[env_options]\nmax_episode_steps = 40\n"
)


def _cfg(**kw):
    return ContinuousTrainConfig(**{"task": "Goal0", **SMALL, **kw})


def _conf(tmp_path, extra=""):
    path = tmp_path / "c.toml"
    path.write_text(extra + CONF)
    return str(path)


def test_resume_of_a_directory_without_a_run_is_an_error(tmp_path, capsys):
    out = tmp_path / "nores"
    assert main(["train", "Goal0", "--steps", "256", "--out", str(out), "--resume"]) == 2
    assert "no run to resume" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("flags", [["--steps", "256"], ["--algo", "ppo"], ["--episodes", "3"], []])
def test_an_unknown_task_is_named_whatever_the_flags(tmp_path, capsys, flags):
    out = tmp_path / "d"
    assert main(["train", "Nope", *flags, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'Nope'" in err and "known:" in err
    assert not out.exists()


def test_out_that_is_a_file_is_named(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["train", "Goal0", "--steps", "256", "--out", str(f)]) == 2
    assert "is a file, not a run directory" in capsys.readouterr().err
    assert f.read_text() == "x"


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["Crowd", "--curriculum"], "--curriculum needs a task"),
        (["Goal0", "--config", "BAD"], "unknown option(s) ['not_an_option']"),
    ],
)
def test_refused_runs_leave_no_directory(tmp_path, capsys, args, problem):
    bad = tmp_path / "bad.toml"
    bad.write_text("[env_options]\nnot_an_option = 1\n")
    out = tmp_path / "run"
    argv = ["train", *[str(bad) if a == "BAD" else a for a in args], "--steps", "256"]
    assert main([*argv, "--out", str(out)]) == 2
    assert problem in capsys.readouterr().err
    assert not out.exists()


def test_a_budget_that_is_no_whole_number_of_rollouts_says_what_it_trains(tmp_path, capsys):
    out = tmp_path / "r"
    conf = _conf(tmp_path)
    assert main(["train", "Goal0", "--steps", "100", "--config", conf, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "64 x 4 = 256 env steps: this run trains 256 steps" in err
    assert json.loads((out / "metrics.json").read_text())["steps"] == 256
    # a whole number of rollouts gets no note
    assert continuous._budget_note(_cfg(steps=512), 1) is None
    assert "vector steps of num_envs = 4" in continuous._budget_note(_cfg(algo="sac", steps=102), 1)


def test_resume_continues_with_the_run_s_recorded_config(tmp_path, monkeypatch, capsys):
    out = tmp_path / "r"
    undo = interrupt_after(monkeypatch, 600)
    argv = ["train", "Goal0", "--steps", "1024", "--config", _conf(tmp_path), "--seed", "3"]
    assert main([*argv, "--out", str(out), "--quiet"]) != 0  # interrupted
    undo()
    held = json.loads((out / "state.json").read_text())["num_timesteps"]
    assert 256 <= held < 1024
    # no --steps, --seed or --config: the run's own are used
    assert main(["train", "Goal0", "--resume", "--out", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 1024
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 3 and config["steps"] == 1024 and config["n_steps"] == 64
    # a change is still refused, naming the key
    argv = ["train", "Goal0", "--resume", "--seed", "4", "--steps", "2048"]
    assert main([*argv, "--out", str(out)]) == 2
    assert "different config" in capsys.readouterr().err


def test_resume_to_fewer_steps_than_the_checkpoint_holds_is_refused(tmp_path, monkeypatch):
    train_interrupted(_cfg(steps=2048, checkpoint_every=256), tmp_path, monkeypatch, 1100)
    held = json.loads((tmp_path / "state.json").read_text())["num_timesteps"]
    assert held >= 768
    with pytest.raises(ValueError, match=f"checkpoint already holds {held} steps, more than"):
        train_continuous(_cfg(steps=512, checkpoint_every=256), tmp_path, resume=True)
    # lowering the budget to what the checkpoint holds is allowed: the run finishes there
    m = train_continuous(_cfg(steps=held, checkpoint_every=256), tmp_path, resume=True)
    assert m["steps"] == held


def test_a_run_killed_while_finishing_resumes(tmp_path, monkeypatch):
    cfg = _cfg(steps=768, checkpoint_every=256)
    train_killed_at(cfg, tmp_path, monkeypatch)
    # the final model is written, the checkpoint is kept until metrics.json is
    assert (tmp_path / "model.zip").is_file() and (tmp_path / "checkpoint.zip").is_file()
    with pytest.raises(ValueError, match="did not finish; use --resume"):
        train_continuous(cfg, tmp_path, progress=False)
    m = train_continuous(cfg, tmp_path, resume=True, progress=False)
    assert m["steps"] == 768 and not (tmp_path / "checkpoint.zip").exists()


@pytest.mark.parametrize(
    "name", ["state.next.json", "checkpoint.zip", "model.zip", "curve.json", "state.json"]
)
def test_a_run_killed_while_finishing_before_any_checkpoint_can_finish(tmp_path, monkeypatch, name):
    cfg = _cfg(steps=512, checkpoint_every=100_000)
    train_killed_at(cfg, tmp_path, monkeypatch, name)
    assert not (tmp_path / "metrics.json").exists()
    loaded = []
    load = continuous._load_model
    monkeypatch.setattr(
        continuous, "_load_model", lambda c, p, e, o: loaded.append(p.name) or load(c, p, e, o)
    )
    m = train_continuous(cfg, tmp_path, resume=True, progress=False)
    # killed before its finishing checkpoint it trains again (less than one interval),
    # after it it resumes at its last step and only writes the files
    before = name in ("state.next.json", "checkpoint.zip")
    assert loaded == ([] if before else ["checkpoint.zip"])
    assert m["steps"] == 512 and m["stopped_by"] == "steps"
    assert m["train_success_last_100"] is not None
    assert not (tmp_path / "checkpoint.zip").exists()
    with pytest.raises(ValueError, match="already complete"):
        train_continuous(cfg, tmp_path, resume=True, progress=False)


def test_a_continued_run_that_is_killed_resumes_from_its_new_checkpoint(tmp_path, monkeypatch):
    train_continuous(_cfg(steps=256, checkpoint_every=256), tmp_path, progress=False)
    more = _cfg(steps=2048, checkpoint_every=256)
    train_interrupted_resume = interrupt_after(monkeypatch, 1100)
    with pytest.raises(KeyboardInterrupt):
        train_continuous(more, tmp_path, resume=True, progress=False)
    train_interrupted_resume()
    assert not (tmp_path / "metrics.json").exists()  # no longer finished while it trains on
    held = json.loads((tmp_path / "state.json").read_text())["num_timesteps"]
    assert held >= 768
    loaded = []
    load = continuous._load_model
    monkeypatch.setattr(
        continuous,
        "_load_model",
        lambda c, p, e, o: loaded.append((p.name, (m := load(c, p, e, o)).num_timesteps)) or m,
    )
    m = train_continuous(more, tmp_path, resume=True, progress=False)
    assert loaded == [("checkpoint.zip", held)] and m["steps"] == 2048


def test_a_run_that_used_its_wall_time_is_refused_unless_the_budget_grows(tmp_path, capsys):
    cfg = _cfg(steps=10_000_000, max_wall_s=1.0, checkpoint_every=256)
    m = train_continuous(cfg, tmp_path, progress=False)
    assert m["stopped_by"] == "wall_time" and m["steps"] < 10_000_000
    with pytest.raises(ValueError, match="used its wall-time budget"):
        train_continuous(cfg, tmp_path, resume=True, progress=False)
    longer = train_continuous(
        _cfg(steps=10_000_000, max_wall_s=m["wall_time_s"] + 1.0, checkpoint_every=256),
        tmp_path,
        resume=True,
        progress=False,
    )
    assert longer["steps"] > m["steps"] and longer["stopped_by"] == "wall_time"


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("env_options", [1], "env_options must be a table"),
        ("net_arch", "abc", "net_arch must be a list"),
        ("algo", "dqn", "algo must be one of"),
        ("env_options", {"nope": 1}, "unknown option(s) ['nope']"),
    ],
)
def test_a_corrupt_field_of_a_run_config_is_named_by_evaluate(
    tmp_path, capsys, field, value, problem
):
    run = tmp_path / "r"
    train_continuous(_cfg(steps=256), run, progress=False)
    cfg = json.loads((run / "config.json").read_text())
    cfg[field] = value
    (run / "config.json").write_text(json.dumps(cfg))
    assert main(["evaluate", str(run), "--episodes", "2", "--json"]) == 2
    err = capsys.readouterr().err
    assert "corrupt run config" in err and problem in err and "Traceback" not in err


def test_evaluating_an_unfinished_run_says_it_reads_the_checkpoint(tmp_path, monkeypatch, capsys):
    train_interrupted(_cfg(steps=1024, checkpoint_every=256), tmp_path, monkeypatch, 300)
    assert main(["evaluate", str(tmp_path), "--episodes", "2", "--json"]) == 0
    captured = capsys.readouterr()
    assert "evaluating its latest checkpoint" in captured.err
    assert json.loads(captured.out)["model_file"] == "checkpoint.zip"


def test_config_file_task_and_yaml_duplicates(tmp_path, capsys):
    other = tmp_path / "t.toml"
    other.write_text('task = "Goal1"\n')
    out = tmp_path / "r"
    assert main(["train", "Goal0", "--config", str(other), "--out", str(out)]) == 2
    assert "task 'Goal1' differs from the command's task 'Goal0'" in capsys.readouterr().err
    same = tmp_path / "s.toml"
    same.write_text('task = "crowdpilot/Goal0-v0"\n' + CONF)
    argv = ["train", "Goal0", "--steps", "256", "--config", str(same)]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    for bad in ("task = 1\n", 'task = ["Goal0"]\n'):
        other.write_text(bad)
        assert main(["train", "Goal0", "--config", str(other), "--out", str(out)]) == 2
        assert "task must be a string" in capsys.readouterr().err
    merged = tmp_path / "m.yaml"
    merged.write_text(
        "n_steps: 64\nbase: &b {max_episode_steps: 40}\n".replace("base: &b ", "env_options: &b ")
        + "shield_options: {}\n"
    )
    assert continuous.load_config_file(merged)["env_options"] == {"max_episode_steps": 40}
    anchors = tmp_path / "a.yaml"
    anchors.write_text(
        "env_options:\n  <<: {max_episode_steps: 40, num_pedestrians: 2}\n  num_pedestrians: 3\n"
    )
    assert continuous.load_config_file(anchors)["env_options"] == {
        "max_episode_steps": 40,
        "num_pedestrians": 3,
    }
    dup = tmp_path / "d.yaml"
    dup.write_text("steps: 1024\nseed: 1\nsteps: 2048\n")
    assert main(["train", "Goal0", "--config", str(dup), "--out", str(tmp_path / "x")]) == 2
    assert "key 'steps' given twice (line 3)" in capsys.readouterr().err


@pytest.mark.parametrize("algo", ["reinforce", "ppo", "ppo-lag", "sac"])
def test_every_algorithm_logs_its_learning_curve_to_tensorboard(tmp_path, algo):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = _cfg(algo=algo, steps=300 if algo == "sac" else 640, tensorboard=True)
    train_continuous(cfg, tmp_path, progress=False)
    acc = EventAccumulator(str(tmp_path / "tb" / "curve"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"crowdpilot/steps_per_s", "crowdpilot/wall_time_s"} <= set(tags)
    curve = json.loads((tmp_path / "curve.json").read_text())
    steps = [e.step for e in acc.Scalars("crowdpilot/wall_time_s")]
    assert steps == [row["steps"] for row in curve]


def test_plan_out_is_checked_before_the_evaluation(tmp_path, capsys):
    argv = ["plan", "Goal0", "--episodes", "1", "--num-envs", "1"]
    assert main([*argv, "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main([*argv, "--out", str(afile / "p.json")]) == 2
    assert "is a file, not a directory" in capsys.readouterr().err
    out = tmp_path / "new" / "p.json"
    assert main(["plan", "Goal0", "--episodes", "1", "--num-envs", "1", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["episodes"] == 1


def test_evaluate_out_keeps_the_runs_own_result(tmp_path, capsys):
    run = tmp_path / "g"
    assert main(["train", "GridGoal0", "--episodes", "5", "--out", str(run), "--quiet"]) == 0
    argv = ["evaluate", str(run), "--episodes", "2"]
    assert main([*argv, "--json"]) == 0
    first = json.loads((run / "eval.json").read_text())
    out = tmp_path / "evals" / "seed7.json"
    assert main([*argv, "--seed", "7", "--out", str(out), "--json"]) == 0
    assert json.loads(out.read_text())["seed"] == 7
    assert json.loads((run / "eval.json").read_text()) == first  # not overwritten
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path)]) == 2  # a directory: refused before evaluating
    assert "is a directory" in capsys.readouterr().err
