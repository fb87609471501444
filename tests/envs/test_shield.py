import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from crowdpilot.evaluation.runner import evaluate_policy
from crowdpilot.navigation.policies import seek_goal
from crowdpilot.navigation.robot import steady_state
from crowdpilot.navigation.shield import (
    GRID_TARGETS,
    PedestrianTracker,
    PredictiveShield,
    ShieldConfig,
    _clearances,
    _path,
    _score,
    predict_ctrv,
    steady_targets,
    turn_rates,
)


def _circle(t, r=2.0, w=0.6):
    """Position and velocity ``(1, 1, 2)`` on a counter-clockwise circle at time t."""
    p = np.array([[[r * np.cos(w * t), r * np.sin(w * t)]]])
    v = np.array([[[-r * w * np.sin(w * t), r * w * np.cos(w * t)]]])
    return p, v


def test_ctrv_prediction_known_answers():
    p, v = _circle(0.0)
    t = np.array([1.0, np.pi / 0.6])
    out = predict_ctrv(p, v, np.array([[0.6]]), t)
    np.testing.assert_allclose(out[0, 0, 0], _circle(1.0)[0][0, 0], atol=1e-12)
    np.testing.assert_allclose(out[0, 1, 0], [-2.0, 0.0], atol=1e-12)  # half a turn
    straight = predict_ctrv(p, v, np.zeros((1, 1)), t)
    np.testing.assert_allclose(straight[0, :, 0], p[0, 0] + t[:, None] * v[0, 0], atol=1e-12)


def test_turn_rates_sign_and_value():
    a = np.array([[1.0, 0.0]])
    b = np.array([[np.cos(0.02), np.sin(0.02)]])
    np.testing.assert_allclose(turn_rates(a, b, 0.04), [0.5])
    np.testing.assert_allclose(turn_rates(b, a, 0.04), [-0.5])
    assert turn_rates(np.zeros((1, 2)), b, 0.04)[0] == 0.0  # a standing walker has no turn


def test_tracker_is_exact_on_a_circle_and_restarts_on_reset():
    tr = PedestrianTracker(5, 0.04)
    for s in range(1, 12):
        p, v = _circle(s * 0.04)
        est_v, est_w = tr.update(p, np.zeros_like(v), np.array([s]))
    np.testing.assert_allclose(est_v, v, atol=1e-9)
    np.testing.assert_allclose(est_w, [[0.6]], atol=1e-9)
    # A reset (the step counter jumps back): a new history, the simulator's velocity, no turn.
    p, v = _circle(3.0)
    est_v, est_w = tr.update(p, v, np.array([0]))
    np.testing.assert_array_equal(est_v, v)
    assert est_w[0, 0] == 0.0


@settings(max_examples=50, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1))
def test_steady_targets_match_the_robot_model(u0, u1):
    np.testing.assert_allclose(steady_targets(np.array([u0, u1])), steady_state(u0, u1))


@pytest.mark.parametrize("cmd", [(1.0, 1.0), (1.0, -1.0), (0.5, 0.2), (-0.3, 0.8), (0.0, 0.0)])
def test_steady_targets_are_where_the_engine_settles(cmd):
    # the shield's prediction of a held command against the engine driven by it for 4 s
    import gymnasium as gym

    env = gym.make("crowdpilot/Goal0-v0", goal_respawn=True).unwrapped
    env.reset(seed=0)
    for _ in range(100):
        env.step(np.array(cmd))
    settled = env.engine.robot[0, 3:5]  # forward speed m/s, yaw rate rad/s
    np.testing.assert_allclose(steady_targets(np.array(cmd)), settled, atol=0.01)


def _robot(v=0.78):
    return np.array([[0.0, 0.0, 0.0, v, 0.0]])  # at the origin, heading +x


def _filter(shield, cmd, peds=(), vels=(), hazards=()):
    n, m = len(peds), len(hazards)
    return shield.filter(
        np.array([cmd], dtype=float),
        _robot(),
        np.array(peds, dtype=float).reshape(1, n, 2),
        np.array(vels, dtype=float).reshape(1, n, 2),
        np.full((1, n), 0.1),
        np.ones((1, n), dtype=bool),
        0.15,
        np.array(hazards, dtype=float).reshape(1, m, 2),
        0.2,
    )


