"""Train and evaluate policies on the continuous tasks (Goal0-Goal3, Crowd): run directories.

``crowdpilot train Goal1 --algo reinforce|ppo|sac|ppo-lag --steps N --num-envs B
--cost-limit C --seed S --out DIR [--resume] [--curriculum] [--shield] [--config FILE]`` calls
:func:`train_continuous`. With ``--shield`` the predictive safety shield
(:mod:`crowdpilot.navigation.shield`) filters every action before the physics, in training
and (by default) in evaluation and rendering of the run. A run directory holds:

====================  ===========================================================================
file                  content
====================  ===========================================================================
``config.json``       the resolved :class:`ContinuousTrainConfig`, env id, observation layout
``checkpoint.zip``    latest checkpoint (SB3 zip; REINFORCE: ``checkpoint.pt``), replaced
                      atomically every ``checkpoint_every`` env steps
``state.json``        step count, wall time, curriculum stage, learning curve of the checkpoint
                      (written first as ``state.next.json``, renamed once the checkpoint is)
``model.zip``         final model (REINFORCE: ``model.pt``)
``curve.json``        learning curve rows: steps, wall_time_s, reward, cost, success, lambda, task
``metrics.json``      training summary (steps, wall time, last-100-episode reward/cost/success,
                      ``code_digest``: the code that trained it, :mod:`crowdpilot.provenance`)
``code.json``         digests of the code that trained the run (one more per resume by other
                      code; :func:`crowdpilot.provenance.stamp_run`)
``init_from.json``    the source of a fine-tuned run (``--init-from``; also in ``metrics.json``)
``tb/``               TensorBoard logs: ``tb/curve`` the learning curve's reward, cost,
                      success, lambda and steps/s under ``crowdpilot/`` (every algorithm);
                      ``tb/<algo>_<k>`` SB3's own scalars (PPO, PPO-Lagrangian, SAC)
====================  ===========================================================================

Validation comes first: a bad config, task, curriculum, ``env_options`` key or ``--out`` (a
file) is refused before anything is written. Budget: PPO and PPO-Lagrangian update on whole
rollouts of ``n_steps x num_envs`` env steps, SAC and REINFORCE step all ``num_envs`` worlds
together, so a run ends at the first whole rollout (vector step) at or past ``steps``: a
``steps`` that is not a multiple of it trains a little longer, and training says so on stderr
before it starts (``metrics.json``'s ``steps`` is what was trained).

``--resume`` loads ``checkpoint.*`` and continues the global step count (at most one checkpoint
interval is lost; the env's episodes restart; SAC's replay buffer is not checkpointed, so it
refills). On a finished run (``metrics.json`` beside the final ``model.*``) it loads the final
model instead and trains on up to the new ``steps`` (an error if the run already has that
many, or a ``max_wall_s`` its wall time has reached). The config must be unchanged except
the budgets ``steps`` and ``max_wall_s``; ``crowdpilot train --resume`` starts from the run's
recorded config, so only what changes needs to be given. A ``steps`` below what the
checkpoint already holds is refused. ``--resume`` of a directory without a run is an error;
one whose run was stopped before its first checkpoint starts it again. A run is finished
when ``metrics.json`` is written: finishing first makes the final weights the checkpoint,
then writes the final model, curve and state, then ``metrics.json``, and only then removes
the checkpoint, so a run killed while finishing resumes at its last step and just writes
those files again. A finished run that trains on loses its ``metrics.json`` until it
finishes again, so a kill then resumes from its new checkpoint. Without ``--resume`` a
directory holding a checkpoint or a finished run is refused, never overwritten.

Fine-tuning (``--init-from RUN``, config key ``init_from``): the new run's policy starts with
the weights of RUN's final model (read as for evaluation, without unpickling) and trains on
its own task, shield and settings; its optimiser, value estimates outside the policy (SAC's
entropy coefficient, PPO-Lagrangian's cost critic and multiplier) start fresh. PPO and
PPO-Lagrangian runs initialise each other (the same actor-critic); SAC and REINFORCE only
their own kind. The run counts its own steps and wall time from zero; ``metrics.json``'s
``init_from`` records RUN and the steps, wall time and code digest that trained it, so the
total is theirs plus the run's.

Curriculum (``--curriculum``, TASK one of Goal1-Goal3): ``n`` stages Goal0, Goal1, ... up
to TASK. **Promotion rule**: leave stage ``k`` (0-based) when the last ``promote_window``
(100) training episodes of the stage have success rate >= ``promote_success`` (0.9) and mean
cost <= ``cost_limit``, or when the run's step count reaches ``steps * (k + 1) / n``
(cumulative: steps a stage leaves unused by an early promotion go to the stages after it);
the last stage trains until ``steps``. The next stage starts by loading the previous
stage's final weights (``stage_<k>.zip``) with the new task's env: every task has the same
108-dim observation layout.

Loading and trust: **evaluation and rendering never unpickle**: they read ``config.json``
(JSON) and the policy weights from the zip's ``policy.pth`` with
``torch.load(weights_only=True)``, and rebuild the policy from the config. ``--resume`` uses
SB3's ``load``, which also unpickles (cloudpickle) the non-JSON fields of the zip's ``data``
entry (spaces, schedules, the Lagrange multiplier state): resume only runs you trust.
REINFORCE files are torch state dicts read with ``weights_only=True``.
"""

from __future__ import annotations

import io
import os
import pickle
import sys
import time
import tomllib
import zipfile
from collections import deque
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from crowdpilot.cli import MAX_SEED
from crowdpilot.files import read_json_object
from crowdpilot.learning.common import (
    check_resume_config,
    load_error_reason,
    save_model_atomic,
)
from crowdpilot.navigation.config import OBS_DIM, OBS_SLICES
from crowdpilot.provenance import stamp_run
from crowdpilot.values import is_int, is_real

ALGOS = ("reinforce", "ppo", "sac", "ppo-lag")
CURRICULUM = ("Goal0", "Goal1", "Goal2", "Goal3")


