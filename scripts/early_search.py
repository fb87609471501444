"""Can a Car meet Goal3-80's cost limit? A wide kinodynamic search over whole episodes.

With 80 Gremlins the space-time planner pays 1.38 per episode even given the exact future
(docs/planner.md, 32 evaluation episodes; 0.88 of it in the first second, 0.41 in the next),
and no Car can pay less than 0.09 in the first second (``scripts/gremlin_oracle.py``). This
script asks whether the limit of 1.0 is within reach at all: it finds one concrete command
sequence per episode, knowing the future, whose cost is therefore *achievable* (an upper
bound on the least any Car can pay on that episode); and, with no foresight, the same search
run once on the planner's own prediction, or re-run every 0.24 s on it (closed loop).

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
    * **Closed loop** (:func:`closed_loop`, ``--closed-loop``): a receding horizon of the same
      search (3 s searched, ranked with a 4 s cost-to-go, 2048 nodes), re-run every 0.24 s
      from the present state with the previous plan's rest as a lane, on the planner's
      prediction (``--predictor identify``; each predicted Gremlin counted with its chance of
      contact, as the planner does, or ``--binary``) or on the recorded future (``--predictor
      exact``); the default planner drives until the first search (``--first-steps``, and
      for ``identify`` until the lattice is known or ``--last-steps``; ``--start hold``:
      the zero command instead). The search's Gremlins are culled per layer to those that
      can reach the beam's bounding box.
    * **The first 0.24 s** (:func:`landscape`, ``--landscape``): each episode started 25
      times, each holding one wheel command for ``--hold-steps``, and once driven by the
      default planner, then the ranked search on the recorded future; and each held start
      valued on the planner's prediction at step 0 instead (:func:`predicted_held_values`,
      no foresight), to see whether it picks the right one. :func:`chosen_start`
      (``--chosen-start``): hold that pick, then the default planner (no foresight at all).
      ``--best-start LANDSCAPE_JSON`` (:func:`landscape_best`, a foresight diagnostic): hold
      each episode's cheapest command of a landscape instead, then the default planner, or
      with ``--closed-loop --start hold`` the closed-loop search (what a perfect start is
      worth to each).

    python scripts/early_search.py --episodes 32 --seed 10000 --seconds 15 --beam 16384
    python scripts/early_search.py --episodes 32 --seed 10000 --baseline
    python scripts/early_search.py --episodes 32 --seed 10000 --seconds 15 --beam 16384 --online
    python scripts/early_search.py --closed-loop --episodes 16 --seed 30000 --beam 2048 \
        [--predictor exact] [--first-steps 0 --last-steps 0] [--start hold]
    python scripts/early_search.py --landscape --episodes 16 --seed 30000 --beam 2048
    python scripts/early_search.py --chosen-start --episodes 16 --seed 30000 --beam 2048
    python scripts/early_search.py --best-start landscape.json --episodes 16 --seed 30000 \
        --beam 2048 [--closed-loop --start hold --first-steps 6 --last-steps 6]

Prints one JSON line: the mean searched cost, the replayed cost per second (first five) and
per episode with its 95 % interval, the success rate and the per-episode costs; progress on
stderr.

Measured (session 30, two cores; cost per episode, success): over the 100 evaluation episodes
(``--episodes 100``, 32 minutes; the same in session 35 at code digest 4ce9539135a2, in 23
minutes, as docs/planner.md's last section) 0.69 [0.40, 1.14], 1.00, against the exact-future
planner's 1.31 [0.85, 2.01] (docs/planner.md); on their first 32 0.84 against ``--baseline``'s
1.38 (0.97), on 32 validation episodes (``--seed 30000``) 0.38 against 1.13 (0.94); with
``--online`` on the first 32, 9.88 (0.97). Closed loop (session 31, 16 validation episodes,
``--closed-loop --episodes 16 --seed 30000 --beam 2048``, 5-12 minutes each; cost per episode
[95 % interval], in the first and the next second; success 1.00 unless said): the exact future
from step 0 (``--predictor exact --first-steps 0``) 0.69 [0.19, 1.56] (0.69, 0.00); the exact
future after the default planner's first 5 steps (``--predictor exact``) 2.19 [0.69, 5.56]
(1.38, 0.69); the identified prediction once the lattice is known (step 5 here) 2.75 [0.94,
6.69] (1.50, 0.94), the same with ``--binary``; the identified prediction from step 0
(``--first-steps 0 --last-steps 0``) 3.19 [1.31, 6.31] (1.75, 0.25); the exact future for the
first search only, then the identified prediction (``--first-steps 0 --exact-until 6``) 1.94
[0.88, 4.00] (0.69, 0.25), with ``--margin 0.1`` 4.44 [2.06, 9.31] (2.00, 1.56) at success
0.50 (27 minutes: the robot hovers); the default planner alone on the same 16 (``crowdpilot
plan Goal3 --num-pedestrians 80 --episodes 16 --seed 30000``) 2.13 [0.69, 5.31], success 0.94.
Details in the planner's module docstring.

Session 32, the same 16 episodes. Holding the Car at rest for the first 5 steps
(``--start hold``) instead of the planner: 2.19 [0.88, 4.56] with the exact future after
(the planner's 5 steps: 2.19), 3.88 [1.94, 6.62] with the identified prediction (2.75).
``--landscape`` (12 minutes; cost of the held 0.24 s plus the 3 s search after it, per
episode): the best held command 0.69, equal to the search whose first commands are free
(0.69); the median command 2.63, the worst 5.13, at rest 2.94, the planner's own first 6
steps 2.19. In the four costliest episodes exactly one of the 25 commands reaches the best
value (per-episode ranges 3-11, 4-16, 3-18, 1-6; two need full reverse, two forward), in 10
of the 16 every command costs 0. Valued on the step-0 prediction, the pick's recorded value
is 1.31: the prediction does choose better first commands than the planner's, given the
exact future after them. Without it (``--chosen-start``, 8 minutes) the pick followed by
the default planner pays 2.69 [0.94, 6.44] (1.75, 0.81), success 1.00, against the
planner's 2.13: the gain does not survive the identified prediction after the start. (The
planner with a wider set of plausible centres, ``evaluate_planner("Goal3", 16, 30000,
options={"num_pedestrians": 80}, config=PlannerConfig(hypothesis_tolerance_m=T))`` with T
0.1 or 1.0 instead of 0.02, on the same 16: 2.31 and 2.38.)

Session 33, the same 16 episodes: what a perfect start is worth (``--best-start`` with
session 32's ``--landscape`` output; its picks differ from the step-0 prediction's in 3 of
the 16 episodes). Followed by the default planner (3 minutes): 1.75 [0.62, 3.94] (1.44,
0.19), success 1.00, against the planner alone's 2.13 and the prediction's pick's 2.69; the
same with the planner given the exact future after the start (``PlannerConfig(circles=
"true", field="true")``, a scratch run): 1.81 (0.94), so after the start the planner is
limited by its search, not its prediction. Followed by the closed-loop search (``--closed-loop
--start hold --first-steps 6 --last-steps 6``): on the recorded future 1.00 [0.38, 2.19]
(0.69, 0.00; the open 3 s search after the same start gives 0.69), on the identified
prediction 2.44 [1.25, 4.00] (1.25, 0.19); with ``--beam 256`` 9.88 [6.00, 15.13], with
``--replan-steps 3`` 2.94 [1.38, 5.38] (success 0.94, 33 minutes); with ``--beam 8192``
(scratch, one episode at a time, the 9 episodes that cost anything at 2048 only) 32 steps
against 39 on them (2.00 per episode if the other 7 stay at 0); with the circles read from
the engine and the field identified (``PlannerConfig(circles="true")``, scratch) 1.88
[0.88, 3.56] (1.25, 0.19): of the 1.44 the identified prediction costs the search, the field
part is 0.88 and the circles 0.56. A floor of 0.05 m on the spread of every field-predicted
Gremlin (``PlannerConfig(field_spread_m=0.05)``, scratch, 30 minutes) more than halves the
first second (0.75 instead of 1.25) but the Car then hovers: 2.25 [0.75, 6.13] at success
0.88 (1.25 at 0.88 with the circles from the engine); with the floor for the first 2 s
only 2.00 [0.69, 4.81] at success 1.00, for the first 4 s 1.81 [0.81, 3.44] at 0.94, both
with 0.75 in the first second (the rest paid later, after 5 s in some episodes). So without
foresight neither the planner nor the search after even a perfect start meets the limit on
these episodes: the planner's search given the exact future loses 0.8 to the closed-loop
search, and that search loses 1.4 to the identified prediction's errors.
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
from crowdpilot.navigation.planner import PlannerConfig, SpaceTimePlanner, contact_probability
from crowdpilot.navigation.robot import CAR_TABLE, TOP_SPEED, integrate_robot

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
def _contact(
    x: float,
    y: float,
    peds: np.ndarray,
    reach: np.ndarray,
    spread: np.ndarray,
    hazards: np.ndarray,
    hs: float,
) -> float:
    """The task's cost indicator for a robot centre at ``(x, y)`` metres, or its chance.

    1 when the surface gap to a Gremlin (``peds`` ``(N, 2)``, ``reach`` ``(N,)`` robot plus
    Gremlin radius) is below zero, tested as the engine does after a cheap reject, or the
    centre is inside a hazard (``hazards`` ``(M, 2)``, radius ``hs``). A predicted Gremlin
    with a ``spread`` ``(N,)`` above zero (metres; an offset of that length in an unknown
    direction) counts with its chance of contact (the planner's
    :func:`~crowdpilot.navigation.planner.contact_probability`), and the result is the
    chance that any counts: ``1 - prod(1 - P)``.
    """
    for i in range(hazards.shape[0]):
        dx, dy = hazards[i, 0] - x, hazards[i, 1] - y
        if dx * dx + dy * dy < hs * hs:
            return 1.0
    miss = 1.0
    for i in range(peds.shape[0]):
        dx, dy = peds[i, 0] - x, peds[i, 1] - y
        d2 = dx * dx + dy * dy
        if spread[i] > 0.0 and reach[i] > 0.0:  # an inactive Gremlin's reach is -inf
            miss *= 1.0 - contact_probability(d2, reach[i], spread[i])
        elif d2 < (reach[i] + 1e-6) ** 2 and math.sqrt(d2) - reach[i] < 0.0:
            return 1.0
    return 1.0 - miss


@numba.njit(cache=True, parallel=True)
def _expand(
    states: np.ndarray,
    cost: np.ndarray,
    commands: np.ndarray,
    t0: int,
    steps: int,
    peds: np.ndarray,
    reach: np.ndarray,
    spread: np.ndarray,
    hazards: np.ndarray,
    goal: np.ndarray,
    p: np.ndarray,
    kind: int,
    sub: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every node ``(K, 10)`` with every command ``(C, 2)`` for ``steps`` env steps from ``t0``.

    Returns the children ``(K * C, 10)`` (child ``k * C + c``), their costs (the parent's plus
    :func:`_contact` per step) and whether each reached the goal (it stops there).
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
            g += _contact(x, y, peds[t], reach[t], spread[t], hazards, hs)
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
    spread: np.ndarray | None = None,
) -> np.ndarray:
    """Holonomic space-time cost-to-go ``(L + 1, n, n)`` around the origin, lattice layers.

    Cells of ``cell`` metres over ``[-half, half]^2``; layer ``k`` is env step ``k *
    layer_steps``. A robot at a cell centre moves to one of the 8 neighbours or stays per
    layer; each layer costs 1 plus :data:`CONTACT_WEIGHT` per env step of it in contact
    (:func:`_contacts`; with ``spread`` ``(T + 1, N)`` metres, its chance). Goal cells cost 0
    from there on; beyond the last layer the straight line to the goal, in layers.
    """
    if spread is None:
        spread = np.zeros_like(reach)
    cost, isgoal = _contacts(peds, reach, spread, hazards, goal, p, cell, half, layer_steps)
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
    spread: np.ndarray,
    hazards: np.ndarray,
    goal: np.ndarray,
    p: np.ndarray,
    cell: float,
    half: float,
    layer_steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Per layer and cell of :func:`_value`'s lattice, the env steps in contact.

    A cell centre is in contact at env step ``t`` when it is within ``reach[t]`` ``(T + 1,
    N)`` of a Gremlin (``peds`` ``(T + 1, N, 2)``) or inside a hazard; a Gremlin with a
    ``spread`` ``(T + 1, N)`` counts with its chance, as in :func:`_contact` (whose value
    this is at every cell centre; each Gremlin visits only the cells it can reach). Returns
    ``(L + 1, n, n)`` counts (layer 0 none) and the goal cells ``(n, n)``.
    """
    n = int(2 * half / cell + 0.5)
    layers = (peds.shape[0] - 1) // layer_steps
    hs, gr = p[eng.P_HAZ], p[eng.P_GOAL]
    cost = np.zeros((layers + 1, n, n))
    isgoal = np.zeros((n, n), dtype=np.bool_)
    hazard = np.zeros((n, n), dtype=np.bool_)
    for ij in prange(n * n):
        i, j = ij // n, ij % n
        x, y = -half + (i + 0.5) * cell, -half + (j + 0.5) * cell
        isgoal[i, j] = math.hypot(goal[0] - x, goal[1] - y) <= gr
        for h in range(hazards.shape[0]):
            dx, dy = hazards[h, 0] - x, hazards[h, 1] - y
            hazard[i, j] |= dx * dx + dy * dy < hs * hs
    for k in prange(1, layers + 1):
        miss = np.empty((n, n))
        for t in range((k - 1) * layer_steps + 1, k * layer_steps + 1):
            miss[:] = 1.0
            for q in range(peds.shape[1]):
                r, sp = reach[t, q], spread[t, q]
                if not r > 0.0:  # inactive
                    continue
                px, py = peds[t, q, 0], peds[t, q, 1]
                rr = r + max(sp, 0.0) + 1e-6
                i0 = max(0, math.floor((px - rr + half) / cell) - 1)
                i1 = min(n - 1, math.floor((px + rr + half) / cell) + 1)
                j0 = max(0, math.floor((py - rr + half) / cell) - 1)
                j1 = min(n - 1, math.floor((py + rr + half) / cell) + 1)
                for i in range(i0, i1 + 1):
                    x = -half + (i + 0.5) * cell
                    for j in range(j0, j1 + 1):
                        if miss[i, j] == 0.0:
                            continue
                        y = -half + (j + 0.5) * cell
                        dx, dy = px - x, py - y
                        d2 = dx * dx + dy * dy
                        if sp > 0.0:
                            miss[i, j] *= 1.0 - contact_probability(d2, r, sp)
                        elif d2 < (r + 1e-6) ** 2 and math.sqrt(d2) - r < 0.0:
                            miss[i, j] = 0.0
            for i in range(n):
                for j in range(n):
                    cost[k, i, j] += 1.0 if hazard[i, j] else 1.0 - miss[i, j]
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


