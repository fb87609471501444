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
        ours = (pts.reshape(b, h, n, p + 1, 2), reach.reshape(b, n, p + 1),
                act.reshape(b, n, p + 1), spread.reshape(b, h, n, p + 1))  # fmt: skip
        # Gremlin j's own hypotheses first, unchanged, then its straight line
        np.testing.assert_array_equal(ours[0][..., :p, :], pts0.reshape(b, h, n, p, 2))
        np.testing.assert_array_equal(ours[1][..., :p], reach0.reshape(b, n, p))
        np.testing.assert_array_equal(ours[2][..., :p], act0.reshape(b, n, p))
        np.testing.assert_array_equal(ours[3][..., :p], spread0.reshape(b, h, n, p))
        assert ours[2][..., p].all()
        np.testing.assert_array_equal(ours[1][..., p], reach0[:, ::p])
        t = np.arange(1, h + 1) * e.config.dt
        line = ours[0][..., p, :]
        near = t <= fs.VELOCITY_AHEAD_S
        np.testing.assert_allclose(
            line[:, near], e.ped_pos[:, None] + e.ped_vel[:, None] * t[near, None, None]
        )
        assert (line[:, ~near] == fs.FAR_M).all() and (~near).any()
        # the spread grows as 0.02 + t^2 until just under the contact distance
        cap = ours[1][:, None, :, p] - 0.01
        np.testing.assert_allclose(ours[3][..., p], np.minimum((0.02 + t**2)[None, :, None], cap))
        assert (ours[3][..., p] < ours[1][:, None, :, p]).all()
        assert (ours[3][..., p][:, near] == cap).any()  # the cap binds before 0.6 s
        e.step(np.zeros((b, 2)))
    # an inactive Gremlin and a world past the first steps get no straight line
    venv.reset(seed=[5, 6])
    base.filter_engine(e)
    extra.filter_engine(e)
    e.ped_active[0, 3] = False
    e.steps[1] += fs.VELOCITY_STEPS
    act = extra.predicted_obstacles(e)[2]
    e.steps[1] -= fs.VELOCITY_STEPS
    q = act.shape[1] // n
    line_on = act.reshape(2, n, q)[..., q - 1]
    assert not line_on[0, 3] and line_on[0, :3].all() and line_on[0, 4:].all()
    assert not line_on[1].any()
    venv.close()


def test_the_velocity_hypothesis_covers_more_of_the_first_steps_future():
    ident = fs.coverage(4, 5, steps=1, near_m=3.0, options=SMALL)[0]
    more = fs.coverage(4, 5, steps=1, near_m=3.0, options=SMALL, planner="velocity")[0]
    assert more["near"] == ident["near"] > 0
    assert more["predictions_per_gremlin"] == pytest.approx(ident["predictions_per_gremlin"] + 1)
    for ahead in ("0.2s", "0.5s"):  # a union of the same hypotheses and one more
        assert more["outside_share"][ahead] <= ident["outside_share"][ahead]
    assert more["outside_share"]["0.2s"] < ident["outside_share"]["0.2s"]
    ran = fs.switch("still", "velocity", 0, 2, 7, seconds=1, options=SMALL)
    assert len(ran["cost_per_second"]) == 1
