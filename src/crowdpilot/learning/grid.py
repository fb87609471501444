"""Train and evaluate agents on the discrete grid tasks (GridGoal0/1/2).

A run is a directory:

=================  ===============================================================
file               content
=================  ===============================================================
``config.json``    task id, algorithm, state encoding, reward mode, env kwargs,
                   hyper-parameters, seed (everything needed to rebuild the env)
``qtable.npz``     Q-table (``--algo qlearning``; see :mod:`.qlearning`)
``model.zip``      Stable-Baselines3 DQN (``--algo dqn``)
``curve.npz``      per-episode training return, success and length
``metrics.json``   training summary (episodes, wall time, last-1000 success, ...,
                   ``code_digest``: the code that trained it, :mod:`crowdpilot.provenance`)
``code.json``      digests of the code that trained the run (one more per resume by
                   other code; :func:`crowdpilot.provenance.stamp_run`)
``checkpoint.npz`` Q-learning checkpoint, written atomically every ``checkpoint_every``
                   episodes; ``resume=True`` continues from it (a finished run from
                   ``qtable.npz``, up to a larger ``episodes``; DQN cannot resume)
=================  ===============================================================

``evaluate_run`` plays the greedy policy for N seeded episodes and returns
``success_rate``, ``collision_rate`` (episodes with at least one collision),
``timeout_rate``, ``mean_steps_to_goal`` (successful episodes), ``mean_return``, ``episodes``,
``seed`` (of the first episode) and ``code_digest`` (the code that evaluated,
:func:`crowdpilot.provenance.code_digest`).

DQN sees the same information as the tabular state: ``cell`` as ``Discrete(W*H)`` (SB3
one-hot encodes it) and ``cell_heading_lidar`` factored as
``MultiDiscrete([W, H, 4, 2, 2, 2, 2])`` (x, y, heading, four near-obstacle bits), which SB3
one-hot encodes per component (52 inputs on 20 x 20) instead of 25,600.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from crowdpilot.cli import MAX_SEED
from crowdpilot.envs import resolve_env_id
from crowdpilot.envs.grid import ACTION_MODES, GridNavEnv, decode_state
from crowdpilot.files import read_json_object, write_atomic
from crowdpilot.learning.common import (
    check_resume_config,
    load_npz,
    save_model_atomic,
)
from crowdpilot.learning.qlearning import (
    QLearningConfig,
    QLearningResult,
    greedy_action,
    load_qtable,
    save_qtable,
    train_qlearning,
)
from crowdpilot.provenance import code_digest, stamp_run
from crowdpilot.values import is_int

ALGOS = ("qlearning", "dqn")
#: First seed of the DQN model-selection episodes (evaluation uses 10000+).
VALIDATION_SEED = 50_000
STATES = ("cell", "cell_lidar", "cell_heading_lidar", "goal_lidar_memory")
REWARDS = ("default", "sparse", "seed", "progress")


def _write_json(path: Path, data: Any) -> None:
    from crowdpilot.files import write_json_atomic

    write_json_atomic(path, data)


class FactoredGridState(gym.ObservationWrapper[Any, Any, Any]):
    """``cell_heading_lidar`` index -> ``MultiDiscrete([W, H, 4, 2, 2, 2, 2])`` for deep RL."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        base = env.unwrapped
        assert isinstance(base, GridNavEnv)
        if base.obs_mode != "cell_heading_lidar":
            raise ValueError("FactoredGridState needs obs_mode='cell_heading_lidar'")
        self.size = base.size
        self.observation_space = gym.spaces.MultiDiscrete([self.size, self.size, 4, 2, 2, 2, 2])

    def observation(self, observation: Any) -> NDArray[np.int64]:
        """Split the flat index into its factors."""
        d = decode_state(int(observation), self.size, "cell_heading_lidar")
        near = d["near"]
        return np.array(
            [
                d["x"],
                d["y"],
                d["heading"],
                near & 1,
                (near >> 1) & 1,
                (near >> 2) & 1,
                (near >> 3) & 1,
            ],
            dtype=np.int64,
        )