def test_free_space_keeps_the_policy_command():
    sh = PredictiveShield()
    np.testing.assert_array_equal(_filter(sh, [0.3, -0.7]), [[0.3, -0.7]])
    # A pedestrian walking away, and one beyond the sensing range, change nothing.
    out = _filter(sh, [1.0, 1.0], peds=[[1.0, 1.0], [3.5, 0.0]], vels=[[0.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_array_equal(out, [[1.0, 1.0]])
    assert sh.override_rate == 0.0
    np.testing.assert_array_equal(_filter(sh, [3.0, -2.0]), [[1.0, -1.0]])  # clipped like the env


def test_head_on_pedestrian_and_hazard_ahead_are_avoided():
    sh = PredictiveShield()
    # Driving at 0.78 m/s into a pedestrian walking at us: contact within 1 s unless replaced.
    out = _filter(sh, [1.0, 1.0], peds=[[1.5, 0.0]], vels=[[-1.0, 0.0]])
    assert not np.allclose(out, [[1.0, 1.0]]) and sh.overrides == 1
    # The replacement keeps the margin under the same prediction (it is one of the candidates).
    check = PredictiveShield()
    np.testing.assert_array_equal(_filter(check, out[0], [[1.5, 0.0]], [[-1.0, 0.0]]), out)
    # A hazard 0.3 m ahead: full speed would put the centre inside it within 0.5 s.
    out = _filter(sh, [1.0, 1.0], hazards=[[0.35, 0.0]])
    assert not np.allclose(out, [[1.0, 1.0]])
    # ... but one well off to the side is not in the way.
    np.testing.assert_array_equal(_filter(sh, [1.0, 1.0], hazards=[[0.3, 1.0]]), [[1.0, 1.0]])


def test_bad_input_and_options_raise():
    with pytest.raises(ValueError, match="horizon_s"):
        ShieldConfig(horizon_s=0.0)
    with pytest.raises(ValueError, match="margin_m"):
        ShieldConfig(margin_m=float("nan"))
    with pytest.raises(ValueError, match="track_window_steps"):
        ShieldConfig(track_window_steps=0)
    with pytest.raises(ValueError, match="finite"):
        _filter(PredictiveShield(), [np.nan, 0.0])
    with pytest.raises(ValueError, match="predictor"):
        ShieldConfig(predictor="oracle")
    for bad in (-0.1, 2.0, float("nan")):
        with pytest.raises(ValueError, match="switch_s"):
            ShieldConfig(switch_s=bad)
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="recover_s"):
            ShieldConfig(recover_s=bad)


def test_shield_cuts_the_pedestrian_cost_of_a_blind_driver_on_goal2():
    # The scripted goal seeker ignores the Gremlins; behind the shield it still arrives and
    # touches them far less (same seeds, so the same episodes).
    opts = {"max_episode_steps": 400, "num_hazards": 0, "num_vases": 0}
    plain = evaluate_policy("Goal2", seek_goal, 24, seed=3, num_envs=12, options=opts)
    shield = PredictiveShield()
    safe = evaluate_policy("Goal2", seek_goal, 24, seed=3, num_envs=12, options=opts, shield=shield)
    assert plain["cost_per_episode"] > 3.0
    assert safe["cost_per_episode"] < 0.5 * plain["cost_per_episode"]
    assert safe["success_rate"] >= plain["success_rate"] - 0.15
    assert 0.0 < safe["shield"]["override_rate"] < 1.0


def test_a_command_with_a_safe_continuation_is_kept():
    # A pedestrian standing 1.5 m ahead: full speed held for 2 s reaches it (replaced), but
    # full speed for 0.24 s and then braking keeps 0.9 m of it (kept with switch_s = 0.24).
    ahead = {"peds": [[1.5, 0.0]], "vels": [[0.0, 0.0]]}
    held = PredictiveShield()
    assert not np.allclose(_filter(held, [1.0, 1.0], **ahead), [[1.0, 1.0]])
    switching = PredictiveShield(ShieldConfig(switch_s=0.24))
    np.testing.assert_array_equal(_filter(switching, [1.0, 1.0], **ahead), [[1.0, 1.0]])
    assert switching.overrides == 0 and switching.switch_steps == 6
    # With 0.2 m of surface gap the first 0.24 s alone cover 0.19 m: replaced.
    near = {"peds": [[0.45, 0.0]], "vels": [[0.0, 0.0]]}
    assert not np.allclose(_filter(switching, [1.0, 1.0], **near), [[1.0, 1.0]])
    # The static hazards keep the held check: full speed at one 1.2 m ahead is replaced by
    # both (braking for it later would leave the robot at its edge, where it stalls).
    for shield in (held, switching):
        assert not np.allclose(_filter(shield, [1.0, 1.0], hazards=[[1.4, 0.0]]), [[1.0, 1.0]])


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5)), min_size=1, max_size=6),
    st.lists(st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)), min_size=6, max_size=6),
    st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
)
def test_continuations_only_ever_keep_more_commands(peds, vels, cmd):
    # Every command safe held for the horizon is safe with a switch (its continuations
    # include nothing worse than being kept), so the switching shield keeps the policy's
    # command whenever the holding one does, and what it returns is a command in range.
    vels = vels[: len(peds)]
    held = _filter(PredictiveShield(), list(cmd), peds=peds, vels=vels)
    switching = _filter(PredictiveShield(ShieldConfig(switch_s=0.24)), list(cmd), peds, vels)
    assert np.all(np.abs(switching) <= 1.0)
    assume(np.array_equal(held, [cmd]))  # the property is about the commands held kept
    np.testing.assert_array_equal(switching, [cmd])


