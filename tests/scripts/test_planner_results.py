"""scripts/planner_results.py: evaluates rows, reuses matching result files, writes the page."""

import importlib.util
import sys
from pathlib import Path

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
