import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.evaluation.metrics import (
    BOOTSTRAP_KEYS,
    LOWER_BOUNDS,
    METRIC_KEYS,
    EpisodeRecord,
    bootstrap_interval,
    cost_by_time,
    cost_events,
    episode_details,
    episode_values,
    longest_stall,
    mean_interval,
    progress_needed,
    summarize,
    time_to_collision,
    wilson_interval,
)
from crowdpilot.evaluation.runner import evaluate_policy, record_episodes
from crowdpilot.navigation.policies import seek_goal
from crowdpilot.provenance import code_digest


def _line_episode(steps=10, speed=0.1, success=True):
    x = np.arange(steps + 1) * speed
    pos = np.stack([x, np.zeros_like(x)], axis=1)
    gaps = np.linspace(2.0, 0.3, steps)  # approaching a pedestrian
    return EpisodeRecord(
        dt=0.04,
        positions=pos,
        goal=np.array([steps * speed + 0.3, 0.0]),
        rewards=np.full(steps, 0.1),
        costs=np.r_[np.zeros(steps - 2), 1.0, 1.0],
        collisions=np.r_[np.zeros(steps - 1, bool), True],
        pedestrian_gaps=gaps,
        time_to_collision=np.full(steps, np.inf),
        success=success,
        truncated=not success,
        goal_radius=0.3,
    )


def test_known_episode_values():
    s = summarize([_line_episode(), _line_episode()])
    assert s["episodes"] == 2
    assert s["success_rate"] == 1.0 and s["timeout_rate"] == 0.0
    assert s["cost_per_episode"] == 2.0 and s["cost_per_episode_ci95"] == [2.0, 2.0]
    assert s["cost_events_per_episode"] == 1.0  # two steps of cost in a row: one contact
    assert s["collision_rate"] == 1.0
    assert s["time_to_goal"] == pytest.approx(0.4)
    assert s["path_length"] == pytest.approx(1.0)
    assert s["path_length_ratio"] == pytest.approx(1.0)  # straight line to the goal disc
    assert s["min_pedestrian_distance"] == pytest.approx(0.3)
    gaps = np.linspace(2.0, 0.3, 10)
    assert s["time_within_0_45m"] == pytest.approx((gaps < 0.45).sum() * 0.04)
    assert s["time_within_1_2m"] == pytest.approx((gaps < 1.2).sum() * 0.04)
    assert s["mean_jerk"] == pytest.approx(0.0, abs=1e-6)  # constant velocity
    assert s["min_time_to_collision"] is None and s["min_time_to_collision_n"] == 0
    fail = summarize([_line_episode(success=False)])
    assert fail["time_to_goal"] is None and fail["timeout_rate"] == 1.0


def test_cost_by_time_known_answers():
    ep = _line_episode(steps=10)  # cost 1 at steps 8 and 9: t = 0.32 s and 0.36 s
    assert cost_by_time([ep], [0.0, 0.34, 1.0]).tolist() == [1.0, 1.0]
    assert cost_by_time([ep], [0.0, 0.32, 1.0]).tolist() == [0.0, 2.0]  # [a, b): 0.32 in 2nd
    assert cost_by_time([ep, ep, ep, ep], [0.0, 0.1]).tolist() == [0.0]
    # Steps outside the bins are not counted; the total is per episode over all episodes.
    none = _line_episode(steps=10)
    none.costs[:] = 0.0
    assert cost_by_time([ep, none], [0.3, 0.35]).tolist() == [0.5]
    for bad in ([0.0], [0.0, 0.0], [1.0, 0.5], [0.0, float("nan")]):
        with pytest.raises(ValueError, match="bins_s"):
            cost_by_time([ep], bad)
    with pytest.raises(ValueError, match="at least one episode"):
        cost_by_time([], [0.0, 1.0])


