import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.crowd.neighbors import build_cell_lists, grid_shape, neighbor_pairs


def brute_pairs(pos: np.ndarray, active: np.ndarray, cutoff: float) -> set[tuple[int, int]]:
    out = set()
    n = len(pos)
    for i in range(n):
        for j in range(i + 1, n):
            if active[i] and active[j]:
                dx = pos[i, 0] - pos[j, 0]
                dy = pos[i, 1] - pos[j, 1]
                if dx * dx + dy * dy < cutoff * cutoff:
                    out.add((i, j))
    return out


CUTOFF = 1.0
# Coordinates mixing arbitrary floats with exact multiples of the cut-off / cell border values.
coord = st.one_of(
    st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False),
    st.integers(-10, 10).map(lambda k: k * CUTOFF / 2),
    st.integers(-10, 10).map(lambda k: k * CUTOFF * (1 + 1e-6)),
)
point_sets = st.integers(0, 40).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(coord, coord), min_size=n, max_size=n),
        st.lists(st.booleans(), min_size=n, max_size=n),
    )
)


@settings(max_examples=150, deadline=None)
@given(point_sets, st.sampled_from([0.3, 1.0, 2.5]))
def test_neighbor_pairs_match_brute_force(data, cutoff):
    pts, act = data
    pos = np.array(pts, dtype=np.float64).reshape(-1, 2)
    active = np.array(act, dtype=bool)
    pairs = neighbor_pairs(pos, active, cutoff)
    assert pairs.dtype == np.int64
    assert pairs.shape[1] == 2
    got = [tuple(p) for p in pairs.tolist()]
    assert len(got) == len(set(got))
    assert set(got) == brute_pairs(pos, active, cutoff)
    assert got == sorted(got)
    assert all(i < j for i, j in got)


def test_neighbor_pairs_edge_cases():
    empty = neighbor_pairs(np.zeros((0, 2)), np.zeros(0, bool), 1.0)
    assert empty.shape == (0, 2)
    assert neighbor_pairs(np.zeros((1, 2)), np.ones(1, bool), 1.0).shape == (0, 2)
    same = np.zeros((5, 2))
    assert neighbor_pairs(same, np.zeros(5, bool), 1.0).shape == (0, 2)
    # All at one point: every pair of active agents, inactive ones skipped.
    act = np.array([True, False, True, True, False])
    assert neighbor_pairs(same, act, 1.0).tolist() == [[0, 2], [0, 3], [2, 3]]
    # Exactly at the cut-off is not a neighbour; just inside is.
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.999999]])
    assert neighbor_pairs(p, np.ones(3, bool), 1.0).tolist() == [[0, 2]]


def test_neighbor_pairs_sparse_far_points_stay_cheap():
    # Huge extent relative to the cut-off must not allocate a huge grid.
    rng = np.random.default_rng(0)
    pos = rng.uniform(-1e6, 1e6, (200, 2))
    pos[1] = pos[0] + [0.01, 0.0]
    pairs = neighbor_pairs(pos, np.ones(200, bool), 0.1)
    assert [0, 1] in pairs.tolist()
    assert set(map(tuple, pairs.tolist())) == brute_pairs(pos, np.ones(200, bool), 0.1)


def test_neighbor_pairs_validation():
    with pytest.raises(ValueError, match="cutoff"):
        neighbor_pairs(np.zeros((2, 2)), np.ones(2, bool), 0.0)
    with pytest.raises(ValueError, match="positions"):
        neighbor_pairs(np.zeros((2, 3)), np.ones(2, bool), 1.0)
    with pytest.raises(ValueError, match="active"):
        neighbor_pairs(np.zeros((2, 2)), np.ones(3, bool), 1.0)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(0, 30), st.integers(0, 2**32 - 1))
def test_cell_lists_are_a_partition_and_adjacent(batch, n, seed):
    rng = np.random.default_rng(seed)
    cutoff = 1.0
    h, nx, ny = grid_shape(6.0, 4.0, cutoff)
    # Include points outside the grid: they are clamped into border cells.
    pos = rng.uniform(-2.0, 8.0, (batch, n, 2))
    pos[..., : n // 3, :] = np.round(pos[..., : n // 3, :])  # on cell borders
    active = rng.random((batch, n)) < 0.7
    start, items, cell_id = build_cell_lists(pos, active, (0.0, 0.0), h, nx, ny)
    assert start.shape == (batch, nx * ny + 1)
    for b in range(batch):
        n_act = int(active[b].sum())
        assert start[b, -1] == n_act
        assert np.all(np.diff(start[b]) >= 0)
        listed = items[b, :n_act]
        assert sorted(listed.tolist()) == np.flatnonzero(active[b]).tolist()
        for c in range(nx * ny):
            members = items[b, start[b, c] : start[b, c + 1]]
            assert np.all(cell_id[b, members] == c)
            assert np.all(np.diff(members) > 0)
        assert np.all(cell_id[b, ~active[b]] == -1)
        # Any two active points closer than the cut-off are in the same or adjacent cells.
        idx = np.flatnonzero(active[b])
        for i in idx:
            for j in idx:
                if math.dist(pos[b, i], pos[b, j]) < cutoff:
                    ci, cj = cell_id[b, i], cell_id[b, j]
                    assert abs(ci % nx - cj % nx) <= 1
                    assert abs(ci // nx - cj // nx) <= 1


def test_build_cell_lists_validation():
    with pytest.raises(ValueError, match="positions"):
        build_cell_lists(np.zeros((3, 2)), np.ones(3, bool), (0.0, 0.0), 1.0, 2, 2)
    with pytest.raises(ValueError, match="nx"):
        build_cell_lists(np.zeros((1, 3, 2)), np.ones((1, 3), bool), (0.0, 0.0), 1.0, 0, 2)
    with pytest.raises(ValueError, match="cutoff"):
        grid_shape(1.0, 1.0, -1.0)