@dataclass(frozen=True)
class GridTrainConfig:
    """What ``crowdpilot train`` needs for a grid task."""

    task: str
    """Env id or short name (``GridGoal1``)."""
    algo: str = "qlearning"
    """``qlearning`` or ``dqn``."""
    state: str = "cell"
    """Observation encoding: ``cell`` (400 states), ``cell_lidar``, ``cell_heading_lidar``."""
    reward: str = "default"
    """Reward mode; ``default`` keeps the task's (sparse for GridGoal0, seed for 1 and 2)."""
    action_mode: str = "turn"
    """``turn`` (turns do not move) or ``relative`` (every action turns, then steps)."""
    max_episode_steps: int | None = None
    """Time limit in env steps; None keeps the registered one (200)."""
    episodes: int = 15_000
    """Training episodes."""
    seed: int = 0
    """Seed of everything."""
    lr: float = 0.9
    """Q-learning rate (the seed's 0.9)."""
    final_lr: float = 1e-4
    """Q-learning rate once epsilon is 0."""
    gamma: float = 0.9
    """Discount (the seed's 0.9)."""
    epsilon_decay: float = 1e-4
    """Per-episode epsilon decrement (the seed's 1e-4)."""
    checkpoint_every: int = 1000
    """Episodes between Q-learning checkpoints."""
    dqn_exploration_steps: int = 50_000
    """DQN: env steps over which epsilon decays linearly from 1 to 0.02 (then stays)."""
    dqn_select_every: int = 20_000
    """DQN: env steps between greedy validation runs; the saved model is the one with the
    best validation success (the final one on ties or when 0, which turns selection off)."""
    dqn_select_episodes: int = 50
    """DQN: validation episodes per check, seeded ``VALIDATION_SEED + i`` (disjoint from the
    evaluation seeds 10000+ of ``crowdpilot evaluate``)."""

    def __post_init__(self) -> None:
        """Validate choices, raising ValueError naming the field."""
        counts = ["episodes", "seed", "checkpoint_every", "dqn_exploration_steps"]
        counts += ["dqn_select_every", "dqn_select_episodes"]
        if self.max_episode_steps is not None:
            counts.append("max_episode_steps")
        for name in counts:
            v = getattr(self, name)
            if not is_int(v):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS} for grid tasks, got {self.algo!r}")
        if self.state not in STATES:
            raise ValueError(f"state must be one of {STATES}, got {self.state!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        if self.dqn_select_every < 0 or self.dqn_select_episodes < 1:
            raise ValueError("dqn_select_every must be >= 0 and dqn_select_episodes >= 1")
        if self.dqn_exploration_steps < 1:
            raise ValueError(
                f"dqn_exploration_steps must be >= 1, got {self.dqn_exploration_steps}"
            )
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed must be in [0, {MAX_SEED}], got {self.seed}")
        self.q_config()  # the Q-learning hyper-parameters' ranges (named)

    def q_config(self) -> QLearningConfig:
        """The tabular learner's settings (validated: ValueError naming the field)."""
        return QLearningConfig(
            episodes=self.episodes,
            lr=self.lr,
            final_lr=self.final_lr,
            gamma=self.gamma,
            epsilon_decay=self.epsilon_decay,
            seed=self.seed,
        )

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``gym.make`` on top of the registered ones."""
        kw: dict[str, Any] = {"obs_mode": self.state}
        if self.reward != "default":
            kw["reward_mode"] = self.reward
        if self.action_mode != "turn":
            kw["action_mode"] = self.action_mode
        if self.max_episode_steps is not None:
            kw["max_episode_steps"] = self.max_episode_steps
        return kw


def make_grid_env(env_id: str, env_kwargs: dict[str, Any], algo: str) -> gym.Env[Any, Any]:
    """Build the training/evaluation env for ``algo`` (factored state for DQN)."""
    env = gym.make(env_id, disable_env_checker=True, **env_kwargs)
    if algo == "dqn" and env_kwargs.get("obs_mode") == "cell_heading_lidar":
        env = FactoredGridState(env)
    return env


def train_grid(
    config: GridTrainConfig, out: str | Path, resume: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Train on a grid task and write the run directory; returns the training metrics.

    ``resume`` (Q-learning only) continues an interrupted run from ``checkpoint.npz``, or a
    finished one from ``qtable.npz``, up to ``config.episodes``; the config must be unchanged
    except ``episodes``.

    Raises:
        ValueError: not a grid task; ``resume`` with DQN, with another config, or of a run
            that already has ``episodes``; ``resume`` of a damaged run (``config.json``,
            table or ``curve.npz`` missing or corrupt; the message names the file); a run in
            ``out`` without ``resume``.
    """
    env_id = resolve_env_id(config.task)
    if not env_id.startswith("crowdpilot/Grid"):
        raise ValueError(f"{env_id} is not a grid task")
    if resume and config.algo == "dqn":
        raise ValueError(
            "--resume is not supported for --algo dqn (DQN runs are not checkpointed); "
            "train into another --out"
        )
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file, not a run directory (--out)")
    held = [
        n
        for n in ("checkpoint.npz", "qtable.npz", "model.zip", "metrics.json")
        if (out / n).exists()
    ]
    if held and not resume:
        how = "use another --out" if config.algo == "dqn" else "use --resume or another --out"
        raise ValueError(f"{out} already holds a run ({held[0]}); {how}")
    env_kwargs = config.env_kwargs()
    cfg_json = {**asdict(config), "task": env_id, "env_kwargs": env_kwargs}
    if resume and (out / "config.json").exists():
        check_resume_config(out, cfg_json, "episodes")
    elif resume and held:
        raise ValueError(
            f"{out / 'config.json'}: missing, so the run's config cannot be checked for "
            f"--resume ({held[0]} is there); train into another --out"
        )
    elif resume:
        raise ValueError(
            f"{out}: no run to resume (no config.json there); train without --resume to start one"
        )
    if resume and "metrics.json" in held and not {"checkpoint.npz", "qtable.npz"} & set(held):
        raise ValueError(
            f"{out / 'qtable.npz'}: missing beside metrics.json (the finished run's table); "
            "train into another --out"
        )
    env = make_grid_env(env_id, env_kwargs, config.algo)
    start = _resume_point(config, env, env_id, out) if resume else None
    out.mkdir(parents=True, exist_ok=True)
    code = stamp_run(out, continues=start is not None)
    _write_json(out / "config.json", cfg_json)
    if config.algo == "qlearning":
        metrics = _train_q(config, env, env_id, env_kwargs, out, start, progress)
    else:
        metrics = _train_dqn(config, env, out, progress, make_grid_env(env_id, env_kwargs, "dqn"))
    metrics["code_digest"] = code
    _write_json(out / "metrics.json", metrics)
    return metrics


def _resume_point(
    config: GridTrainConfig, env: gym.Env[Any, Any], env_id: str, out: Path
) -> tuple[NDArray[np.float64], int] | None:
    """Q-table and episodes done of the run in ``out`` (checkpoint, else final table).

    Raises:
        ValueError: unreadable table (or its ``episodes_done``), or a run with ``episodes``
            done.
    """
    ckpt = out / "checkpoint.npz"
    src = ckpt if ckpt.exists() else out / "qtable.npz"
    if not src.exists():
        return None
    q, header = load_qtable(src, env_id=env_id, env=env, env_kwargs=config.env_kwargs())
    done = header.get("episodes_done")
    if not isinstance(done, int) or isinstance(done, bool) or done < 0:
        raise ValueError(
            f"{src}: corrupt Q-table file (episodes_done must be an integer >= 0, got {done!r})"
        )
    if done >= config.episodes:
        if src == ckpt:
            raise ValueError(
                f"{src}: the checkpoint already has {done} episodes >= episodes "
                f"{config.episodes}; give a larger --episodes to continue it"
            )
        raise ValueError(
            f"{out}: the run is already complete ({done} episodes >= episodes "
            f"{config.episodes}); give a larger --episodes to continue it"
        )
    return q, done


def _load_curve(out: Path, done: int) -> QLearningResult:
    """The first ``done`` episodes of the learning curve saved in ``out/curve.npz``.

    A curve may be longer than its checkpoint (saved just before it), never shorter.

    Raises:
        ValueError: naming the file: missing, not an ``.npz`` archive, a missing or
            non-numeric column, columns of other lengths or fewer than ``done`` episodes.
    """
    path = out / "curve.npz"
    if not path.is_file():
        raise ValueError(
            f"{path}: learning curve missing; the run's {done} episodes cannot be continued "
            "without it (train into another --out)"
        )
    z = load_npz(path, "learning curve")
    missing = [k for k in ("returns", "success", "lengths") if k not in z]
    if missing:
        raise ValueError(f"{path}: corrupt learning curve: missing column(s) {', '.join(missing)}")
    for k in ("returns", "success", "lengths"):
        if z[k].ndim != 1 or z[k].dtype.kind not in "biuf":
            raise ValueError(
                f"{path}: corrupt learning curve: {k} must be a 1-D numeric array, got "
                f"shape {z[k].shape} dtype {z[k].dtype}"
            )
    sizes = {k: len(z[k]) for k in ("returns", "success", "lengths")}
    if len(set(sizes.values())) != 1 or sizes["returns"] < done:
        raise ValueError(
            f"{path}: corrupt learning curve: columns of {sizes} episodes, the run has {done}"
        )
    prev = QLearningResult(q=np.zeros(0))
    prev.episode_returns = z["returns"][:done].tolist()
    prev.episode_success = z["success"][:done].astype(bool).tolist()
    prev.episode_lengths = z["lengths"][:done].tolist()
    return prev


def _curve_metrics(res: QLearningResult, wall: float, episodes: int) -> dict[str, Any]:
    succ = np.asarray(res.episode_success, dtype=float)
    first: NDArray[np.int64] = np.zeros(0, dtype=np.int64)
    if succ.size >= 100:
        first = np.flatnonzero(np.convolve(succ, np.ones(100) / 100, mode="valid") >= 0.9)
    return {
        "episodes": episodes,
        "wall_time_s": wall,
        "train_success_last_1000": float(succ[-1000:].mean()) if succ.size else 0.0,
        "train_return_last_1000": float(np.mean(res.episode_returns[-1000:])) if succ.size else 0.0,
        "episodes_to_rolling_success_0.9": int(first[0] + 100) if len(first) else None,
    }


def _train_q(
    config: GridTrainConfig,
    env: gym.Env[Any, Any],
    env_id: str,
    env_kwargs: dict[str, Any],
    out: Path,
    start_from: tuple[NDArray[np.float64], int] | None,
    progress: bool,
) -> dict[str, Any]:
    from tqdm import tqdm

    qcfg = config.q_config()
    start, q0 = 0, None
    prev = QLearningResult(q=np.zeros(0))
    ckpt = out / "checkpoint.npz"
    if start_from is not None:
        q0, start = start_from
        prev = _load_curve(out, start)
    bar = tqdm(
        total=config.episodes,
        initial=start,
        desc=f"qlearning {env_id}",
        unit="ep",
        disable=not progress,
        mininterval=0.5,
    )
    t0 = time.perf_counter()

    def on_episode(ep: int, res: QLearningResult) -> None:
        bar.update(1)
        done = ep + 1
        if done % 200 == 0:
            bar.set_postfix(success=f"{np.mean(res.episode_success[-200:]):.2f}")
        if done % config.checkpoint_every == 0 and done < config.episodes:
            _save_curve(out, prev, res)
            save_qtable(ckpt, res.q, env_id, env_kwargs, qcfg, {"episodes_done": done})

    res = train_qlearning(env, qcfg, on_episode=on_episode, q_init=q0, start_episode=start)
    bar.close()
    _save_curve(out, prev, res)
    save_qtable(
        out / "qtable.npz", res.q, env_id, env_kwargs, qcfg, {"episodes_done": config.episodes}
    )
    ckpt.unlink(missing_ok=True)
    full = QLearningResult(
        q=res.q,
        episode_returns=prev.episode_returns + res.episode_returns,
        episode_success=prev.episode_success + res.episode_success,
        episode_lengths=prev.episode_lengths + res.episode_lengths,
    )
    return _curve_metrics(full, time.perf_counter() - t0, config.episodes)


def _save_curve(out: Path, prev: QLearningResult, res: QLearningResult) -> None:
    returns = np.asarray(prev.episode_returns + res.episode_returns)
    success = np.asarray(prev.episode_success + res.episode_success)
    lengths = np.asarray(prev.episode_lengths + res.episode_lengths)
    write_atomic(
        out / "curve.npz",
        lambda f: np.savez(f, returns=returns, success=success, lengths=lengths),
        "wb",
    )


def _train_dqn(
    config: GridTrainConfig,
    env: gym.Env[Any, Any],
    out: Path,
    progress: bool,
    val_env: gym.Env[Any, Any],
) -> dict[str, Any]:
    import torch as th
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
    from stable_baselines3.common.monitor import Monitor

    th.set_num_threads(1)
    env = Monitor(env, info_keywords=("is_success",))
    # SB3 schedules epsilon over a fraction of ``total_timesteps``, which here is only an upper
    # bound (training stops after ``episodes`` episodes): fix the decay length in env steps.
    total = config.episodes * 1000
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=100_000,
        learning_starts=1_000,
        batch_size=64,
        gamma=0.95,
        train_freq=4,
        target_update_interval=1_000,
        exploration_fraction=min(1.0, config.dqn_exploration_steps / total),
        exploration_final_eps=0.02,
        policy_kwargs={"net_arch": [128, 128]},
        seed=config.seed,
        verbose=0,
    )

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.res = QLearningResult(q=np.zeros(0))

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                ep = info.get("episode")
                if ep is not None:
                    self.res.episode_returns.append(float(ep["r"]))
                    self.res.episode_lengths.append(int(ep["l"]))
                    self.res.episode_success.append(bool(info.get("is_success", False)))
            return True

    def validate() -> float:
        res = play_greedy(
            val_env,
            lambda o: int(model.predict(o, deterministic=True)[0]),
            config.dqn_select_episodes,
            VALIDATION_SEED,
        )
        return float(res["success_rate"])

    class Select(BaseCallback):
        """Keep the parameters with the best greedy validation success."""

        def __init__(self) -> None:
            super().__init__()
            self.best, self.best_step, self.next = -1.0, -1, config.dqn_select_every

        def _on_step(self) -> bool:
            if config.dqn_select_every and self.num_timesteps >= self.next:
                self.next += config.dqn_select_every
                v = validate()
                if v > self.best:
                    self.best, self.best_step = v, int(self.num_timesteps)
                    save_model_atomic(model, out / "best.zip")
            return True

    curve = Curve()
    select = Select()
    t0 = time.perf_counter()
    model.learn(
        total_timesteps=total,
        progress_bar=False,
        callback=[StopTrainingOnMaxEpisodes(config.episodes), curve, select],
    )
    wall = time.perf_counter() - t0
    final = validate()
    save_model_atomic(model, out / "model.zip")
    chosen = int(model.num_timesteps)
    if select.best > final:
        os.replace(out / "best.zip", out / "model.zip")
        chosen = select.best_step
    (out / "best.zip").unlink(missing_ok=True)
    _save_curve(out, QLearningResult(q=np.zeros(0)), curve.res)
    metrics = _curve_metrics(curve.res, wall, len(curve.res.episode_success))
    metrics["timesteps"] = int(model.num_timesteps)
    metrics["selected_at_step"] = chosen
    metrics["validation_success"] = max(final, select.best)
    if progress:
        print(f"dqn: {metrics['episodes']} episodes, {model.num_timesteps} steps in {wall:.0f} s")
    return metrics


