"""The space-time planner and the online circle identifier (crowdpilot.navigation.planner)."""

import json
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.crowd.gremlin_fit import CircleIdentifier, circles_from_points
from crowdpilot.navigation.env import NavigationVectorEnv
from crowdpilot.navigation.planner import (
    PRIMITIVE_SETS,
    PRIMITIVES,
    PlannerConfig,
    SpaceTimePlanner,
    _space_time_value,
    contact_probability,
    evaluate_planner,
    exact_future,
)

DT = 0.04


@pytest.fixture
def watch(watch_gremlins):
    def errors(task, steps):
        e, idf = watch_gremlins(task, steps, seed=5, worlds=6, final=False)
        return _errors(e, idf)

    return errors


def _errors(e, idf):
    times = (e.steps * DT)[:, None] + np.array([0.0, 1.0, 2.0])[None]
    pts, rms = idf.predict(times)
    return np.linalg.norm(pts - e.circle_points(times), axis=-1), rms


def test_identifier_recovers_plain_circles_exactly(watch):
    err, rms = watch("Goal2", 25)
    assert err.max() < 1e-6
    assert rms.max() < 1e-6


def test_identifier_recovers_perlin_gremlins_circles(watch):
    # |offset| = sigma exactly, so the true circle has zero residual: most fits are exact.
    err, rms = watch("Goal3", 75)
    exact = err.max(axis=1) < 1e-4  # (B, N)
    assert exact.mean() > 0.85
    assert (rms[exact] < 0.02).all()


def test_only_the_true_centre_stays_plausible_on_plain_circles():
    v = NavigationVectorEnv(num_envs=4, task="Goal2")
    v.reset(seed=2)
    e = v.engine
    idf = CircleIdentifier.for_task(e.config, 4, e.ped_pos.shape[1])
    for _ in range(50):
        idf.observe(e.ped_pos, e.steps * DT)
        e.robot[:, 0] = 50.0
        e.step(np.zeros((4, 2)))
    times = (e.steps * DT)[:, None] + np.array([0.5, 1.0])[None]
    pts, plausible = idf.predict_hypotheses(times, 0.02)
    assert (plausible.sum(-1) == 1).all()
    best = np.take_along_axis(pts, plausible.argmax(-1)[:, None, :, None, None], axis=3)[:, :, :, 0]
    assert np.abs(best - e.circle_points(times)).max() < 1e-6


def test_contact_probability_known_values():
    assert contact_probability(0.9**2, 0.5, 0.2) == 0.0  # beyond reach + spread
    assert contact_probability(0.25**2, 0.5, 0.2) == 1.0  # inside reach - spread
    # d^2 + s^2 = reach^2: the offsets that reach span exactly half the circle
    assert contact_probability(0.5**2 - 0.2**2, 0.5, 0.2) == pytest.approx(0.5)
    assert contact_probability(0.3**2, 0.5, 0.0) == 1.0
    assert contact_probability(0.6**2, 0.5, 0.0) == 0.0
    for spread in (0.0, 0.2):  # an inactive Gremlin (reach -inf) or a NaN reach never touches
        assert contact_probability(0.0, -np.inf, spread) == 0.0
        assert contact_probability(0.01, np.nan, spread) == 0.0


@settings(max_examples=30, deadline=None)
@given(d=st.floats(0.05, 1.0), reach=st.floats(0.25, 0.6), spread=st.floats(0.01, 0.24))
def test_contact_probability_matches_random_offsets(d, reach, spread):
    angles = np.linspace(0.0, 2.0 * np.pi, 20_001)[:-1]
    offsets = spread * np.stack([np.cos(angles), np.sin(angles)], 1)
    hit = np.linalg.norm(np.array([d, 0.0]) - offsets, axis=1) < reach
    assert contact_probability(d * d, reach, spread) == pytest.approx(hit.mean(), abs=2e-3)


