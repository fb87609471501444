"""scripts/early_search.py: the cost-to-go, and searched costs that are the engine's."""

import numpy as np
import pytest
from script_loader import load_script


@pytest.fixture(scope="module")
def m():
    return load_script("early_search")


@pytest.fixture(scope="module")
def recorded(m):
    return m.record(2, 10_000, 25)


def _empty(ep, e=0):
    """Episode ``e`` of ``ep`` with every Gremlin and hazard 100 m away."""
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in ep.items()}
    out["peds"][e] = 100.0
    out["hazards"][e] = 100.0
    return out


def test_value_without_gremlins_is_the_lattice_distance_to_the_goal(m, recorded):
    ep = _empty(recorded)
    cell, half = 0.1, 2.0
    goal = np.array([0.35, -0.25])
    v = m._value(ep["peds"][0], ep["reach"][0], ep["hazards"][0], goal, ep["params"],
                 cell, half, 3)  # fmt: skip
    n = v.shape[1]
    xs = -half + (np.arange(n) + 0.5) * cell
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    gi, gj = np.nonzero(np.hypot(gx - goal[0], gy - goal[1]) <= ep["params"][m.eng.P_GOAL])
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    cheb = np.min(np.maximum(np.abs(i[..., None] - gi), np.abs(j[..., None] - gj)), -1)
    layers = v.shape[0] - 1
    near = cheb <= layers  # reachable before the horizon: moves of one cell per layer
    assert np.array_equal(v[0][near], cheb[near].astype(float))
    assert np.all(v[0][~near] > layers)


def test_a_gremlin_in_the_way_costs_contact_weight_per_step(m, recorded):
    ep = _empty(recorded)
    cell, half = 0.1, 2.0
    goal = np.array([1.0, 0.05])
    peds = ep["peds"][0].copy()
    peds[:, 0] = (0.0, 0.05)  # parked on the cell of the origin's row, for every step
    v = m._value(peds, ep["reach"][0], ep["hazards"][0], goal, ep["params"], cell, half, 3)
    n = v.shape[1]
    at = (int((0.0 + half) / cell), int((0.05 + half) / cell))
    # standing on the Gremlin costs every step of the next layer; anywhere clear costs none
    assert v[0][at] >= m.CONTACT_WEIGHT * 3
    far = (at[0] - 10, at[1])
    assert v[0][far] < m.CONTACT_WEIGHT and v[0][far] > 10  # goes round it
    assert v.shape[1:] == (n, n)


def test_searched_costs_are_the_engines_and_the_search_is_deterministic(m, recorded):
    found = [m.search(recorded, e, 25, beam=64, leaves=2) for e in range(2)]
    again = [m.search(recorded, e, 25, beam=64, leaves=2) for e in range(2)]
    for a, b in zip(found, again, strict=True):
        assert [x[0] for x in a] == [x[0] for x in b]
        assert all(np.array_equal(x[3], y[3]) for x, y in zip(a, b, strict=True))
    for j in range(2):
        seqs = [f[min(j, len(f) - 1)][3] for f in found]
        assert all(s.shape[1] == 2 and np.all(np.abs(s) <= 1) for s in seqs)
        searched = [f[min(j, len(f) - 1)][0] for f in found]
        assert m.replay(10_000, seqs).tolist() == searched
    # best first: by cost
    assert all(f[0][0] <= f[-1][0] for f in found)


def test_with_no_gremlins_the_search_drives_to_the_goal_without_cost(m, recorded):
    ep = _empty(recorded)
    ep["goal"][0] = ep["robot"][0][:2] + 0.8 * np.array([np.cos(ep["robot"][0][2]),
                                                         np.sin(ep["robot"][0][2])])  # fmt: skip
    (cost, dist, reached, seq), *_ = m.search(ep, 0, 25, beam=256)
    assert reached and cost == 0.0 and dist == 0.0
    # straight ahead, 0.8 m less the goal radius at most 0.785 m/s after a 0.35 s rise
    assert len(seq) * 0.04 <= (0.8 - ep["params"][m.eng.P_GOAL]) / 0.785 + 0.5


def test_bad_arguments_are_named(m, monkeypatch, capsys):
    for argv, word in ((["--beam", "0"], "--beam"), (["--seconds", "nan"], "--seconds")):
        monkeypatch.setattr("sys.argv", ["early_search.py", *argv])
        with pytest.raises(SystemExit):
            m.main()
        assert word in capsys.readouterr().err


def test_online_hands_over_to_one_search_once_the_lattice_is_known(m):
    kw = {"first_steps": 3, "last_steps": 6, "seconds": 0.4, "beam": 16, "max_steps": 14}
    out = m.online(2, 10_000, **kw)
    assert all(3 <= s <= 6 for s in out["handover_steps"])
    assert all(c is not None and 0 < len(c) <= 10 for c in out["commands"])
    assert np.isfinite(out["searched_cost"]) and out["episodes"] == 2
    lo, hi = out["cost_ci95"]
    assert lo <= out["cost_per_episode"] <= hi and 0 <= out["success_ci95"][0] <= 1
    assert m.online(2, 10_000, **kw)["commands"] == out["commands"]