@dataclass(frozen=True)
class ContinuousTrainConfig:
    """Everything ``crowdpilot train`` needs for a continuous task (config-file keys = fields).

    Attributes:
        task: Env id or short name (``Goal1``).
        algo: ``reinforce``, ``ppo``, ``sac`` or ``ppo-lag``.
        steps: Total env steps (all worlds together).
        num_envs: Worlds simulated together ``B``.
        cost_limit: PPO-Lagrangian limit on the mean episode cost (episode sum of the 0/1 cost
            indicator; 1.0 = one step of contact per episode); the curriculum's promotion too.
        seed: Seed of everything.
        curriculum: Train Goal0 -> ... -> task (see the module docstring).
        env_options: Task options (:class:`~crowdpilot.navigation.config.NavConfig` fields),
            e.g. ``{"goal_respawn": true, "num_pedestrians": 80}``.
        checkpoint_every: Env steps between checkpoints.
        learning_rate: Adam learning rate (PPO, PPO-Lagrangian, SAC).
        n_steps: Rollout length per world (PPO, PPO-Lagrangian).
        batch_size: Minibatch size.
        n_epochs: PPO epochs per rollout.
        gamma: Discount (every algorithm).
        gae_lambda: GAE lambda.
        clip_range: PPO clip range.
        ent_coef: Entropy bonus coefficient.
        target_kl: PPO early-stopping KL (``None``: off).
        net_arch: Hidden widths of actor and critic (tanh for PPO, ReLU for SAC).
        lagrangian: ``plain`` (gradient ascent) or ``pid``.
        lambda_init: Initial Lagrange multiplier.
        lambda_lr: Step size of the plain multiplier update (per unit of episode cost).
        pid_kp: PID proportional gain.
        pid_ki: PID integral gain.
        pid_kd: PID derivative gain.
        sac_buffer_size: SAC replay buffer size (transitions).
        sac_learning_starts: Env steps before SAC updates.
        sac_gradient_steps: SAC gradient steps per vector step.
        reinforce_lr: REINFORCE learning rate (the seed's 1e-4).
        promote_success: Curriculum success threshold.
        promote_window: Curriculum window, episodes.
        tensorboard: Write TensorBoard logs to ``DIR/tb``.
        torch_threads: Torch intra-op threads (1 is fastest on a shared 2-core machine).
        max_wall_s: Wall-time budget of the whole run, seconds (``None``: none): training
            stops at ``steps`` or when the run's wall time (all sessions) reaches it,
            whichever comes first; equal budgets compare algorithms at equal wall time.
        shield: Put the predictive safety shield
            (:class:`~crowdpilot.navigation.shield.PredictiveShield`) between the policy and
            the robot while training; evaluation then uses it too.
        shield_options: :class:`~crowdpilot.navigation.shield.ShieldConfig` fields, e.g.
            ``{"horizon_s": 2.0}``.
        init_from: A finished run directory whose final policy weights this run starts
            from (``None``: fresh weights; see the module docstring).
    """

    task: str
    algo: str = "ppo"
    steps: int = 1_000_000
    num_envs: int = 16
    cost_limit: float = 1.0
    seed: int = 0
    curriculum: bool = False
    env_options: dict[str, Any] = field(default_factory=dict)
    checkpoint_every: int = 50_000
    learning_rate: float = 3e-4
    n_steps: int = 256
    batch_size: int = 1024
    n_epochs: int = 10
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    target_kl: float | None = None
    net_arch: tuple[int, ...] = (64, 64)
    lagrangian: str = "plain"
    lambda_init: float = 0.0
    lambda_lr: float = 0.05
    pid_kp: float = 0.1
    pid_ki: float = 0.01
    pid_kd: float = 0.01
    sac_buffer_size: int = 300_000
    sac_learning_starts: int = 5_000
    sac_gradient_steps: int = 1
    reinforce_lr: float = 1e-4
    promote_success: float = 0.9
    promote_window: int = 100
    tensorboard: bool = True
    torch_threads: int = 1
    max_wall_s: float | None = None
    shield: bool = False
    shield_options: dict[str, Any] = field(default_factory=dict)
    init_from: str | None = None

    def __post_init__(self) -> None:
        """Validate the fields, raising ValueError naming the field."""
        for name in ("task", "algo", "lagrangian"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a string, got {getattr(self, name)!r}")
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS} for continuous tasks, got {self.algo!r}")
        _check_numbers(self)
        for name in ("curriculum", "tensorboard", "shield"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.lagrangian not in ("plain", "pid"):
            raise ValueError(f"lagrangian must be 'plain' or 'pid', got {self.lagrangian!r}")
        if not isinstance(self.net_arch, (list, tuple)) or not all(
            is_int(w) and w >= 1 for w in self.net_arch
        ):
            raise ValueError(
                f"net_arch must be a list of layer widths (integers >= 1), got {self.net_arch!r}"
            )
        if not isinstance(self.env_options, dict):
            raise ValueError("env_options must be a table/mapping of task options")
        if not isinstance(self.shield_options, dict):
            raise ValueError("shield_options must be a table/mapping of ShieldConfig fields")
        if self.shield or self.shield_options:
            make_shield(self.shield_options)  # raises ValueError naming a bad option
        if self.init_from is not None:
            if not isinstance(self.init_from, str) or not self.init_from:
                raise ValueError(f"init_from must be a run directory, got {self.init_from!r}")
            if self.curriculum:
                raise ValueError(
                    "init_from and curriculum are alternatives: the curriculum starts at Goal0"
                )
        object.__setattr__(self, "net_arch", tuple(int(w) for w in self.net_arch))


#: Integer fields of :class:`ContinuousTrainConfig` and their lower bounds
#: (``sac_gradient_steps`` may also be -1: SB3's "as many as env steps").
_INT_FIELDS = {
    "steps": 1,
    "num_envs": 1,
    "seed": 0,
    "checkpoint_every": 1,
    "n_steps": 1,
    "batch_size": 1,
    "n_epochs": 1,
    "sac_buffer_size": 1,
    "sac_learning_starts": 0,
    "sac_gradient_steps": 1,
    "promote_window": 1,
    "torch_threads": 1,
}
#: Real fields: (lower bound, upper bound or None, lower bound excluded).
_FLOAT_FIELDS: dict[str, tuple[float, float | None, bool]] = {
    "cost_limit": (0.0, None, False),
    "learning_rate": (0.0, None, True),
    "gamma": (0.0, 1.0, True),
    "gae_lambda": (0.0, 1.0, False),
    "clip_range": (0.0, None, True),
    "ent_coef": (0.0, None, False),
    "target_kl": (0.0, None, True),
    "lambda_init": (0.0, None, False),
    "lambda_lr": (0.0, None, True),
    "pid_kp": (0.0, None, False),
    "pid_ki": (0.0, None, False),
    "pid_kd": (0.0, None, False),
    "reinforce_lr": (0.0, None, True),
    "promote_success": (0.0, 1.0, True),
    "max_wall_s": (0.0, None, True),
}


def _check_numbers(cfg: ContinuousTrainConfig) -> None:
    """Type and range of the numeric fields; ValueError naming the field."""
    for name, least in _INT_FIELDS.items():
        n = getattr(cfg, name)
        if not is_int(n):
            raise ValueError(f"{name} must be an integer, got {n!r}")
        if n < least and not (name == "sac_gradient_steps" and n == -1):
            raise ValueError(f"{name} must be >= {least}, got {n}")
    if cfg.seed > MAX_SEED:
        raise ValueError(f"seed must be <= {MAX_SEED}, got {cfg.seed}")
    for name, (low, high, low_open) in _FLOAT_FIELDS.items():
        v = getattr(cfg, name)
        if v is None and name in ("target_kl", "max_wall_s"):
            continue
        if not is_real(v) or not np.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if (v <= low if low_open else v < low) or (high is not None and v > high):
            lo = f"> {low:g}" if low_open else f">= {low:g}"
            hi = "" if high is None else f" and <= {high:g}"
            raise ValueError(f"{name} must be {lo}{hi}, got {v}")


def config_keys() -> tuple[str, ...]:
    """The keys a config file may hold."""
    return tuple(f.name for f in fields(ContinuousTrainConfig))


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) config; unknown keys are errors.

    Raises:
        ValueError: unreadable file, unknown extension or unknown keys.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{p}: cannot read config ({exc})") from exc
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            data: Any = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = _load_yaml(text)
        else:
            raise ValueError(f"{p}: config must be .toml, .yaml or .yml")
    except (tomllib.TOMLDecodeError, ImportError) as exc:
        raise ValueError(f"{p}: cannot parse config ({exc})") from exc
    except Exception as exc:
        if isinstance(exc, ValueError) and str(exc).startswith(f"{p}:"):
            raise
        raise ValueError(f"{p}: cannot parse config ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{p}: config must be a mapping of keys to values")
    unknown = sorted(set(data) - set(config_keys()))
    if unknown:
        raise ValueError(f"{p}: unknown config keys {unknown}; known: {', '.join(config_keys())}")
    return data


