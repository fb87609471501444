"""Known answers of the space-time contact bound of scripts/gremlin_oracle.py."""

import math

import numpy as np
from script_loader import load_script

oracle = load_script("gremlin_oracle")

CELL, DT_STEPS = 0.0666, 3


def _episode(peds: np.ndarray, start=(-1.0, 0.0), goal=(1.0, 0.0)) -> dict:
    return {
        "start": np.array(start),
        "goal": np.array(goal),
        "hazards": np.zeros((0, 2)),
        "peds": peds,
        "contact": 0.25,
        "hazard_size": 0.2,
        "goal_size": 0.3,
    }


def test_empty_world_costs_nothing_and_time_limit_makes_it_unreachable():
    far = np.full((301, 1, 2), 40.0)  # one Gremlin far away for 300 steps
    assert oracle.oracle_cost(_episode(far), CELL, DT_STEPS, 2.5) == 0.0
    # 1.4 m to the goal's edge at 0.785 m/s needs ~1.8 s = 45 steps: 30 steps is too short
    assert math.isinf(oracle.oracle_cost(_episode(far[:31]), CELL, DT_STEPS, 2.5))


def test_gremlin_sitting_on_the_start_costs_the_first_lattice_step():
    peds = np.full((301, 1, 2), 40.0)
    peds[:DT_STEPS] = (-1.0, 0.0)  # on the robot's start for the first lattice step only
    assert oracle.oracle_cost(_episode(peds), CELL, DT_STEPS, 2.5) == DT_STEPS


def test_wall_of_gremlins_forces_waiting_not_contact():
    # a line of Gremlins across the corridor x = 0 for the first 100 steps, then gone
    ys = np.arange(-2.5, 2.51, 0.2)
    wall = np.stack([np.zeros_like(ys), ys], axis=-1)
    peds = np.full((301, len(ys), 2), 40.0)
    peds[:100] = wall
    assert oracle.oracle_cost(_episode(peds), CELL, DT_STEPS, 2.5) == 0.0
    peds[:] = wall  # never gone: every path crosses it
    assert oracle.oracle_cost(_episode(peds), CELL, DT_STEPS, 2.5) > 0.0


def test_known_circles_plan_keeps_clear_of_the_offset_only_with_the_spread():
    # A Gremlin whose circle point stands at (0, 0.4) but whose Perlin offset puts it at
    # (0, 0.2), 0.2 m from the straight start-goal line (contact at 0.25 m).
    ep = _episode(np.full((301, 1, 2), (0.0, 0.2)))
    ep["circles"] = np.full((301, 1, 2), (0.0, 0.4))
    true, planned = oracle.circles_plan_cost(ep, CELL, DT_STEPS, 2.5, spread=0.0)
    assert planned == 0.0 and true > 0.0  # the circle point looked 0.4 m away: it was not
    true, planned = oracle.circles_plan_cost(ep, CELL, DT_STEPS, 2.5, spread=0.2)
    assert planned == 0.0 and true == 0.0


def test_planned_path_is_a_lattice_walk_from_start_to_goal():
    ep = _episode(np.full((301, 1, 2), 40.0))
    cost = oracle._layer_costs(ep, ep["peds"], ep["contact"], CELL, DT_STEPS, 2.5)
    si, goal = oracle._ends(ep, CELL, 2.5)
    path = oracle.planned_path(cost, si, goal)
    assert path is not None and path[0] == tuple(si) and goal[path[-1]]
    steps = np.abs(np.diff(np.array(path), axis=0))
    assert steps.max() <= 1  # one of the 9 moves per lattice step
    # earliest arrival in an empty world: the Chebyshev distance to the nearest goal cell
    cheb = np.abs(np.argwhere(goal) - si).max(axis=1).min()
    assert len(path) - 1 == cheb > 20
    assert oracle.planned_path(cost[:5], si, goal) is None  # 4 lattice steps are too few


def test_car_reach_from_rest_bounds_every_command_sequence():
    from crowdpilot.navigation.config import NavConfig
    from crowdpilot.navigation.robot import CAR_TABLE, ROBOT_CAR, TOP_SPEED, integrate_robot

    reach = oracle.car_reach_from_rest(40)
    assert reach[0] == 0.0 and np.all(np.diff(reach) > 0)
    assert np.all(reach <= TOP_SPEED * 0.04 * np.arange(41) + 1e-12)
    cfg = NavConfig()
    h, sub = cfg.physics_dt, cfg.frame_skip
    am, ab = math.exp(-h / cfg.motor_time_constant), math.exp(-h / cfg.body_time_constant)
    rng = np.random.default_rng(0)
    for _ in range(200):  # random wheel commands, switched at random steps
        rob = np.zeros((1, 9))
        u = rng.uniform(-1, 1, 2)
        for t in range(1, 41):
            if rng.random() < 0.2:
                u = rng.choice([-1.0, 1.0], 2) if rng.random() < 0.5 else rng.uniform(-1, 1, 2)
            integrate_robot(rob, 0, u[0], u[1], ROBOT_CAR, h, sub, am, ab, CAR_TABLE)
            assert math.hypot(rob[0, 0], rob[0, 1]) <= reach[t] + 1e-9


def test_unavoidable_contacts_of_a_gremlin_running_at_the_start():
    reach = oracle.car_reach_from_rest(30)
    # head-on at 1.5 m/s from 0.5 m: |g(t)| = 0.5 - 0.06 t until it passes the start
    t = np.arange(31)
    g = np.stack([0.5 - 0.06 * t, np.zeros(31)], -1)[:, None]
    ep = _episode(g, start=(0.0, 0.0))
    hit = oracle.unavoidable_contacts(ep, reach)
    expected = np.abs(0.5 - 0.06 * t) + reach < 0.25
    expected[0] = False
    assert hit.shape == (31,) and np.array_equal(hit, expected) and 3 <= hit.sum() <= 10
    far = _episode(np.full((31, 1, 2), 3.0), start=(0.0, 0.0))
    assert not oracle.unavoidable_contacts(far, reach).any()


def test_early_floor_is_achievable_and_meets_the_lower_bound_where_it_is_tight():
    # Goal3 with 80 Gremlins, episode 10007: a Gremlin reaches the Car wherever it drives
    # in 3 of the first 25 steps, and simple command sequences pay exactly those 3.
    options = {"num_pedestrians": 80}
    ep = oracle.record("Goal3", options, 8, 25, 10_000)[7]
    bound = oracle.unavoidable_contacts(ep, oracle.car_reach_from_rest(25)).sum()
    floor, commands = oracle.early_best_sequence("Goal3", options, 10_007, steps=25)
    assert bound == 3 and floor == 3.0 and commands.shape == (25, 2)
    # the sequence it returns pays that cost when played in the same episode
    venv = oracle.gym.make_vec(
        "crowdpilot/Goal3-v0", num_envs=1, vectorization_mode="vector_entry_point", **options
    )
    venv.reset(seed=[10_007])
    engine, paid = venv.unwrapped.engine, 0.0
    for u in commands:
        engine.step(u[None])
        paid += float(engine.costs[0, 0])
    venv.close()
    assert paid == 3.0
    assert oracle.early_contact_floor("Goal0", {}, 10_007, steps=25) == 0.0
