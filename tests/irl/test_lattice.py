import math

import numpy as np
import pytest

from crowdpilot.irl import FeatureDef, FeatureSet, Lattice, get_feature
from crowdpilot.irl.features import clearance_map
from crowdpilot.irl.lattice import HEADING_DX, HEADING_DY


def _lattice(seed=0, ny=7, nx=9, **kw):
    rng = np.random.default_rng(seed)
    blocked = rng.random((ny, nx)) < 0.2
    return Lattice(blocked, 0.5, **kw)


def test_moves_are_adjacent_and_never_blocked():
    lat = _lattice()
    s, a = np.nonzero(lat.nxt >= 0)
    iy, ix, o = lat.decode(s)
    jy, jx, o2 = lat.decode(lat.nxt[s, a])
    assert not lat.blocked[iy, ix].any() and not lat.blocked[jy, jx].any()
    np.testing.assert_array_equal(o2, (o + np.array(lat.turns)[a]) % 8)
    np.testing.assert_array_equal(jx - ix, HEADING_DX[o2])
    np.testing.assert_array_equal(jy - iy, HEADING_DY[o2])
    # no corner cutting past blocked cells by default
    diag = o2 % 2 == 1
    assert not lat.blocked[jy[diag], ix[diag]].any() and not lat.blocked[iy[diag], jx[diag]].any()
    # length in metres
    np.testing.assert_allclose(lat.length[s, a], np.where(diag, 0.5 * math.sqrt(2), 0.5))


def test_prev_inverts_nxt_and_missing_moves():
    lat = _lattice(1)
    s, a = np.nonzero(lat.nxt >= 0)
    np.testing.assert_array_equal(lat.prev[lat.nxt[s, a], a], s)
    assert (lat.prev >= 0).sum() == (lat.nxt >= 0).sum()
    # an open 3x3 grid centre state has all 5 default moves; edges are blocked
    open3 = Lattice(np.zeros((3, 3), bool))
    assert (open3.nxt[open3.state_index(1, 1, 0)] >= 0).all()
    # bottom-right corner facing east: only the 90-degree left turn (north) stays inside
    assert (open3.nxt[open3.state_index(0, 2, 0)] >= 0).sum() == 1


def test_turns_parameter_and_validation():
    lat = Lattice(np.zeros((5, 5), bool), turns=(0, 1, -1))
    assert lat.num_actions == 3
    with pytest.raises(ValueError, match="turns"):
        Lattice(np.zeros((5, 5), bool), turns=(0, 0))
    with pytest.raises(ValueError, match="cell_size"):
        Lattice(np.zeros((5, 5), bool), cell_size=0.0)
    with pytest.raises(ValueError, match="blocked"):
        Lattice(np.zeros((0, 5), bool))


def test_path_from_cells_and_actions():
    lat = Lattice(np.zeros((5, 5), bool))
    cells = [(0, 0), (0, 1), (1, 2), (2, 2), (2, 2), (3, 1)]
    states = lat.path_from_cells(cells)
    iy, ix, o = lat.decode(states)
    np.testing.assert_array_equal(np.stack([iy, ix], 1), np.array(cells)[[0, 1, 2, 3, 5]])
    np.testing.assert_array_equal(o, [0, 0, 1, 2, 3])
    np.testing.assert_array_equal(np.array(lat.turns)[lat.actions_of(states)], [0, 1, 1, 1])
    with pytest.raises(ValueError, match="adjacent"):
        lat.path_from_cells([(0, 0), (0, 2)])
    with pytest.raises(ValueError, match="not a valid move"):  # 180-degree reversal
        lat.actions_of(lat.path_from_cells([(0, 0), (0, 1), (0, 0)]))


def test_goal_validation():
    blocked = np.zeros((4, 4), bool)
    blocked[2, 2] = True
    lat = Lattice(blocked)
    with pytest.raises(ValueError, match="obstacle"):
        lat.goal_states((2, 2))
    with pytest.raises(ValueError, match="outside"):
        lat.goal_states((4, 0))


