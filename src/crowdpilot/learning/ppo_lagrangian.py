"""PPO-Lagrangian on top of Stable-Baselines3's PPO: a cost critic and a multiplier lambda.

Constrained problem: maximise the expected return subject to ``E[episode cost] <= d``
(``cost_limit``, in the units of the episode sum of the per-step cost indicator
``info["cost"]``, e.g. 1.0 = one step of contact per episode).

One iteration of :class:`PPOLagrangian` (OmniSafe's order):

1. collect a rollout with SB3's ``collect_rollouts`` (the env is tapped to record the per-step
   costs: ``env.step_costs`` if the VecEnv has it, else ``info["cost"]``; and the costs of the
   episodes that *completed* in the rollout, from ``info["episode"]["cost"]``);
2. update lambda **once** from ``J_C`` = the mean cost of the completed episodes (no update when
   none completed): plain projected gradient ascent :class:`LagrangeMultiplier`
   ``lambda <- max(0, lambda + lr * (J_C - d))`` or the PID Lagrangian of Stooke, Achiam & Abbeel
   (2020) :class:`PIDLagrangian`;
3. cost advantages ``A_C`` by GAE from a separate cost critic (an MLP with its own Adam),
   bootstrapped on time-limit truncation like SB3 does for rewards;
4. the PPO surrogate uses ``A = (A_R - lambda A_C) / (1 + lambda)`` with ``A_R`` and ``A_C``
   standardised separately over the rollout first (``normalize_advantage``), the *new* lambda;
5. SB3's ``PPO.train`` (policy + reward critic, unchanged), then the cost critic is fitted to
   the cost returns for ``n_epochs`` epochs of ``batch_size`` minibatches.

The multiplier state lives on the model, so ``save``/``load`` (SB3's zip) keeps it; the cost
critic and its optimiser are saved as torch state dicts beside the policy's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn
from torch import nn

LAGRANGIANS = ("plain", "pid")


@dataclass
class LagrangeMultiplier:
    """Plain projected gradient ascent on lambda.

    Attributes:
        value: Current lambda (>= 0).
        lr: Step size per unit of constraint violation (lambda per episode-cost unit).
        upper: Upper clip of lambda (``None``: none).
    """

    value: float = 0.0
    lr: float = 0.05
    upper: float | None = None

    def __post_init__(self) -> None:
        """Validate the fields."""
        if self.value < 0:
            raise ValueError(f"value (initial lambda) must be >= 0, got {self.value}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")

    def update(self, episode_cost: float, cost_limit: float) -> float:
        """``lambda <- clip(lambda + lr * (episode_cost - cost_limit), 0, upper)``; returns it."""
        v = max(0.0, self.value + self.lr * (float(episode_cost) - float(cost_limit)))
        if self.upper is not None:
            v = min(v, self.upper)
        self.value = v
        return v


@dataclass
class PIDLagrangian:
    """PID Lagrangian multiplier (Stooke, Achiam & Abbeel 2020; OmniSafe's form).

    ``e = J_C - d``; ``I <- max(0, I + ki e)`` (starts at the initial lambda); the P term uses
    an EMA of ``e`` (``alpha_p``), the D term the positive increase of an EMA of ``J_C``
    (``alpha_d``) over the value ``d_delay`` updates earlier;
    ``lambda = clip(kp P + I + kd D, 0, penalty_max)``. With ``kp = kd = 0`` this is
    :class:`LagrangeMultiplier` with ``lr = ki``.

    Attributes:
        value: Current lambda (>= 0); also the integral's start value.
        kp: Proportional gain.
        ki: Integral gain.
        kd: Derivative gain.
        d_delay: Updates between the two costs of the derivative term.
        alpha_p: EMA factor of the error (0 = no smoothing).
        alpha_d: EMA factor of the cost for the derivative.
        penalty_max: Upper clip of lambda.
    """

    value: float = 0.0
    kp: float = 0.1
    ki: float = 0.01
    kd: float = 0.01
    d_delay: int = 10
    alpha_p: float = 0.95
    alpha_d: float = 0.95
    penalty_max: float = 100.0
    integral: float = field(default=-1.0)
    p_ema: float = 0.0
    d_ema: float | None = None
    history: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        """Validate the gains; start the integral at the initial lambda."""
        for name in ("kp", "ki", "kd", "value"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.d_delay < 1:
            raise ValueError(f"d_delay must be >= 1, got {self.d_delay}")
        if not (0 <= self.alpha_p < 1 and 0 <= self.alpha_d < 1):
            raise ValueError("alpha_p and alpha_d must be in [0, 1)")
        if self.integral < 0:
            self.integral = float(self.value)

    def update(self, episode_cost: float, cost_limit: float) -> float:
        """One PID step from the measured mean episode cost; returns the new lambda."""
        jc = float(episode_cost)
        err = jc - float(cost_limit)
        self.integral = max(0.0, self.integral + self.ki * err)
        self.p_ema = self.alpha_p * self.p_ema + (1 - self.alpha_p) * err
        self.d_ema = (
            jc if self.d_ema is None else self.alpha_d * self.d_ema + (1 - self.alpha_d) * jc
        )
        past = self.history[0] if self.history else self.d_ema
        deriv = max(0.0, self.d_ema - past)
        self.history.append(self.d_ema)
        if len(self.history) > self.d_delay:
            self.history.pop(0)
        v = self.kp * self.p_ema + self.integral + self.kd * deriv
        self.value = float(min(max(0.0, v), self.penalty_max))
        return self.value


def make_multiplier(kind: str, init: float, lr: float, **pid: Any) -> Any:
    """``"plain"`` -> :class:`LagrangeMultiplier`, ``"pid"`` -> :class:`PIDLagrangian`."""
    if kind == "plain":
        return LagrangeMultiplier(value=init, lr=lr)
    if kind == "pid":
        return PIDLagrangian(value=init, **pid)
    raise ValueError(f"lagrangian must be one of {LAGRANGIANS}, got {kind!r}")


class _CostTap(VecEnvWrapper):
    """Forwards everything; after each step hands ``(venv, dones, infos)`` to ``sink``."""

    def __init__(self, venv: VecEnv, sink: Callable[[VecEnv, np.ndarray, list[Any]], None]):
        super().__init__(venv)
        self._sink = sink

    def reset(self) -> VecEnvObs:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rew, dones, infos = self.venv.step_wait()
        self._sink(self.venv, dones, infos)
        return obs, rew, dones, infos


def _mlp(n_in: int, arch: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in arch:
        layers += [nn.Linear(n_in, width), nn.Tanh()]
        n_in = width
    layers.append(nn.Linear(n_in, 1))
    return nn.Sequential(*layers)


class PPOLagrangian(PPO):
    """SB3 PPO with a cost critic and a Lagrange multiplier (see the module docstring).

    Args:
        policy: SB3 policy (``"MlpPolicy"``).
        env: The training VecEnv (per-step costs from ``env.step_costs`` or ``info["cost"]``).
        cost_limit: Limit ``d`` on the expected episode cost (episode sum of 0/1 costs).
        lagrangian: ``"plain"`` (gradient ascent) or ``"pid"``.
        lambda_init: Initial lambda (>= 0).
        lambda_lr: Step size of the plain update.
        pid_kp: PID proportional gain.
        pid_ki: PID integral gain.
        pid_kd: PID derivative gain.
        pid_d_delay: PID derivative delay, updates.
        cost_gamma: Discount of the cost returns.
        cost_gae_lambda: GAE lambda of the cost advantages.
        cost_vf_lr: Adam learning rate of the cost critic.
        cost_net_arch: Hidden widths of the cost critic (tanh).
        normalize_advantage: Standardise ``A_R`` and ``A_C`` separately before combining.
        **kwargs: Everything else of :class:`stable_baselines3.PPO`.
    """

    def __init__(
        self,
        policy: Any,
        env: Any,
        cost_limit: float = 1.0,
        lagrangian: str = "plain",
        lambda_init: float = 0.0,
        lambda_lr: float = 0.05,
        pid_kp: float = 0.1,
        pid_ki: float = 0.01,
        pid_kd: float = 0.01,
        pid_d_delay: int = 10,
        cost_gamma: float = 0.99,
        cost_gae_lambda: float = 0.95,
        cost_vf_lr: float = 1e-3,
        cost_net_arch: tuple[int, ...] = (64, 64),
        normalize_advantage: bool = True,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if cost_limit < 0:
            raise ValueError(f"cost_limit must be >= 0, got {cost_limit}")
        self.cost_limit = float(cost_limit)
        self.lagrangian = lagrangian
        pid = {"kp": pid_kp, "ki": pid_ki, "kd": pid_kd, "d_delay": pid_d_delay}
        self.multiplier = make_multiplier(lagrangian, lambda_init, lambda_lr, **pid)
        self.cost_gamma = float(cost_gamma)
        self.cost_gae_lambda = float(cost_gae_lambda)
        self.cost_vf_lr = float(cost_vf_lr)
        self.cost_net_arch = tuple(int(w) for w in cost_net_arch)
        self.standardize_advantages = bool(normalize_advantage)
        self.last_episode_cost: float | None = None
        self._costs = np.zeros((0, 0), dtype=np.float32)
        self._trunc: list[tuple[int, int, np.ndarray]] = []
        self._ep_costs: list[float] = []
        self._t = 0
        super().__init__(
            policy, env, normalize_advantage=False, _init_setup_model=_init_setup_model, **kwargs
        )

    @property
    def lagrange_multiplier(self) -> float:
        """The current lambda."""
        return float(self.multiplier.value)

    def _setup_model(self) -> None:
        super()._setup_model()
        n_in = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        self.cost_critic = _mlp(n_in, self.cost_net_arch).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(), lr=self.cost_vf_lr)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        names, other = super()._get_torch_save_params()
        return [*names, "cost_critic", "cost_optimizer"], other

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "cost_critic",
            "cost_optimizer",
            "_costs",
            "_trunc",
            "_ep_costs",
            "_t",
        ]

    # -- rollout -----------------------------------------------------------------------------

    def _record(self, venv: VecEnv, dones: np.ndarray, infos: list[Any]) -> None:
        costs = getattr(venv, "step_costs", None)
        if costs is None:
            costs = np.array([float(i.get("cost", 0.0)) for i in infos])
        t = self._t
        if t < len(self._costs):
            self._costs[t] = costs
        for i in np.flatnonzero(dones):
            info = infos[i]
            ep = info.get("episode")
            if ep is not None and "cost" in ep:
                self._ep_costs.append(float(ep["cost"]))
            if info.get("TimeLimit.truncated", False) and "terminal_observation" in info:
                self._trunc.append((t, int(i), np.asarray(info["terminal_observation"])))
        self._t = t + 1

    def collect_rollouts(
        self, env: VecEnv, callback: Any, rollout_buffer: Any, n_rollout_steps: int
    ) -> bool:
        """SB3's rollout collection with the env tapped for per-step and episode costs."""
        self._costs = np.zeros((n_rollout_steps, env.num_envs), dtype=np.float32)
        self._trunc = []
        self._ep_costs = []
        self._t = 0
        return super().collect_rollouts(
            _CostTap(env, self._record), callback, rollout_buffer, n_rollout_steps
        )

    # -- update ------------------------------------------------------------------------------

    def _cost_values(self, obs: np.ndarray) -> np.ndarray:
        with th.no_grad():
            x = th.as_tensor(obs, dtype=th.float32, device=self.device)
            return self.cost_critic(x.reshape(len(x), -1)).squeeze(-1).cpu().numpy()

    def _cost_gae(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        buf = self.rollout_buffer
        n, b = buf.buffer_size, buf.n_envs
        obs = np.asarray(buf.observations).reshape(n * b, -1).copy()
        values = self._cost_values(obs).reshape(n, b)
        costs = self._costs.astype(np.float64)
        if self._trunc:
            term = np.stack([o.reshape(-1) for _, _, o in self._trunc])
            tv = self._cost_values(term)
            for (t, i, _), v in zip(self._trunc, tv, strict=True):
                costs[t, i] += self.cost_gamma * v
        last = self._cost_values(np.asarray(self._last_obs).reshape(b, -1))
        dones = np.asarray(self._last_episode_starts, dtype=np.float64)
        starts = np.asarray(buf.episode_starts, dtype=np.float64)
        adv = np.zeros((n, b))
        gae = np.zeros(b)
        for t in reversed(range(n)):
            if t == n - 1:
                nnt, nv = 1.0 - dones, last
            else:
                nnt, nv = 1.0 - starts[t + 1], values[t + 1]
            delta = costs[t] + self.cost_gamma * nv * nnt - values[t]
            gae = delta + self.cost_gamma * self.cost_gae_lambda * nnt * gae
            adv[t] = gae
        return obs, adv, adv + values

    def train(self) -> None:
        """Update lambda, combine advantages, run PPO's update, fit the cost critic."""
        if self._ep_costs:
            self.last_episode_cost = float(np.mean(self._ep_costs))
            self.multiplier.update(self.last_episode_cost, self.cost_limit)
        lam = self.lagrange_multiplier
        obs, adv_c, ret_c = self._cost_gae()
        buf = self.rollout_buffer
        adv_r = np.asarray(buf.advantages, dtype=np.float64)
        if self.standardize_advantages:
            adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
            adv_cn = (adv_c - adv_c.mean()) / (adv_c.std() + 1e-8)
        else:
            adv_cn = adv_c
        buf.advantages[:] = ((adv_r - lam * adv_cn) / (1.0 + lam)).astype(buf.advantages.dtype)
        super().train()
        loss = self._fit_cost_critic(obs, ret_c.reshape(-1))
        self.logger.record("safe/lambda", lam)
        self.logger.record("safe/cost_value_loss", loss)
        if self.last_episode_cost is not None:
            self.logger.record("safe/ep_cost", self.last_episode_cost)

    def _fit_cost_critic(self, obs: np.ndarray, returns: np.ndarray) -> float:
        x = th.as_tensor(obs, dtype=th.float32, device=self.device)
        y = th.as_tensor(returns, dtype=th.float32, device=self.device)
        n = len(x)
        bs = min(int(self.batch_size), n)
        losses = []
        gen = th.Generator().manual_seed(int(self.num_timesteps))
        for _ in range(self.n_epochs):
            perm = th.randperm(n, generator=gen)
            for s in range(0, n, bs):
                idx = perm[s : s + bs]
                pred = self.cost_critic(x[idx]).squeeze(-1)
                loss = nn.functional.mse_loss(pred, y[idx])
                self.cost_optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(self.cost_critic.parameters(), self.max_grad_norm)
                self.cost_optimizer.step()
                losses.append(float(loss.detach()))
        return float(np.mean(losses)) if losses else 0.0
