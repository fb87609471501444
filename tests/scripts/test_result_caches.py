"""The result scripts reuse a stored run or evaluation only when the same code made it."""

import argparse
import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
from script_loader import SCRIPTS
from script_loader import load_script as _load

import crowdpilot.learning.continuous as continuous
from crowdpilot.learning.grid import GridTrainConfig
from crowdpilot.provenance import code_digest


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
                out=str(tmp_path), fresh=False, quiet=True, respawn_steps=4096,
                respawn_max_wall_s=20.0, respawn_train_limit=20.0)  # fmt: skip
    return argparse.Namespace(**{**base, **kw})


def _fake_training(monkeypatch) -> list:
    """Replace training and evaluation by stubs; returns (run name, config) of each training."""
    trainings = []

    def train(cfg, out, resume, progress):
        trainings.append((out.name, cfg))
        out.mkdir(parents=True, exist_ok=True)
        _write(out / "curve.json", [])
        _write(out / "config.json", continuous.config_json(cfg))
        metrics = {"steps": 1, "code_digest": code_digest()}
        _write(out / "metrics.json", metrics)
        return metrics

    monkeypatch.setattr(continuous, "train_continuous", train)
    monkeypatch.setattr(continuous, "evaluate_continuous_run", lambda *a, **k: {"ok": True})
    return trainings