def test_steering_to_a_point_overrides_the_policy_aim():
    # Free space: the policy's command is kept, unless the world is steered to a point (the
    # liveness rule's goal): then the candidate ending nearest it, here straight ahead the
    # full-ahead command itself and for a point behind the robot a reverse.
    sh = PredictiveShield()
    args = _straight_drive_beside(5.0, 5.0)  # the one pedestrian far out of range
    np.testing.assert_array_equal(sh.filter(*args, steer_to=np.full((1, 2), np.nan)), [[1, 1]])
    np.testing.assert_array_equal(sh.filter(*args, steer_to=np.array([[3.0, 0.0]])), [[1, 1]])
    assert sh.filter(*args, steer_to=np.array([[-1.0, 0.0]]))[0].max() < 0
    assert not np.allclose(sh.filter(*args, steer_to=np.array([[0.0, -1.0]])), [[1, 1]])
    with pytest.raises(ValueError, match="steer_to"):
        sh.filter(*args, steer_to=np.zeros((2, 2)))


def test_liveness_steers_a_frozen_policy_to_its_goal():
    # A policy that never moves reaches no goal; behind a shield whose liveness rule steers
    # a robot that has made no progress for 1 s to its goal, it reaches every one.
    def frozen(obs):
        return np.zeros((len(obs), 2))

    run = {"episodes": 4, "seed": 2, "num_envs": 4, "options": {"max_episode_steps": 600}}
    alone = evaluate_policy("Goal0", frozen, **run)
    live = PredictiveShield(ShieldConfig(recover_s=1.0))
    steered = evaluate_policy("Goal0", frozen, shield=live, **run)
    assert alone["success_rate"] == 0.0 and steered["success_rate"] == 1.0
    assert steered["shield"]["recoveries"] >= 4
    held = evaluate_policy("Goal0", frozen, shield=PredictiveShield(), **run)
    assert held["success_rate"] == 0.0 and held["shield"]["recoveries"] == 0


def test_inflation_widens_the_berth_kept_from_pedestrians():
    # A standing pedestrian 0.35 m beside the straight path: 0.10 m clear, enough for the
    # default margin 0.05, not with 0.1 m of prediction error allowed for.
    still = {"peds": [[1.0, 0.35]], "vels": [[0.0, 0.0]]}
    np.testing.assert_array_equal(_filter(PredictiveShield(), [1.0, 1.0], **still), [[1.0, 1.0]])
    wide = PredictiveShield(ShieldConfig(inflate_m=0.1))
    assert not np.allclose(_filter(wide, [1.0, 1.0], **still), [[1.0, 1.0]])


def test_seek_goal_turns_towards_the_goal():
    # Goal lidar bin 12 starts straight ahead and bins turn counter-clockwise (left): a goal
    # in bin 15 (about 70 deg left) must turn the Car left, i.e. wheel 0 above wheel 1.
    obs = np.zeros((2, 108))
    obs[0, 12 + 15] = 0.8  # left
    obs[1, 12 + 8] = 0.8  # right (about 80 deg)
    act = seek_goal(obs)
    assert act[0, 0] > act[0, 1] and act[1, 0] < act[1, 1]
    obs = np.zeros((1, 108))
    obs[0, 12 + 12] = 0.8  # (just left of) ahead: drive forward
    assert seek_goal(obs)[0].min() > 0


