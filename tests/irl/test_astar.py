import numpy as np
import pytest

from crowdpilot.irl import Lattice, UnreachableGoalError, astar, cost_to_go, dijkstra


def _world(seed, ny=15, nx=18):
    rng = np.random.default_rng(seed)
    blocked = rng.random((ny, nx)) < 0.25
    blocked[0, 0] = blocked[-1, -1] = False
    lat = Lattice(blocked, 0.5)
    theta_d = 2.0
    cost = lat.length * (theta_d + 3.0 * rng.random(lat.nxt.shape))
    return lat, cost, theta_d


@pytest.mark.parametrize("seed", range(6))
def test_astar_equals_dijkstra_and_avoids_obstacles(seed):
    lat, cost, theta_d = _world(seed)
    start = int(lat.state_index(0, 0, 0))
    goal = (lat.shape[0] - 1, lat.shape[1] - 1)
    try:
        ref = dijkstra(lat, cost, start, goal)
    except UnreachableGoalError:
        with pytest.raises(UnreachableGoalError):
            astar(lat, cost, start, goal, heuristic_weight=theta_d)
        return
    plan = astar(lat, cost, start, goal, heuristic_weight=theta_d)
    assert plan.cost == pytest.approx(ref.cost, rel=1e-12)
    assert plan.expanded <= ref.expanded
    iy, ix, _ = lat.decode(plan.states)
    assert not lat.blocked[iy, ix].any()
    acts = lat.actions_of(plan.states)  # consecutive states are valid moves
    assert cost[plan.states[:-1], acts].sum() == pytest.approx(plan.cost)
    assert (iy[-1], ix[-1]) == goal
    # reverse cost-to-go agrees with the forward search
    assert cost_to_go(lat, cost, goal)[start] == pytest.approx(ref.cost)


def test_floor_and_errors():
    blocked = np.zeros((5, 5), bool)
    blocked[2, :] = True
    lat = Lattice(blocked)
    cost = np.zeros(lat.nxt.shape)
    start = int(lat.state_index(0, 0, 0))
    plan = astar(lat, cost, start, (1, 4), floor=0.1)
    assert plan.cost == pytest.approx(0.1 * (len(plan.states) - 1))
    with pytest.raises(UnreachableGoalError, match="unreachable"):
        astar(lat, cost, start, (4, 4))
    with pytest.raises(ValueError, match="obstacle"):
        astar(lat, cost, start, (2, 2))
    with pytest.raises(ValueError, match="obstacle"):
        astar(lat, cost, int(lat.state_index(2, 0, 0)), (0, 4))
    with pytest.raises(ValueError, match=">= 0"):
        astar(lat, -np.ones(lat.nxt.shape), start, (1, 4))
    with pytest.raises(ValueError, match="shape"):
        astar(lat, np.ones((3, 3)), start, (1, 4))


@pytest.mark.parametrize("goal", [(25, 37), (29, 4), (3, 39), (17, 20)])
def test_tie_break_prefers_the_straight_line_at_equal_cost(goal):
    from crowdpilot.irl.astar import line_deviation

    lat = Lattice(np.zeros((30, 40), bool), 0.5)
    cost = np.where(lat.nxt >= 0, lat.length, np.inf)
    start_cell = (2, 3)
    start = int(lat.state_index(*start_cell, 0))
    plain = astar(lat, cost, start, goal, 1.0, tie_break=0.0)
    tied = astar(lat, cost, start, goal, 1.0)
    assert tied.cost == pytest.approx(plain.cost, rel=1e-12)  # still a shortest path
    dev = line_deviation(lat, start_cell, goal) / lat.cell_size  # cells
    iy, ix, _ = lat.decode(tied.states)
    # A lattice path hugging the segment stays within half a diagonal of it.
    assert dev[iy, ix].max() <= 0.71
    assert dev[iy, ix].mean() <= 0.36


@pytest.mark.parametrize("seed", [0, 1, 3, 4])  # worlds whose goal is reachable (2 is not)
def test_tie_break_costs_at_most_its_bound(seed):
    lat, cost, theta_d = _world(seed)
    start = int(lat.state_index(0, 0, 0))
    goal = (lat.shape[0] - 1, lat.shape[1] - 1)
    ref = dijkstra(lat, cost, start, goal, tie_break=0.0)
    plan = astar(lat, cost, start, goal, heuristic_weight=theta_d, tie_break=1e-3)
    acts = lat.actions_of(plan.states)
    assert plan.cost == pytest.approx(cost[plan.states[:-1], acts].sum(), rel=1e-12)
    c_min = cost[lat.nxt >= 0].min()
    bound = 1e-3 * c_min * (len(plan.states) - 1)
    assert ref.cost - 1e-9 <= plan.cost <= ref.cost + bound + 1e-9


def test_line_deviation_and_bad_tie_break():
    from crowdpilot.irl.astar import line_deviation

    lat = Lattice(np.zeros((5, 7), bool), 0.5)
    d = line_deviation(lat, (0, 0), (0, 4))
    assert d[0, :5] == pytest.approx(0.0)
    assert d[3, 2] == pytest.approx(1.5)
    assert d[0, 6] == pytest.approx(1.0)  # beyond the goal: distance to the end point
    assert line_deviation(lat, (2, 2), (2, 2))[2, 4] == pytest.approx(1.0)
    cost = np.where(lat.nxt >= 0, lat.length, np.inf)
    with pytest.raises(ValueError, match="tie_break"):
        astar(lat, cost, int(lat.state_index(0, 0, 0)), (4, 6), tie_break=-1.0)
