"""scripts/prediction_sensitivity.py: its "exact" future is the simulator's, and its error."""

import numpy as np
from script_loader import load_script

from crowdpilot.navigation.env import NavigationVectorEnv

sens = load_script("prediction_sensitivity")


def test_exact_future_is_what_the_gremlins_then_do_whatever_the_robot_does():
    for task in ("Goal2", "Goal3"):
        venv = NavigationVectorEnv(num_envs=3, task=task)
        venv.reset(seed=4)
        e = venv.engine
        rng = np.random.default_rng(0)
        for _ in range(5):
            venv.step(rng.uniform(-1, 1, (3, 2)))
        future = sens.exact_future(e, 12)
        same = np.ones(3, dtype=bool)  # worlds still in the episode the future was taken in
        for h in range(12):
            before = e.steps.copy()
            venv.step(rng.uniform(-1, 1, (3, 2)))  # the robot drives about meanwhile
            same &= e.steps == before + 1
            np.testing.assert_array_equal(future[same, h], e.ped_pos[same])
        assert same.any()


def test_displaced_future_is_off_by_the_stated_error_one_second_ahead():
    venv = NavigationVectorEnv(num_envs=2, task="Goal3")
    venv.reset(seed=1)
    e = venv.engine
    shield = sens.ForesightShield(0.3, seed=0)
    seen = {}
    orig = shield.shield.filter_engine

    def spy(engine, commands, ped_future=None):
        seen["future"] = ped_future
        return orig(engine, commands, ped_future=ped_future)

    shield.shield.filter_engine = spy
    shield.filter_engine(e, np.zeros((2, 2)))
    exact = sens.exact_future(e, shield.shield.horizon)
    off = np.linalg.norm(seen["future"] - exact, axis=-1)  # (B, H, N)
    tau = shield.shield.dt * np.arange(1, shield.shield.horizon + 1)
    np.testing.assert_allclose(
        off, np.broadcast_to(0.3 * np.minimum(1.0, tau)[None, :, None], off.shape)
    )
    # one direction per pedestrian along the whole predicted path (a smooth, biased path)
    d = seen["future"] - exact
    unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_allclose(unit, np.broadcast_to(unit[:, :1], unit.shape), atol=1e-9)


def test_circle_prediction_is_within_sigma_of_the_truth_and_exact_now():
    venv = NavigationVectorEnv(num_envs=2, task="Goal3")
    venv.reset(seed=2)
    e = venv.engine
    for _ in range(7):
        venv.step(np.zeros((2, 2)))
    dt = venv.config.dt
    now = e.circle_points(e.steps[:, None] * dt)[:, 0]  # (B, N, 2)
    # the Perlin offset is exactly sigma long (eq. 5)
    np.testing.assert_allclose(np.linalg.norm(e.ped_pos - now, axis=-1), 0.2, atol=1e-9)
    shield = sens.CircleShield(0.2)
    seen = {}
    orig = shield.shield.filter_engine

    def spy(engine, commands, ped_future=None, ped_spread=None):
        seen["future"], seen["spread"] = ped_future, ped_spread
        return orig(engine, commands, ped_future=ped_future, ped_spread=ped_spread)

    shield.shield.filter_engine = spy
    shield.filter_engine(e, np.zeros((2, 2)))
    exact = sens.exact_future(e, shield.shield.horizon)
    err = np.linalg.norm(seen["future"] - exact, axis=-1)  # (B, H, N)
    # the truth lies within the stated spread after the offset may have turned a quarter
    # turn (0.52 s), and never farther than 2 sigma (opposite offsets) before
    late = shield.shield.dt * np.arange(1, shield.shield.horizon + 1) >= np.pi / 6
    assert (err[:, late] <= seen["spread"][:, late] + 1e-9).all()
    assert (err <= 0.4 + 1e-9).all()
    np.testing.assert_allclose(seen["spread"][:, late], 0.2)


