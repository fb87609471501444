"""Input checks of `crowdpilot irl`: damaged trace, run and evaluation files, bad flags.

Every bad input is a ``ValueError`` whose one-line message names the file (or flag), the
field and the value, raised before anything is written.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from crowdpilot.cli import main
from crowdpilot.irl import pipeline
from crowdpilot.irl.pipeline import evaluate, learn, load_run
from crowdpilot.irl.render import load_eval_paths, render_run
from crowdpilot.irl.traces import TraceFileError, load_traces, record_traces, save_traces
from crowdpilot.world.scenario import parse_scenario

HALL = """
name = "hall"
time_step = 0.1
[map]
width = 8.0
height = 3.0
[[groups]]
name = "west"
spawn = { min = [6.0, 0.3], max = [7.7, 2.7] }
goal = { min = [0.0, 0.0], max = [0.8, 3.0] }
count = 5
inflow = 1.0
max_agents = 8
speed = [1.2, 1.3]
radius = 0.25
[[groups]]
name = "east"
spawn = { min = [0.3, 0.3], max = [2.0, 2.7] }
goal = { min = [7.2, 0.0], max = [8.0, 3.0] }
count = 5
inflow = 1.0
max_agents = 8
speed = [1.2, 1.3]
radius = 0.25
"""
FAST = {"stride": 3, "horizon": 4, "radius": 4.0}
FAST_FLAGS = ["--stride", "3", "--horizon", "4", "--radius", "4", "--quiet"]


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict[str, Path]:
    """A trace directory and a run learned from it (shared, never modified)."""
    root = tmp_path_factory.mktemp("made")
    ts = record_traces(parse_scenario(HALL), episodes=1, seed=0, steps=90)
    assert len(ts) >= 3 and len(set(ts.arrays["walker_group"].tolist())) == 2
    save_traces(ts, root / "tr")
    learn(root / "tr", root / "run", **FAST)
    return {"tr": root / "tr", "run": root / "run"}


def _damaged_traces(src: Path, dst: Path, change: Any) -> Path:
    """Copy ``src/traces.npz`` to ``dst/traces.npz`` after ``change(arrays, meta)``."""
    with np.load(src / "traces.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    change(arrays, meta)
    dst.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dst / "traces.npz", meta=np.asarray(json.dumps(meta)), **arrays)
    return dst


def _set(key: str, value: Any) -> Any:
    def change(a: dict[str, Any], m: dict[str, Any]) -> None:
        m[key] = value

    return change


def _edit(key: str, fn: Any) -> Any:
    def change(a: dict[str, Any], m: dict[str, Any]) -> None:
        a[key] = fn(a[key].copy())

    return change


def _at0(value: Any) -> Any:
    def fn(x: np.ndarray) -> np.ndarray:
        x[0] = value
        return x

    return fn


# --------------------------------------------------------------------------------------------
# 1. a failed learn never leaves the weights of one learn beside the config of another
# --------------------------------------------------------------------------------------------


def _files(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(run.iterdir())}


def test_failed_learn_leaves_the_run_as_it_was(made, tmp_path, capsys) -> None:
    mix = tmp_path / "mix"
    shutil.copytree(made["run"], mix)
    before = _files(mix)
    bad = _damaged_traces(made["tr"], tmp_path / "bad", _set("seeds", 5))
    args = ["irl", "learn", "--traces", str(bad), "--out", str(mix), "--lr", "0.5", *FAST_FLAGS]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "crowdpilot: error:" in err and "meta.seeds" in err and "5" in err
    assert _files(mix) == before


def test_learn_writes_weights_last(made, tmp_path, monkeypatch) -> None:
    mix = tmp_path / "mix"
    shutil.copytree(made["run"], mix)
    real = pipeline.write_json_atomic

    def failing(path: Any, data: Any) -> None:
        if Path(path).name == "config.json":
            raise OSError(28, "No space left on device")
        real(path, data)

    monkeypatch.setattr(pipeline, "write_json_atomic", failing)
    with pytest.raises(OSError, match="No space"):
        learn(made["tr"], mix, lr=0.5, **FAST)
    # The old config is still there, the old weights are gone: not a run, never a mixed one.
    assert (mix / "config.json").read_bytes() == (made["run"] / "config.json").read_bytes()
    with pytest.raises(ValueError, match=r"not a learned run .*weights\.json"):
        load_run(mix)


# --------------------------------------------------------------------------------------------
# 2. traces use the time-step bound of `simulate`
# --------------------------------------------------------------------------------------------


def test_traces_refuse_the_time_step_simulate_refuses(tmp_path, capsys) -> None:
    coarse = HALL.replace("time_step = 0.1", "time_step = 1.0")
    with pytest.raises(ValueError, match=r"time_step must be in \(0, .*pass through each other"):
        record_traces(parse_scenario(coarse), episodes=1, seed=0, steps=5)
    with pytest.raises(ValueError, match=r"^dt must be in \(0, "):
        record_traces(parse_scenario(HALL), episodes=1, seed=0, steps=5, dt=1.0)
    toml = tmp_path / "coarse.toml"
    toml.write_text(coarse)
    out = tmp_path / "tr"
    assert main(["irl", "traces", str(toml), "--steps", "5", "--out", str(out)]) == 2
    assert f"{toml}: time_step must be in (0, " in capsys.readouterr().err
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# 3, 5, 6. damaged trace files: errors that name the file and the field
# --------------------------------------------------------------------------------------------


def _goal_far(a: dict[str, Any], m: dict[str, Any]) -> None:
    a["walker_goal"] = a["walker_goal"].copy()
    a["walker_goal"][0] = (999, 999)


def _no_steps_short_offsets(a: dict[str, Any], m: dict[str, Any]) -> None:
    del m["steps"]
    a["crowd_offsets"] = a["crowd_offsets"][:, :20].copy()


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (_edit("walker_goal", lambda x: x[:-1]), r"walker_goal must have shape \(\d+, 2\)"),
        (_edit("walker_radius", lambda x: x[:-1]), r"walker_radius must have shape \(\d+,\)"),
        (_edit("walker_start_xy", lambda x: x[:-1]), "walker_start_xy must have shape"),
        (_set("origin", [0]), r"meta\.origin must be \[x, y\].*got \[0\]"),
        (_set("seeds", 5), r"meta\.seeds must be a list of integers, got 5"),
        (_set("seeds", [0, 1]), r"meta\.seeds has 2 seed\(s\) for the 1 episode"),
        (_set("shape", [40]), r"meta\.shape must have 2 members"),
        (_set("cell_size", "x"), r"meta\.cell_size must be a number, got 'x'"),
        (_set("rho_bar", -1), r"meta\.rho_bar must be a finite number > 0.*got -1"),
        (_set("turns", [0, 9]), r"meta\.turns must be distinct integers in -3\.\.4"),
        (_edit("frames", lambda x: x + 1000), r"frames must be in \[0, 91\).*got 10\d\d"),
        (_edit("crowd_offsets", lambda x: x[:, :20]), r"crowd_offsets has shape \(1, 20\)"),
        (_no_steps_short_offsets, r"crowd_offsets must run from 0 to the \d+ crowd rows"),
        (_goal_far, r"walker_goal must be the walker's last path cell.*\[999, 999\]"),
        (_edit("walker_speed", _at0(-1.0)), r"walker_speed must be > 0 m/s, got -1\.0 at \[0\]"),
        (_edit("walker_radius", _at0(-0.2)), r"walker_radius must be > 0 m, got -0\.2 at \[0\]"),
        (_edit("walker_agent_id", _at0(12345)), r"walker_agent_id 12345 of walker 0 has no crowd"),
        (_edit("walker_group", _at0(2)), r"walker_group must be in \[0, 2\).*got 2 at \[0\]"),
        (_edit("walker_group", _at0(-1)), r"walker_group must be in \[0, 2\)"),
        (_edit("headings", _at0(9)), r"headings must be in 0\.\.7, got 9"),
        (_edit("walker_offsets", lambda x: np.int64(3)), r"walker_offsets must have shape"),
        (_edit("cells", lambda x: x[:, 0].copy()), r"cells must have shape \(n, 2\)"),
        (_edit("frames", lambda x: x[::-1].copy()), "frames must not decrease along a walker"),
    ],
)
def test_damaged_trace_file_is_named(made, tmp_path, change, named) -> None:
    bad = _damaged_traces(made["tr"], tmp_path / "bad", change)
    with pytest.raises(TraceFileError, match=rf"^{tmp_path}/bad/traces\.npz: {named}"):
        load_traces(bad)


def test_damaged_traces_are_cli_errors(made, tmp_path, capsys) -> None:
    bad = _damaged_traces(made["tr"], tmp_path / "bad", _edit("walker_speed", _at0(-1.0)))
    out = tmp_path / "run"
    assert main(["irl", "learn", "--traces", str(bad), "--out", str(out), *FAST_FLAGS]) == 2
    err = capsys.readouterr().err
    assert err.startswith("crowdpilot: error: ") and "walker_speed" in err
    assert "Traceback" not in err and not out.exists()


# --------------------------------------------------------------------------------------------
# 3, 5. flags
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--radius", "inf"], "--radius must be a finite number in [0, 1e+06] (cells), got inf"),
        (["--radius", "1e300"], "--radius must be a finite number in [0, 1e+06]"),
        (["--lr", "inf"], "--lr must be a finite number > 0, got inf"),
        (["--lr", "nan"], "--lr must be a finite number > 0, got nan"),
        (["--horizon", "0"], "--horizon must be >= 1, got 0"),
        (["--stride", "0"], "--stride must be >= 1, got 0"),
        (["--max-traces", "0"], "--max-traces must be >= 1, got 0"),
        (["--average", "1"], "--average must be a finite number in [0, 1), got 1.0"),
        (["--features", "distance,bogus"], "--features: unknown feature 'bogus'"),
        (["--features", ","], "--features must be a non-empty list of names"),
    ],
)
def test_learn_flags_are_named(made, tmp_path, capsys, flags, named) -> None:
    out = tmp_path / "run"
    assert main(["irl", "learn", "--traces", str(made["tr"]), "--out", str(out), *flags]) == 2
    assert f"crowdpilot: error: {named}" in capsys.readouterr().err
    assert not out.exists()


def test_learn_arguments_are_named(made, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"^features must be a non-empty list of names"):
        learn(made["tr"], tmp_path / "run", features="distance")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^radius must be a finite number in \[0, 1e\+06\]"):
        learn(made["tr"], tmp_path / "run", radius=float("inf"))
    with pytest.raises(ValueError, match=r"^lr must be a finite number > 0, got inf"):
        learn(made["tr"], tmp_path / "run", lr=float("inf"))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("size", "named"),
    [
        # (`open` at 1e-4 m would be 4e10 cells; kept small here so that a regression fails
        # without exhausting memory)
        ("0.009", r"--cell-size 0\.009 m makes a 334x889 grid \(296926 cells\) on the 8 x 3"),
        ("1e-300", r"--cell-size 1e-300 m makes a grid of about 3e\+300x8e\+300 cells"),
        ("inf", r"--cell-size must be a finite number > 0 \(m\), got inf"),
        ("nan", r"--cell-size must be a finite number > 0 \(m\), got nan"),
        ("0", r"--cell-size must be a finite number > 0 \(m\), got 0"),
        ("1e12", r"--cell-size 1e\+12 m makes an empty 0x0 grid"),
    ],
)
def test_traces_cell_size_is_checked_before_the_grid_is_built(
    tmp_path, capsys, size, named
) -> None:
    toml = tmp_path / "hall.toml"
    toml.write_text(HALL)
    out = tmp_path / "tr"
    args = ["irl", "traces", str(toml), "--cell-size", size, "--steps", "5", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("crowdpilot: error: ")
    assert re.search(named, err), err
    assert not out.exists()


@pytest.mark.parametrize(
    ("flag", "value", "named"),
    [
        ("--episodes", "0", "--episodes must be >= 1, got 0"),
        ("--pedestrians", "0", "--pedestrians must be >= 1, got 0"),
        ("--steps", "-3", "--steps must be >= 1, got -3"),
        ("--min-cells", "1", "--min-cells must be >= 2, got 1"),
    ],
)
def test_evaluate_flags_are_named(made, capsys, flag, value, named) -> None:
    args = ["irl", "evaluate", str(made["run"]), "--scenario", "open", "--seed", "60"]
    assert main([*args, flag, value]) == 2
    assert f"crowdpilot: error: {named}" in capsys.readouterr().err


def test_traces_flags_are_named(tmp_path, capsys) -> None:
    for flag, value, named in (
        ("--episodes", "0", "--episodes must be >= 1, got 0"),
        ("--steps", "0", "--steps must be >= 1, got 0"),
        ("--min-cells", "1", "--min-cells must be >= 2, got 1"),
    ):
        out = tmp_path / "tr"
        assert main(["irl", "traces", "open", flag, value, "--out", str(out)]) == 2
        assert f"crowdpilot: error: {named}" in capsys.readouterr().err
        assert not out.exists()


# --------------------------------------------------------------------------------------------
# 3, 5. run files (config.json, weights.json)
# --------------------------------------------------------------------------------------------


def _drop(key: str) -> Any:
    def change(c: dict[str, Any], w: dict[str, Any]) -> None:
        del c[key]

    return change


def _cfg(key: str, value: Any) -> Any:
    def change(c: dict[str, Any], w: dict[str, Any]) -> None:
        c[key] = value

    return change


def _weight(label: str, value: Any) -> Any:
    def change(c: dict[str, Any], w: dict[str, Any]) -> None:
        w["weights"][label] = value

    return change


def _no_weight(c: dict[str, Any], w: dict[str, Any]) -> None:
    del w["weights"]["distance"]


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (_drop("cell_size"), r"config\.json: missing key\(s\) cell_size"),
        (_cfg("turns", 5), r"config\.json: turns must be a list of integers, got 5"),
        (_cfg("prior", "bogus"), r"config\.json: prior must be one of empty, mean, got 'bogus'"),
        (_cfg("terminal", "bogus"), r"config\.json: terminal must be one of octile, geodesic"),
        (_cfg("cell_size", "x"), r"config\.json: cell_size must be a number, got 'x'"),
        (_cfg("cell_size", 0), r"config\.json: cell_size must be a finite number > 0"),
        (_cfg("train_seeds", "abc"), r"config\.json: train_seeds must be a list of integers"),
        (_cfg("features", "distance"), r"config\.json: features must be a non-empty list"),
        (_cfg("features", ["bogus"]), r"config\.json: features: unknown feature 'bogus'"),
        (_cfg("radius", True), r"config\.json: radius must be a number, got True"),
        (_cfg("method", "bogus"), r"config\.json: method must be one of local, maxent"),
        (_cfg("scenario", 3), r"config\.json: scenario must be a name or null, got 3"),
        (_cfg("horizon", 1.5), r"config\.json: horizon must be an integer, got 1\.5"),
        (_weight("distance", "x"), r"weights\.json: weights\['distance'\] must be a number"),
        (_weight("distance", -1), r"weights\.json: weights\['distance'\] must be a finite"),
        (_no_weight, r"weights\.json: weights must map each label .*missing distance"),
    ],
)
def test_damaged_run_is_named(made, tmp_path, change, named) -> None:
    run = tmp_path / "run"
    shutil.copytree(made["run"], run)
    config = json.loads((run / "config.json").read_text())
    weights = json.loads((run / "weights.json").read_text())
    change(config, weights)
    (run / "config.json").write_text(json.dumps(config))
    (run / "weights.json").write_text(json.dumps(weights))
    with pytest.raises(ValueError, match=rf"^{run}/{named}"):
        load_run(run)


def test_run_config_not_utf8_and_evaluate_cli(made, tmp_path, capsys) -> None:
    run = tmp_path / "run"
    shutil.copytree(made["run"], run)
    (run / "config.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(ValueError, match=rf"^{run}/config\.json: corrupt run config: not UTF-8"):
        load_run(run)
    config = json.loads((made["run"] / "config.json").read_text())
    del config["cell_size"]
    (run / "config.json").write_text(json.dumps(config))
    assert main(["irl", "evaluate", str(run), "--scenario", "open", "--seed", "60"]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == f"crowdpilot: error: {run}/config.json: missing key(s) cell_size (not a learned run?)\n"
    )


def test_evaluate_checks_the_run_grid_and_the_time_step(made, tmp_path) -> None:
    run = tmp_path / "run"
    shutil.copytree(made["run"], run)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "cell_size": 0.009}))
    hall = parse_scenario(HALL)
    with pytest.raises(ValueError, match=rf"^{run}/config\.json: cell_size 0\.009 m makes a"):
        evaluate(run, hall, seed=60, episodes=1, steps=5, save=False)
    coarse = parse_scenario(HALL.replace("time_step = 0.1", "time_step = 1.0"))
    with pytest.raises(ValueError, match=r"time_step must be in \(0, "):
        evaluate(made["run"], coarse, seed=60, episodes=1, steps=5, save=False)
    with pytest.raises(ValueError, match=r"^episodes must be >= 1, got 0"):
        evaluate(made["run"], hall, seed=60, episodes=0)


# --------------------------------------------------------------------------------------------
# 3, 4. evaluation files drawn by `irl render`
# --------------------------------------------------------------------------------------------


def _eval_arrays() -> dict[str, np.ndarray]:
    """A small valid evaluation file: 2 runs on a 6x8 grid."""
    blocked = np.zeros((6, 8), dtype=bool)
    blocked[0, :] = True
    runs = {
        "human": [[(2, 1), (2, 2), (3, 3), (3, 4)], [(4, 1), (4, 2), (4, 3)]],
        "learned": [[(2, 1), (3, 2), (3, 3), (3, 4)], [(4, 1), (4, 2), (4, 3)]],
        "shortest": [[(2, 1), (2, 2), (2, 3), (3, 4)], [(4, 1), (5, 2), (4, 3)]],
    }
    arrays: dict[str, np.ndarray] = {
        "blocked": blocked,
        "origin": np.array([0.0, 0.0]),
        "cell_size": np.array(0.5),
        "density": np.full((2, 6, 8), 0.1),
    }
    for key, paths in runs.items():
        arrays[f"{key}_offsets"] = np.cumsum([0] + [len(c) for c in paths]).astype(np.int64)
        arrays[f"{key}_cells"] = np.concatenate([np.array(c) for c in paths]).astype(np.int64)
    return arrays


def _put(key: str, value: Any) -> Any:
    def change(a: dict[str, np.ndarray]) -> None:
        a[key] = value(a[key].copy()) if callable(value) else value

    return change


def _cell0(value: tuple[int, int]) -> Any:
    def fn(c: np.ndarray) -> np.ndarray:
        c[0] = value
        return c

    return fn


def _off1(c: np.ndarray) -> np.ndarray:
    c[1] = 10**6
    return c


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (_put("learned_offsets", lambda x: x[:-1]), r"learned_offsets holds 1 runs"),
        (_put("human_offsets", lambda x: x[::-1].copy()), r"human_offsets must start at 0"),
        (_put("human_cells", _cell0((10**6, 10**6))), r"human_cells\[0\] = \[1000000, 1000000\]"),
        (_put("learned_cells", _cell0((-5, -5))), r"learned_cells\[0\] = \[-5, -5\] is outside"),
        (_put("shortest_offsets", _off1), r"shortest_offsets must start at 0"),
        (_put("density", lambda x: x * np.nan), r"density must be finite and >= 0"),
        (_put("density", lambda x: -x), r"density must be finite and >= 0"),
        (_put("cell_size", np.array(0.0)), r"cell_size must be one finite number > 0"),
        (_put("cell_size", np.array(np.nan)), r"cell_size must be one finite number > 0"),
        (_put("blocked", lambda x: x[:-1]), r"blocked \(5, 8\) and density \(2, 6, 8\)"),
        (_put("density", lambda x: x[:1]), r"density holds 1 frame\(s\) for the 2 runs"),
        (_put("human_cells", lambda x: x.astype(float)), r"human_cells must be \(C, 2\) integer"),
        (_put("origin", np.zeros(3)), r"origin must be \(2,\) finite metres"),
        (_put("blocked", lambda x: x.astype(np.int64)), r"blocked must be a non-empty"),
        (_put("learned_cells", lambda x: x[:-1]), r"learned_offsets must start at 0"),
    ],
)
def test_damaged_evaluation_file_is_named(tmp_path, change, named) -> None:
    arrays = _eval_arrays()
    change(arrays)
    path = tmp_path / "eval.npz"
    np.savez_compressed(path, **arrays)
    with pytest.raises(ValueError, match=rf"^{path}: {named}"):
        load_eval_paths(path)


def test_render_draws_a_valid_file_and_refuses_a_damaged_one(tmp_path, capsys) -> None:
    arrays = _eval_arrays()
    np.savez_compressed(tmp_path / "good.npz", **arrays)
    png = render_run(tmp_path / "good.npz", 1, tmp_path / "good.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run = tmp_path / "run"
    run.mkdir()
    arrays["human_offsets"] = arrays["human_offsets"][::-1].copy()
    np.savez_compressed(run / "eval_open_seed5.npz", **arrays)
    out = tmp_path / "bad.png"
    args = ["irl", "render", str(run), "--scenario", "open", "--seed", "5", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"crowdpilot: error: {run}/eval_open_seed5.npz: human_offsets")
    assert not out.exists()