def evaluate_run(run: str | Path, episodes: int = 200, seed: int = 10_000) -> dict[str, Any]:
    """Greedy evaluation of a grid run over ``episodes`` episodes seeded ``seed + i``.

    Raises:
        ValueError: ``episodes`` < 1, not a run directory, missing or corrupt files.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    code = code_digest()  # before playing: the code that was loaded
    run = Path(run)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise ValueError(f"{run}: not a run directory (no config.json)")
    cfg = read_json_object(cfg_path, "run config", required=("task", "algo", "env_kwargs"))
    env_id, algo, env_kwargs = cfg["task"], cfg["algo"], cfg["env_kwargs"]
    if not isinstance(env_id, str) or algo not in ALGOS or not isinstance(env_kwargs, dict):
        raise ValueError(
            f"{cfg_path}: corrupt run config: task must be a string, algo one of {ALGOS} and "
            f"env_kwargs an object, got {env_id!r}, {algo!r}, {env_kwargs!r}"
        )
    try:
        env = make_grid_env(env_id, env_kwargs, algo)
    except (TypeError, ValueError, gym.error.Error) as exc:
        raise ValueError(
            f"{cfg_path}: corrupt run config: task {env_id!r}, env_kwargs: {exc}"
        ) from exc
    rng = np.random.default_rng(seed)
    if algo == "qlearning":
        q, _ = load_qtable(run / "qtable.npz", env_id=env_id, env=env, env_kwargs=env_kwargs)

        def act(obs: Any) -> int:
            return greedy_action(q[int(obs)], rng)
    else:
        from stable_baselines3 import DQN

        path = run / "model.zip"
        if not path.is_file():
            raise ValueError(f"{path}: model file not found")
        try:
            model = DQN.load(path, device="cpu")
        except Exception as exc:
            raise ValueError(f"{path}: cannot load DQN model ({exc})") from exc
        if model.observation_space != env.observation_space:
            raise ValueError(
                f"{path}: model observation space {model.observation_space} does "
                f"not fit {env_id} ({env.observation_space})"
            )

        def act(obs: Any) -> int:
            return int(model.predict(obs, deterministic=True)[0])

    return {
        "task": env_id,
        "algo": algo,
        "state": env_kwargs.get("obs_mode"),
        **play_greedy(env, act, episodes, seed),
        "code_digest": code,
    }


def play_greedy(env: gym.Env[Any, Any], act: Any, episodes: int, seed: int) -> dict[str, Any]:
    """Play ``act`` (obs -> action) for ``episodes`` episodes seeded ``seed + i``; the rates."""
    succ, coll, timeout, steps_to_goal, returns = [], [], [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, n, hit = 0.0, 0, False
        while True:
            obs, r, term, trunc, info = env.step(act(obs))
            total += float(r)
            n += 1
            hit |= bool(info.get("collision", False))
            if term or trunc:
                break
        ok = bool(info.get("is_success", False))
        succ.append(ok)
        coll.append(hit)
        timeout.append(bool(trunc and not ok))
        if ok:
            steps_to_goal.append(n)
        returns.append(total)
    return {
        "episodes": episodes,
        "seed": seed,
        "success_rate": float(np.mean(succ)),
        "collision_rate": float(np.mean(coll)),
        "timeout_rate": float(np.mean(timeout)),
        "mean_steps_to_goal": float(np.mean(steps_to_goal)) if steps_to_goal else None,
        "mean_return": float(np.mean(returns)),
    }