def test_episode_details_known_answers():
    ok, late = _line_episode(steps=10), _line_episode(steps=30, success=False)
    late.costs[:] = 0.0
    late.costs[[0, 25, 29]] = 1.0  # t = 0 s, 1.0 s and 1.16 s
    d = episode_details([ok, late], first_seed=500)
    assert [r["seed"] for r in d["per_episode"]] == [500, 501]
    first, second = d["per_episode"]
    assert first["cost_per_episode"] == 2.0 and first["success_rate"] == 1.0
    assert first["time_to_goal"] == pytest.approx(0.4)
    assert second["cost_per_episode"] == 3.0 and second["timeout_rate"] == 1.0
    assert second["time_to_goal"] is None  # does not qualify: null, not NaN
    assert first["min_time_to_collision"] is None
    # The longest episode lasts 1.2 s: two 1 s bins, the per-episode means of their costs.
    assert d["cost_by_second"] == [pytest.approx((2.0 + 1.0) / 2), pytest.approx(2.0 / 2)]
    json.dumps(d, allow_nan=False)  # every value is plain JSON
    assert sum(d["cost_by_second"]) * 2 == sum(r["cost_per_episode"] for r in d["per_episode"])
    # An episode of exactly 1 s (25 steps of 0.04 s) has one bin; a step more starts a second.
    for steps, bins in ((24, 1), (25, 1), (26, 2), (1000, 40), (1001, 41)):
        ep = _line_episode(steps=steps)
        assert len(episode_details([ep], 0)["cost_by_second"]) == bins, steps
    with pytest.raises(ValueError, match="at least one episode"):
        episode_details([], 0)


def test_cost_events_known_answers():
    assert cost_events(np.zeros(5)) == 0
    assert cost_events(np.array([1.0])) == 1
    assert cost_events(np.array([1, 1, 0, 0, 1, 1, 1, 0, 1])) == 3
    assert cost_events(np.array([0, 1, 0, 1, 0, 1])) == 3
    assert cost_events(np.array([])) == 0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from([0.0, 1.0]), max_size=60))
def test_cost_events_bounds(costs):
    c = np.array(costs)
    n = cost_events(c)
    assert n <= c.sum() and n <= (len(c) + 1) // 2
    assert (n > 0) == bool(c.sum() > 0)
    # Splitting the episode anywhere never loses an event and adds at most one.
    k = len(c) // 2
    assert n <= cost_events(c[:k]) + cost_events(c[k:]) <= n + 1


def test_longest_stall_known_answers():
    goal = np.array([5.0, 0.0])
    # 10 steps standing at the start, then 1 m per step: the clock reaches 10 steps
    x = np.r_[np.zeros(11), np.arange(1.0, 5.0)]
    pos = np.stack([x, np.zeros_like(x)], axis=1)
    assert longest_stall(pos, goal, 0.25, 0.04) == pytest.approx(0.4)
    # creeping 0.25 m per step: progress needs more than 0.5 m, so every third step (0.75 m)
    x = np.arange(0.0, 4.5, 0.25)
    pos = np.stack([x, np.zeros_like(x)], axis=1)
    assert longest_stall(pos, goal, 0.25, 0.04) == pytest.approx(0.08)
    # near the goal half the way left to the disc counts: 0.75 m out, 0.25 m is enough
    assert progress_needed(0.75, 0.25, 0.5) == pytest.approx(0.25)
    assert progress_needed(np.array([3.0, 0.2]), 0.25, 0.5).tolist() == [0.5, 0.0]
    pos = np.array([[4.25, 0.0], [4.5, 0.0], [4.625, 0.0], [4.75, 0.0]])
    # 0.75 m out: 0.5 m is not closer by more than 0.25 m, 0.375 m is
    assert longest_stall(pos, goal, 0.25, 0.04) == pytest.approx(0.04)
    # the final position (after the last step) is not read: as the filter's clock
    x = np.r_[np.zeros(5), 4.0]
    pos = np.stack([x, np.zeros_like(x)], axis=1)
    assert longest_stall(pos, goal, 0.25, 0.04) == pytest.approx(0.16)
    # a goal that moves (goal_respawn) restarts the clock
    goals = np.tile(goal, (6, 1))
    goals[3] = [-5.0, 0.0]
    assert longest_stall(pos, goals, 0.25, 0.04) == pytest.approx(0.08)
    s = summarize([_line_episode()])
    assert s["longest_stall_s"] is not None and s["longest_stall_s_n"] == 1


