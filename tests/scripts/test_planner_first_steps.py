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


def test_the_velocity_planner_adds_one_straight_line_hypothesis_in_the_first_steps():
    import numpy as np

    venv, e = fs._engine(2, 5, SMALL)
    base, extra = fs.SpaceTimePlanner(PlannerConfig()), fs.VelocityHypothesisPlanner()
    for step in range(fs.VELOCITY_STEPS + 1):
        base.filter_engine(e)
        extra.filter_engine(e)
        pts0, reach0, act0, spread0 = base.predicted_obstacles(e)
        pts, reach, act, spread = extra.predicted_obstacles(e)
        b, h, k, _ = pts0.shape
        n = e.ped_pos.shape[1]
        if step == fs.VELOCITY_STEPS:  # afterwards: the planner's own prediction
            for x, y in ((pts0, pts), (reach0, reach), (act0, act), (spread0, spread)):
                np.testing.assert_array_equal(x, y)
            break
        p = k // n
        assert pts.shape == (b, h, n * (p + 1), 2)
        np.testing.assert_array_equal(pts.reshape(b, h, n, p + 1, 2)[..., :p, :],
                                      pts0.reshape(b, h, n, p, 2))  # fmt: skip
        np.testing.assert_array_equal(act.reshape(b, n, p + 1)[..., :p], act0.reshape(b, n, p))
        assert act.reshape(b, n, p + 1)[..., p].all()
        np.testing.assert_array_equal(reach.reshape(b, n, p + 1)[..., p], reach0[:, ::p])
        t = np.arange(1, h + 1) * e.config.dt
        line = pts.reshape(b, h, n, p + 1, 2)[..., p, :]
        near = t <= fs.VELOCITY_AHEAD_S
        np.testing.assert_allclose(
            line[:, near], e.ped_pos[:, None] + e.ped_vel[:, None] * t[near, None, None]
        )
        assert (line[:, ~near] == fs.FAR_M).all() and (~near).any()
        np.testing.assert_allclose(
            spread.reshape(b, h, n, p + 1)[..., p],
            np.broadcast_to((0.02 + 1.0 * t**2)[:, None], (b, h, n)),
        )
        e.step(np.zeros((b, 2)))
    venv.close()


def test_the_velocity_hypothesis_covers_more_of_the_first_steps_future():
    ident = fs.coverage(4, 5, steps=1, near_m=3.0, options=SMALL)[0]
    more = fs.coverage(4, 5, steps=1, near_m=3.0, options=SMALL, planner="velocity")[0]
    assert more["near"] == ident["near"] > 0
    assert more["predictions_per_gremlin"] == ident["predictions_per_gremlin"] + 1.0
    for ahead in ("0.2s", "0.5s"):  # a union of the same hypotheses and one more
        assert more["outside_share"][ahead] <= ident["outside_share"][ahead]
    assert more["outside_share"]["0.2s"] < ident["outside_share"]["0.2s"]
    ran = fs.switch("still", "velocity", 0, 2, 7, seconds=1, options=SMALL)
    assert len(ran["cost_per_second"]) == 1