def test_smoothness_identifies_a_circle_with_a_steady_offset_from_two_samples():
    # a Gremlin on the (1.5, -1.5) circle, r = 1.8 m, 0.8 rad/s, offset fixed at 0.2 m: with
    # the smoothness residuals its parameters are the only zero of the fit's residual
    c, r, a, om = np.array([1.5, -1.5]), 1.8, 0.3, 0.8
    off = 0.2 * np.array([np.cos(2.0), np.sin(2.0)])
    t = np.array([0.0, DT])
    pts = c + r * np.stack([np.cos(a + om * t), np.sin(a + om * t)], -1) + off
    idf = CircleIdentifier(1, 1, sigma=0.2, smooth=2.0, smooth_samples=3, iterations=50)
    for k in range(2):
        idf.observe(pts[k][None, None], t[k : k + 1])
    rms, params = idf.fit_all()
    assert rms[0, 0, 1] < 1e-9
    np.testing.assert_allclose(params[0, 0, 1], [r, a, om], atol=1e-6)
    assert rms[0, 0].argmin() == 1


def _watch_pair(task, steps, **warm_options):
    """A warm-starting and a refit-everything identifier fed the same Gremlins."""
    v = NavigationVectorEnv(num_envs=4, task=task)
    v.reset(seed=3)
    e = v.engine
    n = e.ped_pos.shape[1]
    warm = CircleIdentifier.for_task(e.config, 4, n, **warm_options)
    cold = CircleIdentifier.for_task(e.config, 4, n, exact_tolerance=0.0)
    for _ in range(steps):
        for idf in (warm, cold):
            idf.observe(e.ped_pos, e.steps * DT)
        warm.fit_all(), cold.fit_all()
        e.robot[:, 0] = 50.0
        e.step(np.zeros((4, 2)))
    return e, warm, cold


@pytest.mark.parametrize("task", ["Goal2", "Goal3"])
def test_warm_start_keeps_exact_fits_and_predicts_like_a_refit(task):
    e, warm, cold = _watch_pair(task, 60)
    times = (e.steps * DT)[:, None] + np.array([0.0, 1.0, 2.0])[None]
    (pw, rw), (pc, rc) = warm.predict(times), cold.predict(times)
    exact = (rc < 1e-6) & (rw < 1e-6)
    assert exact.mean() > 0.8
    # the kept fits are exact on the present history and predict the refit's circle points
    assert np.linalg.norm(pw - pc, axis=-1).max(axis=1)[exact].max() < 1e-3
    assert np.abs(pw - e.circle_points(times)).max(axis=(1, 3))[exact].max() < 1e-3
    assert (warm.fit()[0] == cold.fit()[0])[exact].all()
    assert warm.kept_fraction > 0.5 and cold.kept_fraction == 0.0  # and it saved the refits


def test_warm_start_refits_after_a_reset_and_every_refit_every_observations():
    v = NavigationVectorEnv(num_envs=2, task="Goal2")
    v.reset(seed=4)
    e = v.engine
    idf = CircleIdentifier.for_task(e.config, 2, e.ped_pos.shape[1], refit_every=10)
    full = []
    for k in range(60):
        idf.observe(e.ped_pos, e.steps * DT)
        idf.fit_all()
        full.append(idf._since_full.copy())
        if k == 40:
            idf.reset(np.array([True, False]))
        e.robot[:, 0] = 50.0
        e.step(np.zeros((2, 2)))
    since = np.array(full)
    # refitted every observation while the history is short, then every 10
    assert (since[:24] == 0).all() and since[24:40].max() == 9 and (since[24:40] == 0).any()
    assert (since[41:60, 0] == 0).all() and since[41:, 1].max() == 9
    with pytest.raises(ValueError, match="warm_history"):
        CircleIdentifier(1, 1, warm_history=1)
    with pytest.raises(ValueError, match="exact_tolerance"):
        CircleIdentifier(1, 1, exact_tolerance=float("nan"))
    with pytest.raises(ValueError, match="refit_every"):
        CircleIdentifier(1, 1, refit_every=0)


def test_identifier_rejects_bad_positions():
    idf = CircleIdentifier(2, 3)
    with pytest.raises(ValueError, match="NaN"):
        idf.observe(np.full((2, 3, 2), np.nan), np.zeros(2))
    with pytest.raises(ValueError, match="positions must be"):
        idf.observe(np.zeros((2, 4, 2)), np.zeros(2))


def test_identifier_observes_only_the_masked_worlds():
    rng = np.random.default_rng(0)
    full, masked = CircleIdentifier(2, 3), CircleIdentifier(2, 3)
    for k in range(5):
        pos = rng.normal(size=(2, 3, 2))
        full.observe(pos, np.full(2, 0.04 * k))
        masked.observe(pos, np.full(2, 0.04 * k))
    extra = rng.normal(size=(2, 3, 2))
    masked.observe(extra, np.full(2, 0.2), worlds=np.array([False, True]))
    assert masked.count.tolist() == [5, 6]
    np.testing.assert_array_equal(masked.positions[:, 0], full.positions[:, 0])
    np.testing.assert_array_equal(masked.positions[-1, 1], extra[1])
    np.testing.assert_array_equal(masked.positions[:-1, 1], full.positions[1:, 1])


