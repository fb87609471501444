"""scripts/planner_filter_results.py: the page shows each policy's three evaluations."""

import argparse

from script_loader import load_script


def _load():
    return load_script("planner_filter_results")


def _eval(success, cost, override=None, handed=None):
    e = {
        "episodes": 4,
        "success_rate": success,
        "success_rate_ci95": [success - 0.1, 1.0],
        "cost_per_episode": cost,
        "cost_per_episode_ci95": [0.5 * cost, 2.0 * cost],
        "timeout_rate": 1.0 - success,
        "longest_stall_s": 1.5,
    }
    if override is not None:
        e["intervention_rate"], e["handover_rate"] = override, handed
    return e


def test_page_has_a_row_per_policy_with_its_own_numbers():
    m = _load()
    row = {
        "label": "Goal3",
        "train": {"steps": 4096, "wall_time_s": 12.3},
        "ppo": _eval(1.0, 12.5),
        "shield": _eval(0.75, 18.0, 0.2),
        "filter": _eval(1.0, 0.5, 0.125, 0.5),
        "filter_wall_s": 42.0,
    }
    args = argparse.Namespace(
        episodes=4,
        episodes_80=32,
        tolerance=0.05,
        stall_s=4.0,
        out="runs/x",
        num_envs=8,
        max_wall_s=10.0,
        steps=4096,
        seed=0,
    )
    for key in ("ppo", "shield", "filter"):
        row[key]["code_digest"] = "abc123def456"
    text = m.page([row], args)
    lines = [ln for ln in text.splitlines() if ln.startswith("| Goal3 |")]
    assert lines == [
        "| Goal3 | ppo | 4 | 1.00 [0.90, 1.00] | 12.50 [6.25, 25.00] | 0.00 | 1.5 | - | - | 4096 "
        "| 12 | - |",
        "| Goal3 | ppo + shield | 4 | 0.75 [0.65, 1.00] | 18.00 [9.00, 36.00] | 0.25 | 1.5 "
        "| 0.200 | - | 4096 | 12 | - |",
        "| Goal3 | ppo + planner filter | 4 | 1.00 [0.90, 1.00] | 0.50 [0.25, 1.00] | 0.00 | 1.5 "
        "| 0.125 | 0.50 | 4096 | 12 | 42 |",
    ]
    assert "--tasks Goal3 --episodes 4 --episodes-80 32 --tolerance 0.05 --stall-s 4.0`" in text
    args.accept_code = ["0123456789ab", "ba9876543210"]
    again = m.page([row], args)
    assert "--stall-s 4.0 --accept-code 0123456789ab ba9876543210`" in again
    assert "Code: crowdpilot digest abc123def456 (" in text  # one digest, named once


def test_the_smoke_command_trains_evaluates_and_writes_the_page(tmp_path):
    """The docstring's smoke command, end to end: every row of the page is from its run."""
    import json
    import subprocess
    import sys

    from script_loader import SCRIPTS

    out, docs = tmp_path / "runs", tmp_path / "docs"
    cmd = [sys.executable, str(SCRIPTS / "planner_filter_results.py"), "--tasks", "Goal0",
           "--steps", "2048", "--max-wall-s", "20", "--num-envs", "8", "--episodes", "2",
           "--out", str(out), "--docs", str(docs), "--quiet"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = json.loads((out / "planner_filter.json").read_text())
    assert [r["label"] for r in rows] == ["Goal0"]
    assert all(rows[0][k]["episodes"] == 2 for k in ("ppo", "shield", "filter"))
    page = (docs / "planner_filter.md").read_text()
    assert "| Goal0 | ppo + planner filter | 2 |" in page
    assert (out / "Goal0_ppo" / "eval_planner_filter.json").is_file()
