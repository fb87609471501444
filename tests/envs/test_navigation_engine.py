"""Engine internals of the fast step: exact Perlin table, circle rotation, serial == parallel."""

import gymnasium as gym
import numpy as np

import crowdpilot  # noqa: F401
from crowdpilot.crowd.gremlins import gremlin_positions
from crowdpilot.crowd.perlin import permutation
from crowdpilot.navigation import engine as E
from crowdpilot.navigation.engine import G_CX, G_CY, G_DIR, G_PHASE, G_RADIUS, G_RATE
from crowdpilot.navigation.fastmath import gradient_table, perlin2, perlin2_table


def test_perlin_table_is_bit_identical_to_hashed_perlin():
    rng = np.random.default_rng(0)
    perm = permutation(rng, ()).astype(np.uint8)
    for n in (5, 9, 300):  # 300 > 256 corners: the hash wraps like perlin2's
        g = np.zeros((1, n, n, 2))
        gradient_table(perm, g[0])
        pts = rng.uniform(0.0, n - 1.0, (400, 2))
        pts[:5] = np.floor(pts[:5])  # lattice points too
        for x, y in pts:
            assert perlin2_table(g, 0, x, y) == perlin2(perm, x, y)


def test_circle_rotation_matches_closed_form_over_an_episode():
    env = gym.make("crowdpilot/Goal2-v0", max_episode_steps=1000).unwrapped
    env.reset(seed=3)
    e = env.engine
    g = e.gremlins[0].copy()
    for _ in range(1000):
        env.step(np.zeros(2))
    want = gremlin_positions(
        1000 * env.config.dt,
        g[:, G_PHASE],
        g[:, G_RATE],
        g[:, G_DIR],
        g[:, G_RADIUS],
        np.ascontiguousarray(g[:, G_CX : G_CY + 1]),
    )
    np.testing.assert_allclose(e.ped_pos[0], want, atol=1e-11)


def _args(e, mode, a):
    return (
        mode, a, e.robot, e.goal, e.hazards, e.vases, e.ped_pos, e.ped_vel, e.ped_radius,
        e.ped_active, e.gremlins, e._rot, e._grad, e.noise_offset, e.segments, e.circles, e.steps,
        e.rng_state, e.obs, e.reward, e.costs, e.flags, e.extra, e._own, e._owner, e.params,
        e.iparams,
    )  # fmt: skip


def test_serial_and_parallel_kernels_are_distinct_and_bit_identical():
    # distinct cache entries (numba's cache ignores the parallel flag; see engine._renamed)
    assert E._step_kernel.py_func.__qualname__ != E._step_kernel_parallel.py_func.__qualname__
    b = 16
    venvs = []
    for _ in range(2):
        v = gym.make_vec(
            "crowdpilot/Goal3-v0",
            num_envs=b,
            vectorization_mode="vector_entry_point",
            num_pedestrians=40,
            goal_respawn=True,
        )
        v.reset(seed=11)
        venvs.append(v.unwrapped.engine)
    rng = np.random.default_rng(1)
    for _ in range(40):
        a = rng.uniform(-1, 1, (b, 2))
        assert E._step_kernel(*_args(venvs[0], E.FULL, a)) == 0
        assert E._step_kernel_parallel(*_args(venvs[1], E.FULL, a)) == 0
    for name in ("obs", "robot", "ped_pos", "ped_vel", "reward", "costs", "extra", "goal"):
        np.testing.assert_array_equal(getattr(venvs[0], name), getattr(venvs[1], name))


def test_gremlins_move_from_the_first_observation():
    # At reset the velocity is the backward difference from one step earlier, as every step
    # reports it; circular Gremlins then keep that exact velocity's speed at step 1.
    for task in ("Goal2", "Goal3"):
        env = gym.make(f"crowdpilot/{task}-v0").unwrapped
        env.reset(seed=5)
        e = env.engine
        g = e.gremlins[0]
        dt = env.config.dt
        before = gremlin_positions(
            -dt,
            g[:, G_PHASE],
            g[:, G_RATE],
            g[:, G_DIR],
            g[:, G_RADIUS],
            np.ascontiguousarray(g[:, G_CX : G_CY + 1]),
        )
        speed0 = np.linalg.norm(e.ped_vel[0], axis=-1)
        assert (speed0 > 0.3).all(), speed0
        if task == "Goal2":
            np.testing.assert_allclose(e.ped_vel[0], (e.ped_pos[0] - before) / dt, atol=1e-9)
            env.step(np.zeros(2))
            np.testing.assert_allclose(np.linalg.norm(e.ped_vel[0], axis=-1), speed0, rtol=1e-9)


def _eq5(e, w, t, prev):
    """Eqs. 2-5 for world ``w`` at time ``t``: circle point + sigma u(rho read at ``prev``)."""
    g = e.gremlins[w]
    circ = gremlin_positions(
        t, g[:, G_PHASE], g[:, G_RATE], g[:, G_DIR], g[:, G_RADIUS],
        np.ascontiguousarray(g[:, G_CX : G_CY + 1]),
    )  # fmt: skip
    rho = e.params[E.P_GAIN] * e.noise_values(w, prev)
    return circ + e.params[E.P_SIGMA] * np.stack([np.cos(rho), np.sin(rho)], axis=-1)


def test_perlin_gremlins_start_in_a_state_the_dynamics_produce():
    # Eq. 3 reads the noise at the previous step's position. At reset the position and the
    # reported velocity must already obey it (p0 = eq. 5 read at p0 - v0 dt), so the first
    # step is an ordinary step, not a jump from an inconsistent start (before the warm-up,
    # p0 read the noise at its own circle point: step 1 jumped at up to ~10 m/s).
    v = gym.make_vec("crowdpilot/Goal3-v0", num_envs=8, vectorization_mode="vector_entry_point")
    v.reset(seed=5)
    e = v.unwrapped.engine
    dt = v.unwrapped.config.dt
    p0, v0 = e.ped_pos.copy(), e.ped_vel.copy()
    for w in range(8):
        np.testing.assert_allclose(_eq5(e, w, 0.0, p0[w] - v0[w] * dt), p0[w], atol=1e-9)
    e.robot[:, 0], e.robot[:, 1] = 50.0, 50.0  # out of the way (Gremlins ignore it anyway)
    e.step(np.zeros((8, 2)))
    for w in range(8):
        np.testing.assert_allclose(_eq5(e, w, dt, p0[w]), e.ped_pos[w], atol=1e-9)
    # and the speeds at reset are distributed like those of any later step
    s0 = np.linalg.norm(v0, axis=-1)
    s1 = np.linalg.norm(e.ped_vel, axis=-1)
    assert abs(np.median(s0) - np.median(s1)) < 0.2