def test_first_plan_knows_the_circles_from_the_reported_velocities():
    v = NavigationVectorEnv(num_envs=3, task="Goal2")
    v.reset(seed=4)
    e = v.engine
    times = (e.steps[:, None] + np.arange(1, 30)[None]) * DT
    for start, exact in ((False, False), (True, True)):
        planner = SpaceTimePlanner(PlannerConfig(beam=8, layers=2, start_from_velocity=start))
        planner.filter_engine(e)
        assert planner.identifier.count.tolist() == [2 if start else 1] * 3
        pts, _ = planner.identifier.predict(times)
        err = np.linalg.norm(pts - e.circle_points(times), axis=-1).max()
        assert (err < 1e-6) == exact


def test_value_of_an_open_lattice_is_the_cell_count_to_the_goal():
    cell = 0.785 * DT * 3 / np.sqrt(2.0)
    rob = np.zeros((1, 9))
    goal = np.array([[2.0, 0.0]])
    empty = np.zeros((1, 120, 0, 2))
    value, origin = _space_time_value(
        np.ones(1, bool), rob, goal, 0.3, empty, np.zeros((1, 0)), np.zeros((1, 0), bool),
        np.zeros((1, 0, 2)), 0.2, cell, 4.5, 3, 40, 1000.0, np.zeros((1, 120, 0)), False,
    )  # fmt: skip
    i = int((0.0 - origin[0, 0]) / cell)
    steps_needed = (2.0 - 0.3) / cell
    assert abs(value[0, 0, i, i] - steps_needed) <= 1.5
    # a wall of standing Gremlins across the straight line (x = 1 m, |y| <= 1.5 m) makes the
    # way longer (around its end) but not impassable
    ys = np.linspace(-1.5, 1.5, 11)
    blocker = np.zeros((1, 120, ys.size, 2))
    blocker[..., 0] = 1.0
    blocker[..., 1] = ys
    blocked, _ = _space_time_value(
        np.ones(1, bool), rob, goal, 0.3, blocker, np.full((1, ys.size), 0.2),
        np.ones((1, ys.size), bool),
        np.zeros((1, 0, 2)), 0.2, cell, 4.5, 3, 40, 1000.0, np.zeros((1, 120, ys.size)),
        False,
    )  # fmt: skip
    assert value[0, 0, i, i] + 3 < blocked[0, 0, i, i] < 1000.0


def test_crowd_terminal_charges_the_crossing_beyond_a_short_horizon():
    cell = 0.785 * DT * 3 / np.sqrt(2.0)
    rob = np.zeros((1, 9))
    goal = np.array([[2.0, 0.0]])
    ys = np.linspace(-1.5, 1.5, 11)
    wall = np.zeros((1, 15, ys.size, 2))  # standing Gremlins at x = 1 m for the whole horizon
    wall[..., 0] = 1.0
    wall[..., 1] = ys

    def value(layers, crowd, fut=wall):
        v, origin = _space_time_value(
            np.ones(1, bool), rob, goal, 0.3, fut, np.full((1, fut.shape[2]), 0.2),
            np.ones((1, fut.shape[2]), bool), np.zeros((1, 0, 2)), 0.2, cell, 4.5, 3,
            layers, 1000.0, np.zeros(fut.shape[:3]), crowd,
        )  # fmt: skip
        i = int((0.0 - origin[0, 0]) / cell)
        return v[0, 0, i, i]

    straight = (2.0 - 0.3) / (cell * np.sqrt(2.0))
    # five layers (0.6 s) do not reach the wall: the straight-line terminal ignores it
    assert abs(value(5, False) - straight) < 2.0
    # through the mean crowd the way goes around the wall's end, and never through it
    assert straight + 3 < value(5, True) < 1000.0
    # with nobody about both terminals agree with the straight line
    empty = np.zeros((1, 15, 0, 2))
    assert abs(value(5, True, empty) - value(5, False, empty)) < 1.5


