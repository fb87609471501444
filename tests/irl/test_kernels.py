"""The compiled fast paths against the plain numpy / generic-kernel paths they replace."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crowdpilot.irl import FeatureDef, FeatureSet, Lattice
from crowdpilot.irl.lattice import HEADING_UNIT
from crowdpilot.irl.local import _window_fields, _window_states
from crowdpilot.irl.maxent import _octile_potential, solve_lattice, solve_soft

# --------------------------------------------------------------------------------------------
# solve_lattice (heading-major stencil kernels) == solve_soft (generic gather kernels)
# --------------------------------------------------------------------------------------------


def _problem(seed, shape, turns, corner_cutting, kind):
    """A random lattice problem: (lattice, cost, potential, absorb, absorb value, terminal)."""
    rng = np.random.default_rng(seed)
    blocked = rng.random(shape) < 0.15
    blocked.flat[-1] = False
    lat = Lattice(blocked, 0.5, turns, corner_cutting)
    n = lat.num_states
    cost = np.where(lat.nxt >= 0, 0.2 + rng.random(lat.nxt.shape), np.inf)
    goal = divmod(blocked.size - 1, shape[1])
    absorb = lat.goal_mask(goal)
    if kind == "goal":  # MaxEnt: reach the goal by the horizon
        pot = _octile_potential(lat, cost, goal)
        a_val, term = np.zeros(n), np.full(n, -np.inf)
    elif kind == "local":  # local problem: absorbing ring, finite terminal values
        iy, ix, _ = lat.decode(np.arange(n))
        ring = (iy == 0) | (ix == 0)
        term = -rng.random(n) * 2
        absorb = absorb | ring
        a_val = np.where(lat.goal_mask(goal), 0.0, term)
        pot = term.copy()
    else:  # potential with unreachable (-inf) states and zeros elsewhere
        pot = np.where(rng.random(n) < 0.1, -np.inf, 0.0)
        pot[absorb] = 0.0
        a_val, term = np.zeros(n), np.full(n, -np.inf)
    return lat, cost, pot, absorb, a_val, term


def _starts(lat, value, rng):
    ok = np.flatnonzero(np.isfinite(value))
    p0 = np.zeros(lat.num_states)
    if ok.size:
        p0[rng.choice(ok, size=min(3, ok.size), replace=False)] = 1.0
        p0 /= p0.sum()
    return p0


CASES = [
    (0, (1, 1), (0, 1, -1, 2, -2), False, "goal"),
    (1, (1, 6), (0, 1, -1, 2, -2), False, "goal"),
    (2, (3, 3), (0, 1, -1, 2, -2), False, "goal"),
    (3, (6, 7), (0, 1, -1, 2, -2), False, "goal"),
    (4, (6, 7), (0, 1, -1), True, "goal"),
    (5, (5, 8), (0, 1, -1, 2, -2, 3, -3, 4), False, "goal"),
    (6, (7, 6), (0, 1, -1, 2, -2), False, "local"),
    (7, (7, 6), (0, 2, -2), True, "local"),
    (8, (6, 6), (0, 1, -1, 2, -2), False, "unreachable"),
]


@pytest.mark.parametrize(("seed", "shape", "turns", "cc", "kind"), CASES)
@pytest.mark.parametrize(("horizon", "tol"), [(8, 0.0), (40, 1e-12), (200, 1e-12), (30, -1.0)])
def test_solve_lattice_equals_generic_pass(seed, shape, turns, cc, kind, horizon, tol):
    lat, cost, pot, absorb, a_val, term = _problem(seed, shape, turns, cc, kind)
    args = (absorb, a_val, term, horizon)
    ref = solve_soft(lat.nxt, lat.prev, cost, pot, *args, None, tol)
    got = solve_lattice(lat, cost, pot, *args, None, tol)
    np.testing.assert_array_equal(got.value, ref.value)
    assert got.t_conv == ref.t_conv
    p0 = _starts(lat, ref.value, np.random.default_rng(seed))
    if not p0.any():
        return
    ref = solve_soft(lat.nxt, lat.prev, cost, pot, *args, p0, tol)
    got = solve_lattice(lat, cost, pot, *args, p0, tol)
    np.testing.assert_array_equal(got.value, ref.value)
    assert (got.t_conv, got.forward_steps) == (ref.t_conv, ref.forward_steps)
    np.testing.assert_allclose(got.edge_counts, ref.edge_counts, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got.end_mass, ref.end_mass, rtol=1e-12, atol=1e-15)


def test_solve_lattice_start_in_goal_and_errors():
    lat, cost, pot, absorb, a_val, term = _problem(3, (6, 7), (0, 1, -1, 2, -2), False, "goal")
    p0 = np.zeros(lat.num_states)
    p0[np.flatnonzero(absorb)[0]] = 0.5
    p0[np.flatnonzero(np.isfinite(pot) & ~absorb)[-9]] = 0.5  # next to the goal
    args = (absorb, a_val, term, 30, p0)
    ref = solve_soft(lat.nxt, lat.prev, cost, pot, *args)
    got = solve_lattice(lat, cost, pot, *args)
    np.testing.assert_allclose(got.end_mass, ref.end_mass, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got.edge_counts, ref.edge_counts, rtol=1e-12, atol=1e-15)
    # a start that cannot reach the goal
    far = np.zeros(lat.num_states)
    far[np.flatnonzero(~np.isfinite(ref.value))[0]] = 1.0
    for fn in (solve_soft, solve_lattice):
        tables = (lat.nxt, lat.prev) if fn is solve_soft else (lat,)
        with pytest.raises(ValueError, match="cannot reach"):
            fn(*tables, cost, pot, absorb, a_val, term, 30, far)
        # partition function overflow (near-zero costs, long horizon, paths may stop anywhere)
        zero = np.zeros(lat.num_states)
        with pytest.raises(FloatingPointError, match="partition function overflow"):
            fn(*tables, cost * 1e-9, zero, absorb, a_val, zero, 2000, None, -1.0)
        # weights overflow relative to the potential
        with pytest.raises(FloatingPointError, match="weights"):
            fn(*tables, cost, np.where(absorb, 0.0, -1e6), absorb, a_val, term, 5, None)


# --------------------------------------------------------------------------------------------
# Features: compiled built-ins, assembly, cost, expected counts, edge features
# --------------------------------------------------------------------------------------------


def _ref_bins(x, edges):
    e = np.asarray([*list(edges), np.inf])
    return ((x[..., None] >= e[:-1]) & (x[..., None] < e[1:])).astype(np.float64)


def _ref_direction_bins(velocity, min_speed):
    speed = np.linalg.norm(velocity, axis=-1)
    cos = velocity @ HEADING_UNIT.T / np.maximum(speed, 1e-12)[..., None]
    c45 = math.cos(math.pi / 4) - 1e-9
    on = (speed >= min_speed)[..., None]
    with_ = (cos > c45) & on
    against = (cos < -c45) & on
    across = on & ~with_ & ~against
    return np.stack([with_, across, against], axis=-1).astype(np.float64)


def _ref_phi(lat, dens, vel, clear, dd_edges=(0.05, 0.25, 0.6)):
    """The built-in features of DEFAULT_FEATURES with plain numpy, ``(S, K)``."""
    ny, nx = lat.shape
    speed = np.linalg.norm(vel, axis=-1)
    sb = _ref_bins(speed, (0.05, 0.4, 0.9)) * (dens >= 0.05)[..., None]
    db = _ref_direction_bins(vel, 0.05)
    flow = (sb[:, :, None, :, None] * db[:, :, :, None, :]).reshape(ny, nx, 8, 9)
    dd = _ref_bins(dens, dd_edges)[:, :, None, :, None] * db[:, :, :, None, :][..., 1:]
    dd = dd.reshape(ny, nx, 8, -1)
    obst = np.stack([clear < 0.5, (clear >= 0.5) & (clear < 1.0)], axis=-1).astype(float)

    def cell(x):
        return np.broadcast_to(x[:, :, None, :], (ny, nx, 8, x.shape[-1]))

    one = np.ones((ny, nx, 1))
    cols = [
        cell(one),
        cell(_ref_bins(dens, (0.05, 0.25, 0.6))),
        flow,
        dd,
        np.zeros((ny, nx, 8, 2)),  # turn: an action feature (psi), 0 in phi
        cell(obst),
        cell(one),
    ]
    return np.concatenate(cols, axis=-1).reshape(ny * nx * 8, -1)


def _fields(rng, shape):
    dens = rng.random(shape) * (rng.random(shape) < 0.7)
    n = dens.size
    dens.flat[:4] = np.array([0.05, 0.25, 0.6, 0.0])[:n]  # on the bin edges
    vel = rng.normal(size=(*shape, 2)) * 0.7
    special = [(0.5, 0.5), (0.0, 0.0), (-0.3, 0.3), (0.4, 0.0), (0.0, -0.9)]  # diagonal, still...
    vel.reshape(-1, 2)[:5] = np.array(special)[:n]
    return dens, vel


@pytest.mark.parametrize("shape", [(1, 1), (2, 5), (9, 7)])
def test_builtin_features_equal_numpy_reference(shape):
    rng = np.random.default_rng(sum(shape))
    blocked = rng.random(shape) < 0.2
    lat = Lattice(blocked, 0.5)
    dens, vel = _fields(rng, shape)
    feats = FeatureSet().compute(lat, dens, vel)
    from crowdpilot.irl.features import clearance_map

    np.testing.assert_array_equal(feats.phi, _ref_phi(lat, dens, vel, clearance_map(blocked, 0.5)))
    assert feats.phi.flags.c_contiguous
    # unsorted density bins for the direction feature (overlapping bins are allowed)
    from crowdpilot.irl.features import density_direction_feature

    fs = FeatureSet([density_direction_feature((0.5, 0.1, 0.3))])
    got = fs.compute(lat, dens, vel).phi
    db = _ref_direction_bins(vel, 0.05)[..., 1:]
    ref = _ref_bins(dens, (0.5, 0.1, 0.3))[:, :, None, :, None] * db[:, :, :, None, :]
    np.testing.assert_array_equal(got, ref.reshape(lat.num_states, 6))


def test_feature_columns_of_custom_heading_features():
    lat = Lattice(np.zeros((3, 4), bool))
    vals = np.random.default_rng(0).random((3, 4, 8, 2))
    fs = FeatureSet(
        [
            FeatureDef("h", "cell", lambda ctx: vals, ("h0", "h1")),
            "turn",
            FeatureDef("c", "cell", lambda ctx: vals[:, :, 0, :1], ("c",)),
        ]
    )
    phi = fs.compute(lat).phi
    np.testing.assert_array_equal(phi[:, :2], vals.reshape(-1, 2))
    np.testing.assert_array_equal(phi[:, 2:4], 0.0)
    np.testing.assert_array_equal(phi[:, 4], np.repeat(vals[:, :, 0, 0].ravel(), 8))


def test_cost_expected_counts_and_edge_features_equal_numpy_reference():
    rng = np.random.default_rng(5)
    lat = Lattice(rng.random((7, 8)) < 0.2, 0.5, (0, 1, -1, 2))
    dens, vel = _fields(rng, lat.shape)
    feats = FeatureSet().compute(lat, dens, vel)
    th = rng.random(feats.num_features)
    m = feats.per_metre
    t = np.maximum(lat.nxt, 0)
    u, v = feats.phi @ (th * m), feats.phi @ (th * ~m)
    p, q = feats.psi @ (th * m), feats.psi @ (th * ~m)
    ref = np.where(lat.nxt >= 0, lat.length * (u[t] + p[None, :]) + v[t] + q[None, :], np.inf)
    np.testing.assert_array_equal(feats.cost(th), ref)
    d = rng.random(lat.nxt.shape)
    dv = np.where(lat.nxt >= 0, d, 0.0)
    dl = dv * lat.length
    tgt_l = np.bincount(t.ravel(), weights=dl.ravel(), minlength=lat.num_states)
    tgt_1 = np.bincount(t.ravel(), weights=dv.ravel(), minlength=lat.num_states)
    e_l = feats.phi.T @ tgt_l + feats.psi.T @ dl.sum(axis=0)
    e_1 = feats.phi.T @ tgt_1 + feats.psi.T @ dv.sum(axis=0)
    np.testing.assert_array_equal(feats.expected_counts(d), np.where(m, e_l, e_1))
    s, a = np.nonzero(lat.nxt >= 0)
    raw = feats.phi[lat.nxt[s, a]] + feats.psi[a]
    scale = np.where(m[None, :], lat.length[s, a][:, None], 1.0)
    np.testing.assert_array_equal(feats.edge_features(s, a), raw * scale)
    bad = np.flatnonzero(lat.nxt[:, 0] < 0)[0]
    with pytest.raises(ValueError, match="invalid transition"):
        feats.edge_features([s[0], bad], [a[0], 0])


def test_actions_of_equals_numpy_reference():
    rng = np.random.default_rng(6)
    lat = Lattice(np.zeros((6, 6), bool))
    s, _ = np.nonzero(lat.nxt >= 0)
    path = [int(s[0])]
    for _ in range(12):
        ok = np.flatnonzero(lat.nxt[path[-1]] >= 0)
        path.append(int(lat.nxt[path[-1], rng.choice(ok)]))
    p = np.array(path)
    ref = np.argmax(lat.nxt[p[:-1]] == p[1:, None], axis=1)
    np.testing.assert_array_equal(lat.actions_of(p), ref)
    assert lat.actions_of(p[:1]).shape == (0,)
    with pytest.raises(ValueError, match="out of range"):
        lat.actions_of([0, lat.num_states])
    with pytest.raises(ValueError, match="step 1 -> 2"):
        lat.actions_of([*path[:2], path[0]])


# --------------------------------------------------------------------------------------------
# Local problem set-up
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("cy", "cx"), [(6, 7), (0, 0), (11, 3)])
@pytest.mark.parametrize("none", [False, True])
def test_window_helpers_equal_numpy_reference(cy, cx, none):
    rng = np.random.default_rng(cy * 13 + cx)
    ny, nx, w, radius = 12, 14, 3, 2.5
    dens_t, vel_t = rng.random((ny, nx)), rng.normal(size=(ny, nx, 2))
    pd, pv = rng.random((ny, nx)), rng.normal(size=(ny, nx, 2))
    dist = rng.random((ny, nx)) * 5
    goal = (min(cy + 2, ny - 1), cx)
    y0, y1 = max(0, cy - w - 1), min(ny, cy + w + 2)
    x0, x1 = max(0, cx - w - 1), min(nx, cx + w + 2)
    win = (slice(y0, y1), slice(x0, x1))
    dens, vel = _window_fields(dens_t[win], vel_t[win], pd, pv, y0, x0, cy, cx, radius**2)
    gy, gx = np.ogrid[y0:y1, x0:x1]
    seen = (gy - cy) ** 2 + (gx - cx) ** 2 <= radius**2
    np.testing.assert_array_equal(dens, np.where(seen, dens_t[y0:y1, x0:x1], pd[y0:y1, x0:x1]))
    ref_v = np.where(seen[..., None], vel_t[y0:y1, x0:x1], pv[y0:y1, x0:x1])
    np.testing.assert_array_equal(vel, ref_v)
    th_d = 1.7
    dist_c = np.zeros((0, 0)) if none else dist[y0:y1, x0:x1]
    hy, hx = y1 - y0, x1 - x0
    got = _window_states(
        hy, hx, cy - y0, cx - x0, w, goal[0] - y0, goal[1] - x0, dist_c, th_d, none
    )
    ring = np.maximum(np.abs(gy - cy), np.abs(gx - cx)) > w
    in_goal = (gy == goal[0]) & (gx == goal[1])
    goal_s = np.repeat(in_goal.ravel(), 8)
    if none:
        absorb = goal_s
        term = np.full(hy * hx * 8, -np.inf)
        dist_s = np.zeros(hy * hx * 8)
    else:
        absorb = np.repeat((ring | in_goal).ravel(), 8)
        term = np.repeat(-th_d * dist_c.ravel(), 8)
        term[goal_s] = 0.0
        dist_s = np.repeat(dist_c.ravel(), 8)
        dist_s[goal_s] = 0.0
    for g, r in zip(got, (absorb, goal_s, term, np.where(goal_s, 0.0, term), dist_s), strict=True):
        np.testing.assert_array_equal(g, r)
