"""The result scripts reuse a stored run or evaluation only when the same code made it."""

import argparse
import importlib.util
import json
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

import crowdpilot.learning.continuous as continuous
from crowdpilot.learning.grid import GridTrainConfig
from crowdpilot.provenance import code_digest

ROOT = Path(__file__).resolve().parents[2]


def _load(name):
    sys.path.insert(0, str(ROOT / "scripts"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _write(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data), encoding="utf-8")


def test_grid_results_reuses_only_runs_of_this_code(tmp_path):
    m = _load("grid_results")
    cfg = GridTrainConfig(task="GridGoal1", episodes=10)
    run = tmp_path / "run"
    _write(run / "config.json", {**asdict(cfg), "env_kwargs": cfg.env_kwargs()})
    _write(run / "metrics.json", {"episodes": 10, "code_digest": code_digest()})
    assert m._finished(run, cfg) == {"episodes": 10, "code_digest": code_digest()}
    for other in ("0123456789ab", f"unknown+{code_digest()}", None):
        _write(run / "metrics.json", {"episodes": 10, "code_digest": other})
        assert m._finished(run, cfg) is None


def _args(tmp_path, **kw):
    base = dict(steps=2048, max_wall_s=10.0, num_envs=8, episodes=2, cost_limit=1.0, seed=0,
                out=str(tmp_path), fresh=False, quiet=True)  # fmt: skip
    return argparse.Namespace(**{**base, **kw})


def test_safe_rl_results_sets_aside_a_run_of_other_code(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    trained = []

    def train(cfg, out, resume, progress):
        trained.append(out)
        out.mkdir(parents=True, exist_ok=True)
        _write(out / "curve.json", [])
        metrics = {"steps": 1, "code_digest": code_digest()}
        _write(out / "metrics.json", metrics)
        return metrics

    monkeypatch.setattr(continuous, "train_continuous", train)
    monkeypatch.setattr(continuous, "evaluate_continuous_run", lambda *a, **k: {"ok": True})
    m._run("Goal0", "reinforce", _args(tmp_path))
    m._run("Goal0", "reinforce", _args(tmp_path))
    assert len(trained) == 1  # finished by this code: reused
    run = tmp_path / "Goal0_reinforce"
    _write(run / "metrics.json", {"steps": 1, "code_digest": "0123456789ab"})
    m._run("Goal0", "reinforce", _args(tmp_path))
    assert len(trained) == 2  # other code: trained again ...
    old = json.loads((tmp_path / "Goal0_reinforce.stale1" / "metrics.json").read_text())
    assert old["code_digest"] == "0123456789ab"  # ... and the old run kept


def test_planner_filter_results_evaluates_again_for_other_code(tmp_path, monkeypatch):
    m = _load("planner_filter_results")
    run = tmp_path / "Goal3_ppo"
    args = _args(tmp_path, episodes=4, episodes_80=32, tolerance=0.05, stall_s=4.0)
    stored = {"episodes": 4, "seed": 10_000, "shield": {"tolerance": 0.05, "stall_s": 4.0},
              "wall_s": 1.0, "code_digest": code_digest()}  # fmt: skip
    _write(run / "eval_planner_filter.json", stored)
    res, wall = m._filtered("Goal3", args)
    assert res == stored and wall == 1.0

    class Evaluated(Exception):
        pass

    def evaluate(*a, **k):
        raise Evaluated

    monkeypatch.setattr(continuous, "evaluate_continuous_run", evaluate)
    _write(run / "eval_planner_filter.json", {**stored, "code_digest": "0123456789ab"})
    with pytest.raises(Evaluated):
        m._filtered("Goal3", args)


def test_safe_rl_results_reuses_a_rows_evaluation_only_from_the_same_code_and_run(
    tmp_path, monkeypatch
):
    m = _load("safe_rl_results")
    evaluated = []

    def evaluate(run, episodes, seed, shield=None):
        evaluated.append((Path(run).name, episodes, seed, shield is not None))
        return {"episodes": episodes, "n": len(evaluated)}

    monkeypatch.setattr(continuous, "evaluate_continuous_run", evaluate)
    run = tmp_path / "Goal3_ppo"
    run.mkdir()
    train = {"steps": 10, "code_digest": code_digest()}
    first = m._evaluated(run, train, 4)
    shielded = m._evaluated(run, train, 4, shielded=True)
    assert evaluated == [("Goal3_ppo", 4, 10_000, False), ("Goal3_ppo", 4, 10_000, True)]
    assert m._evaluated(run, train, 4) == first  # stored: not evaluated again
    assert m._evaluated(run, train, 4, shielded=True) == shielded
    assert len(evaluated) == 2
    m._evaluated(run, train, 8)  # other episodes
    m._evaluated(run, {**train, "steps": 11}, 8)  # the run trained on
    stored = json.loads((run / "table_eval.json").read_text())
    _write(run / "table_eval.json", {**stored, "key": {**stored["key"], "code_digest": "0"}})
    m._evaluated(run, {**train, "steps": 11}, 8)  # other evaluation code
    assert len(evaluated) == 5


def test_safe_rl_results_writes_each_learning_curve_png_whole(tmp_path):
    m = _load("safe_rl_results")
    curve = [{"steps": 1000 * i, "wall_time_s": float(i), "reward": float(i), "cost": 0.0,
              "success": 0.5} for i in range(4)]  # fmt: skip
    names = m._plots([{"label": "Goal0", "algo": "ppo", "curve": curve}], tmp_path)
    assert names == ["results_Goal0.png"]
    assert [p.name for p in tmp_path.iterdir()] == names  # no temporary file left
    assert (tmp_path / names[0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
