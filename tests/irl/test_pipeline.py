"""Planner in the crowd, the path metric, learn/evaluate and the `crowdpilot irl` CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from crowdpilot.cli import main
from crowdpilot.crowd.continuum import ContinuumCrowdsModel
from crowdpilot.irl import FeatureSet, Lattice, UnreachableGoalError
from crowdpilot.irl.crowd_planner import LearnedCost, ShortestCost, run_robot
from crowdpilot.irl.pipeline import (
    evaluate,
    learn,
    load_prior,
    obstacle_points,
    path_difference,
    same_side,
)
from crowdpilot.irl.traces import record_traces
from crowdpilot.world.scenario import parse_scenario

CORRIDOR = """
name = "corridor"
time_step = 0.1
[map]
width = 8.0
height = 3.0
[[groups]]
name = "west"
spawn = { min = [6.0, 0.3], max = [7.7, 2.7] }
goal = { min = [0.0, 0.0], max = [0.8, 3.0] }
count = 6
inflow = 0.0
max_agents = 6
speed = [1.2, 1.3]
radius = 0.25
"""


def _setup(text: str, seed: int = 0):
    sc = parse_scenario(text)
    grid = sc.map.rasterize(0.5)
    lat = Lattice(grid.blocked, 0.5)
    model = ContinuumCrowdsModel()
    state = model.reset(sc, np.random.default_rng(seed))
    return sc, grid, lat, model, state


def test_path_difference_known_answers() -> None:
    assert path_difference([(0, 0), (0, 1), (0, 2)], [(1, 0), (1, 1), (1, 2)]) == (1.0, 1.0)
    assert path_difference([(0, 0), (3, 4)], [(0, 0)]) == (2.5, 5.0)
    mean, mx = path_difference([(0, 0), (1, 1), (2, 2)], [(0, 0), (1, 1), (2, 2), (5, 5)])
    assert mean == 0.0 and mx == 0.0
    mean, mx = path_difference([(0, 0), (0, 3)], [(0, 1), (1, 3), (4, 3)])
    assert mean == pytest.approx(1.0) and mx == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-empty"):
        path_difference([], [(0, 0)])


def test_robot_reaches_goal_replans_and_crowd_sees_it() -> None:
    sc, grid, lat, model, state = _setup(CORRIDOR)
    fs = FeatureSet()
    theta = np.full(fs.num_features, 0.2)
    theta[fs.index("distance")] = 1.0
    cost = LearnedCost(lat, fs, theta, radius=4.0)
    goal = (3, 15)
    run = run_robot(
        model, state, lat, grid.origin, (0.75, 1.75), goal, 1.2, cost, 0.1, max_steps=200
    )
    assert run.reached
    assert tuple(run.cells[-1]) == goal
    assert run.replans == len(run.cells) - 1  # one plan per entered cell (goal excluded)
    assert np.all(np.abs(np.diff(run.cells, axis=0)).max(axis=1) == 1)
    speed = np.linalg.norm(np.diff(run.positions, axis=0), axis=1) / 0.1
    assert speed.max() <= 1.2 + 1e-9
    # The same crowd without the robot evolves differently: the crowd reacts to it.
    m1 = ContinuumCrowdsModel()
    m1.reset(sc, np.random.default_rng(0))
    short = run_robot(m1, state, lat, grid.origin, (0.75, 1.75), goal, 1.2, cost, 0.1, 25)
    assert not short.reached and short.steps == 25
    alone = state.copy()
    m2 = ContinuumCrowdsModel()
    m2.reset(sc, np.random.default_rng(0))
    for _ in range(short.steps):
        alone = m2.step(alone, 0.1)
    both = alone.active & short.final_state.active
    assert both.any()
    assert np.max(np.abs(alone.positions[both] - short.final_state.positions[both])) > 1e-3


def test_learned_cost_matches_full_feature_computation() -> None:
    _, _, lat, _, _ = _setup(CORRIDOR)
    fs = FeatureSet()
    rng = np.random.default_rng(1)
    theta = rng.random(fs.num_features) + 0.1
    dens = rng.random(lat.shape)
    vel = rng.normal(size=(*lat.shape, 2))
    cost = LearnedCost(lat, fs, theta, radius=3.0)
    c = cost((2, 7), dens, vel)
    gy, gx = np.ogrid[0 : lat.shape[0], 0 : lat.shape[1]]
    seen = (gy - 2) ** 2 + (gx - 7) ** 2 <= 9
    ref = fs.compute(lat, np.where(seen, dens, 0), np.where(seen[..., None], vel, 0)).cost(theta)
    np.testing.assert_allclose(c, ref, rtol=1e-12)
    assert cost.heuristic_weight == theta[fs.index("distance")]


def test_invalid_goal_and_unreachable_goal() -> None:
    # The robot's map has a wall across the corridor at x in [3.5, 4.5] (lattice columns 7-8)
    # that the crowd does not have: a scenario file with it is refused as unreachable.
    _, grid, _, model, state = _setup(CORRIDOR)
    blocked = grid.blocked.copy()
    blocked[:, 7:9] = True
    lat = Lattice(blocked, 0.5)
    shortest = ShortestCost(lat)
    with pytest.raises(ValueError, match="obstacle"):
        run_robot(model, state, lat, grid.origin, (0.75, 1.75), (3, 8), 1.2, shortest, 0.1, 10)
    with pytest.raises(UnreachableGoalError, match="unreachable"):
        run_robot(model, state, lat, grid.origin, (0.75, 1.75), (3, 15), 1.2, shortest, 0.1, 10)
    with pytest.raises(ValueError, match="speed"):
        run_robot(model, state, lat, grid.origin, (0.75, 1.75), (3, 5), 0.0, shortest, 0.1, 10)


def test_learn_rejects_empty_traces(tmp_path) -> None:
    sc = parse_scenario(CORRIDOR)
    empty = record_traces(sc, episodes=1, seed=0, steps=3)  # nobody arrives in 0.3 s
    assert len(empty) == 0
    with pytest.raises(ValueError, match="no traces"):
        learn(empty, tmp_path / "run")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "crowdpilot.cli", "irl", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_end_to_end(tmp_path, capsys) -> None:
    sc_file = tmp_path / "corridor.toml"
    sc_file.write_text(
        CORRIDOR.replace("inflow = 0.0", "inflow = 1.0").replace(
            "max_agents = 6", "max_agents = 10"
        )
    )
    tr, run = tmp_path / "tr", tmp_path / "run"
    r = _cli(
        "traces", str(sc_file), "--episodes", "1", "--seed", "0", "--steps", "90", "--out", str(tr)
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["walkers"] >= 3
    r = _cli(
        "learn",
        "--traces",
        str(tr),
        "--out",
        str(run),
        "--stride",
        "3",
        "--horizon",
        "4",
        "--radius",
        "4",
    )
    assert r.returncode == 0, r.stderr
    config = json.loads((run / "config.json").read_text())
    documented = {"epochs": 1, "lr": 0.02, "average": 0.0, "max_iter": 30, "seed": 0}
    assert {k: config[k] for k in documented} == documented  # defaults of flags not given
    assert (config["terminal"], config["stride"], config["horizon"]) == ("octile", 3, 4)
    weights = json.loads((run / "weights.json").read_text())["weights"]
    assert set(weights) == set(FeatureSet().labels) and min(weights.values()) > 0
    # Error paths in-process (same parser and error handling as the console script).
    args = ["irl", "evaluate", str(run), "--scenario", str(sc_file), "--seed", "0"]
    assert main(args) == 2
    assert "disjoint" in capsys.readouterr().err
    assert main(["irl", "learn", "--traces", str(tmp_path / "nope"), "--out", str(run)]) == 2
    assert "not found" in capsys.readouterr().err
    geo = tmp_path / "geo"
    assert (
        main(
            [
                "irl",
                "learn",
                "--traces",
                str(tr),
                "--out",
                str(geo),
                "--terminal",
                "geodesic",
                "--stride",
                "3",
                "--horizon",
                "4",
                "--radius",
                "4",
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads((geo / "config.json").read_text())["terminal"] == "geodesic"
    r = _cli(
        "evaluate",
        str(run),
        "--scenario",
        str(sc_file),
        "--seed",
        "50",
        "--episodes",
        "1",
        "--pedestrians",
        "2",
        "--steps",
        "90",
        "--min-cells",
        "6",
        "--json",
        "--quiet",
    )
    assert r.returncode == 0, r.stderr
    table = json.loads(r.stdout)
    for key in (
        "runs",
        "weights",
        "improvement_mean_pct",
        "improvement_max_pct",
        "p_value_mean",
        "p_value_max",
    ):
        assert key in table
    for p in ("shortest", "learned"):
        assert table[p]["mean_diff"] >= 0 and table[p]["max_diff"] >= table[p]["mean_diff"]
    assert table["runs"] == len(table["per_run"]) >= 1
    assert (run / "eval_corridor_seed50.json").is_file()
    png = tmp_path / "p.png"
    r = _cli("render", str(run), "--scenario", str(sc_file), "--seed", "50", "--out", str(png))
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gif = tmp_path / "p.gif"  # the paths drawn growing, start to goal
    r = _cli("render", str(run), "--scenario", str(sc_file), "--seed", "50", "--out", str(gif))
    assert r.returncode == 0, r.stderr
    assert gif.read_bytes()[:6] == b"GIF89a"
    import imageio.v3 as iio

    assert 2 <= iio.imread(gif, index=None).shape[0] <= 40  # repeated frames may be merged
    r = _cli("render", str(run), "--scenario", str(sc_file), "--seed", "50", "--out", "x.jpg")
    assert r.returncode != 0 and ".png or .gif" in r.stderr
    # --features selects the feature groups of the learned run.
    run2 = tmp_path / "run2"
    learn_args = ["irl", "learn", "--traces", str(tr), "--out", str(run2), "--quiet"]
    small = ["--stride", "3", "--horizon", "4", "--radius", "4"]
    assert main([*learn_args, *small, "--features", "distance, density,constant"]) == 0
    weights2 = json.loads((run2 / "weights.json").read_text())["weights"]
    assert set(weights2) == set(FeatureSet(("distance", "density", "constant")).labels)
    assert "turn_45" not in weights2
    assert main([*learn_args, "--features", "distance,bogus"]) == 2


def test_same_side_tells_the_homotopy_class_around_each_obstacle() -> None:
    blocked = np.zeros((9, 9), dtype=bool)
    blocked[3:6, 3:6] = True  # a block in the middle
    blocked[:, 0] = True  # a wall on the border: no sides
    pts = obstacle_points(blocked)
    assert pts.shape == (1, 2) and blocked[int(pts[0, 0]), int(pts[0, 1])]
    # from (4, 1) to (4, 7): above the block (rows 1-2) or below it (rows 6-7)
    above = [(4, 1), (3, 2), (2, 3), (2, 4), (2, 5), (3, 6), (4, 7)]
    high = [(4, 1), (2, 1), (1, 2), (1, 3), (1, 4), (1, 5), (1, 6), (2, 7), (4, 7)]
    below = [(4, 1), (5, 2), (6, 3), (6, 4), (6, 5), (5, 6), (4, 7)]
    assert same_side(high, above, pts) and same_side(above, above, pts)
    assert not same_side(below, above, pts) and not same_side(above, below, pts)
    assert same_side(below, above, np.zeros((0, 2)))  # nothing to pass
    with pytest.raises(ValueError, match="non-empty"):
        same_side([], above, pts)


def test_mean_prior_is_the_average_crowd_and_travels_with_the_run(tmp_path) -> None:
    sc = parse_scenario(
        CORRIDOR.replace("inflow = 0.0", "inflow = 1.0").replace(
            "max_agents = 6", "max_agents = 10"
        )
    )
    tr = record_traces(sc, episodes=1, seed=0, steps=90)
    dens, vel = tr.mean_fields()
    frames = tr.arrays["crowd_offsets"].shape[1] - 1
    each = [tr.fields(0, f)[0] for f in range(frames)]
    np.testing.assert_allclose(dens, np.mean(each, axis=0), rtol=1e-12)
    np.testing.assert_allclose(tr.mean_fields(every=2)[0], np.mean(each[::2], axis=0))
    # Everybody walks west: the average flow points west wherever people were.
    walked = dens > 1e-3
    assert walked.any() and np.all(vel[walked, 0] < 0)
    assert np.all(vel[dens == 0] == 0)
    run = tmp_path / "run"
    cfg = learn(tr, run, stride=3, horizon=4, radius=4, prior="mean")
    assert cfg["prior"] == "mean"
    d2, v2 = load_prior(run, tr.lattice.shape)
    np.testing.assert_allclose(d2, dens)
    np.testing.assert_allclose(v2, vel)
    table = evaluate(run, sc, seed=50, episodes=1, pedestrians=1, steps=90, min_cells=6)
    assert table["runs"] == 1 and table["prior"] == "mean"
    # On another scene (another map) the same weights plan with the empty prior.
    other = parse_scenario(CORRIDOR.replace('name = "corridor"', 'name = "hall"'))
    t2 = evaluate(run, other, seed=50, episodes=1, pedestrians=1, steps=90, min_cells=6)
    assert t2["prior"] == "empty"
    # Bad input: unknown prior, missing or corrupt prior file, fields of another map.
    with pytest.raises(ValueError, match="prior"):
        learn(tr, tmp_path / "x", prior="typical")
    with pytest.raises(ValueError, match="local learner"):
        learn(tr, tmp_path / "x", method="maxent", prior="mean")
    (run / "prior.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="corrupt prior"):
        evaluate(run, sc, seed=50, episodes=1, pedestrians=1, steps=90, min_cells=6)
    (run / "prior.npz").unlink()
    with pytest.raises(ValueError, match="missing"):
        load_prior(run, tr.lattice.shape)
    np.savez(run / "prior.npz", density=dens[:-1], velocity=vel[:-1])
    with pytest.raises(ValueError, match="do not match"):
        load_prior(run, tr.lattice.shape)


@pytest.mark.parametrize(
    ("flags", "named"),
    [
        (["--epochs", "0"], "--epochs must be >= 1"),
        (["--epochs", "-2"], "--epochs must be >= 1"),
        (["--method", "maxent", "--max-iter", "0"], "--max-iter must be >= 1"),
        (["--max-iter", "5"], "--max-iter: only for --method maxent"),
        (["--method", "maxent", "--epochs", "3"], "--epochs: only for --method local"),
        (["--method", "maxent", "--lr", "0.1", "--horizon", "4"], "--horizon, --lr: only for"),
        (["--method", "maxent", "--average", "0.5"], "--average: only for --method local"),
        (["--method", "maxent", "--seed", "3"], "--seed: only for --method local"),
    ],
)
def test_learn_cli_refuses_useless_or_other_method_flags(tmp_path, capsys, flags, named) -> None:
    run = tmp_path / "run"
    assert main(["irl", "learn", "--traces", str(tmp_path), "--out", str(run), *flags]) == 2
    assert named in capsys.readouterr().err
    assert not run.exists()


def test_learn_needs_at_least_one_epoch_or_iteration(tmp_path) -> None:
    empty = record_traces(parse_scenario(CORRIDOR), episodes=1, seed=0, steps=3)
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        learn(empty, tmp_path / "run", epochs=0)
    with pytest.raises(ValueError, match="max_iter must be >= 1"):
        learn(empty, tmp_path / "run", method="maxent", max_iter=0)
    assert not (tmp_path / "run").exists()
