import math

import numpy as np
import pytest

from crowdpilot.irl import (
    DemoGroup,
    FeatureDef,
    FeatureSet,
    Lattice,
    MaxEntIRL,
    maxent_pass,
    sample_paths,
)


def _random_cell_features(k, seed, shape):
    rng = np.random.default_rng(seed)
    vals = (rng.random((*shape, k)) < 0.4).astype(float)
    return FeatureDef("rand", "cell", lambda ctx: vals, tuple(f"r{i}" for i in range(k)))


def _brute(lat, cost, feats, s0, goal_mask, horizon):
    """Enumerate every path of <= horizon moves from s0 that ends on entering the goal."""
    z = 0.0
    ef = np.zeros(feats.num_features)
    stack = [(s0, 0, 0.0, np.zeros(feats.num_features))]
    while stack:
        s, t, c, f = stack.pop()
        if goal_mask[s]:
            p = math.exp(-c)
            z += p
            ef += p * f
            continue
        if t == horizon:
            continue
        for a in range(lat.num_actions):
            j = lat.nxt[s, a]
            if j >= 0:
                stack.append((j, t + 1, c + cost[s, a], f + feats.edge_features([s], [a])[0]))
    return z, ef / z


@pytest.mark.parametrize("tol", [0.0, 1e-12])
def test_partition_function_equals_brute_force(tol):
    blocked = np.zeros((3, 3), bool)
    lat = Lattice(blocked, 1.0)
    fs = FeatureSet(["distance", _random_cell_features(2, 0, (3, 3)), "constant"])
    feats = fs.compute(lat)
    theta = np.array([0.3, 0.7, 0.2, 0.4])
    cost = feats.cost(theta)
    goal = (2, 2)
    s0 = int(lat.state_index(0, 0, 2))
    p0 = np.zeros(lat.num_states)
    p0[s0] = 1.0
    horizon = 6
    res = maxent_pass(lat, cost, goal, p0, horizon, tol=tol)
    z, ef = _brute(lat, cost, feats, s0, lat.goal_mask(goal), horizon)
    assert res.value[s0] == pytest.approx(math.log(z), abs=1e-10)
    np.testing.assert_allclose(feats.expected_counts(res.edge_counts), ef, atol=1e-10)
    assert res.end_mass[lat.goal_mask(goal)].sum() == pytest.approx(1.0, abs=1e-12)


def test_theta_zero_is_uniform_over_paths():
    lat = Lattice(np.zeros((2, 3), bool), 1.0)
    fs = FeatureSet(["distance"])
    feats = fs.compute(lat)
    cost = feats.cost([0.0])
    s0 = int(lat.state_index(0, 0, 0))
    z, _ = _brute(lat, cost, feats, s0, lat.goal_mask((1, 2)), 5)
    res = maxent_pass(lat, cost, (1, 2), None, 5)
    assert math.exp(res.value[s0]) == pytest.approx(z)
    assert z == round(z) and z > 1  # a count of paths


def _problem(seed=0, n=30, theta=(1.0, 2.0, 0.5, 3.0), shape=(6, 6)):
    rng = np.random.default_rng(seed)
    blocked = np.zeros(shape, bool)
    blocked[2, 2:4] = True
    lat = Lattice(blocked, 0.5)
    fs = FeatureSet(["distance", _random_cell_features(3, seed, shape)])
    feats = fs.compute(lat)
    goal = (shape[0] - 1, shape[1] - 1)
    cost = feats.cost(np.asarray(theta))
    value = maxent_pass(lat, cost, goal, None, 40).value
    ok = np.flatnonzero(np.isfinite(value) & ~lat.goal_mask(goal))  # some corner headings are stuck
    starts = rng.choice(ok, size=n)
    paths = sample_paths(lat, cost, goal, starts, 40, rng)
    return lat, feats, goal, paths


def test_gradient_matches_finite_differences():
    _, feats, goal, paths = _problem(n=10)
    irl = MaxEntIRL([DemoGroup(feats, goal, paths)], horizon=40)
    theta = np.array([0.8, 1.3, 0.4, 2.0])
    _, g = irl.loss_and_grad(theta)
    eps = 1e-5
    num = np.zeros(4)
    for k in range(4):
        e = np.zeros(4)
        e[k] = eps
        num[k] = (irl.loss_and_grad(theta + e)[0] - irl.loss_and_grad(theta - e)[0]) / (2 * eps)
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-7)


def test_weight_recovery_and_feature_matching():
    true = np.array([1.0, 2.0, 0.5, 3.0])
    _, feats, goal, paths = _problem(seed=1, n=1500, theta=true, shape=(7, 7))
    irl = MaxEntIRL([DemoGroup(feats, goal, paths)], horizon=40)
    fit = irl.fit(method="lbfgs", max_iter=100)
    cos = fit.theta @ true / np.linalg.norm(fit.theta) / np.linalg.norm(true)
    assert cos >= 0.95, fit.theta
    np.testing.assert_allclose(irl.expected_counts(fit.theta), irl.counts, atol=1e-3)
    # the Adam (log-weight) optimiser also keeps weights positive and decreases the loss
    l0, _ = irl.loss_and_grad(np.ones(4))
    fa = irl.fit(method="adam", max_iter=60, lr=0.1)
    assert np.all(fa.theta > 0) and fa.loss < l0


def test_large_weights_concentrate_on_shortest_path():
    lat, feats, goal, _ = _problem(n=1)
    from crowdpilot.irl import dijkstra

    theta = np.array([1.0, 2.0, 0.5, 3.0]) * 200
    cost = feats.cost(theta)
    s0 = int(lat.state_index(0, 0, 0))
    p0 = np.zeros(lat.num_states)
    p0[s0] = 1
    res = maxent_pass(lat, cost, goal, p0, 40)
    plan = dijkstra(lat, cost, s0, goal, floor=0.0)
    assert -res.value[s0] == pytest.approx(plan.cost, rel=1e-3)


def test_invalid_inputs():
    lat, feats, goal, paths = _problem(n=3)
    with pytest.raises(ValueError, match="no demonstrations"):
        MaxEntIRL([])
    with pytest.raises(ValueError, match="at least one"):
        DemoGroup(feats, goal, [])
    with pytest.raises(ValueError, match="obstacle"):
        DemoGroup(feats, (2, 2), paths)
    with pytest.raises(ValueError, match="does not end"):
        DemoGroup(feats, goal, [paths[0][:-1]])
    with pytest.raises(ValueError, match="shorter"):
        MaxEntIRL([DemoGroup(feats, goal, paths)], horizon=1)
    with pytest.raises(ValueError, match="obstacle"):
        maxent_pass(lat, feats.cost(np.ones(4)), (2, 3), None, 10)
    # unreachable goal: wall off the goal cell
    blocked = np.zeros((4, 4), bool)
    blocked[2, :] = True
    lat2 = Lattice(blocked)
    fs = FeatureSet(["distance"]).compute(lat2)
    p0 = np.zeros(lat2.num_states)
    p0[0] = 1
    with pytest.raises(ValueError, match="cannot reach"):
        maxent_pass(lat2, fs.cost([1.0]), (3, 3), p0, 20)
