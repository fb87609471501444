"""scripts/planner_results.py: evaluates rows, reuses matching result files, writes the page."""

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location(
        "planner_results", ROOT / "scripts" / "planner_results.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["planner_results"] = mod
    spec.loader.exec_module(mod)
    return mod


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
    other_seed = m.run(2, 8, tmp_path, 2)
    assert len(calls) == 2 and other_seed[0]["seed"] == 8
    text = m.page(other_seed, 2, 8)
    assert "| Goal0 |" in text and "--seed 8" in text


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


def test_contact_timing_table_renders():
    m = _load()
    timing = {"bins_s": [0.0, 1.0, 40.0], "cost_per_episode": [0.5, 0.25]}
    text = m.page([], 2, 8, timing=timing)
    assert "| 0-1 s | 1-40 s |" in text and "| 0.50 | 0.25 |" in text


def test_first_second_floor_table_renders_both_bounds_and_the_planner():
    m = _load()
    timing = {"bins_s": [0.0, 1.0, 40.0], "cost_per_episode": [0.5, 0.25]}
    floor = {"key": {"steps": 25, "plans": [[9, [5]], [5, [4, 6]]]},
             "lower": [0, 3, 0, 1], "upper": [0.0, 3.0, 2.0, 1.0]}  # fmt: skip
    text = m.page([], 2, 8, timing=timing, floor=floor)
    assert "## How much of the first second no Car can avoid" in text
    assert "the best of 22186 piecewise-constant" in text  # 9^4 + 5^6 sequences
    assert "| 1.00 | 0.50 |" in text and "| 1.50 | 0.75 |" in text  # lower, upper
    assert "| the planner, exact future (table above) | 0.50 | - |" in text