def _load_yaml(text: str) -> Any:
    """``yaml.safe_load`` that refuses a key given twice in one mapping (as TOML does).

    Raises:
        ValueError: a duplicate key, named with its line.
    """
    import yaml

    class _UniqueKeyLoader(yaml.SafeLoader):
        pass

    def mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> Any:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # ``<<: *anchor`` merges, and explicit keys override it, as in YAML
            key = loader.construct_object(key_node)
            if key in seen:
                line = key_node.start_mark.line + 1
                raise ValueError(f"key {key!r} given twice (line {line})")
            seen.add(key)
        return loader.construct_mapping(node)

    _UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    return yaml.load(text, Loader=_UniqueKeyLoader) or {}  # a SafeLoader: no objects


def _task_name(task: str) -> tuple[str, str]:
    from crowdpilot.envs import resolve_env_id

    env_id = resolve_env_id(task)
    name = env_id.split("/")[-1].split("-")[0]
    if "Grid" in name or not env_id.startswith("crowdpilot/"):
        raise ValueError(f"{env_id} is not a continuous navigation task")
    return env_id, name


def is_continuous_task(task: str) -> bool:
    """True for Goal0-Goal3 and Crowd (short names or ids)."""
    try:
        _task_name(task)
    except ValueError:
        return False
    return True


def _write_json(path: Path, data: Any) -> None:
    from crowdpilot.files import write_json_atomic

    write_json_atomic(path, data)


def config_json(cfg: ContinuousTrainConfig) -> dict[str, Any]:
    """``cfg`` as the run's ``config.json`` holds it: the task as its env id, the layout."""
    env_id, _ = _task_name(cfg.task)
    d = asdict(cfg)
    d["net_arch"] = list(cfg.net_arch)
    return {
        "kind": "continuous",
        **d,
        "task": env_id,
        "observation": {"dim": OBS_DIM, "slices": {k: list(v) for k, v in OBS_SLICES.items()}},
    }


# -- progress tracking -----------------------------------------------------------------------