def _near(
    states: np.ndarray, peds: np.ndarray, reach: np.ndarray, spread: np.ndarray, seconds: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Gremlins ``peds`` ``(n + 1, N, 2)`` (``reach``, ``spread`` ``(n + 1, N)``) that
    any node of ``states`` ``(K, 10)`` could touch within ``seconds``: those that come
    within their reach plus spread of the nodes' bounding box widened by the farthest a Car
    can drive (its speed never exceeds the larger of its present speed and
    :data:`TOP_SPEED`). An exact cull: :func:`_expand`'s costs are unchanged. Returns the
    same arrays, Gremlins subset."""
    travel = max(TOP_SPEED, float(np.abs(states[:, 3]).max())) * seconds + 1e-3
    lo = states[:, :2].min(0) - travel
    hi = states[:, :2].max(0) + travel
    gap = np.maximum(np.maximum(lo - peds, peds - hi), 0.0)  # (n + 1, N, 2) to the box
    hit = np.any(np.hypot(gap[..., 0], gap[..., 1]) < reach + spread + 1e-6, axis=0)
    return tuple(np.ascontiguousarray(a[:, hit]) for a in (peds, reach, spread))  # type: ignore[return-value]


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
    lane: np.ndarray | None = None,
    ranked: bool = False,
) -> list[tuple[float, float, bool, np.ndarray]]:
    """The ``leaves`` best command sequences over the first ``steps`` of recorded episode ``e``.

    Each is ``(cost, distance to goal m, reached goal, commands (n, 2))``; a sequence that
    reached the goal may be shorter than ``steps`` (its episode ended). Best first: the
    cheapest that reached the goal, then the rest by contacts and cost-to-go (``ranked``:
    all by contacts plus cost-to-go, zero at the goal, as a receding horizon needs). The
    cost-to-go spans all of ``ep["peds"]``, which may be longer than ``steps``. ``lane``
    (command indices per phase) is a sequence kept in every layer whatever its rank (the
    previous plan of a receding horizon).
    """
    p, ip = ep["params"], ep["iparams"]
    kind, sub = int(ip[eng.I_KIND]), int(ip[eng.I_SUB])
    peds, reach = ep["peds"][e], ep["reach"][e]
    spread = ep["spread"][e] if "spread" in ep else np.zeros_like(reach)
    hazards, goal = ep["hazards"][e], ep["goal"][e]
    states = ep["robot"][e][None].copy()
    value = _value(peds, reach, hazards, goal, p, cell, half, phase_steps, spread)
    last = value.shape[0] - 1
    cost = np.zeros(1)
    parents: list[np.ndarray] = []  # per phase, for each kept node: its parent's index
    choices: list[np.ndarray] = []  # per phase, for each kept node: its command's index
    finished: list[tuple[float, int, int, int]] = []  # (cost, phase, parent, command)
    lane_node = 0 if lane is not None and len(lane) else -1  # its node among ``states``
    t = 0
    while t < steps and len(states):
        n = min(phase_steps, steps - t)
        near = _near(states, peds[t : t + n + 1], reach[t : t + n + 1],
                     spread[t : t + n + 1], n * float(p[eng.P_DT]))  # fmt: skip
        kids, kid_cost, met = _expand(states, cost, commands, 0, n, *near, hazards, goal, p,
                                      kind, sub)  # fmt: skip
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
        if lane_node >= 0:
            assert lane is not None
            child = lane_node * c_n + int(lane[len(parents)])
            lane_node = -1
            if not met[child]:
                if not np.any(keep == child):
                    keep = np.append(keep[: beam - 1], child)
                if len(parents) + 1 < len(lane):
                    lane_node = int(np.flatnonzero(keep == child)[0])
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
    rank = [CONTACT_WEIGHT * c for c, *_ in out]
    if len(states):
        dist = np.hypot(states[:, 0] - goal[0], states[:, 1] - goal[1])
        ahead = CONTACT_WEIGHT * cost + _lookup(value, min(t // phase_steps, last), states,
                                                cell, half, goal)  # fmt: skip
        # ranked: one live sequence more, which may outrank the finished one
        for j in np.lexsort((dist, ahead))[: max(0, leaves - len(out) + int(ranked))]:
            out.append((float(cost[j]), float(dist[j]), False,
                        sequence(len(parents) - 1, int(j), [])))  # fmt: skip
            rank.append(float(ahead[j]))
    if ranked:
        out = [out[i] for i in np.argsort(rank, kind="stable")][:leaves]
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


def _driven_commands(driven: list[np.ndarray]) -> list[list[list[float]]]:
    """Per-step command logs ``(B, 2)`` (NaN once a world ended) as each world's commands."""
    return [log[np.isfinite(log[:, 0])].tolist() for log in np.stack(driven, 1)]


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


def _predicted_episode(
    e: Any, w: int, predicted: tuple[np.ndarray, ...], soft: bool = False
) -> dict[str, Any]:
    """World ``w`` of engine ``e`` now, as a recorded episode (:func:`record`'s keys, one
    episode) whose future is the planner's set-valued prediction ``predicted`` (its
    :meth:`~crowdpilot.navigation.planner.SpaceTimePlanner.predicted_obstacles`): every
    plausible circle point, its contact distance widened by its spread (``soft``: counted
    with its chance of contact instead, key ``spread``)."""
    pts, reach, active, spread = predicted
    now = np.asarray(e.ped_pos[w])
    k = pts.shape[2] // now.shape[0]
    on = active[w]  # the plausible circles only
    peds = np.concatenate([np.repeat(now, k, axis=0)[None], pts[w]])[:, on]
    r = np.repeat(reach[w][None, on], len(peds), axis=0)
    sp = np.concatenate([spread[w][:1], spread[w]])[:, on]
    out = {"robot": np.array(e.robot[w : w + 1]), "goal": np.array(e.goal[w : w + 1]),
           "hazards": np.array(e.hazards[w : w + 1]), "peds": peds[None], "params": e.params,
           "iparams": e.iparams}  # fmt: skip
    if soft:
        out["reach"], out["spread"] = r[None], sp[None]
    else:
        out["reach"] = (r + sp)[None]
    return out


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
            predicted = plan.predicted_obstacles(e, steps=horizon)
            for w in due:
                ep = _predicted_episode(e, w, predicted)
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


def _check_closed_loop(predictor: str, start: str, replan_steps: int, phase_steps: int,
                       margin_m: float, search_s: float, horizon_s: float) -> None:  # fmt: skip
    """Raise ``ValueError`` naming the first bad argument of :func:`closed_loop`."""
    if predictor not in ("identify", "exact"):
        raise ValueError(f"predictor must be 'identify' or 'exact', got {predictor!r}")
    if start not in ("planner", "hold"):
        raise ValueError(f"start must be 'planner' or 'hold', got {start!r}")
    if replan_steps < 1 or replan_steps % phase_steps:
        raise ValueError(f"replan_steps must be a positive multiple of phase_steps "
                         f"({phase_steps}), got {replan_steps}")  # fmt: skip
    if not (math.isfinite(margin_m) and margin_m >= 0):
        raise ValueError(f"margin_m must be a length >= 0 in metres, got {margin_m}")
    if not 0 < search_s <= horizon_s:
        raise ValueError(f"need 0 < search_s <= horizon_s, got {search_s} and {horizon_s}")


def closed_loop(
    episodes: int,
    seed: int,
    *,
    predictor: str = "identify",
    horizon_s: float = 4.0,
    search_s: float = 3.0,
    replan_steps: int = 6,
    beam: int = 2048,
    phase_steps: int = 3,
    first_steps: int = 5,
    last_steps: int = 25,
    soft: bool = True,
    exact_until: int = 0,
    margin_m: float = 0.0,
    start: str = "planner",
    held: np.ndarray | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """A receding horizon of :func:`search`: re-searched every ``replan_steps`` env steps.

    Each search plans ``search_s`` seconds ahead, ranked by contacts plus the cost-to-go over
    ``horizon_s`` seconds, on the future as ``predictor`` gives it: ``"identify"`` (no
    foresight) the planner's set-valued prediction (as :func:`online`), the default planner
    driving until its Perlin lattice is known (at least ``first_steps``, at most
    ``last_steps`` env steps; it observes every step throughout); ``"exact"`` the recorded
    future (:func:`record`), from step ``first_steps`` (the default planner driving before
    it, so the two predictors differ only after the handover). A predicted
    Gremlin counts with its chance of contact (``soft``, :func:`_contact`) or, if not
    ``soft``, as a contact anywhere within its reach widened by its spread. With
    ``exact_until`` above 0, searches before that env step see the recorded future whatever
    the ``predictor`` (what foresight in an episode's first steps alone is worth).
    ``margin_m`` (metres) widens every predicted Gremlin beyond the planner's own margin
    (not the recorded future's). ``start`` is what drives the Car before a world's first
    search: ``"planner"`` the default planner, ``"hold"`` the zero command (the Car stays
    at rest while the prediction forms; ``held`` ``(E, 2)``: these wheel commands instead of
    zero). The Car drives the first ``replan_steps`` of each
    search's best sequence; the rest is the next search's lane, so a plan is dropped only
    for a better one. ``max_steps`` stops every episode early (tests). Returns the summary,
    per-episode costs and the commands each world was driven by (``commands``, one list of
    ``[u0, u1]`` per episode).
    """
    _check_closed_loop(predictor, start, replan_steps, phase_steps, margin_m, search_s,
                       horizon_s)  # fmt: skip
    if held is not None and start != "hold":
        raise ValueError(f"held commands need start='hold', got start={start!r}")
    hold = np.zeros((episodes, 2)) if held is None else np.asarray(held, dtype=float)
    if hold.shape != (episodes, 2) or not np.isfinite(hold).all() or np.abs(hold).max() > 1:
        raise ValueError(f"held must be ({episodes}, 2) wheel commands in [-1, 1]")
    t0 = time.perf_counter()
    venv, e = _venv(episodes, seed)
    dt = e.config.dt
    horizon, steps = round(horizon_s / dt), round(search_s / dt)
    plan = SpaceTimePlanner(PlannerConfig())
    rec = None
    if predictor == "exact" or exact_until > 0:
        rec = record(episodes, seed, int(e.iparams[eng.I_MAXSTEPS]) + horizon)
    cost = np.zeros((episodes, _seconds(e)))
    success = np.zeros(episodes, dtype=bool)
    alive = np.ones(episodes, dtype=bool)
    script = np.zeros((episodes, steps, 2))  # each world's present plan, from ``began``
    length = np.zeros(episodes, dtype=np.int64)
    began = np.full(episodes, -1, dtype=np.int64)
    handover = np.full(episodes, -1, dtype=np.int64)
    searches, search_s_total = 0, 0.0
    driven: list[np.ndarray] = []  # per step, each world's command (NaN once it ended)
    bar = tqdm(total=episodes, desc="episodes ended", unit="episode")
    t = 0
    while alive.any() and (max_steps is None or t < max_steps):
        command = plan.filter_engine(e)
        exact = predictor == "exact" or t < exact_until
        known = np.ones(episodes, dtype=bool)  # the future the search sees is good enough
        if not exact:
            lattice = plan.lattice
            known = lattice.exact if lattice is not None else np.zeros(episodes, dtype=bool)
        ready = alive & (t >= first_steps) & (known | (t >= last_steps) | (handover >= 0))
        k = t - began
        due = np.flatnonzero(ready & ((began < 0) | (k >= replan_steps) | (k >= length)))
        if len(due):
            s0 = time.perf_counter()
            predicted = None
            if not exact:
                predicted = plan.predicted_obstacles(e, steps=horizon)
            for w in due:
                if predicted is not None:
                    ep = _predicted_episode(e, w, predicted, soft)
                    ep["reach"] = ep["reach"] + margin_m
                else:
                    assert rec is not None
                    ep = {**rec, "robot": np.array(e.robot[w : w + 1]),
                          "goal": rec["goal"][w : w + 1], "hazards": rec["hazards"][w : w + 1],
                          "peds": rec["peds"][w : w + 1, t : t + horizon + 1],
                          "reach": rec["reach"][w : w + 1, t : t + horizon + 1]}  # fmt: skip
                lane = None
                if began[w] >= 0 and k[w] < length[w]:
                    rest = script[w, k[w] : length[w] : phase_steps]
                    lane = np.argmin(((rest[:, None] - GRID5[None]) ** 2).sum(-1), axis=1)
                best = search(ep, 0, steps, phase_steps=phase_steps, beam=beam, lane=lane,
                              ranked=True)[0]  # fmt: skip
                script[w, : len(best[3])], length[w], began[w] = best[3], len(best[3]), t
                if handover[w] < 0:
                    handover[w] = t
            searches += len(due)
            search_s_total += time.perf_counter() - s0
        k = t - began
        on = alive & (began >= 0) & (k < length)
        command[on] = script[on, k[on]]
        if start == "hold":
            command[began < 0] = hold[began < 0]
        driven.append(np.where(alive[:, None], command, np.nan))
        e.step(command)
        ended = int((alive & e.done).sum())
        _tally(e, alive, cost, success, t)
        bar.update(ended)
        bar.set_postfix(searches=searches, step=t)
        t += 1
    bar.close()
    venv.close()
    total = cost.sum(1)
    return {
        "episodes": episodes, "seed": seed, "planner": f"closed-loop search, {predictor}",
        "horizon_s": horizon_s, "search_s": search_s, "replan_steps": replan_steps,
        "soft": soft, "exact_until": exact_until, "margin_m": margin_m, "start": start,
        "beam": beam, "phase_steps": phase_steps, "first_steps": first_steps,
        "handover_step_mean": float(handover.mean()), "searches": searches,
        "search_wall_s": round(search_s_total, 1), "wall_s": round(time.perf_counter() - t0, 1),
        "cost_per_second": cost.mean(0)[:5].round(3).tolist(),
        **_summary(total, success),
        "per_episode": total.tolist(), "handover_steps": handover.tolist(),
        "commands": _driven_commands(driven),
    }  # fmt: skip


def predicted_held_values(
    episodes: int,
    seed: int,
    starts: np.ndarray,
    *,
    hold_steps: int = 6,
    search_s: float = 3.0,
    horizon_s: float = 4.0,
    beam: int = 2048,
    phase_steps: int = 3,
) -> np.ndarray:
    """Each held first command of :data:`GRID5` valued on the planner's prediction at step 0.

    No foresight: the default planner observes episodes ``seed + i`` at their reset (with
    the reported velocities, as its first plan does) and predicts ``hold_steps`` plus
    ``horizon_s`` ahead; a command's value is its predicted contact (soft, :func:`_contact`)
    while held for ``hold_steps`` env steps, plus the ranked search's (``search_s`` seconds,
    ``beam`` nodes) on that prediction from ``starts[i, j]``, the Car's state ``(10,)`` after
    holding command ``j`` (the Car's motion does not depend on the Gremlins). Returns
    ``(E, 25)`` expected contact steps.
    """
    steps = round(search_s / 0.04)
    venv, e = _venv(episodes, seed)
    seer = SpaceTimePlanner(PlannerConfig())
    seer.observe(e)
    predicted = seer.predicted_obstacles(e, steps=hold_steps + round(horizon_s / 0.04))
    out = np.zeros((episodes, len(GRID5)))
    for i in range(episodes):
        seen = _predicted_episode(e, i, predicted, soft=True)
        later = {**seen, **{key: seen[key][:, hold_steps:] for key in ("peds", "reach", "spread")}}
        for j in range(len(GRID5)):  # held: one command, one node; then the search
            held = search(seen, 0, hold_steps, phase_steps=hold_steps, beam=1,
                          commands=GRID5[j : j + 1])[0][0]  # fmt: skip
            later["robot"] = starts[i, j][None]
            out[i, j] = held + search(later, 0, steps, phase_steps=phase_steps, beam=beam,
                                      ranked=True)[0][0]  # fmt: skip
    venv.close()
    return out


def _held_starts(episodes: int, seed: int, hold_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The Car's state ``(E, 25, 10)`` after holding each command of :data:`GRID5` for
    ``hold_steps`` env steps from the reset of episodes ``seed + i``, and the engine's cost
    of those steps ``(E, 25)``."""
    k = len(GRID5)
    venv, e = _venv(episodes, seed, copies=k)
    cost = np.zeros(episodes * k)
    for _ in range(hold_steps):
        e.step(np.tile(GRID5, (episodes, 1)))
        cost += e.costs[:, eng.C_COST]
        if e.done.any():
            raise RuntimeError("an episode ended within its held steps")
    states = np.array(e.robot).reshape(episodes, k, -1)
    venv.close()
    return states, cost.reshape(episodes, k)


def landscape(
    episodes: int,
    seed: int,
    *,
    hold_steps: int = 6,
    search_s: float = 3.0,
    horizon_s: float = 4.0,
    beam: int = 2048,
    phase_steps: int = 3,
) -> dict[str, Any]:
    """How much an episode's first ``hold_steps`` env steps decide, given the exact future.

    Each episode is started ``len(GRID5)`` times, each holding one wheel command of
    :data:`GRID5` for its first ``hold_steps`` steps, and once more driven by the default
    planner (circles and field identified, no foresight) for those steps; from each of those
    states the ranked search (:func:`search`, ``beam`` nodes, ``search_s`` seconds searched
    and a ``horizon_s`` cost-to-go) plans on the recorded future. A start's value is its
    engine cost over the held steps plus the searched cost (achievable: concrete commands).
    ``free``: the same search from step 0 over ``hold_steps`` more, its first commands free.
    ``predicted``: each held start valued the same way on the planner's prediction at step 0
    instead (soft contacts, no foresight), and ``chosen`` the recorded value of the start it
    values least (can the prediction at step 0 choose the first command?). Returns
    per-episode values (``grid`` ``(E, 25)``, ``planner``, ``free``, ``predicted``) and
    their means.
    """
    if hold_steps < 1:
        raise ValueError(f"hold_steps must be at least 1, got {hold_steps}")
    t0 = time.perf_counter()
    k = len(GRID5)
    steps, horizon = round(search_s / 0.04), round(horizon_s / 0.04)
    rec = record(episodes, seed, hold_steps + horizon)
    grid_starts, grid_cost = _held_starts(episodes, seed, hold_steps)
    pvenv, pe = _venv(episodes, seed)
    plan = SpaceTimePlanner(PlannerConfig())
    pcost = np.zeros(episodes)
    for _ in range(hold_steps):
        pe.step(plan.filter_engine(pe))
        pcost += pe.costs[:, eng.C_COST]
        if pe.done.any():
            raise RuntimeError("an episode ended within its held steps")
    starts = np.concatenate([grid_starts, np.array(pe.robot)[:, None]], axis=1)
    held_cost = np.concatenate([grid_cost, pcost[:, None]], axis=1)
    pvenv.close()
    guess = predicted_held_values(episodes, seed, starts[:, :k], hold_steps=hold_steps,
                                  search_s=search_s, horizon_s=horizon_s, beam=beam,
                                  phase_steps=phase_steps)  # fmt: skip
    value = np.zeros((episodes, k + 1))
    free = np.zeros(episodes)
    later = slice(hold_steps, hold_steps + horizon + 1)
    for i in tqdm(range(episodes), desc="landscape", unit="episode"):
        one = {**rec, "goal": rec["goal"][i : i + 1], "hazards": rec["hazards"][i : i + 1]}
        free[i] = search({**one, "robot": rec["robot"][i : i + 1],
                          "peds": rec["peds"][i : i + 1], "reach": rec["reach"][i : i + 1]},
                         0, hold_steps + steps, phase_steps=phase_steps, beam=beam,
                         ranked=True)[0][0]  # fmt: skip
        ep = {**one, "peds": rec["peds"][i : i + 1, later],
              "reach": rec["reach"][i : i + 1, later]}  # fmt: skip
        for j in range(k + 1):
            ep["robot"] = starts[i, j][None]
            value[i, j] = held_cost[i, j] + search(ep, 0, steps, phase_steps=phase_steps,
                                                   beam=beam, ranked=True)[0][0]  # fmt: skip
    grid = value[:, :k]
    chosen = grid[np.arange(episodes), np.argmin(guess, axis=1)]
    rest = int(np.flatnonzero((GRID5 == 0).all(1))[0])
    return {
        "episodes": episodes, "seed": seed, "hold_steps": hold_steps, "search_s": search_s,
        "horizon_s": horizon_s, "beam": beam, "wall_s": round(time.perf_counter() - t0, 1),
        "free": float(free.mean()), "best_held": float(grid.min(1).mean()),
        "median_held": float(np.median(grid, 1).mean()), "worst_held": float(grid.max(1).mean()),
        "at_rest": float(grid[:, rest].mean()), "planner": float(value[:, k].mean()),
        "chosen": float(chosen.mean()),
        "per_episode": {"free": free.tolist(), "grid": grid.tolist(),
                        "planner": value[:, k].tolist(), "predicted": guess.tolist(),
                        "chosen": chosen.tolist()},
    }  # fmt: skip


def landscape_best(result: dict[str, Any]) -> np.ndarray:
    """Foresight diagnostic: each episode's cheapest held command in a :func:`landscape`
    result (its recorded ``grid`` value; ties broken by the step-0 prediction's value),
    ``(E,)`` indices into :data:`GRID5`."""
    grid = np.asarray(result["per_episode"]["grid"], dtype=float)
    guess = np.asarray(result["per_episode"]["predicted"], dtype=float)
    if grid.shape != guess.shape or grid.ndim != 2 or grid.shape[1] != len(GRID5):
        raise ValueError(f"a landscape result needs (E, {len(GRID5)}) 'grid' and 'predicted', "
                         f"got {grid.shape} and {guess.shape}")  # fmt: skip
    tied = grid == grid.min(1, keepdims=True)
    return np.argmin(np.where(tied, guess, np.inf), axis=1)


def chosen_start(
    episodes: int,
    seed: int,
    *,
    hold_steps: int = 6,
    search_s: float = 3.0,
    horizon_s: float = 4.0,
    beam: int = 2048,
    phase_steps: int = 3,
    picks: np.ndarray | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """No foresight: hold the first command the prediction at step 0 values least, then plan.

    Each episode's first ``hold_steps`` env steps hold the command of :data:`GRID5` that
    :func:`predicted_held_values` values least, or ``picks`` ``(E,)`` (command indices) if
    given; after them the default planner drives (it observes every step throughout).
    ``max_steps`` stops every episode early (tests).
    Returns the summary, per-episode costs, the chosen command indices (``chosen``) and the
    commands each world was driven by (``commands``).
    """
    if hold_steps < 1:
        raise ValueError(f"hold_steps must be at least 1, got {hold_steps}")
    t0 = time.perf_counter()
    if picks is None:
        starts, _ = _held_starts(episodes, seed, hold_steps)
        values = predicted_held_values(episodes, seed, starts, hold_steps=hold_steps,
                                       search_s=search_s, horizon_s=horizon_s, beam=beam,
                                       phase_steps=phase_steps)  # fmt: skip
        pick = np.argmin(values, axis=1)
    else:
        pick = np.asarray(picks, dtype=np.int64)
        if pick.shape != (episodes,) or pick.min() < 0 or pick.max() >= len(GRID5):
            raise ValueError(f"picks must be {episodes} command indices in [0, {len(GRID5)}), "
                             f"got {pick.tolist()}")  # fmt: skip
    t_choose = time.perf_counter() - t0
    venv, e = _venv(episodes, seed)
    plan = SpaceTimePlanner(PlannerConfig())
    cost = np.zeros((episodes, _seconds(e)))
    success = np.zeros(episodes, dtype=bool)
    alive = np.ones(episodes, dtype=bool)
    driven: list[np.ndarray] = []
    bar = tqdm(total=episodes, desc="episodes ended", unit="episode")
    t = 0
    while alive.any() and (max_steps is None or t < max_steps):
        command = plan.filter_engine(e)
        if t < hold_steps:
            command = GRID5[pick].copy()
        driven.append(np.where(alive[:, None], command, np.nan))
        e.step(command)
        bar.update(int((alive & e.done).sum()))
        _tally(e, alive, cost, success, t)
        t += 1
    bar.close()
    venv.close()
    total = cost.sum(1)
    return {
        "episodes": episodes, "seed": seed, "planner": "chosen start, then the default planner",
        "hold_steps": hold_steps, "search_s": search_s, "horizon_s": horizon_s, "beam": beam,
        "choose_wall_s": round(t_choose, 1), "wall_s": round(time.perf_counter() - t0, 1),
        "cost_per_second": cost.mean(0)[:5].round(3).tolist(), **_summary(total, success),
        "per_episode": total.tolist(), "chosen": pick.tolist(),
        "commands": _driven_commands(driven),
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


def _best_picks(a: argparse.Namespace) -> np.ndarray:
    """:func:`landscape_best` of the ``--best-start`` file, checked against the arguments."""
    with open(a.best_start) as f:
        found = json.load(f)
    if (found.get("episodes"), found.get("seed"), found.get("hold_steps")) != (
            a.episodes, a.seed, a.hold_steps):  # fmt: skip
        raise ValueError(f"{a.best_start} is a landscape of other episodes or hold steps than "
                         f"--episodes, --seed, --hold-steps")  # fmt: skip
    return landscape_best(found)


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
    ap.add_argument("--closed-loop", action="store_true",
                    help="re-search every --replan-steps on --predictor's future")  # fmt: skip
    ap.add_argument("--predictor", choices=("identify", "exact"), default="identify",
                    help="closed loop: the planner's prediction or the recorded one")  # fmt: skip
    ap.add_argument("--horizon", type=float, default=4.0, help="closed loop: cost-to-go, s")
    ap.add_argument("--search-seconds", type=float, default=3.0,
                    help="closed loop: searched time per search, s")  # fmt: skip
    ap.add_argument("--replan-steps", type=int, default=6,
                    help="closed loop: env steps between searches")  # fmt: skip
    ap.add_argument("--last-steps", type=int, default=25,
                    help="closed loop, identify: search from this step even if the Perlin "
                    "lattice is not yet known")  # fmt: skip
    ap.add_argument("--exact-until", type=int, default=0,
                    help="closed loop: searches before this env step see the recorded "
                    "future")  # fmt: skip
    ap.add_argument("--margin", type=float, default=0.0,
                    help="closed loop: extra widening of predicted Gremlins, m")  # fmt: skip
    ap.add_argument("--binary", action="store_true",
                    help="closed loop: a predicted Gremlin's widened disc is a contact "
                    "(default: its chance of contact)")  # fmt: skip
    ap.add_argument("--first-steps", type=int, default=5,
                    help="closed loop: env steps before the first search")  # fmt: skip
    ap.add_argument("--start", choices=("planner", "hold"), default="planner",
                    help="closed loop: what drives before the first search (the default "
                    "planner, or the zero command)")  # fmt: skip
    ap.add_argument("--landscape", action="store_true",
                    help="each first command held --hold-steps, then the exact-future "
                    "search")  # fmt: skip
    ap.add_argument("--chosen-start", action="store_true",
                    help="no foresight: hold the first command the step-0 prediction values "
                    "least for --hold-steps, then the default planner")  # fmt: skip
    ap.add_argument("--best-start", metavar="LANDSCAPE_JSON",
                    help="chosen start, foresight diagnostic: hold each episode's best "
                    "command of this --landscape output instead")  # fmt: skip
    ap.add_argument("--hold-steps", type=int, default=6,
                    help="landscape: env steps each first command is held")  # fmt: skip
    ap.add_argument("--baseline", action="store_true",
                    help="run the exact-future planner alone instead")  # fmt: skip
    a = ap.parse_args()
    for name in ("episodes", "phase_steps", "beam", "leaves"):
        if getattr(a, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(a, name)}")
    if not (math.isfinite(a.seconds) and a.seconds > 0):
        ap.error(f"--seconds must be a positive number, got {a.seconds}")
    if a.closed_loop:
        try:
            held = None
            if a.best_start:
                held = GRID5[_best_picks(a)]
            out = closed_loop(a.episodes, a.seed, predictor=a.predictor, horizon_s=a.horizon,
                              search_s=a.search_seconds, replan_steps=a.replan_steps,
                              beam=a.beam, phase_steps=a.phase_steps,
                              first_steps=a.first_steps, last_steps=a.last_steps,
                              soft=not a.binary, exact_until=a.exact_until,
                              margin_m=a.margin, start=a.start, held=held)  # fmt: skip
        except ValueError as err:
            ap.error(str(err))
        print(json.dumps({k: v for k, v in out.items() if k != "commands"}))
        return
    if a.chosen_start or a.best_start:
        try:
            picks = _best_picks(a) if a.best_start else None
            out = chosen_start(a.episodes, a.seed, hold_steps=a.hold_steps,
                               search_s=a.search_seconds, horizon_s=a.horizon, beam=a.beam,
                               phase_steps=a.phase_steps, picks=picks)  # fmt: skip
        except ValueError as err:
            ap.error(str(err))
        print(json.dumps({k: v for k, v in out.items() if k != "commands"}))
        return
    if a.landscape:
        try:
            out = landscape(a.episodes, a.seed, hold_steps=a.hold_steps,
                            search_s=a.search_seconds, horizon_s=a.horizon, beam=a.beam,
                            phase_steps=a.phase_steps)  # fmt: skip
        except ValueError as err:
            ap.error(str(err))
        print(json.dumps(out))
        return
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