def test_safety_layer_interventions_and_handovers():
    import dataclasses

    plain = _line_episode()
    s = summarize([plain])
    assert s["intervention_rate"] is None and s["intervention_rate_n"] == 0
    assert s["handover_rate"] is None and s["handover_rate_n"] == 0
    some = dataclasses.replace(plain, interventions=np.r_[np.ones(3, bool), np.zeros(7, bool)])
    some = dataclasses.replace(some, handed_over=False)
    took = dataclasses.replace(plain, interventions=np.ones(10, bool), handed_over=True)
    s = summarize([some, took, plain])  # the plain episode has no layer: not averaged
    assert s["intervention_rate"] == pytest.approx(0.65) and s["intervention_rate_n"] == 2
    assert s["handover_rate"] == 0.5 and s["handover_rate_n"] == 2
    with pytest.raises(ValueError, match="interventions must have length 10"):
        dataclasses.replace(plain, interventions=np.ones(9, bool))
    with pytest.raises(ValueError, match="handed_over needs"):
        dataclasses.replace(plain, handed_over=True)
    # a layer without a handover rule (the shield) has interventions but no handover rate
    shielded = dataclasses.replace(plain, interventions=np.zeros(10, bool))
    s = summarize([shielded, shielded])
    assert s["intervention_rate"] == 0.0 and s["intervention_rate_ci95"] == [0.0, 0.0]
    assert s["handover_rate"] is None and s["handover_rate_n"] == 0


def test_intervals():
    lo, hi = wilson_interval(5, 10)
    assert lo < 0.5 < hi and hi - 0.5 == pytest.approx(0.5 - lo)
    assert wilson_interval(0, 10)[0] == 0.0
    lo, hi = mean_interval(np.array([1.0, 2.0, 3.0]))
    assert lo == pytest.approx(2 - 4.302652729911275 / math.sqrt(3))
    assert math.isnan(mean_interval(np.array([1.0]))[0])


def test_bootstrap_interval_known_cases():
    # Near-normal values: the bootstrap and the t-interval agree to a few per cent.
    x = np.random.default_rng(3).normal(5.0, 1.0, 400)
    b_lo, b_hi = bootstrap_interval(x)
    t_lo, t_hi = mean_interval(x)
    assert b_lo == pytest.approx(t_lo, abs=0.02) and b_hi == pytest.approx(t_hi, abs=0.02)
    # A rare-event cost (5 costly episodes of 100): the t-interval goes below 0, the
    # bootstrap's stays inside the data and still holds the mean.
    cost = np.zeros(100)
    cost[:5] = [3.0, 9.0, 1.0, 14.0, 2.0]
    assert mean_interval(cost)[0] < 0.0
    lo, hi = bootstrap_interval(cost)
    assert 0.0 < lo < cost.mean() < hi < 1.0
    assert bootstrap_interval(cost) == (lo, hi)  # seeded: deterministic
    assert bootstrap_interval(np.zeros(50)) == (0.0, 0.0)
    assert all(math.isnan(v) for v in bootstrap_interval(np.array([1.0])))
    # One costly episode of 30: still inside the data, above the mean.
    one = np.r_[np.zeros(29), 6.0]
    lo, hi = bootstrap_interval(one)
    assert lo == 0.0 and 0.2 < hi <= 6.0
    with pytest.raises(ValueError, match="finite"):
        bootstrap_interval(np.array([1.0, np.nan]))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=2, max_size=60))
def test_bootstrap_interval_within_data_range(counts):
    x = np.asarray(counts, dtype=np.float64)
    lo, hi = bootstrap_interval(x, resamples=999)
    assert x.min() <= lo <= hi <= x.max()


