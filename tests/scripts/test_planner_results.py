"""scripts/planner_results.py: evaluates rows, reuses matching result files, writes the page."""

import numpy as np
import pytest
from script_loader import load_script


def _load():
    return load_script("planner_results")


def test_rows_are_evaluated_once_then_reused(tmp_path, monkeypatch):
    m = _load()
    monkeypatch.setattr(m, "ROWS", [("Goal0", "Goal0", {}, {"beam": 16, "layers": 4})])
    calls = []
    real = m.evaluate_planner

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(m, "evaluate_planner", counting)
    first = m.run(2, 7, tmp_path, 2)
    again = m.run(2, 7, tmp_path, 2)
    assert len(calls) == 1
    assert first == again
    assert first[0]["episodes"] == 2 and first[0]["planner"]["beam"] == 16
    timing = first[0]["cost_by_time"]
    assert timing["bins_s"] == list(m.TIMING_BINS_S)
    assert len(timing["cost_per_episode"]) == len(m.TIMING_BINS_S) - 1
    other_seed = m.run(2, 8, tmp_path, 2)
    assert len(calls) == 2 and other_seed[0]["seed"] == 8
    text = m.page(other_seed, 2, 8)
    assert "| Goal0 |" in text and "--seed 8" in text
    assert "| cost events / episode [95 % CI] |" in text
    row = next(line for line in text.splitlines() if line.startswith("| Goal0 |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 10 and cells[4] == m._events(other_seed[0])
    assert "## When the cost is paid" in text
    noted = m.page(other_seed, 2, 8, machine_note="a busy afternoon.")
    assert "Wall times: a busy afternoon." in noted and "Wall times:" not in text


def test_rows_in_worker_processes_give_the_same_results(tmp_path, monkeypatch):
    m = _load()
    small = {"beam": 16, "layers": 4}
    monkeypatch.setattr(m, "ROWS", [("Goal0", "Goal0", {}, small), ("Goal1", "Goal1", {}, small)])
    alone = m.run(2, 7, tmp_path / "alone", 2)
    together = m.run(2, 7, tmp_path / "together", 2, jobs=2)
    for a, b in zip(alone, together, strict=True):
        a.pop("wall_s"), b.pop("wall_s")
    assert [r["name"] for r in together] == ["Goal0", "Goal1"]
    assert alone == together
    assert sorted(p.name for p in (tmp_path / "together").iterdir()) == ["Goal0.json", "Goal1.json"]


def test_an_interrupted_run_keeps_its_finished_rows(tmp_path, monkeypatch):
    m = _load()
    small = {"beam": 16, "layers": 4}
    monkeypatch.setattr(m, "ROWS", [("Goal0", "Goal0", {}, small), ("Goal1", "Goal1", {}, small)])
    real, calls = m.evaluate_planner, []

    def interrupted(task, *args, **kwargs):
        calls.append(task)
        if task == "Goal1":
            raise KeyboardInterrupt
        return real(task, *args, **kwargs)

    monkeypatch.setattr(m, "evaluate_planner", interrupted)
    with pytest.raises(KeyboardInterrupt):
        m.run(2, 7, tmp_path, 2)
    assert [p.name for p in tmp_path.iterdir()] == ["Goal0.json"]
    monkeypatch.setattr(
        m, "evaluate_planner", lambda task, *a, **k: (calls.append(task), real(task, *a, **k))[1]
    )
    again = m.run(2, 7, tmp_path, 2)
    assert calls == ["Goal0", "Goal1", "Goal1"]  # Goal0 was not evaluated again
    assert [r["name"] for r in again] == ["Goal0", "Goal1"]


def test_a_row_stored_by_other_code_is_evaluated_again(tmp_path, monkeypatch):
    m = _load()
    monkeypatch.setattr(m, "ROWS", [("Goal0", "Goal0", {}, {"beam": 16, "layers": 4})])
    calls = []

    def fake(task, n, seed, num_envs, opts, cfg, records_out):
        calls.append(task)
        return {"task": "crowdpilot/Goal0-v0", "options": opts, "seed": seed, "episodes": n,
                "planner": dict(cfg.__dict__), "code_digest": m.code_digest()}  # fmt: skip

    monkeypatch.setattr(m, "evaluate_planner", fake)
    monkeypatch.setattr(m, "cost_by_time", lambda recs, bins: np.zeros(len(bins) - 1))
    m.run(2, 7, tmp_path, 2)
    m.run(2, 7, tmp_path, 2)
    assert calls == ["Goal0"]  # the same code: reused
    monkeypatch.setattr(m, "code_digest", lambda: "0123456789ab")
    m.run(2, 7, tmp_path, 2)
    assert calls == ["Goal0", "Goal0"]  # other code: evaluated again


def _timed(name, costs, bins=(0.0, 1.0, 40.0)):
    return {"name": name, "cost_by_time": {"bins_s": list(bins), "cost_per_episode": costs}}


def test_field_table_measures_the_map_against_the_engines_future(monkeypatch):
    m = _load()
    monkeypatch.setattr(m, "FIELD_HISTORIES_S", (0.48, 1.2))
    monkeypatch.setattr(m, "FIELD_AHEAD_S", (0.04, 0.4))
    rows = m.field_table(worlds=2, seed=1, gremlins=40)
    got = [v for r in rows for v in (r["history_s"], r["ahead_s"])]
    assert got == pytest.approx([0.48, 0.04, 0.48, 0.4, 1.2, 0.04, 1.2, 0.4])
    later = rows[2]
    assert later["mapped_fraction"] > 0.5
    assert later["p50_m"] < 0.05  # a ring of 0.2 m without the map
    text = m.page([], 2, 8, field=rows)
    assert "## The offset-field map" in text and "| 1.2 | 0.04 |" in text


def test_cost_by_time_table_renders_a_row_per_result():
    m = _load()
    results = [_timed("Goal3", [0.5, 0.25]), _timed("Goal3-80_exact", [1.0, 0.0])]
    text = "\n".join(m.timing_lines(results))
    assert "| task | 0-1 s | 1-40 s | all |" in text
    assert "| Goal3 | 0.50 | 0.25 | 0.75 |" in text
    assert "| Goal3, 80 Gremlins, exact future (diagnostic) | 1.00 | 0.00 | 1.00 |" in text


def test_first_second_floor_table_renders_both_bounds_and_the_planner():
    m = _load()
    floor = {"key": {"steps": 25, "plans": [[9, [5]], [5, [4, 6]]]},
             "lower": [0, 3, 0, 1], "upper": [0.0, 3.0, 2.0, 1.0]}  # fmt: skip
    text = "\n".join(m.floor_lines(floor, [_timed("Goal3-80_exact", [0.5, 0.25])]))
    assert "## How much of the first second no Car can avoid" in text
    assert "the best of 22186 piecewise-constant" in text  # 9^4 + 5^6 sequences
    assert "| 1.00 | 0.50 |" in text and "| 1.50 | 0.75 |" in text  # lower, upper
    assert "| the planner, exact future (tables above) | 0.50 | - |" in text
    greedy = {"key": {"steps": 25}, "first": [0.0, 1.0], "next": [4.0, 0.0], "rest": [1.0, 0.0],
              "success": [True, False]}  # fmt: skip
    exact = {**_timed("Goal3-80_exact", [0.5, 0.25, 0.0], (0, 1, 2, 40)), "cost_per_episode": 0.75}
    text = "\n".join(m.floor_lines(floor, [exact], greedy))
    assert "pays 0.50 in the first second, 2.00 in the next and 3.00 per episode" in text
    assert "(success 0.50), against the planner's own 0.50, 0.25 and 0.75. So" in text


def test_cost_events_column_is_a_dash_for_results_that_predate_the_metric():
    m = _load()
    assert m._events({"cost_per_episode": 1.0}) == "-"
    got = m._events({"cost_events_per_episode": 0.34, "cost_events_per_episode_ci95": [0.2, 0.5]})
    assert got == "0.34 [0.20, 0.50]"


def test_greedy_start_drives_the_sequences_first_then_the_planner_and_caches(tmp_path, monkeypatch):
    import functools

    import gymnasium as gym

    import crowdpilot.navigation.engine as eng
    import crowdpilot.navigation.planner as planner

    m = _load()
    # Goal3-80's episode 10007: a Gremlin reaches the Car wherever it drives in 3 of the
    # first 25 steps (test_gremlin_oracle), so the first second costs something.
    seed, steps = 10_007, m.FLOOR_STEPS
    monkeypatch.setattr(
        m, "PlannerConfig", functools.partial(m.PlannerConfig, beam=16, layers=4, value_layers=20)
    )
    commands = np.random.default_rng(0).uniform(-1.0, 1.0, (1, steps, 2))
    floor = {"key": {"episodes": 1, "seed": seed}, "sequences": commands.tolist()}
    got = m.greedy_start(floor, tmp_path)
    assert set(got) == {"key", "first", "next", "rest", "success"}
    assert all(len(got[k]) == 1 for k in ("first", "next", "rest", "success"))
    # the first second is the sequence alone: replayed without any planner, it costs the same
    venv = gym.make_vec("crowdpilot/Goal3-v0", num_envs=1,
                        vectorization_mode="vector_entry_point", num_pedestrians=80)  # fmt: skip
    venv.reset(seed=[seed])
    e = venv.unwrapped.engine
    replayed = 0.0
    for t in range(steps):
        e.step(commands[:, t])
        replayed += float(e.costs[0, eng.C_COST])
    venv.close()
    assert got["first"] == [replayed] and replayed >= 3.0
    assert isinstance(got["success"][0], bool) and got["next"][0] >= 0 and got["rest"][0] >= 0

    def unused(*args, **kwargs):
        raise AssertionError("a cached result was evaluated again")

    monkeypatch.setattr(planner, "SpaceTimePlanner", unused)
    assert m.greedy_start(floor, tmp_path) == got


def test_greedy_start_splits_the_cost_at_the_handover_and_stops_at_the_episode_end(
    tmp_path, monkeypatch
):
    import gymnasium as gym

    import crowdpilot.navigation.engine as eng
    import crowdpilot.navigation.planner as planner

    m = _load()

    class Still:  # the planner after the handover: wheels at zero, so the episode times out
        def __init__(self, config):
            pass

        def filter_engine(self, engine):
            return np.zeros((engine.num_envs, 2))

    monkeypatch.setattr(planner, "SpaceTimePlanner", Still)
    seed, steps = 10_007, m.FLOOR_STEPS
    commands = np.random.default_rng(1).uniform(-1.0, 1.0, (1, steps, 2))
    floor = {"key": {"episodes": 1, "seed": seed}, "sequences": commands.tolist()}
    got = m.greedy_start(floor, tmp_path)
    venv = gym.make_vec("crowdpilot/Goal3-v0", num_envs=1,
                        vectorization_mode="vector_entry_point", num_pedestrians=80)  # fmt: skip
    venv.reset(seed=[seed])
    e = venv.unwrapped.engine
    per_step = []
    while not per_step or not e.done[0]:
        t = len(per_step)
        e.step(commands[:, t] if t < steps else np.zeros((1, 2)))
        per_step.append(float(e.costs[0, eng.C_COST]))
        assert not e.flags[0, eng.F_GOAL]
    venv.close()
    assert len(per_step) > 2 * steps  # the episode outlasts both seconds
    assert got["first"] == [sum(per_step[:steps])]
    assert got["next"] == [sum(per_step[steps : 2 * steps])]
    assert got["rest"] == [sum(per_step[2 * steps :])]
    assert got["success"] == [False]


def _searched(per_episode):
    return {"per_episode": per_episode, "seconds": 15.0, "commands": 25, "phase_steps": 3,
            "beam": 16384, "success_rate": 1.0, "cost_per_episode": float(np.mean(per_episode)),
            "cost_ci95": [0.1, 2.0], "replay_matches_search": True, "wall_s": 1920.4}  # fmt: skip


def test_foresight_section_sets_the_search_beside_the_planner_rows():
    m = _load()
    default = {"name": "Goal3-80", "episodes": 4, "success_rate": 0.75,
               "cost_per_episode": 2.5, "cost_per_episode_ci95": [1.0, 4.0]}  # fmt: skip
    exact = {"name": "Goal3-80_exact", "episodes": 2, "success_rate": 1.0,
             "cost_per_episode": 1.5, "cost_per_episode_ci95": [0.5, 3.0]}  # fmt: skip
    text = "\n".join(m.foresight_lines(_searched([0.0, 2.0, 1.0, 0.0]), [default, exact]))
    assert "## What a Car can pay knowing the future, with 80 Gremlins" in text
    assert "| a Car knowing the future (this search) | 4 | 1.00 | 0.75 [0.10, 2.00] |" in text
    assert "| the planner (table above) | 4 | 0.75 | 2.50 [1.00, 4.00] |" in text
    assert "| this search, the first 2 episodes | 2 | - | 1.00 |" in text  # mean of 0 and 2
    assert "| the planner, exact future (table above) | 2 | 1.00 | 1.50 [0.50, 3.00] |" in text
    assert "the replayed cost equals the searched one. Wall time of the search: 1920 s" in text
    differs = m.foresight_lines({**_searched([0.0]), "replay_matches_search": False}, [])
    assert "The replayed costs differ from the searched ones" in "\n".join(differs)
    # rows on other episode counts are left out rather than compared
    other = "\n".join(m.foresight_lines(_searched([0.0, 2.0]), [default]))
    assert "the planner (table above)" not in other
    assert "## What a Car can pay" in m.page([], 4, 10_000, foresight=_searched([0.0, 2.0]))


def test_foresight_search_is_cached_with_its_inputs_and_code(tmp_path, monkeypatch):
    m = _load()
    import early_search as es

    calls = []

    def fake_run(episodes, seed, seconds, **kw):
        calls.append((episodes, seed, seconds, kw))
        return _searched([1.0] * episodes)

    monkeypatch.setattr(es, "run", fake_run)
    got = m.foresight_search(2, 10_000, tmp_path)
    assert calls == [(2, 10_000, 15.0, {"phase_steps": 3, "beam": 16384, "leaves": 1})]
    assert got["key"]["code_digest"] == m.code_digest() and got["per_episode"] == [1.0, 1.0]
    assert m.foresight_search(2, 10_000, tmp_path) == got and len(calls) == 1
    m.foresight_search(3, 10_000, tmp_path)  # other inputs: searched again
    assert len(calls) == 2
    monkeypatch.setattr(m, "code_digest", lambda: "other")
    m.foresight_search(3, 10_000, tmp_path)  # other code: searched again
    assert len(calls) == 3
    monkeypatch.setattr(m, "script_digest", lambda *paths: "edited")
    m.foresight_search(3, 10_000, tmp_path)  # early_search.py edited: searched again
    assert len(calls) == 4
