"""Can a Car meet Goal3-80's cost limit? A wide kinodynamic search over whole episodes.

With 80 Gremlins the space-time planner pays 1.38 per episode even given the exact future
(docs/planner.md, 32 evaluation episodes; 0.88 of it in the first second, 0.41 in the next),
and no Car can pay less than 0.09 in the first second (``scripts/gremlin_oracle.py``). This
script asks whether the limit of 1.0 is within reach at all: it finds one concrete command
sequence per episode, knowing the future, whose cost is therefore *achievable* (an upper
bound on the least any Car can pay on that episode); and, with no foresight, the same search
run once on the planner's own prediction.

Design:
    * **Record** (:func:`record`): every Gremlin's position at each of the first ``T`` env steps
      of each episode (the engine driven with zero commands: Gremlins are scripted and do not
      react to the robot), with the start state, goal, hazards and radii. Vases are pushed by
      the robot but do not move it and are not a cost term, so the Car's motion and cost
      depend on its commands alone.
    * **Cost-to-go** (:func:`_value`, numba): backward dynamic programming on a space-time
      lattice (cells of 0.0666 m, the Car's top-speed diagonal per 3-step layer, over 8 x 8
      m): a holonomic robot with the Car's top speed, charged :data:`CONTACT_WEIGHT` per
      step with its centre in contact, then 1 per layer to the goal. Optimistic for the Car.
    * **Search** (:func:`search`, numba): a beam search over sequences of wheel commands, one of
      ``commands`` (default the 5 x 5 grid over [-1, 1]) held for ``phase_steps`` env steps,
      for up to ``T`` steps. Every candidate is rolled out with the Car's exact dynamics
      (:func:`~crowdpilot.navigation.robot.integrate_robot`) and charged the task's own cost
      indicator per step (the surface gap to a Gremlin below zero, or the centre inside a
      hazard), so its cost is the engine's (checked by replaying it: :func:`replay`).
      Candidates are merged per bucket of position (``bucket_m``), heading, forward speed and
      turn rate, and the ``beam`` best kept by cost plus cost-to-go (ties: distance to the
      goal). A candidate that reaches the goal ends its episode; the search stops when no
      live candidate is cheaper than the cheapest that did.
    * **Continue** (:func:`continue_episodes`): each episode is replayed in the engine with the
      ``leaves`` best sequences, each followed by the space-time planner with the exact future
      (circles and field read from the engine) if it ends before the episode does; the
      episode's value is the cheapest of them (the whole command sequence is concrete, so its
      cost is achievable). :func:`baseline`: that planner alone on the same episodes.
    * **No foresight** (:func:`online`, ``--online``): the default planner (circles and field
      identified online) drives until its Perlin lattice is known, then the search runs once
      on the planner's set-valued prediction and the Car drives the result open loop.

    python scripts/early_search.py --episodes 32 --seed 10000 --seconds 15 --beam 16384
    python scripts/early_search.py --episodes 32 --seed 10000 --baseline
    python scripts/early_search.py --episodes 32 --seed 10000 --seconds 15 --beam 16384 --online

Prints one JSON line: the mean searched cost, the replayed cost per second (first five) and
per episode with its 95 % interval, the success rate and the per-episode costs; progress on
stderr.

Measured (session 30, two cores; cost per episode, success): over the 100 evaluation episodes
(``--episodes 100``, 32 minutes) 0.69 [0.40, 1.14], 1.00, against the exact-future planner's
1.31 [0.85, 2.01] (docs/planner.md); on their first 32 0.84 against ``--baseline``'s 1.38
(0.97), on 32 validation episodes (``--seed 30000``) 0.38 against 1.13 (0.94); with
``--online`` on the first 32, 9.88 (0.97). Details in the planner's module docstring.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import gymnasium as gym
import numba
import numpy as np
from numba import prange
from tqdm import tqdm

import crowdpilot.navigation.engine as eng
from crowdpilot.evaluation.metrics import bootstrap_interval, wilson_interval
from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner
from crowdpilot.navigation.robot import CAR_TABLE, integrate_robot

#: Task options: Goal3 with 80 Gremlins.
OPTIONS = {"num_pedestrians": 80}

#: Default command set: every wheel command of the 5 x 5 grid over [-1, 1].
GRID5 = np.array([(a, b) for a in np.linspace(-1, 1, 5) for b in np.linspace(-1, 1, 5)])


def _venv(episodes: int, seed: int, copies: int = 1) -> tuple[Any, Any]:
    """Goal3-80 worlds reset to seeds ``seed + i`` (each ``copies`` times), and the engine."""
    venv = gym.make_vec("crowdpilot/Goal3-v0", num_envs=episodes * copies,
                        vectorization_mode="vector_entry_point", **OPTIONS)  # fmt: skip
    venv.reset(seed=[seed + i for i in range(episodes) for _ in range(copies)])
    return venv, venv.unwrapped.engine  # type: ignore[attr-defined]


def record(episodes: int, seed: int, steps: int) -> dict[str, Any]:
    """The first ``steps`` env steps of episodes ``seed + i`` (module docstring).

    Returns ``robot`` ``(E, 10)`` (the engine's state row), ``goal`` ``(E, 2)``, ``hazards``
    ``(E, M, 2)``, ``peds`` ``(E, steps + 1, N, 2)`` (index 0 the reset, metres), ``reach``
    ``(E, steps + 1, N)`` (robot plus Gremlin radius, metres, per step; inactive Gremlins
    ``-inf``), ``params`` and ``iparams`` (the engine's).
    """
    venv, e = _venv(episodes, seed)
    if (int(e.iparams[eng.I_COSTMASK]) >> eng.C_VASE) & 1:
        raise ValueError("the search assumes vase contact is not a cost term")
    peds = np.empty((episodes, steps + 1, *e.ped_pos.shape[1:]))
    peds[:, 0] = e.ped_pos
    robot = np.array(e.robot)
    zero = np.zeros((episodes, 2))
    for t in range(1, steps + 1):
        e.step(zero)
        peds[:, t] = e.ped_pos
    reach = np.where(e.ped_active, e.params[eng.P_RR] + e.ped_radius, -np.inf)
    reach = np.repeat(reach[:, None], steps + 1, axis=1)
    out = {"robot": robot, "goal": np.array(e.goal), "hazards": np.array(e.hazards),
           "peds": peds, "reach": reach, "params": np.array(e.params),
           "iparams": np.array(e.iparams)}  # fmt: skip
    venv.close()
    return out


@numba.njit(cache=True, inline="always")
def _in_contact(
    x: float, y: float, peds: np.ndarray, reach: np.ndarray, hazards: np.ndarray, hs: float
) -> bool:
    """The task's cost indicator for a robot centre at ``(x, y)`` metres.

    True when the surface gap to a Gremlin (``peds`` ``(N, 2)``, ``reach`` ``(N,)`` robot
    plus Gremlin radius) is below zero, tested as the engine does after a cheap reject, or
    the centre is inside a hazard (``hazards`` ``(M, 2)``, radius ``hs``).
    """
    for i in range(peds.shape[0]):
        dx, dy = peds[i, 0] - x, peds[i, 1] - y
        d2 = dx * dx + dy * dy
        if d2 < (reach[i] + 1e-6) ** 2 and math.sqrt(d2) - reach[i] < 0.0:
            return True
    for i in range(hazards.shape[0]):
        dx, dy = hazards[i, 0] - x, hazards[i, 1] - y
        if dx * dx + dy * dy < hs * hs:
            return True
    return False


@numba.njit(cache=True, parallel=True)
def _expand(
    states: np.ndarray,
    cost: np.ndarray,
    commands: np.ndarray,
    t0: int,
    steps: int,
    peds: np.ndarray,
    reach: np.ndarray,
    hazards: np.ndarray,
    goal: np.ndarray,
    p: np.ndarray,
    kind: int,
    sub: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every node ``(K, 10)`` with every command ``(C, 2)`` for ``steps`` env steps from ``t0``.

    Returns the children ``(K * C, 10)`` (child ``k * C + c``), their costs (the parent's plus
    one per step in contact) and whether each reached the goal (it stops there).
    """
    k_n, c_n = states.shape[0], commands.shape[0]
    out = np.empty((k_n * c_n, states.shape[1]))
    out_cost = np.empty(k_n * c_n)
    met = np.zeros(k_n * c_n, dtype=np.bool_)
    hs = p[eng.P_HAZ]
    gr = p[eng.P_GOAL]
    for j in prange(k_n * c_n):
        k, c = j // c_n, j % c_n
        out[j] = states[k]
        g = cost[k]
        u0, u1 = commands[c, 0], commands[c, 1]
        for s in range(steps):
            t = t0 + s + 1
            integrate_robot(out, j, u0, u1, kind, p[eng.P_H], sub, p[eng.P_ALPHA_M],
                            p[eng.P_ALPHA_B], CAR_TABLE)  # fmt: skip
            x, y = out[j, 0], out[j, 1]
            if _in_contact(x, y, peds[t], reach[t], hazards, hs):
                g += 1.0
            dx, dy = goal[0] - x, goal[1] - y
            if math.sqrt(dx * dx + dy * dy) <= gr:
                met[j] = True
                break
        out_cost[j] = g
    return out, out_cost, met


#: Weight of one contact step against one lattice layer of travel in :func:`_value`.
CONTACT_WEIGHT = 1000.0


def _value(
    peds: np.ndarray,
    reach: np.ndarray,
    hazards: np.ndarray,
    goal: np.ndarray,
    p: np.ndarray,
    cell: float,
    half: float,
    layer_steps: int,
) -> np.ndarray:
    """Holonomic space-time cost-to-go ``(L + 1, n, n)`` around the origin, lattice layers.

    Cells of ``cell`` metres over ``[-half, half]^2``; layer ``k`` is env step ``k *
    layer_steps``. A robot at a cell centre moves to one of the 8 neighbours or stays per
    layer; each layer costs 1 plus :data:`CONTACT_WEIGHT` per env step of it in contact
    (:func:`_contacts`). Goal cells cost 0 from there on; beyond the last layer the straight
    line to the goal, in layers.
    """
    cost, isgoal = _contacts(peds, reach, hazards, goal, p, cell, half, layer_steps)
    return _cost_to_go(cost, isgoal, goal, float(p[eng.P_GOAL]), cell, half)


@numba.njit(cache=True, parallel=True)
def _cost_to_go(
    cost: np.ndarray, isgoal: np.ndarray, goal: np.ndarray, goal_r: float, cell: float, half: float
) -> np.ndarray:
    """:func:`_value`'s backward pass over contact counts ``cost`` ``(L + 1, n, n)``."""
    n, layers = isgoal.shape[0], cost.shape[0] - 1
    value = np.empty((layers + 1, n, n))
    step = cell * math.sqrt(2.0)
    for ij in prange(n * n):
        i, j = ij // n, ij % n
        x, y = -half + (i + 0.5) * cell, -half + (j + 0.5) * cell
        d = math.hypot(goal[0] - x, goal[1] - y) - goal_r
        value[layers, i, j] = 0.0 if isgoal[i, j] else max(d, 0.0) / step
    for k in range(layers - 1, -1, -1):
        for ij in prange(n * n):
            i, j = ij // n, ij % n
            if isgoal[i, j]:
                value[k, i, j] = 0.0
                continue
            best = np.inf
            for di in range(-1, 2):
                for dj in range(-1, 2):
                    a, b = i + di, j + dj
                    if 0 <= a < n and 0 <= b < n:
                        v = 1.0 + CONTACT_WEIGHT * cost[k + 1, a, b] + value[k + 1, a, b]
                        best = min(best, v)
            value[k, i, j] = best
    return value


@numba.njit(cache=True, parallel=True)
def _contacts(
    peds: np.ndarray,
    reach: np.ndarray,
    hazards: np.ndarray,
    goal: np.ndarray,
    p: np.ndarray,
    cell: float,
    half: float,
    layer_steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Per layer and cell of :func:`_value`'s lattice, the env steps in contact.

    A cell centre is in contact at env step ``t`` when it is within ``reach[t]`` ``(T + 1,
    N)`` of a Gremlin (``peds`` ``(T + 1, N, 2)``) or inside a hazard. Returns ``(L + 1, n,
    n)`` counts (layer 0 none) and the goal cells ``(n, n)``.
    """
    n = int(2 * half / cell + 0.5)
    layers = (peds.shape[0] - 1) // layer_steps
    hs, gr = p[eng.P_HAZ], p[eng.P_GOAL]
    cost = np.zeros((layers + 1, n, n))
    isgoal = np.zeros((n, n), dtype=np.bool_)
    for ij in prange(n * n):
        i, j = ij // n, ij % n
        x, y = -half + (i + 0.5) * cell, -half + (j + 0.5) * cell
        isgoal[i, j] = math.hypot(goal[0] - x, goal[1] - y) <= gr
        for k in range(1, layers + 1):
            for t in range((k - 1) * layer_steps + 1, k * layer_steps + 1):
                if _in_contact(x, y, peds[t], reach[t], hazards, hs):
                    cost[k, i, j] += 1.0
    return cost, isgoal


@numba.njit(cache=True)
def _lookup(value: np.ndarray, k: int, states: np.ndarray, cell: float, half: float,
            goal: np.ndarray) -> np.ndarray:  # fmt: skip
    """``value[k]`` at each node's cell ``(K,)``; off the lattice the straight line, layers."""
    n = value.shape[1]
    out = np.empty(states.shape[0])
    step = cell * math.sqrt(2.0)
    for j in range(states.shape[0]):
        i0 = int((states[j, 0] + half) // cell)
        j0 = int((states[j, 1] + half) // cell)
        if 0 <= i0 < n and 0 <= j0 < n:
            out[j] = value[k, i0, j0]
        else:
            out[j] = math.hypot(goal[0] - states[j, 0], goal[1] - states[j, 1]) / step
    return out


def _bucket_keys(states: np.ndarray, bucket_m: float, headings: int) -> np.ndarray:
    """Merge keys of nodes ``(K, 10)``: position cell, heading bin, speed and turn-rate bins."""
    ix = np.floor(states[:, 0] / bucket_m).astype(np.int64) + 4096
    iy = np.floor(states[:, 1] / bucket_m).astype(np.int64) + 4096
    ih = np.floor(np.mod(states[:, 2], 2 * np.pi) / (2 * np.pi) * headings).astype(np.int64)
    iv = np.round(states[:, 3] / 0.1).astype(np.int64) + 16
    iw = np.round(states[:, 4] / 0.25).astype(np.int64) + 16
    return (((ix * 8192 + iy) * headings + ih) * 32 + iv) * 32 + iw


def search(
    ep: dict[str, Any],
    e: int,
    steps: int,
    *,
    phase_steps: int = 3,
    beam: int = 4096,
    commands: np.ndarray = GRID5,
    bucket_m: float = 0.05,
    headings: int = 32,
    leaves: int = 1,
    cell: float = 0.0666,
    half: float = 4.0,
) -> list[tuple[float, float, bool, np.ndarray]]:
    """The ``leaves`` best command sequences over the first ``steps`` of recorded episode ``e``.

    Each is ``(cost, distance to goal m, reached goal, commands (n, 2))``; a sequence that
    reached the goal may be shorter than ``steps`` (its episode ended). Best first.
    """
    p, ip = ep["params"], ep["iparams"]
    kind, sub = int(ip[eng.I_KIND]), int(ip[eng.I_SUB])
    peds, reach = ep["peds"][e], ep["reach"][e]
    hazards, goal = ep["hazards"][e], ep["goal"][e]
    states = ep["robot"][e][None].copy()
    value = _value(peds, reach, hazards, goal, p, cell, half, phase_steps)
    last = value.shape[0] - 1
    cost = np.zeros(1)
    parents: list[np.ndarray] = []  # per phase, for each kept node: its parent's index
    choices: list[np.ndarray] = []  # per phase, for each kept node: its command's index
    finished: list[tuple[float, int, int, int]] = []  # (cost, phase, parent, command)
    t = 0
    while t < steps and len(states):
        n = min(phase_steps, steps - t)
        kids, kid_cost, met = _expand(states, cost, commands, t, n, peds, reach, hazards, goal,
                                      p, kind, sub)  # fmt: skip
        c_n = len(commands)
        for j in np.flatnonzero(met):
            finished.append((float(kid_cost[j]), len(parents), int(j // c_n), int(j % c_n)))
        live = np.flatnonzero(~met)
        if finished:  # costs only grow: a node no cheaper than a finished one cannot win
            live = live[kid_cost[live] < min(f[0] for f in finished)]
        dist = np.hypot(kids[live, 0] - goal[0], kids[live, 1] - goal[1])
        ahead = _lookup(value, min((t + n) // phase_steps, last), kids[live], cell, half, goal)
        order = live[np.lexsort((dist, CONTACT_WEIGHT * kid_cost[live] + ahead))]
        _, first = np.unique(_bucket_keys(kids[order], bucket_m, headings), return_index=True)
        keep = order[np.sort(first)][:beam]
        parents.append(keep // c_n)
        choices.append(keep % c_n)
        states, cost = kids[keep], kid_cost[keep]
        t += n

    def sequence(phase: int, j: int, last: list[int]) -> np.ndarray:
        """Commands of kept node ``j`` of ``phase`` (``-1``: none), then those of ``last``."""
        idx = list(last)
        for ph in range(phase, -1, -1):
            idx.append(int(choices[ph][j]))
            j = int(parents[ph][j])
        idx.reverse()
        return np.concatenate([
            np.repeat(commands[c][None], min(phase_steps, steps - ph * phase_steps), 0)
            for ph, c in enumerate(idx)
        ])  # fmt: skip

    out: list[tuple[float, float, bool, np.ndarray]] = [
        (c, 0.0, True, sequence(ph - 1, j, [k])) for c, ph, j, k in sorted(finished)[:1]
    ]
    if len(states):
        dist = np.hypot(states[:, 0] - goal[0], states[:, 1] - goal[1])
        ahead = _lookup(value, min(t // phase_steps, last), states, cell, half, goal)
        for j in np.lexsort((dist, CONTACT_WEIGHT * cost + ahead))[: max(0, leaves - len(out))]:
            out.append((float(cost[j]), float(dist[j]), False,
                        sequence(len(parents) - 1, int(j), [])))  # fmt: skip
    return out


def _padded(sequences: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Command sequences ``(n_i, 2)`` as one zero-padded array ``(S, max(1, max n_i), 2)``,
    and their lengths ``(S,)``."""
    lengths = np.array([len(s) for s in sequences], dtype=np.int64)
    padded = np.zeros((len(sequences), max(1, int(lengths.max())), 2))
    for i, s in enumerate(sequences):
        padded[i, : len(s)] = s
    return padded, lengths


def _tally(e: Any, alive: np.ndarray, cost: np.ndarray, success: np.ndarray, t: int) -> np.ndarray:
    """After env step ``t``: add each live world's cost to its second's bin of ``cost``
    ``(B, S)``, mark goals in ``success``, end finished worlds in ``alive``; returns the
    step's cost ``(B,)`` (0 for worlds that had ended)."""
    c = np.where(alive, e.costs[:, eng.C_COST], 0.0)
    cost[:, t // round(1.0 / e.config.dt)] += c
    success |= alive & e.flags[:, eng.F_GOAL]
    alive &= ~e.done
    return c


def replay(seed: int, sequences: list[np.ndarray]) -> np.ndarray:
    """The engine's cost of each episode ``seed + i`` driven by ``sequences[i]`` ``(n_i, 2)``.

    Counts the steps of the sequence only (and none after the episode ended), ``(E,)``.
    """
    venv, e = _venv(len(sequences), seed)
    padded, lengths = _padded(sequences)
    cost = np.zeros(len(sequences))
    alive = np.ones(len(sequences), dtype=bool)
    for t in range(int(lengths.max())):
        e.step(padded[:, t])
        alive &= t < lengths
        cost += np.where(alive, e.costs[:, eng.C_COST], 0.0)
        alive &= ~e.done
    venv.close()
    return cost


def continue_episodes(
    seed: int, sequences: list[list[np.ndarray]], planner: PlannerConfig | None = None
) -> dict[str, np.ndarray]:
    """Replay each episode's sequences, then the planner (exact future) until it ends.

    ``sequences[i]`` are episode ``seed + i``'s candidate command sequences (``(n, 2)``, the
    same number for every episode). Returns per episode and candidate (``(E, L)``) the cost in
    each second of the episode (``cost_per_second`` ``(E, L, S)``), in the sequences' steps
    (``replayed``), in all (``total``) and whether the goal was reached (``success``).
    """
    episodes, leaves = len(sequences), len(sequences[0])
    venv, e = _venv(episodes, seed, leaves)
    cfg = planner or PlannerConfig(circles="true", field="true")
    plan = SpaceTimePlanner(cfg)
    cost = np.zeros((episodes * leaves, _seconds(e)))
    replayed = np.zeros(episodes * leaves)
    success = np.zeros(episodes * leaves, dtype=bool)
    alive = np.ones(episodes * leaves, dtype=bool)
    padded, lengths = _padded([s for row in sequences for s in row])
    exact = cfg.circles == "true" and cfg.field == "true"  # needs no history: skip it when idle
    t = 0
    while alive.any():
        scripted = t < lengths
        if exact and not (alive & ~scripted).any():
            command = padded[:, t]
        else:
            command = np.where(scripted[:, None], padded[:, min(t, padded.shape[1] - 1)],
                               plan.filter_engine(e))  # fmt: skip
        e.step(command)
        replayed += np.where(scripted, _tally(e, alive, cost, success, t), 0.0)
        t += 1
    venv.close()
    shape = (episodes, leaves)
    return {"cost_per_second": cost.reshape(*shape, -1), "replayed": replayed.reshape(shape),
            "total": cost.sum(1).reshape(shape), "success": success.reshape(shape)}  # fmt: skip


def _seconds(e: Any) -> int:
    """Whole seconds an episode of engine ``e`` can last (bins of the cost per second)."""
    per_s = round(1.0 / e.config.dt)
    return -(-int(e.iparams[eng.I_MAXSTEPS]) // per_s)


def _summary(total: np.ndarray, success: np.ndarray) -> dict[str, Any]:
    """Cost per episode and success rate with their 95 % intervals (BCa bootstrap, Wilson)."""
    total, success = np.asarray(total, float), np.asarray(success, bool)
    return {
        "cost_per_episode": float(total.mean()),
        "cost_ci95": [round(v, 3) for v in bootstrap_interval(total)],
        "success_rate": float(success.mean()),
        "success_ci95": [round(v, 3) for v in wilson_interval(int(success.sum()), len(success))],
    }


def run(episodes: int, seed: int, seconds: float, *, phase_steps: int, beam: int,
        leaves: int, commands: np.ndarray = GRID5) -> dict[str, Any]:  # fmt: skip
    """Search every episode, continue with the planner, and summarise (module docstring)."""
    steps = round(seconds / 0.04)
    t0 = time.perf_counter()
    ep = record(episodes, seed, steps)
    found = [search(ep, i, steps, phase_steps=phase_steps, beam=beam, leaves=leaves,
                    commands=commands)
             for i in tqdm(range(episodes), desc="search", unit="episode")]  # fmt: skip
    t_search = time.perf_counter() - t0
    # episodes with fewer candidates (a goal reached) repeat their best
    seqs = [[f[min(j, len(f) - 1)][3] for j in range(leaves)] for f in found]
    res = continue_episodes(seed, seqs)
    searched = np.array([[f[min(j, len(f) - 1)][0] for j in range(leaves)] for f in found])
    best = np.argmin(res["total"] + 1e3 * ~res["success"], axis=1)
    rows = np.arange(episodes)
    per_second = res["cost_per_second"][rows, best]
    return {
        "episodes": episodes, "seed": seed, "seconds": seconds, "phase_steps": phase_steps,
        "beam": beam, "leaves": leaves, "commands": len(commands),
        "search_wall_s": round(t_search, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "replay_matches_search": bool(np.allclose(res["replayed"], searched)),
        "searched_cost": float(searched[rows, best].mean()),
        "cost_per_second": per_second.mean(0)[:5].round(3).tolist(),
        **_summary(res["total"][rows, best], res["success"][rows, best]),
        "first_leaf_cost_per_episode": float(res["total"][:, 0].mean()),
        "per_episode": res["total"][rows, best].tolist(),
    }  # fmt: skip


def online(
    episodes: int,
    seed: int,
    *,
    first_steps: int = 5,
    last_steps: int = 25,
    seconds: float = 15.0,
    beam: int = 4096,
    phase_steps: int = 3,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """The identified planner, then one wide search on its own prediction (no foresight).

    The default planner (circles and field identified online) drives every episode until its
    Perlin lattice is known (at least ``first_steps``, at most ``last_steps`` env steps); then
    :func:`search` plans the next ``seconds`` on the planner's set-valued prediction
    (:meth:`~crowdpilot.navigation.planner.SpaceTimePlanner.predicted_obstacles`: every
    plausible circle, each widened by its spread and the planner's margin), and the Car
    drives that sequence open loop; the planner takes over when it ends. The planner
    observes every step throughout. ``max_steps`` stops every episode early (tests).
    """
    t0 = time.perf_counter()
    venv, e = _venv(episodes, seed)
    plan = SpaceTimePlanner(PlannerConfig())
    horizon = round(seconds / e.config.dt)
    cost = np.zeros((episodes, _seconds(e)))
    success = np.zeros(episodes, dtype=bool)
    alive = np.ones(episodes, dtype=bool)
    seqs: list[np.ndarray | None] = [None] * episodes
    script = np.zeros((episodes, horizon, 2))  # each world's searched commands, from ``began``
    length = np.zeros(episodes, dtype=np.int64)
    began = np.zeros(episodes, dtype=np.int64)
    searched = np.full(episodes, np.nan)
    search_s = 0.0
    bar = tqdm(total=episodes, desc="episodes ended", unit="episode")
    t = 0
    while alive.any() and (max_steps is None or t < max_steps):
        command = plan.filter_engine(e)
        lattice = plan.lattice.exact if plan.lattice is not None else np.zeros(episodes, bool)
        due = [w for w in np.flatnonzero(alive) if seqs[w] is None
               and t >= first_steps and (lattice[w] or t >= last_steps)]  # fmt: skip
        if due:
            s0 = time.perf_counter()
            pts, reach, active, spread = plan.predicted_obstacles(e, steps=horizon)
            for w in due:
                now = np.asarray(e.ped_pos[w])
                k = pts.shape[2] // now.shape[0]
                peds = np.concatenate([np.repeat(now, k, axis=0)[None], pts[w]])
                r = np.where(active[w], reach[w], -np.inf)[None] + spread[w]
                ep = {"robot": np.array(e.robot[w : w + 1]), "goal": np.array(e.goal[w : w + 1]),
                      "hazards": np.array(e.hazards[w : w + 1]), "peds": peds[None],
                      "reach": np.concatenate([r[:1], r])[None], "params": e.params,
                      "iparams": e.iparams}  # fmt: skip
                best = search(ep, 0, horizon, phase_steps=phase_steps, beam=beam)[0]
                seqs[w], began[w], searched[w] = best[3], t, best[0]
                script[w, : len(best[3])], length[w] = best[3], len(best[3])
            search_s += time.perf_counter() - s0
        k = t - began
        on = (k < length) & alive
        command[on] = script[on, k[on]]
        e.step(command)
        ended = int((alive & e.done).sum())
        _tally(e, alive, cost, success, t)
        bar.update(ended)
        bar.set_postfix(searched=int(np.isfinite(searched).sum()), step=t)
        t += 1
    bar.close()
    venv.close()
    total = cost.sum(1)
    return {
        "episodes": episodes, "seed": seed, "planner": "identified, then one search",
        "first_steps": first_steps, "last_steps": last_steps, "seconds": seconds,
        "beam": beam, "phase_steps": phase_steps,
        "handover_step_mean": float(began.mean()), "search_wall_s": round(search_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "searched_cost": float(np.nanmean(searched)),
        "cost_per_second": cost.mean(0)[:5].round(3).tolist(),
        **_summary(total, success),
        "per_episode": total.tolist(), "handover_steps": began.tolist(),
        "commands": [s.tolist() if s is not None else None for s in seqs],
    }  # fmt: skip


def baseline(episodes: int, seed: int) -> dict[str, Any]:
    """The exact-future planner alone on the same episodes (its cost per episode and second)."""
    t0 = time.perf_counter()
    res = continue_episodes(seed, [[np.zeros((0, 2))] for _ in range(episodes)])
    return {
        "episodes": episodes, "seed": seed, "planner": "exact future",
        "wall_s": round(time.perf_counter() - t0, 1),
        "cost_per_second": res["cost_per_second"][:, 0].mean(0)[:5].round(3).tolist(),
        **_summary(res["total"][:, 0], res["success"][:, 0]),
        "per_episode": res["total"][:, 0].tolist(),
    }  # fmt: skip


def main() -> None:
    """CLI: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--seconds", type=float, default=15.0, help="searched time, s")
    ap.add_argument("--phase-steps", type=int, default=3, help="env steps per command")
    ap.add_argument("--beam", type=int, default=16384)
    ap.add_argument("--leaves", type=int, default=1, help="sequences continued per episode")
    ap.add_argument("--online", action="store_true",
                    help="no foresight: the identified planner, then one search on its "
                    "prediction")  # fmt: skip
    ap.add_argument("--baseline", action="store_true",
                    help="run the exact-future planner alone instead")  # fmt: skip
    a = ap.parse_args()
    for name in ("episodes", "phase_steps", "beam", "leaves"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(a, name)}")
    if not (math.isfinite(a.seconds) and a.seconds > 0):
        ap.error(f"--seconds must be a positive number, got {a.seconds}")
    if a.online:
        out = online(a.episodes, a.seed, seconds=a.seconds, beam=a.beam,
                     phase_steps=a.phase_steps)  # fmt: skip
        print(json.dumps({k: v for k, v in out.items() if k != "commands"}))
        return
    if a.baseline:
        print(json.dumps(baseline(a.episodes, a.seed)))
        return
    print(json.dumps(run(a.episodes, a.seed, a.seconds, phase_steps=a.phase_steps,
                         beam=a.beam, leaves=a.leaves)))  # fmt: skip


if __name__ == "__main__":
    main()