def test_config_is_validated():
    with pytest.raises(ValueError, match="beam"):
        PlannerConfig(beam=0)
    with pytest.raises(ValueError, match="circles"):
        PlannerConfig(circles="guess")
    with pytest.raises(ValueError, match="spread_m"):
        PlannerConfig(spread_m=float("nan"))
    with pytest.raises(ValueError, match="field"):
        PlannerConfig(field="guess")
    with pytest.raises(ValueError, match="circles='true'"):
        PlannerConfig(field="true")
    with pytest.raises(ValueError, match="field_turn_per_m"):
        PlannerConfig(field_turn_per_m=-1.0)
    with pytest.raises(ValueError, match="hypothesis_tolerance_m"):
        PlannerConfig(hypothesis_tolerance_m=-0.1)
    with pytest.raises(ValueError, match="terminal"):
        PlannerConfig(terminal="cliff")
    with pytest.raises(ValueError, match="early_replan_steps"):
        PlannerConfig(early_replan_steps=-1)
    with pytest.raises(ValueError, match="smooth_weight"):
        PlannerConfig(smooth_weight=float("inf"))
    with pytest.raises(ValueError, match="smooth"):
        CircleIdentifier(1, 1, smooth=-1.0)
    with pytest.raises(ValueError, match="primitives"):
        PlannerConfig(primitives="all")
    with pytest.raises(ValueError, match="lattice_tolerance_rad"):
        PlannerConfig(lattice_tolerance_rad=0.0)
    with pytest.raises(ValueError, match="field_spread_until_s"):
        PlannerConfig(field_spread_until_s=float("nan"))


def test_grid_primitives_keep_the_basic_ones_under_their_indices():
    from crowdpilot.learning.cli import PLANNER_PRIMITIVES

    assert tuple(PRIMITIVE_SETS) == PLANNER_PRIMITIVES
    grid = PRIMITIVE_SETS["grid5"]
    np.testing.assert_array_equal(grid[: len(PRIMITIVES)], PRIMITIVES)
    assert grid.shape == (25, 2) and len({tuple(r) for r in grid.tolist()}) == 25
    levels = np.linspace(-1.0, 1.0, 5)
    assert np.isin(grid, levels).all()


def test_grid_primitives_plan_with_commands_of_their_set():
    v = NavigationVectorEnv(num_envs=2, task="Goal1")
    v.reset(seed=4)
    e = v.engine
    planner = SpaceTimePlanner(PlannerConfig(primitives="grid5", beam=16, layers=3))
    assert planner.primitives is PRIMITIVE_SETS["grid5"]
    used = set()
    for _ in range(60):
        cmd = planner.filter_engine(e)
        used |= {tuple(c) for c in cmd.tolist()}
        e.step(cmd)
    assert used <= {tuple(r) for r in PRIMITIVE_SETS["grid5"].tolist()}
    assert used - {tuple(r) for r in PRIMITIVES.tolist()}  # it uses commands beyond the basic


def test_planner_refuses_the_unicycle():
    v = NavigationVectorEnv(num_envs=1, task="Goal0", robot="unicycle")
    v.reset(seed=0)
    with pytest.raises(ValueError, match="Car"):
        SpaceTimePlanner().filter_engine(v.engine, np.zeros((1, 2)))


def test_planner_reaches_goals_around_hazards_deterministically():
    a = evaluate_planner("Goal1", episodes=6, seed=3, num_envs=6)
    b = evaluate_planner("Goal1", episodes=6, seed=3, num_envs=6)
    assert a["success_rate"] == b["success_rate"]
    assert a["cost_per_episode"] == b["cost_per_episode"]
    assert a["success_rate"] == 1.0
    assert a["cost_per_episode"] == 0.0
    assert a["planner"]["plans"] > 0
    assert a["intervention_rate"] is None and a["handover_rate_n"] == 0  # it drives itself


def test_planner_commands_do_not_depend_on_the_thread_count():
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here (NUMBA_NUM_THREADS): nothing to compare")

    def drive(threads):
        v = NavigationVectorEnv(num_envs=4, task="Goal3")
        v.reset(seed=2)
        e = v.engine
        planner = SpaceTimePlanner(PlannerConfig(beam=32, layers=4, value_layers=20))
        numba.set_num_threads(threads)
        try:
            out = []
            for _ in range(13):
                cmd = planner.filter_engine(e)
                out.append(cmd)
                e.step(cmd)
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        return np.array(out), planner.planned_contacts

    one, two = drive(1), drive(2)
    np.testing.assert_array_equal(one[0], two[0])
    assert one[1] == two[1]
    assert np.abs(one[0]).sum() > 0  # the robots were driven