def test_builtin_features_bins_and_scaling():
    ny, nx = 6, 6
    lat = Lattice(np.zeros((ny, nx), bool))
    fs = FeatureSet()
    dens = np.zeros((ny, nx))
    vel = np.zeros((ny, nx, 2))
    dens[3, 3] = 0.7  # high
    vel[3, 3] = (1.0, 0.0)  # fast flow towards +x
    feats = fs.compute(lat, dens, vel)
    # straight move east into (3, 3): with the flow; west into (3, 3): against
    s_e = lat.state_index(3, 2, 0)
    s_w = lat.state_index(3, 4, 4)
    f_e = feats.edge_features([s_e], [0])[0]
    f_w = feats.edge_features([s_w], [0])[0]
    lab = fs.labels
    assert f_e[lab.index("distance")] == pytest.approx(0.5)
    assert f_e[lab.index("density_high")] == pytest.approx(0.5)
    assert f_e[lab.index("flow_fast_with")] == pytest.approx(0.5)
    assert f_w[lab.index("flow_fast_against")] == pytest.approx(0.5)
    assert f_w[lab.index("density_high_against")] == pytest.approx(0.5)
    assert f_e[lab.index("density_high_against")] == 0.0
    assert f_e[lab.index("constant")] == 1.0
    # diagonal move: indicators scale by sqrt(2) h, constant does not
    s_d = lat.state_index(2, 2, 1)
    f_d = feats.edge_features([s_d], [0])[0]
    assert f_d[lab.index("distance")] == pytest.approx(0.5 * math.sqrt(2))
    assert f_d[lab.index("density_high")] == pytest.approx(0.5 * math.sqrt(2))
    assert f_d[lab.index("constant")] == 1.0
    # a 90-degree turn
    f_t = feats.edge_features([lat.state_index(1, 1, 0)], [lat.turns.index(2)])[0]
    assert f_t[lab.index("turn_90")] == pytest.approx(0.5)
    # obstacle nearness: border cells are near the map edge
    f_b = feats.edge_features([lat.state_index(1, 1, 6)], [0])[0]  # into (0, 1)
    assert f_b[lab.index("obstacle_near")] == pytest.approx(0.5)
    assert np.all(feats.phi >= 0)


def test_cost_and_expected_counts_match_dense_features():
    rng = np.random.default_rng(3)
    lat = _lattice(3)
    ny, nx = lat.shape
    fs = FeatureSet()
    feats = fs.compute(lat, rng.random((ny, nx)), rng.normal(size=(ny, nx, 2)))
    theta = rng.random(fs.num_features)
    s, a = np.nonzero(lat.nxt >= 0)
    dense = feats.edge_features(s, a)
    cost = feats.cost(theta)
    np.testing.assert_allclose(cost[s, a], dense @ theta)
    assert np.all(np.isinf(cost[lat.nxt < 0]))
    d = rng.random(lat.nxt.shape)
    np.testing.assert_allclose(feats.expected_counts(d), d[s, a] @ dense)


def test_registry_custom_cell_action_and_edge_features():
    lat = Lattice(np.zeros((4, 5), bool))
    fs = FeatureSet(
        [
            "distance",
            FeatureDef("x", "cell", lambda ctx: np.arange(20.0).reshape(4, 5, 1), ("x",)),
            FeatureDef(
                "e",
                "edge",
                lambda ctx: np.ones((ctx.lattice.num_states, ctx.lattice.num_actions, 1)),
                ("e",),
                per_metre=False,
            ),
        ]
    )
    feats = fs.compute(lat)
    s = lat.state_index(1, 1, 0)
    f = feats.edge_features([s], [0])[0]  # into (1, 2): x = 7
    np.testing.assert_allclose(f, [0.5, 3.5, 1.0])
    assert get_feature("distance").labels == ("distance",)
    with pytest.raises(ValueError, match="returned shape"):
        FeatureSet([FeatureDef("bad", "cell", lambda ctx: np.ones(3), ("b",))]).compute(lat)
    with pytest.raises(ValueError, match="fields"):
        FeatureSet().compute(lat, np.zeros((2, 2)))


def test_clearance_map():
    blocked = np.zeros((5, 5), bool)
    blocked[2, 2] = True
    c = clearance_map(blocked, 1.0)
    assert c[2, 2] == 0.0
    assert c[2, 1] == pytest.approx(0.5)
    assert c[0, 0] == pytest.approx(0.5)  # map edge counts