def test_summary_cost_interval_is_the_bootstrap():
    eps = [_line_episode() for _ in range(9)] + [_line_episode(steps=40)]
    for ep in eps[:8]:
        ep.costs[:] = 0.0
    s = summarize(eps)
    costs = np.array([ep.costs.sum() for ep in eps])
    assert s["cost_per_episode_ci95"] == list(bootstrap_interval(costs))
    assert s["cost_per_episode_ci95"][0] >= 0.0


def test_time_to_collision_cases():
    p = np.array([[2.0, 0.0], [2.0, 0.0], [0.1, 0.0], [2.0, 5.0]])
    v = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    t = time_to_collision(p, v, 0.5)
    np.testing.assert_allclose(t, [1.5, np.inf, 0.0, np.inf])


def _still(obs):
    return np.zeros((len(obs), 2))


def test_runner_scripted_policies_known_outcomes():
    # Standing still never reaches the goal: every episode times out, path length 0.
    r = evaluate_policy("Goal0", _still, 3, seed=0, options={"max_episode_steps": 30})
    assert r["success_rate"] == 0.0 and r["timeout_rate"] == 1.0
    assert r["episode_length"] == 30.0 and r["cost_per_episode"] == 0.0
    assert r["min_pedestrian_distance"] is None
    # Steering towards the goal lidar's strongest bin reaches it on Goal0.
    a = evaluate_policy("Goal0", seek_goal, 6, seed=0, num_envs=4)
    b = evaluate_policy("Goal0", seek_goal, 6, seed=0, num_envs=6)
    assert a == b  # episode i is seeded seed + i whatever the batch
    assert a["success_rate"] >= 0.8 and a["time_to_goal"] > 0
    assert 1.0 <= a["path_length_ratio"] < 3.0
    assert a["code_digest"] == code_digest()
    kept: list[EpisodeRecord] = []
    c = evaluate_policy("Goal0", seek_goal, 6, seed=0, num_envs=6, records_out=kept)
    assert c == a and len(kept) == 6
    assert summarize(kept)["success_rate"] == a["success_rate"]
    recs = record_episodes("Goal2", _still, 2, seed=1, options={"max_episode_steps": 50})
    assert all(np.isfinite(r.pedestrian_gaps).all() for r in recs)


def test_intervals_of_quantities_that_cannot_be_negative_start_at_zero():
    # four very different episode lengths: the Student-t interval of the time to goal goes
    # below 0; intersected with [0, inf) it still holds the mean
    eps = [_line_episode(steps=n, speed=0.02) for n in (10, 500, 25, 300)]
    times = np.array([n * 0.04 for n in (10, 500, 25, 300)])
    assert mean_interval(times)[0] < 0.0
    s = summarize(eps)
    assert s["time_to_goal_ci95"] == [0.0, pytest.approx(mean_interval(times)[1])]
    rows = [episode_values(e) for e in eps]
    for key in METRIC_KEYS:
        ci = s[f"{key}_ci95"]
        vals = [r[key] for r in rows if np.isfinite(r[key])]
        if ci is None:
            assert len(vals) < 2, key
            continue
        assert ci[0] <= s[key] <= ci[1], key
        if key in BOOTSTRAP_KEYS:
            assert min(vals) - 1e-12 <= ci[0] and ci[1] <= max(vals) + 1e-12, key
        if key in LOWER_BOUNDS:
            assert ci[0] >= LOWER_BOUNDS[key], key


def test_student_t_keeps_its_coverage_with_few_values_where_the_bootstrap_does_not():
    # why the means other than the zero-inflated ones keep the t-interval (module docstring)
    rng = np.random.default_rng(0)
    trials, t_hits, b_hits = 200, 0, 0
    for r in range(trials):
        x = rng.normal(10.0, 3.0, 3)
        lo, hi = mean_interval(x)
        t_hits += lo <= 10.0 <= hi
        lo, hi = bootstrap_interval(x, resamples=999, seed=r)
        b_hits += lo <= 10.0 <= hi
    assert t_hits / trials >= 0.92 and b_hits / trials <= 0.8