def test_the_page_names_the_evaluating_code_and_each_policys_training(tmp_path):
    import argparse
    import json

    import pytest

    from crowdpilot.provenance import code_digest

    run = tmp_path / "Goal2_ppo"
    run.mkdir()
    with pytest.raises(FileNotFoundError):
        sens.trained(run)
    (run / "metrics.json").write_text("{", encoding="utf-8")
    with pytest.raises(ValueError, match=r"metrics\.json: corrupt run metrics"):
        sens.trained(run)
    (run / "metrics.json").write_text(
        json.dumps({"steps": 1_234_567, "code_digest": "0123456789ab"}), encoding="utf-8"
    )
    runs = {"Goal2": sens.trained(run)}
    assert runs == {"Goal2": {"steps": 1_234_567, "code_digest": "0123456789ab"}}
    row = {"task": "Goal2", "prediction": "exact", "success_rate": 1.0,
           "success_rate_ci95": [0.9, 1.0], "cost_per_episode": 0.5,
           "cost_per_episode_ci95": [0.1, 0.9], "fallback_rate": 0.01, "episodes": 4,
           "code_digest": code_digest()}  # fmt: skip
    args = argparse.Namespace(tasks=["Goal2"], episodes=4, seed=10_000, algo="ppo",
                              accept_code=[])  # fmt: skip
    errors = {"Goal2": {"median_m": 0.0, "p90_m": 0.0}}
    page = sens.markdown([row], errors, args, runs)
    assert "--seed 10000 --algo ppo`." in page
    assert f"evaluated by crowdpilot digest {code_digest()} (`crowdpilot.provenance`)" in page
    assert "Goal2 1.23M steps, digest 0123456789ab." in page and "page written" not in page
    assert "| Goal2 | exact | 1.00 [0.90, 1.00] | 0.50 [0.10, 0.90] | 0.010 |" in page
    # rows accepted earlier codes evaluated: the page names their digests and the writer's
    args.accept_code = ["ba9876543210", "000000000000"]
    older = {**row, "code_digest": "ba9876543210"}
    oldest = {**row, "code_digest": "000000000000"}
    page = sens.markdown([older, oldest], errors, args, runs)
    # one option with both digests: a repeated option would keep only the last one
    assert "--algo ppo --accept-code ba9876543210 000000000000`." in page
    assert "evaluated by crowdpilot digest 000000000000 and ba9876543210 (" in page
    assert f"page written by digest {code_digest()} (`--accept-code`)." in page
    mixed = sens.markdown([older, row], errors, args, runs)  # the writer evaluated some rows
    both = " and ".join(sorted(["ba9876543210", code_digest()]))
    assert f"evaluated by crowdpilot digest {both} (" in mixed and "page written" not in mixed


def test_rows_are_stored_in_the_run_and_reused_until_inputs_or_code_change(tmp_path, monkeypatch):
    import json

    (tmp_path / "metrics.json").write_text(json.dumps({"steps": 1000, "code_digest": "abc"}))
    calls = []

    def fake_evaluate(task, policy, episodes, seed, options, shield):
        calls.append(shield)
        return {"success_rate": 1.0, "success_rate_ci95": [0.5, 1.0], "cost_per_episode": 0.5,
                "cost_per_episode_ci95": [0.0, 1.0], "episodes": episodes}  # fmt: skip

    monkeypatch.setattr(sens, "load_policy", lambda run, env_id: None)
    monkeypatch.setattr(sens, "evaluate_policy", fake_evaluate)
    first = sens.rows("Goal2", tmp_path, 2, 10_000)
    names = [r["prediction"] for r in first]
    assert names == ["none", "tracker", "exact", "exact + 0.1 m", "exact + 0.2 m", "exact + 0.3 m"]
    assert len(calls) == 6 and all("key" not in r for r in first)
    stored = sorted(p.name for p in tmp_path.glob("sensitivity_*.json"))
    assert "sensitivity_exact_0.1m.json" in stored and len(stored) == 6
    assert sens.rows("Goal2", tmp_path, 2, 10_000) == first and len(calls) == 6  # reused
    sens.rows("Goal2", tmp_path, 3, 10_000)  # other episodes: evaluated again
    assert len(calls) == 12
    monkeypatch.setattr(sens, "code_digest", lambda: "other")
    older = sens.rows("Goal2", tmp_path, 3, 10_000)  # other code: evaluated again
    assert len(calls) == 18 and {r["code_digest"] for r in older} == {"other"}
    monkeypatch.setattr(sens, "code_digest", lambda: "newer")
    again = sens.rows("Goal2", tmp_path, 3, 10_000, ["newer", "other"])  # --accept-code other
    assert len(calls) == 18 and again == older
    newer = sens.rows("Goal2", tmp_path, 3, 10_000, ["newer"])  # only this code's: again
    assert len(calls) == 24 and {r["code_digest"] for r in newer} == {"newer"}
    monkeypatch.setattr(sens, "script_digest", lambda *paths: "edited")
    edited = sens.rows("Goal2", tmp_path, 3, 10_000, ["newer", "other"])  # evaluated again
    assert len(calls) == 30
    # a row evaluated now is stored and named as this code's, not the last digest tried
    assert {r["code_digest"] for r in edited} == {"newer"}
    stored = json.loads((tmp_path / "sensitivity_exact.json").read_text())
    assert stored[sens.STORED_KEY]["code_digest"] == "newer"
    (tmp_path / "metrics.json").write_text(json.dumps({"steps": 2000, "code_digest": "abc"}))
    sens.rows("Goal2", tmp_path, 3, 10_000)  # the policy trained on: evaluated again
    assert len(calls) == 36
    sens.rows("Goal2", tmp_path, 3, 10_000)
    assert len(calls) == 36