def test_early_replanning_searches_every_step_then_every_primitive():
    counts = {}
    for early in (0, 4):
        v = NavigationVectorEnv(num_envs=2, task="Goal1")
        v.reset(seed=0)
        e = v.engine
        planner = SpaceTimePlanner(PlannerConfig(beam=8, layers=2, early_replan_steps=early))
        for _ in range(10):
            e.step(planner.filter_engine(e))
        counts[early] = planner.plans
    # steps 0 and 6 without; steps 0-3, then 6 steps after step 3 (step 9), with
    assert counts == {0: 2 * 2, 4: 2 * 5}


def test_planner_predicts_the_circles_it_identified():
    v = NavigationVectorEnv(num_envs=2, task="Goal2")
    v.reset(seed=1)
    e = v.engine
    planner = SpaceTimePlanner(PlannerConfig(beam=16, layers=3, value_layers=10))
    for _ in range(30):
        e.step(planner.filter_engine(e))
    fut = planner.predicted_positions(e)
    times = (e.steps[:, None] + np.arange(1, planner.horizon + 1)[None]) * DT
    # worlds that restarted recently have less history; every world has >= 2 observations
    young = e.steps < 2
    err = np.linalg.norm(fut - e.circle_points(times), axis=-1)
    assert err[~young].max() < 1e-6


