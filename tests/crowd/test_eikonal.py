"""Tests of the anisotropic fast-marching eikonal solver."""

from __future__ import annotations

import numpy as np
import pytest

from crowdpilot.crowd.eikonal import E, N, S, W, solve_eikonal


def _point_source(n: int, cost: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = np.full((4, n, n), cost)
    goal = np.zeros((n, n), dtype=bool)
    goal[n // 2, n // 2] = True
    return c, goal, np.zeros((n, n), dtype=bool)


def test_axis_aligned_exact_for_constant_cost() -> None:
    c, goal, blocked = _point_source(41, cost=2.0)
    phi = solve_eikonal(c, goal, blocked, cell_size=0.5)
    k = np.arange(21)
    expected = 2.0 * 0.5 * k
    np.testing.assert_allclose(phi[20, 20:], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(phi[20, 20::-1], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(phi[20:, 20], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(phi[20::-1, 20], expected, rtol=0, atol=1e-12)
    assert phi[20, 20] == 0.0


def test_one_dimensional_docstring_case_and_strip_goal() -> None:
    # A full-height goal column gives phi depending on x only: h * C * distance in cells.
    c = np.full((4, 7, 9), 1.5)
    goal = np.zeros((7, 9), dtype=bool)
    goal[:, 0] = True
    phi = solve_eikonal(c, goal, np.zeros((7, 9), dtype=bool), cell_size=0.25)
    np.testing.assert_allclose(phi, np.broadcast_to(0.25 * 1.5 * np.arange(9), (7, 9)), atol=1e-12)


def test_diagonal_error_below_five_percent() -> None:
    c, goal, blocked = _point_source(41, cost=2.0)
    phi = solve_eikonal(c, goal, blocked, cell_size=1.0)
    iy, ix = np.mgrid[0:41, 0:41]
    exact = 2.0 * np.hypot(iy - 20, ix - 20)
    k = np.arange(15, 21)
    diag = np.concatenate([phi[20 + k, 20 + k], phi[20 - k, 20 - k], phi[20 + k, 20 - k]])
    exact_diag = np.tile(2.0 * np.sqrt(2.0) * k, 3)
    assert np.all(np.abs(diag - exact_diag) / exact_diag < 0.05)
    far = exact >= 2.0 * 10  # first-order errors are largest next to the source
    rel = np.abs(phi[far] - exact[far]) / exact[far]
    assert rel.max() < 0.08  # worst off-axis direction (about 20-30 degrees)
    # FMM never underestimates the Euclidean distance here (it is an upper bound).
    assert np.all(phi >= exact - 1e-9)
    assert phi[40, 40] == pytest.approx(58.618, abs=0.01)  # measured in docs (3.12)


def test_monotone_away_from_goal_isotropic() -> None:
    c, goal, blocked = _point_source(31, cost=1.3)
    phi = solve_eikonal(c, goal, blocked, cell_size=0.5)
    for ray in (
        phi[15, 15:],
        phi[15:, 15],
        phi[15::-1, 15],
        np.diag(phi)[15:],
        np.diag(phi[::-1])[15:],
        np.diag(phi)[15::-1],
    ):
        assert np.all(np.diff(ray) > 0)


def test_no_local_minima_in_random_costs() -> None:
    rng = np.random.default_rng(3)
    c = rng.uniform(0.5, 3.0, size=(4, 30, 25))
    goal = np.zeros((30, 25), dtype=bool)
    goal[4, 7] = True
    phi = solve_eikonal(c, goal, np.zeros((30, 25), dtype=bool), cell_size=0.5)
    assert np.all(np.isfinite(phi))
    # No local minimum except the goal: every other cell has a strictly lower neighbour.
    pad = np.pad(phi, 1, constant_values=np.inf)
    lowest_nbr = np.minimum.reduce([pad[1:-1, 2:], pad[1:-1, :-2], pad[2:, 1:-1], pad[:-2, 1:-1]])
    assert np.all(lowest_nbr[~goal] < phi[~goal])


def test_symmetry_under_flips_with_anisotropic_costs() -> None:
    rng = np.random.default_rng(11)
    ny, nx = 17, 23
    c = rng.uniform(0.5, 3.0, size=(4, ny, nx))
    goal = np.zeros((ny, nx), dtype=bool)
    goal[5, 3] = goal[12, 18] = True
    blocked = rng.random((ny, nx)) < 0.1
    blocked[goal] = False
    phi = solve_eikonal(c, goal, blocked, 0.5)
    # Mirror in x: east and west costs swap.
    cx = c[[W, N, E, S]][:, :, ::-1]
    phi_x = solve_eikonal(cx, goal[:, ::-1], blocked[:, ::-1], 0.5)
    np.testing.assert_allclose(phi_x[:, ::-1], phi, rtol=1e-12)
    # Mirror in y: north and south swap.
    cy = c[[E, S, W, N]][:, ::-1, :]
    phi_y = solve_eikonal(cy, goal[::-1], blocked[::-1], 0.5)
    np.testing.assert_allclose(phi_y[::-1], phi, rtol=1e-12)
    # Transpose (swap x and y): E <-> N, W <-> S.
    ct = np.ascontiguousarray(c[[N, E, S, W]].transpose(0, 2, 1))
    phi_t = solve_eikonal(ct, goal.T, blocked.T, 0.5)
    np.testing.assert_allclose(phi_t.T, phi, rtol=1e-12)


def test_anisotropy_costs_of_walking_east_and_west() -> None:
    n = 41
    c = np.empty((4, n, n))
    c[E], c[W], c[N], c[S] = 1.0, 4.0, 2.0, 2.0
    goal = np.zeros((n, n), dtype=bool)
    goal[20, 20] = True
    phi = solve_eikonal(c, goal, np.zeros((n, n), dtype=bool), 1.0)
    assert phi[20, 10] == pytest.approx(10.0)  # 10 cells west: walks east at cost 1
    assert phi[20, 30] == pytest.approx(40.0)  # 10 cells east: walks west at cost 4
    assert phi[30, 20] == pytest.approx(20.0)
    assert phi[10, 20] == pytest.approx(20.0)


def test_geodesic_around_wall() -> None:
    # 20 m square of 0.25 m cells; source at (5, 10); a wall at x = 10 m from y = 4 m upwards.
    h, n = 0.25, 80
    c = np.ones((4, n, n))
    ys, xs = (np.mgrid[0:n, 0:n] + 0.5) * h
    blocked = (np.abs(xs - 10.0) < 0.3) & (ys > 4.0)
    src, tgt, corner = (40, 20), (60, 48), (15, 40)  # (iy, ix) cells; corner below the wall end
    goal = np.zeros((n, n), dtype=bool)
    goal[src] = True
    phi = solve_eikonal(c, goal, blocked, h)
    # Continuous geodesic around the wall end (10, 4), and the straight (blocked) line.
    p_src, p_tgt = np.array([xs[src], ys[src]]), np.array([xs[tgt], ys[tgt]])
    wall_end = np.array([10.0, 4.0])
    exact = np.linalg.norm(wall_end - p_src) + np.linalg.norm(p_tgt - wall_end)
    assert phi[tgt] == pytest.approx(exact, rel=0.06)  # measured +5.2 %
    assert phi[tgt] > 1.2 * np.linalg.norm(p_tgt - p_src)  # it really went around
    # Same discretisation, composed through the corner cell: the two legs in free space.
    free = np.zeros((n, n), dtype=bool)
    g1 = np.zeros((n, n), dtype=bool)
    g1[corner] = True
    leg = solve_eikonal(c, g1, free, h)
    assert phi[tgt] == pytest.approx(leg[src] + leg[tgt], rel=0.03)


def test_blocked_and_unreachable_cells_are_inf() -> None:
    n = 20
    c = np.ones((4, n, n))
    blocked = np.zeros((n, n), dtype=bool)
    blocked[5:10, 5] = blocked[5:10, 9] = blocked[5, 5:10] = blocked[9, 5:10] = True  # a box
    goal = np.zeros((n, n), dtype=bool)
    goal[0, 0] = True
    phi = solve_eikonal(c, goal, blocked, 0.5)
    assert np.all(np.isinf(phi[blocked]))
    assert np.all(np.isinf(phi[6:9, 6:9]))  # enclosed: unreachable
    outside = ~blocked
    outside[6:9, 6:9] = False
    assert np.all(np.isfinite(phi[outside]))
    # No goal cell at all: everything is inf; a blocked goal cell is ignored.
    assert np.all(np.isinf(solve_eikonal(c, np.zeros((n, n), dtype=bool), blocked, 0.5)))
    g2 = np.zeros((n, n), dtype=bool)
    g2[5, 5] = True
    assert np.all(np.isinf(solve_eikonal(c, g2, blocked, 0.5)))


def test_infinite_cost_forbids_a_move() -> None:
    c = np.ones((4, 1, 4))
    c[E, 0, 1] = np.inf  # cell 1 may not move east
    goal = np.zeros((1, 4), dtype=bool)
    goal[0, 3] = True
    phi = solve_eikonal(c, goal, np.zeros((1, 4), dtype=bool), 1.0)
    np.testing.assert_allclose(phi[0, 2:], [1.0, 0.0])
    assert np.isinf(phi[0, 0]) and np.isinf(phi[0, 1])


def test_input_validation() -> None:
    c, goal, blocked = _point_source(5)
    with pytest.raises(ValueError, match="cost"):
        solve_eikonal(c[:3], goal, blocked, 1.0)
    with pytest.raises(ValueError, match="blocked"):
        solve_eikonal(c, goal, blocked[:4], 1.0)
    with pytest.raises(ValueError, match="cell_size"):
        solve_eikonal(c, goal, blocked, 0.0)
    bad = c.copy()
    bad[0, 0, 0] = -1.0
    with pytest.raises(ValueError, match="cost"):
        solve_eikonal(bad, goal, blocked, 1.0)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        solve_eikonal(bad, goal, blocked, 1.0)
