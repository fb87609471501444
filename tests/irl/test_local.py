import numpy as np
import pytest

from crowdpilot.irl import (
    DemoGroup,
    Demonstration,
    FeatureSet,
    Lattice,
    LocalConfig,
    LocalIRL,
    MaxEntIRL,
    maxent_pass,
    sample_paths,
)


def _setup(seed=0, shape=(9, 10)):
    rng = np.random.default_rng(seed)
    blocked = np.zeros(shape, bool)
    blocked[4, 3:6] = True
    lat = Lattice(blocked, 0.5)
    fs = FeatureSet()
    dens = rng.random(shape) * 0.8
    vel = rng.normal(size=(*shape, 2)) * 0.6
    theta = np.full(fs.num_features, 0.5)
    theta[fs.index("distance")] = 3.0
    feats = fs.compute(lat, dens, vel)
    goal = (shape[0] - 1, shape[1] - 2)
    cost = feats.cost(theta)
    value = maxent_pass(lat, cost, goal, None, 60).value
    ok = np.flatnonzero(np.isfinite(value) & ~lat.goal_mask(goal))
    starts = rng.choice(ok, size=4)
    paths = [p for p in sample_paths(lat, cost, goal, starts, 60, rng) if len(p) > 2]
    return lat, fs, feats, dens, vel, theta, goal, paths


def test_local_update_with_full_window_equals_full_gradient():
    lat, fs, feats, dens, vel, theta, goal, paths = _setup()
    horizon = 60
    cfg = LocalConfig(radius=100.0, horizon=horizon, window=100, terminal="none")
    local = LocalIRL(lat, fs, cfg)
    for p in paths:
        demo = Demonstration(p, dens, vel)
        r = local.local_gradient(theta, demo, 0)
        full = MaxEntIRL([DemoGroup(feats, goal, [p])], horizon=horizon)
        loss, g = full.loss_and_grad(theta)
        np.testing.assert_allclose(r.grad, g, atol=1e-9)
        assert r.loss == pytest.approx(loss, abs=1e-9)


def test_local_gradient_matches_finite_differences():
    lat, fs, _, dens, vel, theta, _, paths = _setup(1)
    dyn_d = np.stack([dens * (1 + 0.1 * t) for t in range(len(paths[0]))])
    dyn_v = np.stack([vel] * len(paths[0]))
    demo = Demonstration(paths[0], dyn_d, dyn_v)
    for terminal in ("octile", "geodesic"):
        local = LocalIRL(lat, fs, LocalConfig(radius=3.0, horizon=4, terminal=terminal))
        th = theta * np.random.default_rng(2).uniform(0.5, 1.5, theta.size)
        r = local.local_gradient(th, demo, 1)
        eps = 1e-6
        for k in range(th.size):
            e = np.zeros(th.size)
            e[k] = eps
            num = (
                local.local_gradient(th + e, demo, 1).loss
                - local.local_gradient(th - e, demo, 1).loss
            ) / (2 * eps)
            assert r.grad[k] == pytest.approx(num, abs=1e-5)


def test_fields_outside_radius_are_ignored():
    lat, fs, _, dens, vel, theta, _, paths = _setup(2)
    demo = Demonstration(paths[0], dens, vel)
    cy, cx, _ = lat.decode(paths[0][0])
    far = np.ones(lat.shape, bool)
    yy, xx = np.mgrid[: lat.shape[0], : lat.shape[1]]
    far[(yy - cy) ** 2 + (xx - cx) ** 2 <= 4] = False
    dens2 = np.where(far, 0.9, dens)
    local = LocalIRL(lat, fs, LocalConfig(radius=2.0, horizon=3))
    a = local.local_gradient(theta, demo, 0)
    b = local.local_gradient(theta, Demonstration(paths[0], dens2, vel), 0)
    np.testing.assert_allclose(a.grad, b.grad)
    big = LocalIRL(lat, fs, LocalConfig(radius=20.0, horizon=3))
    c = big.local_gradient(theta, Demonstration(paths[0], dens2, vel), 0)
    assert not np.allclose(c.expected, big.local_gradient(theta, demo, 0).expected)


def test_fit_moves_towards_demonstrations_and_errors():
    lat, fs, _, dens, vel, _theta, _, paths = _setup(3)
    demos = [Demonstration(p, dens, vel) for p in paths]
    local = LocalIRL(lat, fs, LocalConfig(radius=5.0, horizon=5, lr=0.05))
    th0 = np.ones(fs.num_features)

    def total(th):
        return sum(local.local_gradient(th, d, t).loss for d in demos for t in range(d.num_steps))

    th = local.fit(demos, th0, epochs=3, rng=np.random.default_rng(0))
    assert np.all(th > 0)
    assert total(th) < total(th0)
    with pytest.raises(ValueError, match="no demonstrations"):
        local.fit([])
    with pytest.raises(ValueError, match="at least two"):
        Demonstration(paths[0][:1], dens, vel)
    with pytest.raises(ValueError, match="density"):
        Demonstration(paths[0], dens[None], vel)
    with pytest.raises(ValueError, match="horizon"):
        LocalConfig(horizon=0)
    with pytest.raises(ValueError, match="distance"):
        LocalIRL(lat, FeatureSet(["constant"]))


def test_iterate_averaging_is_the_geometric_mean_of_the_last_iterates():
    lat, fs, _, dens, vel, _theta, _, paths = _setup(3)
    demos = [Demonstration(p, dens, vel) for p in paths]
    local = LocalIRL(lat, fs, LocalConfig(radius=5.0, horizon=5, lr=0.05))
    th0 = np.ones(fs.num_features)
    n = sum(len(range(d.num_steps)) for d in demos)  # stride 1: steps per epoch
    before = []  # the weights each step starts from
    orig = local.local_gradient

    def spy(th, demo, t):
        before.append(np.log(th))
        return orig(th, demo, t)

    local.local_gradient = spy  # type: ignore[method-assign]
    last = local.fit(demos, th0, epochs=2, rng=np.random.default_rng(4))
    local.local_gradient = orig  # type: ignore[method-assign]
    after = [*before[1:], np.log(last)]  # log-weights after each of the 2 n steps
    assert len(after) == 2 * n
    avg = local.fit(demos, th0, epochs=2, rng=np.random.default_rng(4), average=0.5)
    np.testing.assert_allclose(np.log(avg), np.mean(after[n:], axis=0), rtol=1e-9, atol=1e-12)
    assert not np.allclose(avg, last)
    with pytest.raises(ValueError, match="average"):
        local.fit(demos, th0, average=1.0)