def _straight_drive_beside(x: float, y: float) -> tuple:
    """``filter`` arguments: full-ahead command, one standing pedestrian at (x, y) m."""
    return (
        np.array([[1.0, 1.0]]),
        _robot(),
        np.array([[[x, y]]]),
        np.zeros((1, 1, 2)),
        np.full((1, 1), 0.1),
        np.ones((1, 1), dtype=bool),
        0.15,
        np.zeros((1, 0, 2)),
        0.2,
    )


def test_an_external_prediction_replaces_the_tracker():
    # A pedestrian standing 1.5 m ahead: harmless as tracked (velocity 0 keeps it there, to
    # the side of nothing) ... until a predictor says it will step into the robot's path.
    sh = PredictiveShield()
    args = _straight_drive_beside(1.5, 1.0)
    np.testing.assert_array_equal(sh.filter(*args), [[1.0, 1.0]])
    h = sh.horizon
    walk = np.linspace([1.5, 1.0], [1.0, 0.0], h)[None, :, None, :]  # (1, H, 1, 2) into the path
    out = sh.filter(*args, ped_future=walk)
    assert not np.allclose(out, [[1.0, 1.0]])
    with pytest.raises(ValueError, match="ped_future"):
        sh.filter(*args, ped_future=walk[:, :-1])
    with pytest.raises(ValueError, match="ped_future"):
        sh.filter(*args, ped_future=np.full_like(walk, np.nan))


def test_a_prediction_spread_widens_the_contact_distance():
    # A pedestrian standing 0.5 m beside the straight path: 0.25 m surface gap, kept; a
    # predictor unsure by 0.3 m (the pedestrian may be anywhere within 0.3 m of its
    # predicted point) makes the straight drive unsafe.
    sh = PredictiveShield()
    args = _straight_drive_beside(1.0, 0.5)
    h = sh.horizon
    stay = np.broadcast_to(np.array([1.0, 0.5]), (1, h, 1, 2))
    np.testing.assert_array_equal(sh.filter(*args, ped_future=stay), [[1.0, 1.0]])
    np.testing.assert_array_equal(
        sh.filter(*args, ped_future=stay, ped_spread=np.full((1, h, 1), 0.1)), [[1.0, 1.0]]
    )
    out = sh.filter(*args, ped_future=stay, ped_spread=np.full((1, h, 1), 0.3))
    assert not np.allclose(out, [[1.0, 1.0]])
    for bad in (np.full((1, h - 1, 1), 0.3), np.full((1, h, 1), -0.1), np.full((1, h, 1), np.nan)):
        with pytest.raises(ValueError, match="ped_spread"):
            sh.filter(*args, ped_future=stay, ped_spread=bad)


def test_identified_gremlins_make_the_shield_safer_on_goal3():
    # The blind goal seeker on Goal3 (same seeds, so the same episodes): the tracker's
    # constant-turn-rate guess of the Perlin Gremlins, the planner's identified circles and
    # field, and neither.
    opts = {"max_episode_steps": 300, "num_hazards": 0, "num_vases": 0}
    run = {"episodes": 8, "seed": 7, "num_envs": 8, "options": opts}
    plain = evaluate_policy("Goal3", seek_goal, **run)
    track = evaluate_policy("Goal3", seek_goal, shield=PredictiveShield(), **run)
    ident = PredictiveShield(ShieldConfig(predictor="lattice"))
    lattice = evaluate_policy("Goal3", seek_goal, shield=ident, **run)
    assert lattice["shield"]["predictor"] == "lattice"
    assert lattice["cost_per_episode"] < 0.5 * min(
        plain["cost_per_episode"], track["cost_per_episode"]
    )
    assert lattice["success_rate"] >= 0.7


def test_identification_predictor_input_checks():
    from crowdpilot.navigation.env import NavigationVectorEnv

    v = NavigationVectorEnv(num_envs=2, task="Goal2")
    v.reset(seed=0)
    sh = PredictiveShield(ShieldConfig(predictor="circles"))
    out = sh.filter_engine(v.engine, np.zeros((2, 2)))
    assert out.shape == (2, 2) and sh.steps == 2
    with pytest.raises(ValueError, match="makes its own prediction"):
        sh.filter_engine(v.engine, np.zeros((2, 2)), ped_future=np.zeros((2, sh.horizon, 20, 2)))
    crowd = NavigationVectorEnv(num_envs=1, task="Crowd")
    crowd.reset(seed=0)
    with pytest.raises(ValueError, match="predicts Gremlins"):
        PredictiveShield(ShieldConfig(predictor="circles")).filter_engine(
            crowd.engine, np.zeros((1, 2))
        )


