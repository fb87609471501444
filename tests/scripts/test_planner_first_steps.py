"""scripts/planner_first_steps.py: the handover driver and the prediction-coverage check."""

import pytest
from script_loader import load_script

from crowdpilot.navigation.planner import PlannerConfig

fs = load_script("planner_first_steps")

SMALL = {"num_pedestrians": 12}


def test_the_exact_future_lies_inside_the_exact_planners_own_prediction():
    rows = fs.coverage(2, 5, steps=2, near_m=50.0, options=SMALL,
                       config=PlannerConfig(circles="true", field="true"))  # fmt: skip
    assert [r["step"] for r in rows] == [0, 1]
    for r in rows:
        assert r["near"] == 2 * 12  # every Gremlin is within 50 m
        assert r["predictions_per_gremlin"] == 1.0
        assert set(r["outside_share"]) == {"0.2s", "0.5s", "1.0s"}
        assert all(v == 0.0 for v in r["outside_share"].values())


def test_the_identified_prediction_misses_some_gremlins_at_the_first_step():
    row = fs.coverage(2, 5, steps=1, near_m=50.0, options=SMALL)[0]
    assert row["outside_share"]["1.0s"] > 0.0  # one position and velocity do not fix a circle


def test_the_first_planner_drives_until_the_handover():
    a = fs.switch("exact", "exact", 0, 2, 7, seconds=1, options=SMALL)
    b = fs.switch("exact", "exact", 10, 2, 7, seconds=1, options=SMALL)
    assert a["cost_per_second"] == b["cost_per_second"]  # the same planner either side
    assert len(a["cost_per_second"]) == 1
    assert b["moved_m_at_k"] + b["turned_rad_at_k"] > 0.01  # it drove in its 10 steps
    still = fs.switch("still", "exact", 10, 2, 7, seconds=1, options=SMALL)
    assert still["moved_m_at_k"] == still["turned_rad_at_k"] == 0.0  # wheels at zero till then
    with pytest.raises(ValueError, match="planners"):
        fs.switch("exact", "still", 3, 2, 7)


def test_commands_are_compared_per_episode(monkeypatch):
    rows = fs.commands(2, 5, steps=2, options=SMALL)
    assert [r["step"] for r in rows] == [0, 1]
    assert rows[0]["exact_changed_share"] is None and rows[0]["ident_changed_share"] is None
    assert all(0.0 <= rows[1][f"{n}_changed_share"] <= 1.0 for n in ("exact", "ident"))
    monkeypatch.setitem(fs.PLANNERS, "ident", fs.PLANNERS["exact"])  # the same planner twice
    same = fs.commands(2, 5, steps=2, options=SMALL)
    assert [r["agree_share"] for r in same] == [1.0, 1.0]
    assert same[1]["exact_changed_share"] == same[1]["ident_changed_share"]


def test_the_ident_planners_configuration_can_be_replaced():
    exact = fs.switch("exact", "exact", 10, 2, 7, seconds=1, options=SMALL)
    as_ident = fs.switch("ident", "ident", 10, 2, 7, seconds=1, options=SMALL,
                         ident=PlannerConfig(circles="true", field="true"))  # fmt: skip
    assert as_ident["cost_per_second"] == exact["cost_per_second"]
    assert as_ident["moved_m_at_k"] == exact["moved_m_at_k"] > 0.0
