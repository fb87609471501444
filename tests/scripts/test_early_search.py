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
