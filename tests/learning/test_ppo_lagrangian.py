import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from crowdpilot.learning.ppo_lagrangian import (
    LagrangeMultiplier,
    PIDLagrangian,
    PPOLagrangian,
)


class BanditVecEnv(VecEnv):
    """Two arms: action > 0 pays reward 1 and cost 1, else 0 and 0; episodes of ``horizon``."""

    def __init__(self, num_envs=8, horizon=10):
        super().__init__(
            num_envs,
            spaces.Box(-1.0, 1.0, (1,), np.float32),
            spaces.Box(-1.0, 1.0, (1,), np.float32),
        )
        self.horizon = horizon
        self.t = np.zeros(num_envs, dtype=int)
        self.ep_cost = np.zeros(num_envs)
        self.ep_ret = np.zeros(num_envs)
        self.step_costs = np.zeros(num_envs)
        self._a = np.zeros((num_envs, 1))

    def reset(self):
        self.t[:] = 0
        self.ep_cost[:] = 0
        self.ep_ret[:] = 0
        return np.zeros((self.num_envs, 1), np.float32)

    def step_async(self, actions):
        self._a = np.asarray(actions).reshape(self.num_envs, 1)

    def step_wait(self):
        arm = (self._a[:, 0] > 0).astype(float)
        self.step_costs = arm.copy()
        self.ep_cost += arm
        self.ep_ret += arm
        self.t += 1
        done = self.t >= self.horizon
        infos = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(done):
            infos[i] = {
                "terminal_observation": np.zeros(1, np.float32),
                "TimeLimit.truncated": True,
                "episode": {"r": self.ep_ret[i], "l": self.horizon, "cost": self.ep_cost[i]},
            }
            self.t[i] = 0
            self.ep_cost[i] = 0
            self.ep_ret[i] = 0
        return np.zeros((self.num_envs, 1), np.float32), arm.astype(np.float32), done, infos

    def close(self):
        pass

    def get_attr(self, name, indices=None):
        return [getattr(self, name)] * self.num_envs

    def set_attr(self, name, value, indices=None):
        setattr(self, name, value)

    def env_method(self, name, *args, indices=None, **kw):
        return [getattr(self, name)(*args, **kw)] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def test_plain_multiplier_up_down_and_clamped():
    m = LagrangeMultiplier(value=0.5, lr=0.1)
    assert m.update(3.0, 1.0) == pytest.approx(0.7)
    assert m.update(0.0, 1.0) == pytest.approx(0.6)
    for _ in range(20):
        m.update(0.0, 1.0)
    assert m.value == 0.0


def test_pid_without_p_and_d_equals_plain_update():
    rng = np.random.default_rng(0)
    pid = PIDLagrangian(value=0.3, kp=0.0, ki=0.05, kd=0.0)
    plain = LagrangeMultiplier(value=0.3, lr=0.05)
    for c in rng.uniform(0, 4, size=50):
        assert pid.update(c, 2.0) == pytest.approx(plain.update(c, 2.0))


def test_pid_derivative_damps_only_increases():
    a = PIDLagrangian(value=0.0, kp=0.0, ki=0.0, kd=1.0, d_delay=1, alpha_d=0.0)
    a.update(1.0, 5.0)
    assert a.update(3.0, 5.0) == pytest.approx(2.0)  # rising cost: D term 3 - 1
    assert a.update(0.0, 5.0) == 0.0  # falling cost: no negative D term


def _run(cost_limit, steps=8 * 64 * 3, **kw):
    model = PPOLagrangian(
        "MlpPolicy",
        BanditVecEnv(),
        cost_limit=cost_limit,
        lambda_init=1.0,
        lambda_lr=0.05,
        n_steps=64,
        batch_size=128,
        n_epochs=2,
        seed=0,
        device="cpu",
        **kw,
    )
    model.learn(steps)
    return model


def test_lambda_rises_when_cost_exceeds_limit_and_falls_otherwise():
    # A random Gaussian policy pulls arm 1 about half the time: ~5 cost per 10-step episode.
    high = _run(cost_limit=1.0)
    assert high.last_episode_cost > 1.0
    assert high.lagrange_multiplier > 1.0
    low = _run(cost_limit=9.5)  # a 10-step episode rarely exceeds 9.5
    assert low.last_episode_cost < 9.5
    assert low.lagrange_multiplier < 1.0
    pid = _run(cost_limit=1.0, lagrangian="pid", pid_ki=0.05)
    assert pid.lagrange_multiplier > 1.0


def test_save_load_keeps_multiplier_and_cost_critic(tmp_path):
    model = _run(cost_limit=1.0, steps=8 * 64)
    model.save(tmp_path / "m.zip")
    loaded = PPOLagrangian.load(tmp_path / "m.zip", env=BanditVecEnv(), device="cpu")
    assert loaded.lagrange_multiplier == model.lagrange_multiplier
    x = np.zeros((3, 1), np.float32)
    np.testing.assert_allclose(loaded._cost_values(x), model._cost_values(x))
    loaded.learn(8 * 64, reset_num_timesteps=False)
    assert loaded.num_timesteps == 2 * 8 * 64


@pytest.mark.slow
def test_bandit_cmdp_holds_the_limit_on_average_around_the_tie():
    # Arm 1 reward 1 cost 1; with d = 2.5 per 10 pulls the optimum pulls arm 1 a quarter of
    # the time, where both arms tie at lambda = 1. Plain gradient ascent on lambda does not
    # settle there: policy and multiplier circle the tie (pulls about 0.5-4 per episode,
    # lambda 0-2.7 with these rates), and what primal-dual methods promise is the time
    # average: the mean episode cost over the second half of training is the limit.
    from stable_baselines3.common.callbacks import BaseCallback

    class Trace(BaseCallback):
        def __init__(self):
            super().__init__()
            self.costs, self.lambdas = [], []

        def _on_step(self):
            return True

        def _on_rollout_end(self):
            if self.model.last_episode_cost is not None:
                self.costs.append(self.model.last_episode_cost)
                self.lambdas.append(self.model.lagrange_multiplier)

    trace = Trace()
    model = PPOLagrangian("MlpPolicy", BanditVecEnv(), cost_limit=2.5, lambda_init=1.0,
                          lambda_lr=0.05, n_steps=64, batch_size=128, n_epochs=2, seed=0,
                          device="cpu", ent_coef=0.0)  # fmt: skip
    model.learn(200_000, callback=trace)
    half = len(trace.costs) // 2
    assert np.mean(trace.costs[half:]) == pytest.approx(2.5, abs=0.4)
    late = np.asarray(trace.lambdas[half:])
    assert late.min() < 1.0 < late.max()  # the multiplier moves on both sides of the tie
    assert 0.5 < late.mean() < 2.0
