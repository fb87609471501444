"""Play a policy on a continuous navigation task and record episodes for :mod:`.metrics`.

:func:`record_episodes` runs ``episodes`` episodes in chunks of ``num_envs`` worlds of one
batched engine (no per-env Python loop per step). Episode ``i`` is world ``i % num_envs`` of
chunk ``i // num_envs``, seeded ``seed + i``, so on the Goal tasks it is the same episode as
``gymnasium.make(task).reset(seed=seed + i)`` whatever ``num_envs`` is (Crowd draws its spawns
from one shared generator per chunk). Each world plays exactly one episode; worlds that have
finished are stepped on with their results ignored until the chunk is done.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from crowdpilot.evaluation.metrics import (
    EpisodeRecord,
    episode_details,
    summarize,
    time_to_collision,
)
from crowdpilot.navigation.engine import (
    C_COST,
    C_OBSTACLE,
    C_PEDESTRIAN,
    F_GOAL,
    F_TERM,
    F_TRUNC,
    P_AMAX,
    P_AMIN,
    R_PSI,
    R_V,
    R_X,
    R_Y,
)
from crowdpilot.provenance import code_digest

#: A batched policy: observations ``(B, 108)`` -> actions ``(B, 2)``.
BatchPolicy = Callable[[np.ndarray], np.ndarray]


def _task_name(task: str) -> str:
    from crowdpilot.envs import resolve_env_id

    env_id = resolve_env_id(task)
    name = env_id.split("/")[-1].split("-")[0]
    if "Grid" in name:
        raise ValueError(f"{env_id} is a grid task, not a continuous navigation task")
    return name


def record_episodes(
    task: str,
    policy: BatchPolicy,
    episodes: int,
    seed: int = 0,
    num_envs: int = 16,
    options: dict[str, Any] | None = None,
    shield: Any = None,
    progress: bool = False,
) -> list[EpisodeRecord]:
    """Play ``episodes`` episodes of ``task`` with ``policy`` and record them.

    Args:
        task: Env id or short name (``Goal1``).
        policy: Batched policy ``(B, 108) -> (B, 2)``.
        episodes: Number of episodes (>= 1).
        seed: Seed of episode 0 (episode ``i`` uses ``seed + i``).
        num_envs: Worlds stepped together.
        options: Task options (:class:`~crowdpilot.navigation.config.NavConfig` fields).
        shield: A safety layer between the policy and the robot (anything with
            ``filter_engine(engine, commands) -> commands``: the
            :class:`~crowdpilot.navigation.shield.PredictiveShield`, the
            :class:`~crowdpilot.navigation.planner_filter.PlannerFilter`), or None. Each
            record then has its ``interventions`` (steps whose executed command differs from
            the policy's, both clipped to the engine's command range) and, for a layer with a
            ``handed``
            attribute (``(B,)`` bool: worlds it has taken over), ``handed_over``.
        progress: Show a tqdm bar of finished episodes on stderr (off when not a terminal).

    Returns:
        One :class:`EpisodeRecord` per episode, in episode order.
    """
    from crowdpilot.navigation.env import NavigationVectorEnv

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    name = _task_name(task)
    records: list[EpisodeRecord] = []
    b = min(num_envs, episodes)
    venv = NavigationVectorEnv(num_envs=b, task=name, **(options or {}))
    dt = venv.config.physics_dt * venv.config.frame_skip
    e = venv.engine
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"evaluating {name}", unit="episode", disable=None)
    lo, hi = float(e.params[P_AMIN]), float(e.params[P_AMAX])  # the executed command range
    for start in range(0, episodes, b):
        n = min(b, episodes - start)
        venv.seed_worlds(seed + start)
        e.reset_worlds()
        obs = e.obs.copy()
        pos = [e.robot[:, [R_X, R_Y]].copy()]
        goals = [e.goal.copy()]
        rew, cost, coll, gap, ttc, replaced = [], [], [], [], [], []
        alive = np.ones(b, dtype=bool)
        alive[n:] = False
        end = np.full(b, -1, dtype=np.int64)
        success = np.zeros(b, dtype=bool)
        trunc = np.zeros(b, dtype=bool)
        handed = np.zeros(b, dtype=bool)
        rule = False  # the layer has a handover rule
        t = 0
        while alive.any():
            act = np.asarray(policy(obs), dtype=np.float64).reshape(b, -1)
            if shield is not None:
                wanted = np.clip(act, lo, hi)  # what the engine would execute
                act = shield.filter_engine(e, act)
                replaced.append(np.any(np.clip(act, lo, hi) != wanted, axis=1))
                took = getattr(shield, "handed", None)  # a layer that took a world over
                if took is not None:
                    rule = True
                    handed |= np.asarray(took, dtype=bool) & alive
            e.step(act)
            obs = e.obs.copy()
            pos.append(e.robot[:, [R_X, R_Y]].copy())
            goals.append(e.goal.copy())
            rew.append(e.reward.copy())
            cost.append(e.costs[:, C_COST].copy())
            coll.append((e.costs[:, C_PEDESTRIAN] > 0) | (e.costs[:, C_OBSTACLE] > 0))
            gap.append(e.extra[:, 0].copy())
            ttc.append(_ttc(e))
            done = (e.flags[:, F_TERM] | e.flags[:, F_TRUNC]) & alive
            if done.any():
                success[done] = e.flags[done, F_GOAL]
                trunc[done] = e.flags[done, F_TRUNC]
                end[done] = t + 1
                alive &= ~done
                if bar is not None:
                    bar.update(int(done.sum()))
            t += 1
        p = np.stack(pos, axis=1)
        gs = np.stack(goals, axis=1)
        arrays = [np.stack(x, axis=1) for x in (rew, cost, coll, gap, ttc)]
        layer = np.stack(replaced, axis=1) if replaced else None
        for w in range(n):
            k = int(end[w])
            records.append(
                EpisodeRecord(
                    dt=dt,
                    positions=p[w, : k + 1],
                    goal=gs[w, 0],
                    goals=gs[w, : k + 1],
                    rewards=arrays[0][w, :k],
                    costs=arrays[1][w, :k],
                    collisions=arrays[2][w, :k].astype(bool),
                    pedestrian_gaps=arrays[3][w, :k],
                    time_to_collision=arrays[4][w, :k],
                    success=bool(success[w]),
                    truncated=bool(trunc[w]),
                    goal_radius=float(venv.config.goal_size),
                    interventions=None if layer is None else layer[w, :k],
                    handed_over=bool(handed[w]) if rule else None,
                )
            )
    if bar is not None:
        bar.close()
    return records


def _ttc(e: Any) -> np.ndarray:
    """Minimum time to contact with an active pedestrian per world ``(B,)`` seconds."""
    if e.ped_pos.shape[1] == 0:
        return np.full(e.num_envs, np.inf)
    psi, v = e.robot[:, R_PSI], e.robot[:, R_V]
    rv = np.stack([v * np.cos(psi), v * np.sin(psi)], axis=1)
    rel_p = e.ped_pos - e.robot[:, None, [R_X, R_Y]]
    rel_v = e.ped_vel - rv[:, None, :]
    t = time_to_collision(rel_p, rel_v, e.ped_radius + e.robot_radius)
    t = np.where(e.ped_active, t, np.inf)
    return np.asarray(t.min(axis=1))


def evaluate_policy(
    task: str,
    policy: BatchPolicy,
    episodes: int,
    seed: int = 0,
    num_envs: int = 16,
    options: dict[str, Any] | None = None,
    shield: Any = None,
    progress: bool = False,
    records_out: list[EpisodeRecord] | None = None,
    per_episode: bool = False,
) -> dict[str, Any]:
    """:func:`record_episodes` then :func:`~crowdpilot.evaluation.metrics.summarize`.

    The summary also has ``code_digest`` (:func:`crowdpilot.provenance.code_digest`, the
    code that produced it). With a ``shield``, it also has ``shield``: its options,
    ``override_rate`` (the fraction of the policy's commands it replaced) and
    ``fallback_rate`` (the fraction of steps without a safe candidate). A ``records_out``
    list receives the recorded episodes (for metrics beyond the summary). ``per_episode``
    adds :func:`~crowdpilot.evaluation.metrics.episode_details` (``per_episode``,
    ``cost_by_second``).
    """
    code = code_digest()  # before playing: the code that was loaded
    recs = record_episodes(
        task, policy, episodes, seed=seed, num_envs=num_envs, options=options, shield=shield,
        progress=progress,
    )  # fmt: skip
    if records_out is not None:
        records_out.extend(recs)
    out = summarize(recs)
    out["code_digest"] = code
    if per_episode:
        out.update(episode_details(recs, seed))
    if shield is not None:
        out["shield"] = shield.describe()
    return out