def test_a_lane_is_kept_in_every_layer_even_with_a_beam_of_one(m, recorded):
    idx = np.array([4, 12, 20, 3, 7, 24, 0, 18])  # 8 phases of 3 env steps
    ((cost, _, reached, seq),) = m.search(recorded, 0, 24, beam=1, lane=idx)
    assert not reached and np.array_equal(seq, np.repeat(m.GRID5[idx], 3, axis=0))
    assert m.replay(10_000, [seq]).tolist() == [cost]
    ((_, _, _, own),) = m.search(recorded, 0, 24, beam=1)  # its own best instead
    assert not np.array_equal(own, seq)


def test_ranked_search_prefers_the_goal_when_it_is_free(m, recorded):
    ep = _empty(recorded)
    ep["goal"][0] = ep["robot"][0][:2] + 0.5 * np.array([np.cos(ep["robot"][0][2]),
                                                         np.sin(ep["robot"][0][2])])  # fmt: skip
    found = m.search(ep, 0, 25, beam=64, leaves=3, ranked=True)
    assert found[0][2] and found[0][0] == 0.0  # nothing live can beat it: pruned


@pytest.mark.parametrize("predictor", ["exact", "identify"])
def test_closed_loop_searches_on_schedule_and_its_costs_are_the_engines(m, predictor):
    kw = {"predictor": predictor, "first_steps": 2, "replan_steps": 6, "horizon_s": 0.6,
          "search_s": 0.36, "beam": 16, "max_steps": 14}  # fmt: skip
    if predictor == "identify":
        kw["last_steps"] = 6
    out = m.closed_loop(2, 10_000, **kw)
    hand = out["handover_steps"]
    assert all(2 <= s <= 6 for s in hand)
    # a search at handover, then every 6 steps (sooner only if a plan ran out)
    assert out["searches"] >= sum(1 + (13 - s) // 6 for s in hand)
    assert all(len(c) == 14 for c in out["commands"])
    assert np.allclose(m.replay(10_000, [np.array(c) for c in out["commands"]]),
                       out["per_episode"])  # fmt: skip
    again = m.closed_loop(2, 10_000, **kw)
    assert again["commands"] == out["commands"] and again["searches"] == out["searches"]


def test_closed_loop_rejects_a_replan_period_off_the_command_grid_and_a_bad_margin(
    m, monkeypatch, capsys
):
    with pytest.raises(ValueError, match="replan_steps"):
        m.closed_loop(1, 10_000, replan_steps=4)
    with pytest.raises(ValueError, match="margin_m"):
        m.closed_loop(1, 10_000, margin_m=float("nan"))
    monkeypatch.setattr("sys.argv", ["early_search.py", "--closed-loop", "--replan-steps", "4"])
    with pytest.raises(SystemExit):
        m.main()
    assert "replan_steps" in capsys.readouterr().err


def test_lattice_contacts_are_the_contact_chance_at_every_cell_centre(m, recorded):
    peds, reach = recorded["peds"][0][:7], recorded["reach"][0][:7].copy()
    rng = np.random.default_rng(0)
    spread = np.where(rng.random(reach.shape) < 0.5, 0.2, 0.0)  # half soft, half exact
    reach[:, ::7] = -np.inf  # some inactive
    hazards, goal, p = recorded["hazards"][0], recorded["goal"][0], recorded["params"]
    cell, half = 0.25, 3.0
    cost, _ = m._contacts(peds, reach, spread, hazards, goal, p, cell, half, 3)
    n = cost.shape[1]
    xs = -half + (np.arange(n) + 0.5) * cell
    for k in (1, 2):
        want = [[sum(m._contact(x, y, peds[t], reach[t], spread[t], hazards, p[m.eng.P_HAZ])
                     for t in range(3 * k - 2, 3 * k + 1)) for y in xs] for x in xs]  # fmt: skip
        assert np.allclose(cost[k], want, rtol=0, atol=1e-12)
    assert 0 < cost[1:].max() <= 3 and np.any((cost[1:] > 0) & (cost[1:] < 1))


def test_closed_loop_with_foresight_at_the_start_searches_from_step_zero(m):
    kw = {"first_steps": 0, "horizon_s": 0.6, "search_s": 0.36, "beam": 16, "max_steps": 8}
    # without foresight the first search waits for the Perlin lattice (here at least 2 steps)
    assert m.closed_loop(1, 10_000, **kw)["handover_steps"][0] >= 2
    out = m.closed_loop(1, 10_000, exact_until=3, **kw)
    assert out["handover_steps"] == [0] and out["exact_until"] == 3 and out["searches"] == 2


def test_closed_loop_held_start_keeps_the_car_at_rest_until_its_first_search(m):
    kw = {"predictor": "exact", "first_steps": 3, "horizon_s": 0.6, "search_s": 0.36,
          "beam": 16, "max_steps": 6}  # fmt: skip
    out = m.closed_loop(1, 10_000, start="hold", **kw)
    assert out["start"] == "hold" and out["handover_steps"] == [3]
    assert np.array_equal(np.array(out["commands"][0][:3]), np.zeros((3, 2)))
    planner = m.closed_loop(1, 10_000, **kw)["commands"][0][:3]
    assert np.abs(np.array(planner)).max() > 0  # the default start drives
    with pytest.raises(ValueError, match="start"):
        m.closed_loop(1, 10_000, start="wait")


def test_landscape_summarises_its_grid_of_held_starts_and_names_bad_hold_steps(m):
    out = m.landscape(2, 10_000, hold_steps=3, search_s=0.36, horizon_s=0.6, beam=16)
    grid = np.array(out["per_episode"]["grid"])
    assert grid.shape == (2, len(m.GRID5)) and np.all(grid >= 0)
    assert out["best_held"] == pytest.approx(grid.min(1).mean())
    rest = int(np.flatnonzero((m.GRID5 == 0).all(1))[0])
    assert out["at_rest"] == pytest.approx(grid[:, rest].mean())
    assert out["best_held"] <= out["median_held"] <= out["worst_held"]
    guess = np.array(out["per_episode"]["predicted"])
    assert guess.shape == grid.shape and np.all(guess >= 0)
    pick = grid[np.arange(2), guess.argmin(1)]  # the recorded value of the predicted best
    assert out["per_episode"]["chosen"] == pick.tolist()
    assert out["best_held"] <= out["chosen"] <= out["worst_held"]
    with pytest.raises(ValueError, match="hold_steps"):
        m.landscape(1, 10_000, hold_steps=0)


def test_chosen_start_holds_the_predicted_best_command_then_the_planner_drives(m):
    kw = {"hold_steps": 3, "search_s": 0.36, "horizon_s": 0.6, "beam": 16}
    out = m.chosen_start(2, 10_000, max_steps=8, **kw)
    starts, _ = m._held_starts(2, 10_000, 3)
    values = m.predicted_held_values(2, 10_000, starts, **kw)
    assert values.shape == (2, len(m.GRID5)) and np.all(values >= 0)
    assert out["chosen"] == values.argmin(1).tolist()
    for world, j in enumerate(out["chosen"]):
        assert np.array_equal(
            np.array(out["commands"][world][:3]), np.repeat(m.GRID5[j][None], 3, 0)
        )
    assert np.allclose(m.replay(10_000, [np.array(c) for c in out["commands"]]),
                       out["per_episode"])  # fmt: skip
    assert m.chosen_start(2, 10_000, max_steps=8, **kw)["commands"] == out["commands"]
    with pytest.raises(ValueError, match="hold_steps"):
        m.chosen_start(1, 10_000, hold_steps=0)


def test_best_start_picks_the_cheapest_recorded_command_ties_by_the_prediction(m):
    grid = np.full((2, len(m.GRID5)), 5.0)
    grid[0, [3, 7]] = 1.0  # a tie, broken by the prediction
    grid[1, 11] = 0.0
    guess = np.arange(len(m.GRID5), dtype=float)[::-1][None].repeat(2, 0)
    found = {"per_episode": {"grid": grid.tolist(), "predicted": guess.tolist()}}
    assert m.landscape_best(found).tolist() == [7, 11]
    with pytest.raises(ValueError, match="grid"):
        m.landscape_best({"per_episode": {"grid": [[0.0]], "predicted": [[0.0]]}})


def test_given_picks_and_held_commands_drive_the_first_steps(m):
    kw = {"hold_steps": 3, "search_s": 0.36, "horizon_s": 0.6, "beam": 16, "max_steps": 5}
    out = m.chosen_start(2, 10_000, picks=np.array([24, 2]), **kw)
    assert out["chosen"] == [24, 2]
    assert np.array_equal(np.array(out["commands"][1][:3]), np.repeat(m.GRID5[2][None], 3, 0))
    with pytest.raises(ValueError, match="picks"):
        m.chosen_start(2, 10_000, picks=np.array([25, 0]), **kw)
    held = np.array([[1.0, -0.5]])
    loop = {"predictor": "exact", "first_steps": 3, "horizon_s": 0.6, "search_s": 0.36,
            "beam": 16, "max_steps": 4}  # fmt: skip
    got = m.closed_loop(1, 10_000, start="hold", held=held, **loop)["commands"][0]
    assert np.array_equal(np.array(got[:3]), np.repeat(held, 3, 0))
    with pytest.raises(ValueError, match="held"):
        m.closed_loop(1, 10_000, start="hold", held=np.array([[2.0, 0.0]]), **loop)
    with pytest.raises(ValueError, match="held commands need start='hold'"):
        m.closed_loop(1, 10_000, held=held, **loop)