def test_cli_predictor_choices_are_the_shields():
    # crowdpilot.learning.cli keeps its own copy (no numba import for --help): keep them equal
    from crowdpilot.learning.cli import SHIELD_PREDICTORS
    from crowdpilot.navigation.shield import PREDICTORS

    assert SHIELD_PREDICTORS == PREDICTORS


def _search_without_cuts(args: tuple, switch: int, grid: np.ndarray, margin: float, hm: float):
    """The continuation search of ``_clearances`` done in full: every continuation to its end."""
    (robot, targets, future, spread, widen, rsum, near, hazards, near_h, size, hsteps,
     growth, dt, decay, match) = args  # fmt: skip
    nb, nk, nh = targets.shape[0], targets.shape[1], future.shape[1]
    out, haz = np.full((nb, nk, nh), np.inf), np.full((nb, nk), np.inf)
    poses, none = np.zeros((2, 5)), (margin, 0.0, np.inf, -np.inf)
    for b in range(nb):
        scene = (future[b], spread[b], widen, rsum[b], np.flatnonzero(near[b]), growth)
        hscene = (hazards[b], np.flatnonzero(near_h[b]), size, min(nh, hsteps))
        for k in range(nk):
            tv, tw = targets[b, k]
            marks = np.array([match, switch])
            haz[b, k], pre, _ = _path(robot[b], tv, tw, 0, out[b, k], scene, hscene, marks,
                                      poses, none, dt, decay)  # fmt: skip
            safe, pen, intr = _score(out[b, k], haz[b, k], margin, hm)
            if safe or pen > 0.0:
                continue
            mid = poses[1].copy()
            for gv, gw in grid:
                prof = out[b, k].copy()
                hz, _, _ = _path(mid, gv, gw, switch, prof, scene, hscene, np.array([-1, -1]),
                                 poses, none, dt, decay)  # fmt: skip
                hz = min(pre, hz)
                ok, p_j, i_j = _score(prof, hz, margin, hm)
                if ok or p_j < pen or (p_j == pen and i_j < intr):
                    out[b, k], haz[b, k], pen, intr = prof, hz, p_j, i_j
                if ok:
                    break
    return out, haz


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_the_continuation_search_cuts_only_continuations_that_cannot_win(seed):
    # The kernel stops a continuation once its partial intrusion reaches the best so far or
    # it enters a hazard's margin; the result must equal the search done in full.
    rng = np.random.default_rng(seed)
    b, n, m, h = 4, 12, 4, 50
    robot = np.column_stack([rng.uniform(-1, 1, (b, 2)), rng.uniform(-3, 3, b),
                             rng.uniform(-0.5, 0.8, b), rng.uniform(-1, 1, b)])  # fmt: skip
    targets = np.concatenate([rng.uniform(-1, 1, (b, 1, 2)),
                              np.broadcast_to(GRID_TARGETS, (b, 25, 2))], 1)  # fmt: skip
    start = rng.uniform(-2.5, 2.5, (b, 1, n, 2))
    walk = rng.normal(0, 0.03, (b, h, n, 2)) + rng.uniform(-0.05, 0.05, (b, 1, n, 2))
    future = start + np.cumsum(walk, 1)
    spread = rng.uniform(0, 0.1, (b, h, n))
    rsum = np.full((b, n), 0.35)
    near = rng.random((b, n)) < 0.8
    hazards = rng.uniform(-2, 2, (b, m, 2))
    near_h = rng.random((b, m)) < 0.8
    decay = float(np.exp(-0.04 / 0.18))
    args = (robot, np.ascontiguousarray(targets), np.ascontiguousarray(future), spread, True,
            rsum, near, hazards, near_h, 0.2, 50, 0.0, 0.04, decay, 12)  # fmt: skip
    switch, margin, hm = 12, 0.05, 0.05
    out, haz, ends = _clearances(*args, switch, np.ascontiguousarray(GRID_TARGETS), margin, hm)
    want_out, want_haz = _search_without_cuts(args, switch, GRID_TARGETS, margin, hm)
    np.testing.assert_array_equal(out, want_out)
    np.testing.assert_array_equal(haz, want_haz)
    held, held_haz, ends0 = _clearances(*args, 0, np.ascontiguousarray(GRID_TARGETS), margin, hm)
    np.testing.assert_array_equal(ends, ends0)  # the match-horizon poses do not depend on it
    searched = (held.min(axis=-1) < margin) & (held_haz >= hm)
    assert searched.sum() >= 10  # the scene exercises the search (and its cuts)