class Tracker:
    """Episode statistics, progress bar, learning curve, checkpoints and curriculum stops."""

    def __init__(
        self,
        cfg: ContinuousTrainConfig,
        out: Path,
        save: Any,
        total: int,
        start: int,
        wall0: float,
        curve: list[dict[str, Any]],
        progress: bool,
    ) -> None:
        from tqdm import tqdm

        self.cfg, self.out, self.save = cfg, out, save
        self.total = total
        w = cfg.promote_window
        self.rew: deque[float] = deque(maxlen=w)
        self.cost: deque[float] = deque(maxlen=w)
        self.succ: deque[float] = deque(maxlen=w)
        self.curve = curve
        self.wall0 = wall0
        self.t0 = time.perf_counter()
        self.last_step = self.start = start
        self.next_ckpt = (start // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        self.curve_every = max(cfg.num_envs, cfg.steps // 200)
        self.next_curve = (start // self.curve_every + 1) * self.curve_every
        self.stage_task = cfg.task
        self.stage_limit: int | None = None
        self.promoted = False
        self.time_up = False
        self.lam: Any = lambda: None
        self.bar = tqdm(
            total=total,
            initial=start,
            unit="step",
            disable=not progress,
            mininterval=1.0,
            desc=f"{cfg.algo} {cfg.task}",
            unit_scale=True,
        )
        self._last_post = 0.0
        self.writer: Any = None
        if cfg.tensorboard and _have_tensorboard():
            from torch.utils.tensorboard import SummaryWriter

            # a resumed run drops the rows it logged past its checkpoint (they are trained again)
            purge = start if start > 0 else None
            self.writer = SummaryWriter(log_dir=str(out / "tb" / "curve"), purge_step=purge)

    def wall(self) -> float:
        """Wall time of the run so far (including previous sessions), seconds."""
        return self.wall0 + time.perf_counter() - self.t0

    def stats(self) -> dict[str, Any]:
        """Mean reward, cost and success of the last ``promote_window`` episodes."""

        def m(d: deque[float]) -> float | None:
            return float(np.mean(d)) if d else None

        return {"reward": m(self.rew), "cost": m(self.cost), "success": m(self.succ)}

    def on_step(self, steps: int, dones: np.ndarray, infos: list[dict[str, Any]]) -> bool:
        """Record ended episodes; checkpoint; returns False to stop (curriculum promotion)."""
        for i in np.flatnonzero(dones):
            ep = infos[i].get("episode")
            if ep is not None:
                self.rew.append(float(ep["r"]))
                self.cost.append(float(ep.get("cost", 0.0)))
                self.succ.append(float(bool(infos[i].get("is_success", False))))
        self.bar.update(steps - self.last_step)
        self.last_step = steps
        now = time.perf_counter()
        if now - self._last_post > 1.0:
            self._post(steps, now)
        if steps >= self.next_curve:
            row = {
                "steps": steps,
                "wall_time_s": self.wall(),
                **self.stats(),
                "lambda": self.lam(),
                "task": self.stage_task,
            }
            self.curve.append(row)
            self._log_row(row, now)
            self.next_curve = (steps // self.curve_every + 1) * self.curve_every
        if steps >= self.next_ckpt:
            self.save(steps)
            self.next_ckpt = (steps // self.cfg.checkpoint_every + 1) * self.cfg.checkpoint_every
        if self.cfg.max_wall_s is not None and self.wall() >= self.cfg.max_wall_s:
            self.time_up = True
            return False
        if self.stage_limit is not None:
            s = self.stats()
            full = len(self.succ) >= self.cfg.promote_window
            good = (
                full
                and (s["success"] or 0.0) >= self.cfg.promote_success
                and (s["cost"] or 0.0) <= self.cfg.cost_limit
            )
            if good or steps >= self.stage_limit:
                self.promoted = True
                return False
        return True

    def steps_per_s(self, steps: int, now: float) -> float:
        """Env steps per second of wall time in this session."""
        return (steps - self.start) / max(now - self.t0, 1e-9)

    def _post(self, steps: int, now: float) -> None:
        """Show the window's reward, cost and success and the steps/s on the progress bar."""
        s = self.stats()
        self.bar.set_postfix(
            reward=_fmt(s["reward"]),
            cost=_fmt(s["cost"]),
            success=_fmt(s["success"]),
            sps=f"{self.steps_per_s(steps, now):.0f}",
        )
        self._last_post = now

    def _log_row(self, row: dict[str, Any], now: float) -> None:
        """Write a learning-curve row to TensorBoard (``tb/curve``, tags ``crowdpilot/*``)."""
        if self.writer is None:
            return
        steps = int(row["steps"])
        for key in ("reward", "cost", "success", "lambda"):
            if row[key] is not None:
                self.writer.add_scalar(f"crowdpilot/{key}", float(row[key]), steps)
        self.writer.add_scalar("crowdpilot/steps_per_s", self.steps_per_s(steps, now), steps)
        self.writer.add_scalar("crowdpilot/wall_time_s", float(row["wall_time_s"]), steps)

    def abort(self) -> None:
        """Close the progress bar and flush the log of an interrupted run."""
        self.bar.close()
        if self.writer is not None:
            self.writer.close()

    def close(self, steps: int) -> None:
        """Show the final statistics on the progress bar, then close it and the log."""
        self.bar.update(steps - self.last_step)
        self.last_step = steps
        self._post(steps, time.perf_counter())
        self.bar.refresh()
        self.bar.close()
        if self.writer is not None:
            self.writer.close()


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


# -- building models -------------------------------------------------------------------------


def _make_env(cfg: ContinuousTrainConfig, task: str, seed: int) -> Any:
    from crowdpilot.learning.common.vecenv import CostSB3VecEnv

    _, name = _task_name(task)
    env = CostSB3VecEnv(name, num_envs=cfg.num_envs, **cfg.env_options)
    if cfg.shield:
        env.shield = make_shield(cfg.shield_options)
    env.seed(seed)
    return env


def make_shield(options: dict[str, Any]) -> Any:
    """A :class:`~crowdpilot.navigation.shield.PredictiveShield` from ShieldConfig fields."""
    from crowdpilot.navigation.shield import PredictiveShield, ShieldConfig

    try:
        return PredictiveShield(ShieldConfig(**options))
    except TypeError as exc:
        raise ValueError(f"invalid shield_options: {exc}") from exc


def _new_model(cfg: ContinuousTrainConfig, env: Any, out: Path) -> Any:
    tb = str(out / "tb") if cfg.tensorboard and _have_tensorboard() else None
    if cfg.algo == "reinforce":
        from crowdpilot.learning.reinforce import Reinforce

        return Reinforce(OBS_DIM, 2, lr=cfg.reinforce_lr, gamma=cfg.gamma, seed=cfg.seed)
    if cfg.algo == "sac":
        from stable_baselines3 import SAC

        return SAC(
            "MlpPolicy",
            env,
            learning_rate=cfg.learning_rate,
            buffer_size=cfg.sac_buffer_size,
            learning_starts=cfg.sac_learning_starts,
            batch_size=cfg.batch_size,
            gamma=cfg.gamma,
            gradient_steps=cfg.sac_gradient_steps,
            policy_kwargs={"net_arch": list(cfg.net_arch)},
            seed=cfg.seed,
            device="cpu",
            tensorboard_log=tb,
            verbose=0,
        )
    kw: dict[str, Any] = {
        "learning_rate": cfg.learning_rate,
        "n_steps": cfg.n_steps,
        "batch_size": cfg.batch_size,
        "n_epochs": cfg.n_epochs,
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_range": cfg.clip_range,
        "ent_coef": cfg.ent_coef,
        "target_kl": cfg.target_kl,
        "policy_kwargs": {"net_arch": list(cfg.net_arch)},
        "seed": cfg.seed,
        "device": "cpu",
        "tensorboard_log": tb,
        "verbose": 0,
    }
    if cfg.algo == "ppo":
        from stable_baselines3 import PPO

        return PPO("MlpPolicy", env, **kw)
    from crowdpilot.learning.ppo_lagrangian import PPOLagrangian

    return PPOLagrangian(
        "MlpPolicy",
        env,
        cost_limit=cfg.cost_limit,
        lagrangian=cfg.lagrangian,
        lambda_init=cfg.lambda_init,
        lambda_lr=cfg.lambda_lr,
        pid_kp=cfg.pid_kp,
        pid_ki=cfg.pid_ki,
        pid_kd=cfg.pid_kd,
        cost_gamma=cfg.gamma,
        cost_gae_lambda=cfg.gae_lambda,
        **kw,
    )


def _have_tensorboard() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def _algo_class(algo: str) -> Any:
    if algo == "ppo":
        from stable_baselines3 import PPO

        return PPO
    if algo == "sac":
        from stable_baselines3 import SAC

        return SAC
    from crowdpilot.learning.ppo_lagrangian import PPOLagrangian

    return PPOLagrangian


def _ext(algo: str) -> str:
    return ".pt" if algo == "reinforce" else ".zip"


def _load_model(cfg: ContinuousTrainConfig, path: Path, env: Any, out: Path) -> Any:
    if cfg.algo == "reinforce":
        from crowdpilot.learning.reinforce import Reinforce

        return Reinforce.load(path, seed=cfg.seed)
    tb = str(out / "tb") if cfg.tensorboard and _have_tensorboard() else None
    try:
        model = _algo_class(cfg.algo).load(str(path), env=env, device="cpu", tensorboard_log=tb)
    except (zipfile.BadZipFile, KeyError, RuntimeError, EOFError, ValueError) as exc:
        raise ValueError(f"{path}: corrupt or unreadable model file ({exc})") from exc
    model._last_obs = None  # a fresh env: learn() resets it
    return model


def _learn(model: Any, cfg: ContinuousTrainConfig, env: Any, target: int, tracker: Tracker) -> None:
    remaining = target - int(model.num_timesteps)
    if remaining <= 0:
        return
    if cfg.algo == "reinforce":
        max_len = int(env.venv.config.max_episode_steps)
        model.learn(env, target, max_len, on_step=tracker.on_step)
        return
    from stable_baselines3.common.callbacks import BaseCallback

    class _CB(BaseCallback):
        def _on_step(self) -> bool:
            return tracker.on_step(
                int(self.model.num_timesteps), self.locals["dones"], self.locals["infos"]
            )

    model.learn(
        remaining,
        callback=_CB(),
        reset_num_timesteps=False,
        progress_bar=False,
        tb_log_name=cfg.algo,
    )


def _stages(cfg: ContinuousTrainConfig) -> list[str]:
    _, name = _task_name(cfg.task)
    if not cfg.curriculum:
        return [name]
    if name not in CURRICULUM:
        raise ValueError(f"--curriculum needs a task among {CURRICULUM}, got {name}")
    return list(CURRICULUM[: CURRICULUM.index(name) + 1])


# -- training --------------------------------------------------------------------------------


def _previous_state(
    cfg_json: dict[str, Any], out: Path, resume: bool, ckpt: Path, final: Path, n_stages: int
) -> dict[str, Any]:
    """The ``state.json`` a resumed run continues from (a fresh state otherwise).

    Raises:
        ValueError: ``resume`` with another config or of a directory without a run; a
            damaged run (``config.json`` or ``state.json`` corrupt, or missing beside a
            checkpoint or final model, a stage beyond the run's ``n_stages``); an
            interrupted or finished run in ``out`` without ``resume``.
    """
    state: dict[str, Any] = {"num_timesteps": 0, "wall_time_s": 0.0, "stage": 0, "curve": []}
    held = ckpt.is_file() or final.is_file()
    if resume and (out / "config.json").is_file():
        check_resume_config(out, cfg_json, "steps", "max_wall_s")
        if (out / "state.json").is_file():
            state = _read_state(out / "state.json", n_stages)
        elif held and (out / PENDING_STATE).is_file():
            state = _read_state(out / PENDING_STATE, n_stages)  # its checkpoint's: _state_of
        elif held:
            raise ValueError(
                f"{out / 'state.json'}: missing beside {(ckpt if ckpt.is_file() else final).name}"
                " (step count, stage and learning curve unknown); train into another --out"
            )
        if state["num_timesteps"] > 0 and not held:
            raise ValueError(
                f"{out}: state.json records {state['num_timesteps']} steps but neither "
                f"{ckpt.name} nor {final.name} is there; train into another --out"
            )
    elif resume and held:
        raise ValueError(
            f"{out / 'config.json'}: missing, so the run's config cannot be checked for "
            "--resume; train into another --out"
        )
    elif resume:
        raise ValueError(
            f"{out}: no run to resume (no config.json there); train without --resume to start one"
        )
    elif (out / "metrics.json").is_file():
        raise ValueError(
            f"{out} already holds a finished run; use --resume (with a larger --steps) to "
            "continue it, or another --out"
        )
    elif held:
        raise ValueError(
            f"{out} already holds a run that did not finish; use --resume or another --out"
        )
    return state


def _read_state(path: Path, n_stages: int) -> dict[str, Any]:
    """``state.json`` (see :func:`train_continuous`), checked; ValueError naming the file."""
    state = read_json_object(
        path, "training state", required=("num_timesteps", "wall_time_s", "stage", "curve")
    )

    def bad(problem: str) -> ValueError:
        return ValueError(f"{path}: corrupt training state: {problem}")

    n, wall, stage, curve = (state[k] for k in ("num_timesteps", "wall_time_s", "stage", "curve"))
    if not is_int(n) or n < 0:
        raise bad(f"num_timesteps must be an integer >= 0, got {n!r}")
    if not is_real(wall) or not np.isfinite(wall) or wall < 0:
        raise bad(f"wall_time_s must be a finite number >= 0, got {wall!r}")
    if not is_int(stage) or not 0 <= stage < n_stages:
        raise bad(f"stage must be an integer in [0, {n_stages - 1}] for this run, got {stage!r}")
    if not isinstance(curve, list):
        raise bad(f"curve must be a list of rows, got {type(curve).__name__}")
    for i, row in enumerate(curve):
        if not isinstance(row, dict) or not is_int(row.get("steps")):
            raise bad(f"curve[{i}] must be an object with an integer 'steps', got {row!r}")
    return state


def train_continuous(
    cfg: ContinuousTrainConfig, out: str | Path, resume: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Train on a continuous task and write the run directory; returns the training metrics.

    Raises:
        ValueError: invalid config, ``--resume`` with another config, a corrupt checkpoint or
            final model, a missing or corrupt ``config.json`` / ``state.json`` (named), a
            finished run resumed without more ``steps``, an existing run in ``out`` without
            ``resume``.
    """
    import torch as th

    out = Path(out)
    cfg_json, stages = _validated(cfg, out, resume)
    th.set_num_threads(max(1, int(cfg.torch_threads)))
    ext = _ext(cfg.algo)
    ckpt = out / f"checkpoint{ext}"
    final = out / f"model{ext}"
    finished = final.is_file() and (out / "metrics.json").is_file()
    state = _previous_state(cfg_json, out, resume, ckpt, final, len(stages))
    stage = int(state["stage"])
    model: Any = None
    env: Any = None
    source = final if finished else ckpt if ckpt.is_file() else final if final.is_file() else None
    init, init_load = _fine_tuning(cfg, out, resume and source is not None)
    if resume and source is not None:
        # An interrupted run continues from its checkpoint, a finished one from its final
        # model (the same file format), up to the new ``steps``.
        env = _make_env(cfg, stages[stage], cfg.seed + 1000 * stage)
        model = _load_model(cfg, source, env, out)
        state = _state_of(out, state, int(model.num_timesteps), len(stages))
        if int(state["stage"]) != stage:
            env = _make_env(cfg, stages[state["stage"]], cfg.seed + 1000 * state["stage"])
            model = _load_model(cfg, source, env, out)
            stage = int(state["stage"])
        state["num_timesteps"] = int(model.num_timesteps)
        _check_resumed_steps(cfg, out, state, int(model.num_timesteps), finished, source == ckpt)
    out.mkdir(parents=True, exist_ok=True)
    code = stamp_run(out, continues=resume and source is not None)
    if finished and resume:
        # trained on, the run is not finished until it writes metrics.json again: a kill
        # then resumes from its new checkpoint, not from the old final model
        (out / "metrics.json").unlink()
    _write_json(out / "config.json", cfg_json)
    if init_load is not None:
        _write_json(out / "init_from.json", init)
    start = int(state["num_timesteps"])
    curve = [r for r in state["curve"] if r["steps"] <= start]

    holder: dict[str, Any] = {}

    def save(steps: int) -> None:
        # the state goes first to state.next.json, which becomes state.json once the
        # checkpoint is written: a kill in between leaves the pair that belongs together
        m = holder["model"]
        _write_json(
            out / PENDING_STATE,
            {
                "num_timesteps": int(m.num_timesteps),
                "wall_time_s": tracker.wall(),
                "stage": holder["stage"],
                "curve": list(tracker.curve),
            },
        )
        save_model_atomic(m, ckpt)
        os.replace(out / PENDING_STATE, out / "state.json")

    tracker = Tracker(
        cfg, out, save, cfg.steps, start, float(state["wall_time_s"]), curve, progress
    )
    try:
        model = _train_stages(cfg, out, stages, stage, env, model, init_load, holder, tracker)
    except BaseException:
        tracker.abort()
        raise
    return _finish(cfg, out, model, tracker, save, stages, init, code)


def _train_stages(
    cfg: ContinuousTrainConfig,
    out: Path,
    stages: list[str],
    stage: int,
    env: Any,
    model: Any,
    init_load: Any,
    holder: dict[str, Any],
    tracker: Tracker,
) -> Any:
    """Train the stages from ``stage`` on; returns the model.

    ``env`` and ``model``: a resumed run's, or ``None`` (new ones). ``holder`` names the
    model and stage that ``tracker``'s checkpoints save.
    """
    ext = _ext(cfg.algo)
    for k in range(stage, len(stages)):
        task = stages[k]
        if env is None:
            env = _make_env(cfg, task, cfg.seed + 1000 * k)
        if model is None:
            model = _new_model(cfg, env, out)
            if init_load is not None:
                init_load(model)  # a run that had no checkpoint yet starts from the source
        elif cfg.algo == "reinforce":
            pass
        elif model.get_env() is not env:
            model.set_env(env)
        holder["model"], holder["stage"] = model, k
        tracker.stage_task = task
        tracker.lam = lambda m=model: getattr(m, "lagrange_multiplier", None)
        tracker.promoted = False
        last = k == len(stages) - 1
        tracker.stage_limit = None if last else int(cfg.steps * (k + 1) / len(stages))
        tracker.succ.clear()
        tracker.rew.clear()
        tracker.cost.clear()
        _learn(model, cfg, env, cfg.steps, tracker)
        if tracker.time_up:
            break
        if not last:
            path = out / f"stage_{k}{ext}"
            save_model_atomic(model, path)
            holder["stage"] = k + 1
            env = _make_env(cfg, stages[k + 1], cfg.seed + 1000 * (k + 1))
            model = _load_model(cfg, path, env, out)
            holder["model"] = model
    return model


#: Where a checkpoint's state is written before the checkpoint (then renamed to state.json).
PENDING_STATE = "state.next.json"


def _state_of(out: Path, state: dict[str, Any], steps: int, n_stages: int) -> dict[str, Any]:
    """The state that belongs to a loaded model of ``steps`` env steps.

    ``state.json`` (``state``), unless a kill came between writing a checkpoint's pending
    state and renaming it: then the pending state is the checkpoint's if its step count is
    the model's.
    """
    pending = out / PENDING_STATE
    if pending.is_file() and int(state["num_timesteps"]) != steps:
        candidate = _read_state(pending, n_stages)
        if int(candidate["num_timesteps"]) == steps:
            return candidate
    return state


def _validated(
    cfg: ContinuousTrainConfig, out: Path, resume: bool
) -> tuple[dict[str, Any], list[str]]:
    """The run's ``config.json`` and stages, checked before anything is written.

    A new run whose ``steps`` is not a whole number of rollouts gets a note on stderr.

    Raises:
        ValueError: ``out`` is a file; an unknown task, a curriculum it cannot have, or
            ``env_options`` some stage does not take.
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file, not a run directory (--out)")
    cfg_json = config_json(cfg)
    stages = _stages(cfg)
    _check_env_options(cfg, stages)
    note = None if resume else _budget_note(cfg, len(stages))
    if note:
        print(f"note: {note}", file=sys.stderr)
    return cfg_json, stages


def _fine_tuning(
    cfg: ContinuousTrainConfig, out: Path, continues: bool
) -> tuple[dict[str, Any] | None, Any]:
    """``--init-from``'s record for ``metrics.json`` and its weight loader.

    The loader is ``None`` if the run ``continues`` its own weights (the source is not read
    again: it may be gone).
    """
    if cfg.init_from is None:
        return None, None
    if continues:
        return read_json_object(out / "init_from.json", "fine-tuning source record"), None
    return _init_source(cfg)


def _check_resumed_steps(
    cfg: ContinuousTrainConfig,
    out: Path,
    state: dict[str, Any],
    done: int,
    finished: bool,
    from_checkpoint: bool,
) -> None:
    """Refuse a resume with nothing left to train, or to fewer steps than its checkpoint's.

    Nothing is left for a finished run with ``done >= steps`` or its wall time at
    ``max_wall_s``. ``done``: the steps of the loaded checkpoint (``from_checkpoint``) or
    final model; ``state``: the run's ``state.json``.

    Raises:
        ValueError: naming the run and the step counts.
    """
    if finished and done >= cfg.steps:
        raise ValueError(
            f"{out}: the run is already complete ({done} steps >= steps {cfg.steps}); give a "
            "larger --steps to continue it"
        )
    wall = float(state["wall_time_s"])
    if finished and cfg.max_wall_s is not None and wall >= cfg.max_wall_s:
        raise ValueError(
            f"{out}: the run has used its wall-time budget ({wall:.0f} s >= max_wall_s "
            f"{cfg.max_wall_s:g}); give a larger --max-wall-s to continue it"
        )
    recorded: Any = read_json_object(out / "config.json", "run config").get("steps")
    if from_checkpoint and done > cfg.steps and is_int(recorded) and cfg.steps < recorded:
        raise ValueError(
            f"{out}: its checkpoint already holds {done} steps, more than steps {cfg.steps}; "
            f"resume with steps >= {done}, or train into another --out"
        )


def _finish(
    cfg: ContinuousTrainConfig,
    out: Path,
    model: Any,
    tracker: Tracker,
    save: Any,
    stages: list[str],
    init: dict[str, Any] | None,
    code: str,
) -> dict[str, Any]:
    """Write the final model, curve, state and ``metrics.json``, then drop the checkpoint.

    A run is finished once ``metrics.json`` is written. First the final weights become the
    checkpoint (``save``), and it goes only after ``metrics.json``: a run killed anywhere in
    between resumes from a checkpoint of its last step and only writes these files again.
    """
    ext = _ext(cfg.algo)
    steps = int(model.num_timesteps)
    tracker.close(steps)
    save(steps)
    save_model_atomic(model, out / f"model{ext}")
    wall = tracker.wall()
    _write_json(out / "curve.json", tracker.curve)
    _write_json(
        out / "state.json",
        {
            "num_timesteps": steps,
            "wall_time_s": wall,
            "stage": len(stages) - 1,
            "curve": tracker.curve,
        },
    )
    s = tracker.stats()
    last = tracker.curve[-1] if tracker.curve else {}
    if all(v is None for v in s.values()) and last.get("task") == tracker.stage_task:
        # no episode ended in this session (a run resumed at its last step to finish): the
        # curve's last row of the same task holds the last window's means
        s = {k: last.get(k) for k in s}
    metrics = {
        "task": _task_name(cfg.task)[0],
        "algo": cfg.algo,
        "steps": steps,
        "wall_time_s": wall,
        "stopped_by": "wall_time" if tracker.time_up else "steps",
        "steps_per_s": tracker.steps_per_s(steps, time.perf_counter()),
        "train_reward_last_100": s["reward"],
        "train_cost_last_100": s["cost"],
        "train_success_last_100": s["success"],
        "lagrange_multiplier": getattr(model, "lagrange_multiplier", None),
        "cost_limit": cfg.cost_limit,
        "stages": stages,
        "init_from": init,
        "code_digest": code,
    }
    _write_json(out / "metrics.json", metrics)
    (out / f"checkpoint{ext}").unlink(missing_ok=True)
    return metrics


def _check_env_options(cfg: ContinuousTrainConfig, stages: list[str]) -> None:
    """Refuse ``env_options`` that some stage's task does not take (ValueError naming them)."""
    from crowdpilot.navigation.config import task_config

    for name in stages:
        try:
            task_config(name, **cfg.env_options)
        except TypeError as exc:
            raise ValueError(f"invalid env_options for {name}: {exc}") from exc


def _budget_note(cfg: ContinuousTrainConfig, n_stages: int) -> str | None:
    """What a run trains when ``steps`` is not a whole number of rollouts (``None`` if it is).

    PPO and PPO-Lagrangian update on rollouts of ``n_steps x num_envs`` env steps, SAC and
    REINFORCE step all worlds together; training ends at the first whole one at or past
    ``steps`` (a curriculum's stage ends can add up to one more per stage).
    """
    ppo = cfg.algo in ("ppo", "ppo-lag")
    unit = cfg.n_steps * cfg.num_envs if ppo else cfg.num_envs
    if cfg.steps % unit == 0:
        return None
    what = (
        f"rollouts of n_steps x num_envs = {cfg.n_steps} x {cfg.num_envs} = {unit} env steps"
        if ppo
        else f"vector steps of num_envs = {unit} env steps"
    )
    total = -(-cfg.steps // unit) * unit
    if n_stages > 1:
        return (
            f"steps {cfg.steps} is not a whole number of {what}: the curriculum trains up to "
            f"one more per stage"
        )
    return f"steps {cfg.steps} is not a whole number of {what}: this run trains {total} steps"


# -- loading policies without unpickling ---------------------------------------------------


def read_run_config(run: str | Path) -> dict[str, Any]:
    """``config.json`` of a continuous run.

    Raises:
        ValueError: not a run directory, corrupt config, not a continuous run.
    """
    path = Path(run) / "config.json"
    if not path.is_file():
        raise ValueError(f"{run}: not a run directory (no config.json)")
    cfg = read_json_object(path, "run config")
    if cfg.get("kind") != "continuous":
        raise ValueError(
            f"{run}: not a continuous-task run (its config.json names task "
            f"{cfg.get('task')!r}); grid-task runs are played by `crowdpilot evaluate`"
        )
    missing = [k for k in ("algo", "task") if not isinstance(cfg.get(k), str)]
    if missing:
        raise ValueError(f"{path}: corrupt run config: {', '.join(missing)} must be a string")
    try:
        # every field as training checks it (types, ranges, the task's env_options)
        values = {k: cfg[k] for k in config_keys() if k in cfg}
        if is_int(values.get("seed")) and values["seed"] > MAX_SEED:
            # runs of code before the bound stay readable: only new runs are held to it
            values["seed"] = MAX_SEED
        recorded = ContinuousTrainConfig(**values)
        _check_env_options(recorded, [_task_name(recorded.task)[1]])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: corrupt run config: {exc}") from exc
    return cfg


def is_continuous_run(run: str | Path) -> bool:
    """True if ``run`` is a directory with a continuous-task ``config.json``.

    Raises:
        ValueError: ``run`` has a corrupt ``config.json`` (not a JSON object), named.
    """
    path = Path(run) / "config.json"
    if not path.is_file():
        return False
    return read_json_object(path, "run config").get("kind") == "continuous"


def _check_layout(cfg: dict[str, Any], env_id: str, path: Path, use: str = "evaluated") -> None:
    """Refuse a run (config file ``path``) trained on another observation layout.

    ``use`` completes the error's "it cannot be ... there" (``"evaluated"``, or
    ``"used to initialise a run"`` for ``--init-from``).
    """
    obs = cfg.get("observation", {})
    obs = obs if isinstance(obs, dict) else {}
    want = {k: list(v) for k, v in OBS_SLICES.items()}
    raw = obs.get("slices")
    slices: dict[str, Any] = raw if isinstance(raw, dict) else {}
    if obs.get("dim") != OBS_DIM or slices != want:
        diff = sorted(k for k in set(want) | set(slices) if slices.get(k) != want.get(k))
        what = f"dim {obs.get('dim')}" + (f", slices {', '.join(diff)} differ" if diff else "")
        raise ValueError(
            f"{path}: the run was trained with another observation layout ({what}) than "
            f"{env_id} (dim {OBS_DIM}); it cannot be {use} there"
        )


def load_policy(run: str | Path, task: str | None = None) -> Any:
    """A deterministic batched policy ``(B, 108) -> (B, 2)`` from a run's final model.

    Reads only JSON and tensors (no unpickling; see the module docstring).

    Raises:
        ValueError: not a run, missing/corrupt model, or another observation layout.
    """
    run = Path(run)
    cfg = read_run_config(run)
    env_id, _ = _task_name(task or cfg["task"])
    _check_layout(cfg, env_id, run / "config.json")
    algo = cfg["algo"]
    path = model_file(run, algo)
    if algo == "reinforce":
        from crowdpilot.learning.reinforce import Reinforce

        model = Reinforce.load(path)
        if model.policy.obs_dim != OBS_DIM:
            raise ValueError(f"{path}: model expects {model.policy.obs_dim} observations")
        return lambda obs: model.predict(obs, deterministic=True)
    from crowdpilot.navigation.config import task_config
    from crowdpilot.navigation.env import action_space, observation_space

    state = _policy_weights(path)
    _, name = _task_name(cfg["task"])
    acts = action_space(task_config(name, **cfg.get("env_options", {})))
    obs_space = observation_space()
    net: dict[str, Any] = {"net_arch": list(cfg.get("net_arch", [64, 64]))}
    if algo == "sac":
        from stable_baselines3.sac.policies import SACPolicy

        policy: Any = SACPolicy(obs_space, acts, lambda _: 0.0, **net)
    else:
        from stable_baselines3.common.policies import ActorCriticPolicy

        policy = ActorCriticPolicy(obs_space, acts, lambda _: 0.0, **net)
    try:
        policy.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(
            f"{path}: weights do not fit a policy for {env_id} (observation {OBS_DIM}, "
            f"net_arch {net['net_arch']} of config.json): {load_error_reason(exc, 160)}"
        ) from exc
    policy.set_training_mode(False)

    def act(obs: np.ndarray) -> np.ndarray:
        a, _ = policy.predict(np.asarray(obs, dtype=np.float32), deterministic=True)
        return np.asarray(a, dtype=np.float64)

    return act


def model_file(run: str | Path, algo: str) -> Path:
    """The model file of a run: ``model.*``, else (training or killed) ``checkpoint.*``.

    Raises:
        ValueError: neither is there.
    """
    path = Path(run) / f"model{_ext(algo)}"
    if path.is_file():
        return path
    ck = Path(run) / f"checkpoint{_ext(algo)}"
    if not ck.is_file():
        raise ValueError(f"{path}: model file not found (training not finished?)")
    return ck


def _policy_weights(path: Path) -> dict[str, Any]:
    """The policy's state dict in an SB3 model zip (its ``policy.pth``), never unpickled.

    Raises:
        ValueError: naming ``path``: not a zip, no ``policy.pth``, unreadable tensors.
    """
    import torch as th

    try:
        with zipfile.ZipFile(path) as z:
            raw = z.read("policy.pth")
    except (zipfile.BadZipFile, KeyError, RuntimeError, EOFError, OSError) as exc:
        raise ValueError(
            f"{path}: corrupt or unreadable model file ({load_error_reason(exc)})"
        ) from exc
    try:
        state = th.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except (KeyError, RuntimeError, EOFError, OSError, pickle.UnpicklingError) as exc:
        raise ValueError(
            f"{path}: corrupt model file: its policy.pth does not load as torch weights "
            f"({type(exc).__name__}: {load_error_reason(exc)})"
        ) from exc
    if not isinstance(state, dict):
        raise ValueError(f"{path}: corrupt model file (policy.pth is not a state dict)")
    return state


#: Algorithms whose policies have the same parameters (``--init-from`` crosses within one).
_POLICY_KIND = {
    "ppo": "actor-critic",
    "ppo-lag": "actor-critic",
    "sac": "sac",
    "reinforce": "reinforce",
}


def _init_source(cfg: ContinuousTrainConfig) -> tuple[dict[str, Any], Any]:
    """Check ``cfg.init_from`` and say how to load it.

    Returns the record for ``metrics.json`` (``run``, ``algo``, ``steps``, ``wall_time_s``,
    ``code_digest`` of the source, ``None`` where its metrics do not say) and a function
    ``load(model)`` that copies the source's final policy weights into a new model.

    Raises:
        ValueError: naming the source: not a continuous run, another observation layout, a
            policy of another kind or net_arch, not finished (no final model), corrupt.
    """
    src = Path(str(cfg.init_from))
    src_cfg = read_run_config(src)
    env_id, _ = _task_name(cfg.task)
    _check_layout(src_cfg, env_id, src / "config.json", "used to initialise a run")
    algo = src_cfg["algo"]
    if _POLICY_KIND.get(algo) != _POLICY_KIND[cfg.algo]:
        raise ValueError(
            f"{src}: a {algo!r} run cannot initialise a {cfg.algo!r} policy (--init-from "
            "crosses only between ppo and ppo-lag)"
        )
    arch = list(src_cfg.get("net_arch", [64, 64]))
    if algo != "reinforce" and arch != list(cfg.net_arch):
        raise ValueError(
            f"{src}: its policy has net_arch {arch}, this run's is {list(cfg.net_arch)}"
        )
    path = src / f"model{_ext(algo)}"
    if not path.is_file():
        raise ValueError(f"{path}: not found: --init-from needs a finished run")
    metrics = (
        read_json_object(src / "metrics.json", "training metrics")
        if (src / "metrics.json").is_file()
        else {}
    )
    record = {
        "run": str(src),
        "algo": algo,
        "steps": metrics.get("steps"),
        "wall_time_s": metrics.get("wall_time_s"),
        "code_digest": metrics.get("code_digest"),
    }
    if algo == "reinforce":
        from crowdpilot.learning.reinforce import Reinforce

        weights = Reinforce.load(path).policy.state_dict()
    else:
        weights = _policy_weights(path)

    def load(model: Any) -> None:
        try:
            model.policy.load_state_dict(weights)
        except RuntimeError as exc:
            raise ValueError(
                f"{path}: weights do not fit this run's policy: {load_error_reason(exc, 160)}"
            ) from exc

    return record, load


def evaluate_continuous_run(
    run: str | Path,
    task: str | None = None,
    episodes: int = 100,
    seed: int = 10_000,
    num_envs: int = 16,
    env_options: dict[str, Any] | None = None,
    shield: Any = None,
    progress: bool = False,
    per_episode: bool = False,
) -> dict[str, Any]:
    """Evaluate a run's final policy: the metrics of :mod:`crowdpilot.evaluation.metrics`.

    Episode ``i`` is seeded ``seed + i``; the task defaults to the one trained on (the last
    curriculum stage) with the run's ``env_options``, updated by ``env_options`` (e.g.
    ``{"cost_terms": ["hazard", "pedestrian"]}`` to score a run trained with a wider cost).
    ``shield``: a :class:`~crowdpilot.navigation.shield.PredictiveShield` filtering the
    policy's commands; a run trained with ``shield = true`` gets its own shield by default.
    ``per_episode`` adds each episode's values and the cost by second
    (:func:`~crowdpilot.evaluation.metrics.episode_details`). Besides the metrics the result
    names the ``task``, ``algo``, ``run``, ``seed`` and ``model_file`` (``model.zip``, or for a
    run that has not finished its latest ``checkpoint.zip``, which a note on stderr points out).
    """
    from crowdpilot.evaluation.runner import evaluate_policy

    cfg = read_run_config(run)
    env_id, _ = _task_name(task or cfg["task"])
    policy = load_policy(run, env_id)
    if model_file(run, cfg["algo"]).name.startswith("checkpoint"):
        print(
            f"note: {run} has no final model; evaluating its latest checkpoint",
            file=sys.stderr,
        )
    options = {**cfg.get("env_options", {}), **(env_options or {})}
    if shield is None and cfg.get("shield"):
        shield = make_shield(cfg.get("shield_options", {}))
    res = evaluate_policy(
        env_id,
        policy,
        episodes,
        seed=seed,
        num_envs=num_envs,
        options=options,
        shield=shield,
        progress=progress,
        per_episode=per_episode,
    )
    model = model_file(run, cfg["algo"])
    return {
        "task": env_id,
        "algo": cfg["algo"],
        "run": str(run),
        "model_file": model.name,
        "seed": seed,
        **res,
    }


def single_obs_policy(run: str, env: Any, seed: int) -> Any:
    """``--policy RUN_DIR`` loader for ``crowdpilot render``: obs ``(108,)`` -> action ``(2,)``."""
    task = getattr(getattr(env, "unwrapped", env), "config", None)
    name = getattr(task, "task", None)
    batched = load_policy(run, name)
    cfg = read_run_config(run)
    engine = getattr(getattr(env, "unwrapped", env), "engine", None)
    if cfg.get("shield") and engine is not None:
        # A run trained behind the shield is shown behind it (the render is of what it does).
        shield = make_shield(cfg.get("shield_options", {}))
        return lambda obs: shield.filter_engine(engine, batched(np.asarray(obs)[None]))[0]
    return lambda obs: batched(np.asarray(obs)[None])[0]
