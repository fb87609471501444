"""End-to-end: run the CLI as a user would (a subprocess of the installed console entry)."""

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from crowdpilot.trajectories import TrajectoryFileError, load_trajectories


def cli(*args, check=True):
    proc = subprocess.run(
        [sys.executable, "-m", "crowdpilot.cli", *args], capture_output=True, text=True, timeout=600
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\nstdout:{proc.stdout}\nstderr:{proc.stderr}")
    return proc


def test_scenarios_lists_builtins():
    out = cli("scenarios", "--json").stdout
    names = json.loads(out)
    assert {"open", "lanes", "crossing", "intersection", "mall"} <= set(names)


@pytest.mark.parametrize("model", ["continuum", "gremlins", "social-force"])
def test_simulate_writes_trajectories_gif_summary(tmp_path, model):
    out = tmp_path / "run"
    cli(
        "simulate",
        "open",
        "--model",
        model,
        "--steps",
        "30",
        "--seed",
        "4",
        "--out",
        str(out),
        "--quiet",
        "--max-frames",
        "10",
        "--density",
    )
    summary = json.loads((out / "summary.json").read_text())
    for key in ("agents", "mean_speed", "throughput", "wall_time", "steps_per_s", "exited"):
        assert key in summary
    assert summary["steps"] == 30
    assert summary["agents"] >= 12
    traj = load_trajectories(out / "trajectories.npz")
    assert traj.num_frames == 31
    assert traj.meta["model"] == model and traj.meta["seed"] == 4
    assert len(traj.agent_ids()) == summary["agents"]
    frames = iio.imread(out / "simulation.gif")
    assert frames.ndim == 4 and frames.shape[0] == 10
    assert frames.std() > 1.0


def test_same_seed_same_file_content(tmp_path):
    for d in ("a", "b"):
        cli(
            "simulate",
            "lanes",
            "--model",
            "social-force",
            "--steps",
            "20",
            "--seed",
            "9",
            "--out",
            str(tmp_path / d),
            "--quiet",
            "--no-gif",
        )
    a = load_trajectories(tmp_path / "a" / "trajectories.npz")
    b = load_trajectories(tmp_path / "b" / "trajectories.npz")
    for k in a.columns:
        np.testing.assert_array_equal(a.columns[k], b.columns[k])


def test_bad_inputs_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\n[map]\nwidth = 5\nheight = 5\n[[groups]]\nname = "g"\n'
        "spawn = { min = [0, 0], max = [1, 1] }\ngoal = { min = [3, 3], max = [9, 4] }\n"
        "count = 2\nspeed = 1.0\n"
    )
    proc = cli("simulate", str(bad), "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2
    assert "bad.toml: groups[0].goal: region" in proc.stderr and "outside the map" in proc.stderr
    proc = cli("simulate", "atlantis", "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and "unknown scenario 'atlantis'" in proc.stderr
    proc = cli("simulate", "open", "--steps", "0", "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and "--steps" in proc.stderr


def test_corrupt_trajectory_file_is_named(tmp_path):
    p = tmp_path / "t.npz"
    p.write_bytes(b"not a zip file")
    with pytest.raises(TrajectoryFileError, match=r"t\.npz: not a \.npz .*not a zip archive"):
        load_trajectories(p)
    truncated = tmp_path / "cut.npz"
    np.savez(truncated, frame=np.zeros(300, np.int64))
    truncated.write_bytes(truncated.read_bytes()[:-40])
    with pytest.raises(TrajectoryFileError, match=r"cut\.npz: not a"):
        load_trajectories(truncated)
    np.savez(p, frame=np.zeros(3, np.int64))
    with pytest.raises(TrajectoryFileError, match="meta"):
        load_trajectories(p)
    np.savez(p, meta=np.asarray('{"schema_version": 1, "dt": -1}'))
    with pytest.raises(TrajectoryFileError, match=r"meta\.dt must be a number > 0 .* got -1"):
        load_trajectories(p)


@pytest.mark.parametrize(
    ("column", "values", "match"),
    [
        ("frame", [0, 1, 1, 0], r"column frame must be sorted .* row 3 has frame 0 after 1"),
        ("frame", [-1, 0, 0, 1], r"column frame must be >= 0, row 0"),
        ("group", [0, 1, 2, 0], r"column group must index group_names \(0\.\.1\), row 2 has 2"),
        ("group", [0, -1, 1, 0], r"column group must index group_names .* row 1 has -1"),
        ("radius", [0.25, -0.25, 0.25, 0.25], r"column radius must be > 0 m, row 1 has -0\.25"),
        ("radius", [0.25, 0.25, 0.0, 0.25], r"column radius must be > 0 m, row 2"),
        ("t", [-0.1, -0.1, 0.0, 0.0], r"column t must be >= 0 s, row 0 has -0\.1"),
        ("t", [0.0, 0.1, 0.1, 0.1], r"one time per frame.* row 1 has t 0\.1 at frame 0"),
        ("t", [0.1, 0.1, 0.1, 0.1], r"one time per frame.* row 2 has t 0\.1 at frame 1"),
        ("agent_id", [3, 3, 3, 4], r"agent_id 3 appears twice in frame 0 \(row 1\)"),
    ],
)
def test_inconsistent_trajectory_rows_are_named(tmp_path, column, values, match):
    from crowdpilot.trajectories import _COLUMNS, Trajectories, save_trajectories

    cols = {k: np.zeros(4, dtype) for k, dtype in _COLUMNS.items()}
    cols.update(frame=np.array([0, 0, 1, 1]), group=np.array([0, 1, 0, 1]), radius=np.full(4, 0.25))
    cols.update(t=np.array([0.0, 0.0, 0.1, 0.1]), agent_id=np.array([3, 4, 3, 4]))
    good = Trajectories(cols, ["east", "west"], {"model": "m"})
    p = save_trajectories(good, tmp_path / "t.npz")
    assert load_trajectories(p).num_frames == 2
    cols[column] = np.asarray(values, dtype=_COLUMNS[column])
    save_trajectories(Trajectories(cols, ["east", "west"], {"model": "m"}), p)
    with pytest.raises(TrajectoryFileError, match=match) as info:
        load_trajectories(p)
    assert str(info.value).startswith(f"{p}: ")


@pytest.mark.parametrize(
    "command",
    [
        ["simulate", "lanes", "--steps", "5", "--out", "{d}"],
        ["train", "GridGoal1", "--episodes", "2", "--out", "{d}"],
        ["train", "Goal1", "--steps", "256", "--out", "{d}"],
        ["evaluate", "{d}"],
        ["plan", "Goal1", "--episodes", "1", "--num-envs", "1"],
        ["render", "--task", "Goal1", "--gif", "{d}.gif"],
        ["irl", "traces", "lanes", "--out", "{d}"],
        ["irl", "learn", "--traces", "{d}", "--out", "{d}"],
        ["irl", "evaluate", "{d}", "--scenario", "lanes"],
        ["irl", "render", "{d}", "--scenario", "lanes", "--out", "{d}.png"],
    ],
)
@pytest.mark.parametrize("seed", ["-1", "x", "99999999999"])
def test_every_seed_flag_must_be_a_non_negative_integer(tmp_path, capsys, command, seed):
    from crowdpilot.cli import main

    args = [a.format(d=tmp_path / "d") for a in command]
    with pytest.raises(SystemExit) as exc:
        main([*args, "--seed", seed])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    bound = "integer >= 0" if seed != "99999999999" else "integer <= 2147483647"
    assert "argument --seed" in err and bound in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("flag", "value"), [("--max-frames", "0"), ("--dt", "0"), ("--dt", "nan"), ("--dt", "-1")]
)
def test_simulate_checks_max_frames_and_dt_before_writing(tmp_path, capsys, flag, value):
    from crowdpilot.cli import main

    out = tmp_path / "o"
    assert main(["simulate", "lanes", "--steps", "5", flag, value, "--out", str(out)]) == 2
    assert flag in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("value", ["1e6", "0.2"])
def test_simulate_rejects_a_dt_above_one_radius_per_step(tmp_path, capsys, value):
    from crowdpilot.cli import main

    out = tmp_path / "o"
    assert main(["simulate", "crossing", "--steps", "5", "--dt", value, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("crowdpilot: error: --dt must be in (0, 0.1667] seconds")
    assert "group 'eastbound' (radius 0.25 m)" in err and "more than its radius" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_simulate_accepts_a_dt_at_the_printed_bound(tmp_path):
    from crowdpilot.cli import main

    out = tmp_path / "o"
    args = ["simulate", "crossing", "--steps", "2", "--dt", "0.1667", "--no-gif", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["dt"] == 0.1667


def test_simulate_rejects_a_scenario_time_step_above_one_radius_per_step(tmp_path, capsys):
    from crowdpilot.cli import main

    sc = tmp_path / "big_step.toml"
    sc.write_text(
        'name = "big_step"\ntime_step = 5.0\n[map]\nwidth = 10\nheight = 4\n[[groups]]\n'
        'name = "east"\nspawn = { min = [0, 0.5], max = [2, 3.5] }\n'
        "goal = { min = [8, 0.5], max = [10, 3.5] }\ncount = 3\nspeed = [1.0, 1.2]\n"
    )
    out = tmp_path / "o"
    assert main(["simulate", str(sc), "--steps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{sc}: time_step must be in (0, 0.2083] seconds" in err and "'east'" in err
    assert not out.exists()


def test_run_simulation_rejects_a_dt_above_one_radius_per_step():
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.simulation import max_time_step, run_simulation
    from crowdpilot.world.scenario import load_scenario

    sc = load_scenario("lanes")
    assert max_time_step(sc) == pytest.approx(0.25 / 1.4)
    with pytest.raises(ValueError, match=r"dt must be in \(0, 0.1786\] seconds .* got 1e\+06"):
        run_simulation(sc, make_model("social-force"), steps=1, seed=0, dt=1e6)
    assert run_simulation(sc, make_model("social-force"), steps=1, seed=0, dt=0.178).summary


PENDING = """
name = "pending"
[map]
width = 10.0
height = 4.0
[[groups]]
name = "crowded"
spawn = { min = [0.0, 1.5], max = [1.0, 2.5] }
goal = { min = [8.0, 0.5], max = [10.0, 3.5] }
count = 40
speed = [1.0, 1.2]
[[groups]]
name = "late"
spawn = { min = [9.0, 0.5], max = [10.0, 3.5] }
goal = { min = [0.0, 0.5], max = [2.0, 3.5] }
count = 0
inflow = 0.05
speed = [1.0, 1.2]
[[groups]]
name = "fine"
spawn = { min = [4.0, 0.5], max = [6.0, 3.5] }
goal = { min = [8.0, 0.5], max = [10.0, 3.5] }
count = 2
speed = [1.0, 1.2]
"""


def test_run_simulation_warns_per_group_about_agents_that_never_entered():
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.simulation import PendingAgentsWarning, run_simulation
    from crowdpilot.world.scenario import parse_scenario

    sc = parse_scenario(PENDING)
    with pytest.warns(PendingAgentsWarning) as record:
        result = run_simulation(sc, make_model("social-force"), steps=20, seed=0)
    messages = [str(w.message) for w in record if w.category is PendingAgentsWarning]
    assert len(messages) == 2
    crowded, late = messages
    pending = result.summary["pending"]
    assert pending > 0
    assert crowded.startswith(f"group 'crowded': {pending} agent(s) never entered")
    assert "spawn region [0.0, 1.5]-[1.0, 2.5] had no room" in crowded
    assert late.startswith("group 'late': no agent entered")
    assert "first agent is due at t = 20 s, after the simulated 2 s" in late


def test_run_simulation_does_not_warn_when_every_agent_entered(recwarn):
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.simulation import PendingAgentsWarning, run_simulation
    from crowdpilot.world.scenario import load_scenario

    run_simulation(load_scenario("lanes"), make_model("social-force"), steps=5, seed=0)
    assert not [w for w in recwarn if w.category is PendingAgentsWarning]


def test_simulate_prints_one_warning_line_per_group_that_never_entered(tmp_path, capsys):
    from crowdpilot.cli import main

    sc = tmp_path / "pending.toml"
    sc.write_text(PENDING)
    out = tmp_path / "o"
    assert (
        main(["simulate", str(sc), "--steps", "20", "--no-gif", "--quiet", "--out", str(out)]) == 0
    )
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("crowdpilot: warning: group 'crowded': ")
    assert lines[1].startswith("crowdpilot: warning: group 'late': no agent entered")
    assert (out / "summary.json").exists()


def test_unwritable_out_is_a_one_line_error():
    proc = cli("simulate", "lanes", "--steps", "5", "--out", "/proc/nope", "--quiet", check=False)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("crowdpilot: error:") and "/proc/nope" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_keyboard_interrupt_is_reported_without_traceback(monkeypatch, capsys):
    import crowdpilot.cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(crowdpilot.cli, "_cmd_scenarios", interrupted)
    assert crowdpilot.cli.main(["scenarios"]) == 130
    assert capsys.readouterr().err.strip() == "crowdpilot: interrupted"


def test_running_out_of_memory_is_a_one_line_error(monkeypatch, capsys):
    import crowdpilot.cli as cli_module

    def too_big(_args):
        raise MemoryError("Unable to allocate 1.31 TiB for an array with shape (1200000, 1200000)")

    parser = cli_module.build_parser()
    monkeypatch.setattr(cli_module, "build_parser", lambda: parser)
    parser._subparsers._group_actions[0].choices["scenarios"].set_defaults(func=too_big)
    assert cli_module.main(["scenarios"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("crowdpilot: error: out of memory (Unable to allocate 1.31 TiB")
    assert "Traceback" not in err

    def bare(_args):
        raise MemoryError

    parser._subparsers._group_actions[0].choices["scenarios"].set_defaults(func=bare)
    assert cli_module.main(["scenarios"]) == 1
    assert "out of memory (allocation failed)" in capsys.readouterr().err