def test_plan_cli_writes_the_metrics(tmp_path):
    out = tmp_path / "plan.json"
    proc = subprocess.run(
        [sys.executable, "-m", "crowdpilot.cli", "plan", "Goal0", "--episodes", "2",
         "--num-envs", "2", "--json", "--out", str(out), "--beam", "32",
         "--contact-weight", "50", "--naive-start", "--terminal", "crowd", "--field", "none",
         "--field-spread", "0.05", "--field-spread-until", "1", "--per-episode"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res == json.loads(out.read_text())
    for key in ("success_rate", "cost_per_episode", "episodes", "planner", "time_to_goal"):
        assert key in res
    assert res["task"] == "crowdpilot/Goal0-v0"
    assert res["planner"]["beam"] == 32
    assert res["planner"]["contact_weight"] == 50.0
    assert res["planner"]["early_replan_steps"] == 0
    assert res["planner"]["terminal"] == "crowd"
    assert not res["planner"]["start_from_velocity"]
    assert res["planner"]["field"] == "none"
    assert res["planner"]["field_spread_m"] == 0.05
    assert res["planner"]["field_spread_until_s"] == 1.0
    assert [r["seed"] for r in res["per_episode"]] == [10_000, 10_001]
    assert res["cost_per_episode"] == sum(r["cost_per_episode"] for r in res["per_episode"]) / 2
    assert sum(res["cost_by_second"]) == pytest.approx(res["cost_per_episode"])
    # the planner drives: no safety layer's rates, in the summary or in any episode
    assert res["intervention_rate"] is None and res["handover_rate"] is None
    assert all(r["intervention_rate"] is None for r in res["per_episode"])
    assert all(r["handover_rate"] is None for r in res["per_episode"])


def test_plan_cli_names_bad_planner_options():
    for flags, named in (
        (["--field", "true"], "circles='true'"),
        (["--field-spread-until", "-1"], "field_spread_until_s must be None or a time >= 0"),
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "crowdpilot.cli", "plan", "Goal3", "--episodes", "1", *flags],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert proc.returncode != 0
        assert named in proc.stderr


def _drive(task, config, steps, worlds=2, seed=4, **options):
    v = NavigationVectorEnv(num_envs=worlds, task=task, **options)
    v.reset(seed=seed)
    planner = SpaceTimePlanner(config)
    for _ in range(steps):
        v.engine.step(planner.filter_engine(v.engine))
    return v.engine, planner


def test_exact_future_diagnostic_is_the_engines_own_future():
    e, planner = _drive("Goal3", PlannerConfig(circles="true", field="true"), 3)
    fut, _, active, spread = planner.predicted_obstacles(e)
    assert (spread == 0).all() and active.all() and fut.shape[1] == planner.horizon
    short = planner.predicted_obstacles(e, steps=7)  # the shield's shorter look-ahead
    assert short[0].shape == (2, 7, fut.shape[2], 2) and np.array_equal(short[0], fut[:, :7])
    # step the engine itself and compare with what the planner was told
    for t in range(5):
        e.robot[:, 0] = 50.0
        e.step(np.zeros((2, 2)))
        assert np.abs(e.ped_pos - fut[:, t]).max() < 1e-9


def test_learned_field_narrows_the_mapped_gremlins_and_no_field_does_not():
    e, planner = _drive("Goal3", PlannerConfig(), 40)
    spread = planner.predicted_obstacles(e)[3]
    assert planner.field_map is not None and (planner.field_map.known_fraction() > 0).all()
    per_gremlin = spread[:, 0].reshape(2, -1, 4).min(-1)  # four hypothesis slots each
    assert (per_gremlin < 0.2).mean() > 0.6  # 1.6 s in, most are mapped one step ahead
    assert (spread <= 0.2).all()
    e, planner = _drive("Goal3", PlannerConfig(field="none"), 5)
    assert planner.field_map is None and (planner.predicted_obstacles(e)[3] == 0.2).all()
    e, planner = _drive("Goal2", PlannerConfig(), 5)  # no Perlin offsets on Goal2
    assert planner.field_map is None and (planner.predicted_obstacles(e)[3] == 0.0).all()


def test_field_spread_floor_widens_the_mapped_gremlins_while_it_lasts():
    config = PlannerConfig(field_spread_m=0.05, field_spread_until_s=1.0)
    e, planner = _drive("Goal3", config, 40)  # 1.6 s: the floor is over
    late = planner.predicted_obstacles(e)[3]
    planner.config = replace(config, field_spread_m=0.0)
    none = planner.predicted_obstacles(e)[3]
    planner.config = replace(config, field_spread_until_s=None)
    held = planner.predicted_obstacles(e)[3]
    assert np.array_equal(late, none)
    mapped = none < 0.2  # the unmapped keep sigma
    assert (none[mapped] < 0.05).any() and (held[mapped] >= 0.05).all()
    assert np.array_equal(held[~mapped], none[~mapped])
    assert np.array_equal(held[mapped], np.maximum(none[mapped], 0.05))
    # per world: each world's own episode time decides
    planner.config = config
    floor = planner._field_floor(SimpleNamespace(steps=np.array([24, 25])))
    assert floor.tolist() == [0.05, 0.0]  # 0.96 s and 1.00 s


def test_lattice_field_identifies_the_episodes_field_and_predicts_its_future():
    e, planner = _drive("Goal3", PlannerConfig(field="lattice"), 40)
    assert planner.lattice is not None and planner.lattice.exact.all()
    assert planner.describe()["lattice_fits"] >= 2
    times = planner._future_times(e)
    fut, err = planner._field_prediction(e, times)
    exact = err == 0.0
    assert exact[:, 24].mean() > 0.5  # 1 s ahead, predicted exactly for most Gremlins
    miss = np.linalg.norm(fut - exact_future(e, times), axis=-1)[exact]
    # exact up to the fitted circles (trusted within 5 mm RMS; most are exact to 1e-9 m)
    assert np.median(miss) < 1e-6 and miss.max() < 1e-3
    # with the field known, the circles follow in closed form from four circle points
    found = planner.identifier.known[0]
    assert found.mean() > 0.6
    circle, _ = planner.identifier.predict(times)
    truth = np.asarray(e.circle_points(times))
    assert np.linalg.norm(circle - truth, axis=-1).max(axis=1)[found].max() < 1e-4
    # a new episode forgets the field
    planner.lattice.reset(np.array([True, False]))
    assert not planner.lattice.exact[0] and planner.lattice.exact[1]


def test_lattice_is_fitted_between_plans_until_every_field_is_known():
    # one plan at step 0 (no samples yet), the next only at step 60: the field is found
    # from the samples of the steps between
    config = PlannerConfig(
        field="lattice", early_replan_steps=0, primitive_steps=60, beam=8, layers=1
    )
    e, planner = _drive("Goal3", config, 20, worlds=2, seed=30000, num_pedestrians=80)
    assert planner.plans == 2  # both worlds planned once
    assert planner.lattice is not None and planner.lattice.exact.all()
    fits = planner.lattice.fits
    for _ in range(5):  # every field known: no more fits between plans
        e.step(planner.filter_engine(e))
    assert planner.lattice.fits == fits


def test_lattice_is_found_from_the_first_exact_fits():
    # with 80 Gremlins the circle fits reach 5 samples at step 3; their field samples are
    # good to ~1e-4 rad, which the planner's lattice tolerance (1e-3 rad) accepts
    from crowdpilot.crowd.perlin_fit import wrap_angle

    config = PlannerConfig(beam=16, layers=2)
    e, planner = _drive("Goal3", config, 6, worlds=4, seed=30000, num_pedestrians=80)
    assert planner.lattice is not None and planner.lattice.exact.all()
    ang, known = planner.lattice.angles(e.ped_pos)
    assert known.mean() > 0.5
    assert np.abs(wrap_angle(ang - e.offset_angles(e.ped_pos)))[known].max() < 1e-3
    # the fit's own tolerance of 1e-5 rad would not have found them all yet
    strict = PlannerConfig(beam=16, layers=2, lattice_tolerance_rad=1e-5)
    _, slow = _drive("Goal3", strict, 6, worlds=4, seed=30000, num_pedestrians=80)
    assert slow.lattice is not None and not slow.lattice.exact.all()


def _circle_points(centre, r, a, omega, times):
    the = a + omega * times
    return np.asarray(centre) + r * np.stack([np.cos(the), np.sin(the)], -1)


def test_circles_from_exact_circle_points_known_answer_and_refusals():
    centres = np.array([[1.5, 1.5], [1.5, -1.5], [-1.5, 1.5], [-1.5, -1.5]])
    times = 1.0 + 0.04 * np.arange(4)
    # world 0: Gremlin 0 on centre 2, Gremlin 1 the same but 1 mm off, Gremlin 2 too fast,
    # Gremlin 3 with a point unknown
    pts = np.zeros((4, 1, 4, 2))
    pts[:, 0, 0] = _circle_points(centres[2], 1.7, 0.3, -0.6, times)
    pts[:, 0, 1] = pts[:, 0, 0] + np.array([[0.0, 0.0], [0.001, 0.0], [0.0, 0.0], [0.0, 0.0]])
    pts[:, 0, 2] = _circle_points(centres[0], 1.2, 0.0, 2.0, times)  # 2.4 m/s
    pts[:, 0, 3] = pts[:, 0, 0]
    valid = np.ones((4, 1, 4), bool)
    valid[1, 0, 3] = False
    found, centre, params = circles_from_points(
        pts, np.repeat(times[:, None], 1, 1), valid, centres, (1.0, 2.5), (0.75, 1.5)
    )
    assert found[0].tolist() == [True, False, False, False]
    assert centre[0, 0] == 2
    assert params[0, 0] == pytest.approx([1.7, 0.3, -0.6], abs=1e-9)
    with pytest.raises(ValueError, match="K >= 3"):
        circles_from_points(pts[:2], times[:2, None], valid[:2], centres, (1, 2.5), (0.75, 1.5))


def test_known_circles_override_the_fits_until_their_world_resets():
    idf = CircleIdentifier(2, 3)
    times = 0.04 * np.arange(6)
    for t in times:  # Gremlins standing still: no circle fits them
        idf.observe(np.zeros((2, 3, 2)) + 0.3, np.full(2, t))
    found = np.array([[True, False, False], [False, False, True]])
    centre = np.array([[1, 0, 0], [0, 0, 3]])
    params = np.zeros((2, 3, 3))
    params[0, 0], params[1, 2] = [1.4, 0.2, 0.7], [2.0, -1.0, -0.5]
    idf.set_known_circles(found, centre, params)
    best, x, rms = idf.fit()
    assert best[0, 0] == 1 and best[1, 2] == 3 and rms[found].max() == 0.0
    assert x[0, 0] == pytest.approx([1.4, 0.2, 0.7]) and x[1, 2] == pytest.approx([2.0, -1, -0.5])
    rms_c, _ = idf.fit_all()
    assert (rms_c[0, 0, [0, 2, 3]] == 10.0).all()  # the other centres are implausible
    pts, _ = idf.predict(np.array([[1.0], [1.0]]))
    assert pts[0, 0, 0] == pytest.approx(_circle_points([1.5, -1.5], 1.4, 0.2, 0.7, 1.0))
    idf.reset(np.array([True, False]))
    assert not idf.known[0][0].any() and idf.known[0][1, 2]
    with pytest.raises(ValueError, match="found and centre"):
        idf.set_known_circles(found[:1], centre, params)