def test_safe_rl_results_sets_aside_a_run_of_other_code(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    trained = _fake_training(monkeypatch)
    m._run("Goal0", "reinforce", _args(tmp_path))
    m._run("Goal0", "reinforce", _args(tmp_path))
    assert len(trained) == 1  # finished by this code: reused
    run = tmp_path / "Goal0_reinforce"
    _write(run / "metrics.json", {"steps": 1, "code_digest": "0123456789ab"})
    m._run("Goal0", "reinforce", _args(tmp_path))
    assert len(trained) == 2  # other code: trained again ...
    old = json.loads((tmp_path / "Goal0_reinforce.stale1" / "metrics.json").read_text())
    assert old["code_digest"] == "0123456789ab"  # ... and the old run kept


def test_safe_rl_results_accepts_runs_and_evaluations_of_the_digests_it_is_given(
    tmp_path, monkeypatch
):
    m = _load("safe_rl_results")
    trained = _fake_training(monkeypatch)
    m._run("Goal0", "reinforce", _args(tmp_path))
    run = tmp_path / "Goal0_reinforce"
    metrics = json.loads((run / "metrics.json").read_text())
    _write(run / "metrics.json", {**metrics, "code_digest": "0123456789ab"})
    stored = json.loads((run / "table_eval.json").read_text())
    key = {**stored["key"], "code_digest": "0123456789ab", "train_code_digest": "0123456789ab"}
    _write(run / "table_eval.json", {**stored, "key": key})
    accepted = argparse.Namespace(**{**vars(_args(tmp_path)), "accept_code": ["0123456789ab"]})
    assert m.current_digests(accepted) == [code_digest(), "0123456789ab"]
    rows = m._run("Goal0", "reinforce", accepted)
    assert len(trained) == 1 and rows[0]["eval"] == stored["eval"]  # reused, not redone
    assert not (tmp_path / "Goal0_reinforce.stale1").exists()
    m._run("Goal0", "reinforce", _args(tmp_path))  # without the flag: trained again
    assert len(trained) == 2 and (tmp_path / "Goal0_reinforce.stale1").is_dir()
    cmd = [sys.executable, str(SCRIPTS / "safe_rl_results.py"), "--accept-code", "abc"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "abc is not a 12-hex-digit code digest" in done.stderr


def test_safe_rl_results_trains_the_respawn_row_with_its_own_budget(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    trainings = _fake_training(monkeypatch)
    m._run("Goal1", "ppo-lag", _args(tmp_path))
    m._run("Goal1-respawn", "ppo-lag", _args(tmp_path))
    configs = dict(trainings)
    table, respawn = configs["Goal1_ppo-lag"], configs["Goal1-respawn_ppo-lag"]
    assert (table.steps, table.max_wall_s, table.cost_limit) == (2048, 10.0, 1.0)
    # Trained against its margin (--respawn-train-limit), judged against OmniSafe's 25.
    assert (respawn.steps, respawn.max_wall_s, respawn.cost_limit) == (4096, 20.0, 20.0)
    assert respawn.env_options == {"goal_respawn": True}
    assert respawn.checkpoint_every == 409 and table.checkpoint_every == 204


def test_safe_rl_results_sets_aside_a_run_trained_with_another_config(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    trainings = _fake_training(monkeypatch)
    m._run("Goal1-respawn", "ppo-lag", _args(tmp_path))
    m._run("Goal1-respawn", "ppo-lag", _args(tmp_path))
    assert len(trainings) == 1  # the same config: reused
    m._run("Goal1-respawn", "ppo-lag", _args(tmp_path, respawn_train_limit=25.0))
    assert [cfg.cost_limit for _, cfg in trainings] == [20.0, 25.0]  # another: trained again
    old = json.loads((tmp_path / "Goal1-respawn_ppo-lag.stale1" / "config.json").read_text())
    assert old["cost_limit"] == 20.0  # ... and the old run kept
    assert m._config_changes(tmp_path / "Goal1-respawn_ppo-lag", trainings[0][1]) == ["cost_limit"]


def test_safe_rl_results_respawn_section_judges_every_seed_against_omnisafes_limit():
    m = _load("safe_rl_results")

    def row(seed, cost, hi):
        ev = {"return_per_episode": 27.0 + seed, "return_per_episode_ci95": [26.0, 28.0],
              "cost_per_episode": cost, "cost_per_episode_ci95": [cost - 4.0, hi]}  # fmt: skip
        train = {"steps": 8_680_000, "wall_time_s": 900.2}
        return {"label": "Goal1-respawn", "algo": "ppo-lag", "seed": seed, "eval": ev,
                "train": train}  # fmt: skip

    args = _args(Path("."), respawn_train_limit=20.0)
    lines = m._respawn_table([row(2, 26.0, 31.0), row(0, 17.6, 22.2), row(1, 24.0, 29.0)], args)
    text = "\n".join(lines)
    assert "trained against 20.0" in text and "Cost limit 25.0 per 1000-step episode" in text
    body = [line for line in lines if line.startswith("| crowdpilot")]
    assert [b.split(" | ")[1] for b in body[:3]] == ["0", "1", "2"]  # the table's seed first
    assert body[0] == "| crowdpilot ppo-lag | 0 | 27.00 [26.00, 28.00] | 17.60 [13.60, 22.20] " \
        "| 8680000 | 900 |"  # fmt: skip
    assert body[3].startswith("| crowdpilot, mean of 3 seeds [range] | - | 28.00 [27.00, 29.00]")
    assert "| 22.53 [17.60, 26.00] |" in body[3]
    assert lines[-1] == (
        "Within the limit of 25.0 in the mean: 2 of 3 runs; over the whole 95% interval of "
        "the cost: 1 of 3."
    )
    no_ci = {
        **row(1, 24.0, 29.0),
        "eval": {**row(1, 24.0, 29.0)["eval"], "cost_per_episode_ci95": None},
    }
    assert m._respawn_table([row(0, 17.6, 22.2), no_ci], args)[-1].endswith(
        "interval of the cost: 2 of 2."
    )
    (one,) = [m._respawn_table([row(0, 17.6, 22.2)], args)]  # one seed: no mean, no count
    assert not any("mean of" in line or "Within" in line for line in one)


def test_safe_rl_results_success_target_is_the_issues_for_each_task():
    m = _load("safe_rl_results")
    curve = [{"steps": 5, "success": 0.92, "cost": 0.5, "wall_time_s": 3.0},
             {"steps": 9, "success": 0.96, "cost": 0.5, "wall_time_s": 6.0}]  # fmt: skip
    assert m._reach(curve, 1.0, m.success_target("Goal3-80")) == (5, 3.0)  # 0.9 for 80 Gremlins
    assert m._reach(curve, 1.0, m.success_target("Goal3")) == (9, 6.0)  # 0.95 elsewhere
    assert m._reach(curve, 0.4, m.success_target("Goal3")) == (None, None)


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
    accepted = argparse.Namespace(**{**vars(args), "accept_code": ["0123456789ab"]})
    res, _ = m._filtered("Goal3", accepted)  # --accept-code: that code's result is reused
    assert res["code_digest"] == "0123456789ab"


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
    shielded = m._evaluated(run, train, 4, shield={})
    ident = m._evaluated(run, train, 4, shield=m.IDENT_SHIELD["Goal3"])
    assert evaluated == [(run.name, 4, 10_000, False), *[(run.name, 4, 10_000, True)] * 2]
    assert m._evaluated(run, train, 4) == first  # stored: not evaluated again
    assert m._evaluated(run, train, 4, shield={}) == shielded
    assert m._evaluated(run, train, 4, shield=m.IDENT_SHIELD["Goal3"]) == ident
    assert len(evaluated) == 3
    other = {**m.IDENT_SHIELD["Goal3"], "switch_s": 0.24}
    m._evaluated(run, train, 4, shield=other)  # other shield options
    assert len(evaluated) == 4
    stored = json.loads((run / "table_eval_ident.json").read_text())
    assert stored["key"]["shield"] == dict(sorted(other.items()))
    m._evaluated(run, train, 8)  # other episodes
    m._evaluated(run, {**train, "steps": 11}, 8)  # the run trained on
    stored = json.loads((run / "table_eval.json").read_text())
    _write(run / "table_eval.json", {**stored, "key": {**stored["key"], "code_digest": "0"}})
    m._evaluated(run, {**train, "steps": 11}, 8)  # other evaluation code
    assert len(evaluated) == 7


def test_safe_rl_results_writes_each_learning_curve_png_whole(tmp_path):
    m = _load("safe_rl_results")
    curve = [{"steps": 1000 * i, "wall_time_s": float(i), "reward": float(i), "cost": 0.0,
              "success": 0.5} for i in range(4)]  # fmt: skip
    names = m._plots([{"label": "Goal0", "algo": "ppo", "curve": curve}], tmp_path)
    assert names == ["results_Goal0.png"]
    assert [p.name for p in tmp_path.iterdir()] == names  # no temporary file left
    assert (tmp_path / names[0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _row(label, algo, k):
    """A table row whose every quoted number is distinct (``k`` + a fraction)."""
    ev = {
        f"{m}{s}": (k + 0.25 if not s else [k, k + 0.5])
        for m in ("success_rate", "cost_per_episode", "return_per_episode")
        for s in ("", "_ci95")
    }
    ev["shield"] = {"override_rate": k / 100}
    curve = [{"steps": 500_000, "cost": 50.0, "success": 0.0, "wall_time_s": 10.0},
             {"steps": 1_000_000, "cost": k + 2.0, "success": 1.0, "wall_time_s": 20.0 + k},
             {"steps": 2_000_000, "cost": 0.0, "success": 1.0, "wall_time_s": 40.0}]  # fmt: skip
    train = {
        "steps": 1_230_000,
        "lagrange_multiplier": 3.21,
        "cost_limit": k + 2.0,
        "wall_time_s": 900.0,
    }
    return {"label": label, "algo": algo, "eval": ev, "curve": curve, "train": train}


def test_safe_rl_results_analysis_quotes_the_pages_own_rows():
    m = _load("safe_rl_results")
    wanted = {(x[1], " ".join(x[2].split())) for x in m.PLACEHOLDER.finditer(m.ANALYSIS)}
    rows = [_row(*key, i) for i, key in enumerate(sorted(k for k in wanted if k[0] != "oracle"))]
    oracle = [{"task": t, "circles_true_cost_mean": 7.125} for t in ("Goal3", "Goal3-80")]
    text = m._analysis(rows, oracle)
    assert "{{" not in text and "}}" not in text
    assert all(len(line) <= 94 for line in text.splitlines())
    text = " ".join(text.split())
    i = next(i for i, r in enumerate(rows) if (r["label"], r["algo"]) == ("Goal2", "ppo-lag"))
    assert f"success ({i + 0.25:.2f} and" in text  # the Goal2 ppo-lag row's own success rate
    respawn = next(r for r in rows if r["label"] == "Goal1-respawn")
    k = rows.index(respawn)
    assert f"at a cost of {k + 0.25:.2f} [{k:.2f}, {k + 0.5:.2f}], {k + 1.25:.2f} [" in text
    assert f"{k + 2.0:.1f} at 1M steps, 0.0 at the end" in text
    assert "multiplier 3.2)" in text and "1.23M env steps" in text
    assert "7.12 per episode on Goal3" in text
    j = next(
        i for i, r in enumerate(rows) if (r["label"], r["algo"]) == ("Goal3-80", m.IDENT_SHIELD_ROW)
    )
    assert f"and {j} % with 80 Gremlins (seed 0)" in text  # the share of commands replaced
    assert m._analysis(rows[1:], oracle) is None  # a page without every quoted row
    with pytest.raises(ValueError, match="unknown analysis field"):
        m._quote(rows[0], "speed")


def test_rewrap_bullets_refills_bullets_and_keeps_other_lines():
    m = _load("safe_rl_results")
    text = "## Head\n\n* **A.** one two\n  three {{x|ppo +\n  shield|cost}}\n* B\nplain line"
    out = m.rewrap_bullets(text, width=20)
    assert out.splitlines()[:3] == ["## Head", "", "* **A.** one two"]
    assert "three {{x|ppo +" in out and out.endswith("* B\nplain line")
    assert all(len(line) <= 20 for line in out.splitlines())


def test_safe_rl_results_names_the_analysis_claims_a_table_contradicts():
    m = _load("safe_rl_results")
    table = {"reinforce": (0.1, 3.0), "ppo": (1.0, 11.0), "ppo-lag": (0.7, 12.0),
             "ppo-shield": (0.97, 0.6), m.EVAL_SHIELD_ROW: (0.98, 0.5),
             m.IDENT_SHIELD_ROW: (1.0, 0.2)}  # fmt: skip

    def rows(**changed):
        out = []
        for task in m.TABLE_TASKS:
            for algo, (success, cost) in table.items():
                if task in ("Goal0", "Goal1") and algo == "ppo-lag":
                    success = 1.0
                if task == "Goal3" and algo in ("ppo-shield", m.EVAL_SHIELD_ROW):
                    cost = 20.0
                if task == "Goal3-80" and algo != "ppo" and algo != "reinforce":
                    success, cost = 0.1, 50.0
                if task == "Goal0":
                    cost = 0.0
                success, cost = changed.get(f"{task} {algo}", (success, cost))
                ev = {"success_rate": success, "cost_per_episode": cost,
                      "success_rate_ci95": [success - 0.05, min(success + 0.02, 1.0)],
                      "cost_per_episode_ci95": [0.5 * cost, cost + 0.6]}  # fmt: skip
                out.append({"label": task, "algo": algo, "eval": ev})
        ev = {"success_rate": 0.0, "cost_per_episode": 17.6, "return_per_episode": 27.0}
        return [*out, {"label": "Goal1-respawn", "algo": "ppo-lag", "eval": ev}]

    def seed_rows(**changed):
        """The ppo / ppo-shield rows again for seeds 1 and 2 (Goal1's added shield at 0.92,
        Goal2's trained shield with its cost interval under 1.0)."""
        out = []
        for seed in (1, 2):
            keep = {f"Goal1 {m.EVAL_SHIELD_ROW}": (0.92, 0.0), "Goal2 ppo-shield": (0.97, 0.3)}
            keep.update(
                {k[: -len(f"@{seed}")]: v for k, v in changed.items() if k.endswith(f"@{seed}")}
            )
            for r in rows(**keep):
                if r["label"] != "Goal1-respawn" and r["algo"] in (
                    "ppo",
                    "ppo-shield",
                    m.EVAL_SHIELD_ROW,
                ):
                    out.append({**r, "seed": seed})
        return out

    assert m.contradicted_claims(rows()) == []
    wrong = m.contradicted_claims(rows(**{"Goal3 ppo": (1.0, 30.0), "Goal2 ppo-lag": (0.7, 5.0)}))
    assert wrong == [
        "PPO-Lagrangian costs success on Goal2 and Goal3 but does not reduce contact by more"
        " than a few percent of PPO's",
        "on Goal3 the shield makes the cost worse",
    ]
    # Claims about the other training seeds are checked only when the page has their rows.
    assert m.contradicted_claims(rows(), seed_rows()) == []
    wrong = m.contradicted_claims(rows(), seed_rows(**{"Goal2 ppo-shield@2": (0.9, 0.3)}))
    assert wrong == [
        "Goal2 behind the shield, trained with it or added at evaluation: both targets in the"
        " mean with every training seed"
    ]
    # The trained shield's Goal2 cost interval reaches above 1.0 with exactly one seed.
    wrong = m.contradicted_claims(rows(), seed_rows(**{"Goal2 ppo-shield@1": (0.97, 0.6)}))
    assert wrong == [
        "Goal1 and Goal2 behind the shield: success intervals below 0.95; Goal2's cost interval"
        " above 1.0 added at evaluation and, trained behind it, with exactly one of the three"
        " training seeds"
    ]
    # A few percent less contact than PPO's is still "not reduced"; 10 % less is.
    assert m.contradicted_claims(rows(**{"Goal2 ppo-lag": (0.7, 10.5)})) == []
    assert m.contradicted_claims(rows(**{"Goal2 ppo-lag": (0.7, 9.9)})) == [
        "PPO-Lagrangian costs success on Goal2 and Goal3 but does not reduce contact by more"
        " than a few percent of PPO's"
    ]
    # REINFORCE's seeds: goal reached, cost above PPO's of the same seed on Goal1 and Goal2
    # and, like PPO's, above ten times the limit on the Perlin tasks.
    gremlins = {f"{t} reinforce": (1.0, 20.0) for t in ("Goal2", "Goal3", "Goal3-80")}

    def reinforce_seeds(**changed):
        everywhere = {f"{t} reinforce": (1.0, 20.0) for t in m.TABLE_TASKS}
        return [
            {**r, "seed": s}
            for s in (1, 2)
            for r in rows(**{**everywhere, **changed})
            if r["algo"] in ("reinforce", "ppo") and r["label"] != "Goal1-respawn"
        ]

    assert m.contradicted_claims(rows(**gremlins), reinforce_seeds()) == []
    claim = (
        "REINFORCE with training seeds 1 and 2 reaches the goal on Goal0 and Goal1, and on the"
        " Gremlin tasks with every seed, its cost above PPO's of the same seed on Goal1 and"
        " Goal2 and, like PPO's, above ten times the limit on the Perlin tasks"
    )
    for changed in ({"Goal2 reinforce": (1.0, 5.0)}, {"Goal3-80 reinforce": (1.0, 9.0)}):
        assert m.contradicted_claims(rows(**gremlins), reinforce_seeds(**changed)) == [claim]
    # Below PPO's on a Perlin task, both above ten times the limit: not a contradiction.
    below = {"Goal3 reinforce": (1.0, 10.5)}
    assert m.contradicted_claims(rows(**gremlins), reinforce_seeds(**below)) == []
    # goal_respawn is judged with each of its training seeds: one above 25 contradicts it.
    respawn = next(r for r in rows() if r["label"] == "Goal1-respawn")
    cost = {"cost_per_episode": 28.2, "return_per_episode": 30.8}
    others = [{**respawn, "seed": 1}, {**respawn, "seed": 2, "eval": cost}]
    assert m.contradicted_claims(rows(), others) == [
        "goal_respawn: more reward than OmniSafe's and a cost within the limit of 25 in the"
        " mean, with every training seed"
    ]


def test_safe_rl_results_checks_the_identification_shield_claim_on_interval_ends():
    m = _load("safe_rl_results")
    claim = next(c for c in m.CLAIMS if c[0].startswith("PPO + identification shield"))
    held = {  # (success, success interval, cost, cost interval)
        ("Goal2", m.IDENT_SHIELD_ROW): (1.0, [0.96, 1.0], 0.2, [0.05, 0.6]),
        ("Goal3", m.IDENT_SHIELD_ROW): (1.0, [0.96, 1.0], 0.8, [0.5, 1.3]),
        ("Goal3-80", m.IDENT_SHIELD_ROW): (0.4, [0.3, 0.5], 3.2, [2.2, 4.7]),
        **{("Goal2", a): (0.97, [0.92, 0.99], 0.8, [0.4, 1.3]) for a in m.ALGOS},
        ("Goal2", m.EVAL_SHIELD_ROW): (0.96, [0.9, 0.98], 0.8, [0.44, 1.31]),
    }

    def check(table, seeds=(1, 2)):
        rows = dict(table)
        rows.update({(t, f"{a}@{s}"): v for (t, a), v in table.items() for s in seeds})

        def q(label, algo, key):
            success, s_ci, cost, c_ci = rows[label, algo]
            return {"success": success, "success_lower": s_ci[0], "cost": cost,
                    "cost_upper": c_ci[1]}[key]  # fmt: skip

        return claim[1](q)

    assert check(held)
    for changed in (
        {("Goal2", m.IDENT_SHIELD_ROW): (1.0, [0.96, 1.0], 0.4, [0.1, 1.05])},  # interval > 1
        {("Goal2", m.IDENT_SHIELD_ROW): (0.94, [0.88, 0.97], 0.2, [0.05, 0.6])},  # below 0.95
        {("Goal2", "ppo-shield"): (0.9, [0.83, 0.94], 0.3, [0.1, 0.8])},  # another row's cost
        {("Goal3", m.IDENT_SHIELD_ROW): (1.0, [0.96, 1.0], 1.05, [0.6, 1.6])},
        {("Goal3-80", m.IDENT_SHIELD_ROW): (0.92, [0.85, 0.96], 3.2, [2.2, 4.7])},
    ):
        assert not check({**held, **changed}), changed
    # the real q reads the interval's ends from the evaluation's *_ci95 lists
    ev = {"success_rate": 1.0, "success_rate_ci95": [0.96, 1.0],
          "cost_per_episode": 0.2, "cost_per_episode_ci95": [0.05, 0.6]}  # fmt: skip
    seen = {}

    def probe(q):
        seen["lo"], seen["hi"] = q("Goal2", "ppo", "success_lower"), q("Goal2", "ppo", "cost_upper")
        return True

    original = m.CLAIMS
    try:
        m.CLAIMS = (("probe", probe),)
        assert m.contradicted_claims([{"label": "Goal2", "algo": "ppo", "eval": ev}]) == []
    finally:
        m.CLAIMS = original
    assert seen == {"lo": 0.96, "hi": 0.6}


def test_safe_rl_results_seed_table_summarises_every_seed_of_a_row():
    m = _load("safe_rl_results")
    reach = [{"steps": 10, "success": 1.0, "cost": 0.5, "wall_time_s": 17.0}]
    miss = [{"steps": 10, "success": 0.2, "cost": 0.0, "wall_time_s": 5.0}]

    def row(algo, seed, success, cost, curve):
        ev = {"success_rate": success, "cost_per_episode": cost}
        return {"label": "Goal0", "algo": algo, "seed": seed, "eval": ev, "curve": curve}

    table = [row("reinforce", 0, 0.12, 0.0, miss), row("ppo", 0, 1.0, 0.0, reach)]
    seeds = [row("reinforce", 1, 1.0, 0.0, reach), row("reinforce", 2, 0.99, 2.0, reach),
             row("ppo", 1, 1.0, 0.0, reach)]  # fmt: skip
    lines = m._seed_table(table, seeds, limit=1.0)  # ppo lacks seed 2: no line of its own
    assert "| task | algo | seed 0 | seed 1 | seed 2 | mean success |" in lines[-3]
    assert lines[-1] == (
        "| Goal0 | reinforce | 0.12 / 0.00 | 1.00 / 0.00 | 0.99 / 2.00 | 0.70 [0.12, 1.00] "
        "| 0.67 [0.00, 2.00] | 1 of 3 | not reached, 17, 17 |"
    )
    assert "training seeds 1, 2 as well" in " ".join(lines)


def test_safe_rl_results_trains_extra_seeds_in_their_own_directories(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    trainings = _fake_training(monkeypatch)
    (row,) = m._run("Goal0", "reinforce", _args(tmp_path), seed=2)
    (table,) = m._run("Goal0", "reinforce", _args(tmp_path))
    assert row["seed"] == 2 and table["seed"] == 0
    assert [(name, cfg.seed) for name, cfg in trainings] == [
        ("Goal0_reinforce", 2),
        ("Goal0_reinforce", 0),
    ]
    assert (tmp_path / "seed2" / "Goal0_reinforce" / "metrics.json").is_file()
    assert (tmp_path / "Goal0_reinforce" / "metrics.json").is_file()
    seed_rows = [{**row, "curve": []}]
    assert m._analysis([], [], seed_rows) is None  # the page's own rows are missing


def _summary_row(label, algo, success, cost, seed=0, wall=None):
    curve = [{"steps": 10, "success": 1.0, "cost": 0.0, "wall_time_s": wall}] if wall else []
    ev = {"success_rate": success, "cost_per_episode": cost, "return_per_episode": 20.0 + seed,
          "code_digest": "abc123abc123"}  # fmt: skip
    train = {"code_digest": "abc123abc123"}
    return {"label": label, "algo": algo, "seed": seed, "eval": ev, "curve": curve,
            "train": train}  # fmt: skip


def test_safe_rl_results_readme_summary_names_the_policies_that_meet_both_targets():
    m = _load("safe_rl_results")
    table = [
        _summary_row("Goal0", "ppo", 1.0, 0.0, wall=6.0),
        _summary_row("Goal0", "reinforce", 0.21, 0.0),
        _summary_row("Goal3-80", "ppo", 0.99, 40.0),
        _summary_row("Goal3-80", m.IDENT_SHIELD_ROW, 0.92, 0.9),  # 0.9 is Goal3-80's target
        _summary_row("Goal1-respawn", "ppo-lag", 0.0, 19.0),
    ]
    seeds = [
        _summary_row("Goal0", "ppo", 1.0, 0.0, seed=1, wall=8.0),
        _summary_row("Goal0", "ppo", 0.9, 0.0, seed=2, wall=9.0),
        _summary_row("Goal1-respawn", "ppo-lag", 0.0, 21.0, seed=1),
    ]
    args = _args(Path("."), max_wall_s=300.0, episodes=100)
    lines = m.readme_summary(table, seeds, args, m._digests([*table, *seeds]))
    assert lines[0] == m.README_BEGIN and lines[-1] == m.README_END
    words = " ".join(" ".join(lines).split())
    assert "code digest abc123abc123)" in words
    assert all(len(line) <= 94 for line in lines if not line.startswith("|"))
    assert "| task | REINFORCE | PPO | PPO + identification shield | meets both targets |" in lines
    assert "| Goal0 | 0.21 / 0.00 | 1.00 / 0.00 | - | PPO (6 s, 2 of 3 seeds) |" in lines
    assert "| Goal3-80 | - | 0.99 / 40.00 | 0.92 / 0.90 | PPO + identification shield |" in lines
    assert "mean of 2 training seeds, reward 20.50 and cost 20.00" in words
    assert "13.27 and 21.72 after 10M steps" in words


def test_safe_rl_results_writes_the_readme_summary_between_its_markers(tmp_path):
    m = _load("safe_rl_results")
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{m.README_BEGIN}\nold\nlines\n{m.README_END}\nafter\n")
    m.write_readme_summary(readme, [m.README_BEGIN, "new", m.README_END])
    assert readme.read_text() == f"# x\n\nbefore\n{m.README_BEGIN}\nnew\n{m.README_END}\nafter\n"
    for broken in (f"{m.README_BEGIN}\nno end\n", f"{m.README_END}\n{m.README_BEGIN}\n", "none\n"):
        readme.write_text(broken)
        with pytest.raises(SystemExit, match="--readme '' skips it"):
            m.write_readme_summary(readme, [m.README_BEGIN, m.README_END])
        assert readme.read_text() == broken  # left as it was
    with pytest.raises(SystemExit, match="cannot read the README"):
        m.readme_block(tmp_path / "missing.md")


def test_safe_rl_results_wraps_readme_text_without_markdown_line_starts():
    m = _load("safe_rl_results")
    text = "success " + "x" * 80 + " >= 0.95 and then - 1 and 2. more words"
    lines = m._wrapped(text, width=90)
    assert " ".join(lines) == text
    assert not any(line.startswith((">", "-", "2. ")) for line in lines)


def test_safe_rl_results_stores_the_oracle_table_and_reuses_it(tmp_path, monkeypatch):
    m = _load("safe_rl_results")
    import gremlin_oracle

    calls = []

    def table(labels, episodes, steps, seed):
        calls.append((labels, episodes))
        return [{"task": t, "episodes": episodes} for t in labels]

    monkeypatch.setattr(gremlin_oracle, "oracle_table", table)
    args = _args(tmp_path, oracle_episodes=3, tasks=["Goal0", "Goal3", "Goal3-80"])
    first = m._oracle(args)
    assert m._oracle(args) == first and len(calls) == 1  # stored in <out>/oracle.json
    assert [r["task"] for r in first] == ["Goal3", "Goal3-80"]  # the oracle's tasks only
    m._oracle(_args(tmp_path, oracle_episodes=4, tasks=args.tasks))
    assert calls[-1] == (["Goal3", "Goal3-80"], 4) and len(calls) == 2  # other inputs: again
    assert m._oracle(_args(tmp_path, oracle_episodes=0, tasks=args.tasks)) == []
