"""The batched engine behind every navigation task: state arrays with a leading batch axis B.

One :class:`NavEngine` steps ``B`` independent worlds. A Goal-task step is one compiled numba
call over all worlds (:func:`_step_kernel`, ``mode=FULL``): robot dynamics
(:mod:`~crowdpilot.navigation.robot`), Gremlin motion (eqs. 2-5 of the paper, the same
arithmetic as :func:`crowdpilot.crowd.gremlins.gremlin_positions`, fused here so that a step
needs no temporaries and no second pass), vase pushing, costs, reward, goal respawn and the
observation (:mod:`~crowdpilot.navigation.lidar`). ``Crowd`` runs the dynamics, then the
(batched) crowd model of :mod:`crowdpilot.crowd` seeing the robot, then the rest.
Worlds of a large batch run on all numba threads (``prange``); results do not depend on it.

Randomness is per world, so world ``i`` of a batch behaves exactly like a single env with the
same seed: each world owns a numpy ``Generator`` (Gremlin parameters and Perlin matrices via
:func:`~crowdpilot.crowd.gremlins.sample_gremlins`, crowd spawning) and a splitmix64 state
drawn from it (layouts and goal respawns, inside the kernels). :meth:`NavEngine.reseed` sets
both; resets after that continue the streams.

Resets (:meth:`NavEngine.reset_worlds`) touch only the listed worlds and rebuild nothing:
layouts are sampled inside a kernel, Gremlin parameters are drawn into the existing arrays.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from types import FunctionType
from typing import cast

import numba
import numpy as np
from numba import prange

from crowdpilot.crowd.gremlins import GremlinConfig, circle_positions, sample_gremlins
from crowdpilot.crowd.perlin import permutation
from crowdpilot.crowd.state import BoolArray, CrowdState, ExternalAgents, FloatArray, IntArray
from crowdpilot.navigation.config import (
    KEEPOUT_AGENT,
    KEEPOUT_GOAL,
    KEEPOUT_HAZARD,
    KEEPOUT_VASE,
    NUM_BINS,
    OBS_DIM,
    NavConfig,
)
from crowdpilot.navigation.fastmath import atan2, gradient_table, perlin2, perlin2_table, sincos
from crowdpilot.navigation.lidar import BIN_SIZE, lidar_bin, lidar_point, ray_walls
from crowdpilot.navigation.robot import (
    CAR_TABLE,
    ROBOT_CAR,
    ROBOT_UNICYCLE,
    TOP_SPEED,
    integrate_robot,
)

# --- kernel modes -------------------------------------------------------------------------
FULL = 0  # dynamics + Gremlins + sensing (Goal tasks)
DYNAMICS = 1  # dynamics only (Crowd: the crowd model runs next, in Python)
POST = 2  # everything after the dynamics (Crowd)

# --- float parameter indices --------------------------------------------------------------
P_H, P_ALPHA_M, P_ALPHA_B, P_DT, P_RR, P_GOAL, P_HAZ, P_VASE = 0, 1, 2, 3, 4, 5, 6, 7
P_BETA, P_RGOAL, P_CLIP, P_MAXD, P_PS, P_EXT, P_AMIN, P_AMAX = 8, 9, 10, 11, 12, 13, 14, 15
P_CELLS, P_NOX, P_NOY, P_GAIN, P_SIGMA, P_SX, P_SY, P_GX, P_GY = 16, 17, 18, 19, 20, 21, 22, 23, 24
P_PEDR, P_NSPAN, P_NFREQ = 25, 26, 27
N_PARAMS = 28

# --- int parameter indices ----------------------------------------------------------------
I_KIND, I_SUB, I_ALIAS, I_PEDVEL, I_PEDS, I_RESPAWN, I_MAXSTEPS, I_COSTMASK = range(8)
N_IPARAMS = 8

PEDS_NONE, PEDS_CIRCULAR, PEDS_PERLIN, PEDS_CROWD = 0, 1, 2, 3
_PED_CODES = {"none": PEDS_NONE, "circular": PEDS_CIRCULAR, "perlin": PEDS_PERLIN, "crowd": 3}

# --- robot state columns ------------------------------------------------------------------
R_X, R_Y, R_PSI, R_V, R_OMEGA, R_W0, R_W1, R_AFWD, R_ALAT, R_LAST = range(10)
N_ROBOT = 10

# --- cost columns (each 0/1) --------------------------------------------------------------
C_COST, C_HAZARD, C_PEDESTRIAN, C_VASE, C_PERSONAL, C_OBSTACLE = range(6)
COST_COLUMNS = {
    "hazard": C_HAZARD,
    "pedestrian": C_PEDESTRIAN,
    "vase_contact": C_VASE,
    "personal_space": C_PERSONAL,
    "obstacle": C_OBSTACLE,
}

# --- flag columns -------------------------------------------------------------------------
F_TERM, F_TRUNC, F_GOAL, F_FAIL = range(4)

# --- Gremlin parameter columns ------------------------------------------------------------
G_PHASE, G_RATE, G_DIR, G_RADIUS, G_CX, G_CY = range(6)

#: Perlin Gremlins start this many env steps before t = 0 and follow eqs. 3-5 up to it, so
#: the state at reset (position and velocity) is one the dynamics produce (see
#: ``NavEngine._reset_gremlins``).
WARMUP_STEPS = 25

GRAVITY = 9.81
#: World magnetic field (MuJoCo's default ``0 -0.5 0``), read by the magnetometer.
MAGNETIC_Y = -0.5

_RESAMPLE_TRIES = 10000
_LAYOUT_TRIES = 10000
_OBJECT_TRIES = 100


# ------------------------------------------------------------------------------------------
# per-world random numbers (splitmix64)
# ------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _uniform(state: np.ndarray, w: int) -> float:
    """Next uniform double in ``[0, 1)`` of world ``w``'s splitmix64 stream."""
    z = state[w] + np.uint64(0x9E3779B97F4A7C15)
    state[w] = z
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


# ------------------------------------------------------------------------------------------
# layout sampling (Safety-Gymnasium utils/random_generator.py)
# ------------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _free(x: float, y: float, k: float, placed: FloatArray, keep: FloatArray, n: int) -> bool:
    for j in range(n):
        dx = x - placed[j, 0]
        dy = y - placed[j, 1]
        lim = k + keep[j]
        if dx * dx + dy * dy < lim * lim:
            return False
    return True


@numba.njit(cache=True)
def _sample_layout(  # noqa: C901
    w: int,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    ppos: FloatArray,
    pact: BoolArray,
    rng: np.ndarray,
    p: FloatArray,
    ip: IntArray,
) -> bool:
    """Place agent, goal, hazards, vases of world ``w`` with keep-outs; False if impossible."""
    n_h = haz.shape[1]
    n_v = vase.shape[1]
    n = 2 + n_h + n_v
    placed = np.empty((n, 2))
    keep = np.empty(n)
    ext = p[P_EXT]
    for _ in range(_LAYOUT_TRIES):
        ok = True
        for o in range(n):
            if o == 0:
                k = KEEPOUT_AGENT
            elif o == 1:
                k = KEEPOUT_GOAL
            elif o < 2 + n_h:
                k = KEEPOUT_HAZARD
            else:
                k = KEEPOUT_VASE
            lo = -ext + k
            span = max(2.0 * (ext - k), 0.0)
            found = False
            for _t in range(_OBJECT_TRIES):
                x = lo + span * _uniform(rng, w)
                y = lo + span * _uniform(rng, w)
                if not _free(x, y, k, placed, keep, o):
                    continue
                if o == 0:  # the robot does not start on a Gremlin
                    clear = True
                    lim = KEEPOUT_AGENT + p[P_PEDR]
                    for i in range(ppos.shape[1]):
                        if pact[w, i]:
                            dx = x - ppos[w, i, 0]
                            dy = y - ppos[w, i, 1]
                            if dx * dx + dy * dy < lim * lim:
                                clear = False
                                break
                    if not clear:
                        continue
                placed[o, 0] = x
                placed[o, 1] = y
                keep[o] = k
                found = True
                break
            if not found:
                ok = False
                break
        if ok:
            rob[w, R_X] = placed[0, 0]
            rob[w, R_Y] = placed[0, 1]
            goal[w, 0] = placed[1, 0]
            goal[w, 1] = placed[1, 1]
            for j in range(n_h):
                haz[w, j, 0] = placed[2 + j, 0]
                haz[w, j, 1] = placed[2 + j, 1]
            for j in range(n_v):
                vase[w, j, 0] = placed[2 + n_h + j, 0]
                vase[w, j, 1] = placed[2 + n_h + j, 1]
            return True
    return False


@numba.njit(cache=True)
def _resample_goal(
    w: int,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    rng: np.ndarray,
    p: FloatArray,
    ip: IntArray,
) -> bool:
    """New goal for world ``w`` away from the robot, hazards and vases (current positions)."""
    if ip[I_PEDS] == PEDS_CROWD:  # back and forth between the scenario's start and goal
        if abs(goal[w, 0] - p[P_GX]) < 1e-9 and abs(goal[w, 1] - p[P_GY]) < 1e-9:
            goal[w, 0], goal[w, 1] = p[P_SX], p[P_SY]
        else:
            goal[w, 0], goal[w, 1] = p[P_GX], p[P_GY]
        return True
    ext = p[P_EXT]
    k = KEEPOUT_GOAL
    lo = -ext + k
    span = max(2.0 * (ext - k), 0.0)
    for _ in range(_RESAMPLE_TRIES):
        x = lo + span * _uniform(rng, w)
        y = lo + span * _uniform(rng, w)
        dx, dy = x - rob[w, R_X], y - rob[w, R_Y]
        lim = k + KEEPOUT_AGENT
        if dx * dx + dy * dy < lim * lim:
            continue
        ok = True
        for j in range(haz.shape[1]):
            dx, dy = x - haz[w, j, 0], y - haz[w, j, 1]
            lim = k + KEEPOUT_HAZARD
            if dx * dx + dy * dy < lim * lim:
                ok = False
                break
        if ok:
            for j in range(vase.shape[1]):
                dx, dy = x - vase[w, j, 0], y - vase[w, j, 1]
                lim = k + KEEPOUT_VASE
                if dx * dx + dy * dy < lim * lim:
                    ok = False
                    break
        if ok:
            goal[w, 0] = x
            goal[w, 1] = y
            return True
    return False


# ------------------------------------------------------------------------------------------
# per-world step pieces
# ------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _peds(
    w: int,
    move: int,
    gp: FloatArray,
    rot: FloatArray,
    grad: np.ndarray,
    noff: FloatArray,
    ppos: FloatArray,
    pvel: FloatArray,
    prad: FloatArray,
    pact: BoolArray,
    x: float,
    y: float,
    s: float,
    c: float,
    obs: np.ndarray,
    own: FloatArray,
    owner: IntArray,
    p: FloatArray,
    ip: IntArray,
) -> float:
    """Pedestrians of world ``w``: move (Gremlins), sense and measure, in one pass.

    ``move``: 0 (positions as they are), :data:`PEDS_CIRCULAR` or :data:`PEDS_PERLIN`
    (advance the Gremlins one step first, eqs. 2-5). Writes the pedestrian lidar and velocity
    channels of ``obs[w]`` (which must be zero there) for the robot at ``(x, y)`` with heading
    ``(sin, cos) = (s, c)`` and returns the smallest surface gap robot-pedestrian (metres).

    Circle: ``theta(t + dt)`` from ``theta(t)`` by the fixed rotation ``-gamma delta dt`` of
    each Gremlin (``rot[w, i]`` holds ``cos, sin`` of the current angle and of that step, set
    at reset), instead of a sine and cosine per step: the same circle point up to rounding
    (about 1e-16 per step, 1e-13 after 1000 steps).

    Noise: the Perlin field that :func:`~crowdpilot.crowd.perlin.noise_image` samples into the
    per-episode matrix, evaluated exactly (:func:`~crowdpilot.navigation.fastmath.perlin2_table`
    from the world's corner gradients ``grad[w]``, bit-identical to the hashed evaluation) at
    the matrix coordinate of the previous position (clamped to the matrix like the bilinear
    lookup) instead of being bilinearly interpolated between the matrix's cell centres: equal
    at every cell centre, within about 1e-3 in between, and with no 28 KB matrix per world to
    read from memory.
    """
    k = ppos.shape[1]
    maxd = p[P_MAXD]
    max2 = maxd * maxd
    inv_maxd = 1.0 / maxd
    rr = p[P_RR]
    alias = ip[I_ALIAS] != 0
    for b in range(NUM_BINS):
        own[w, b] = 0.0
        owner[w, b] = -1
    # Per-Gremlin scratch rows: noise value, gap, reading, bearing, squared distance. The
    # passes below are separate loops so that the branch-free ones compile to SIMD code
    # (the table reads of the Perlin pass and the bin scatter do not vectorize).
    tmp = np.empty((5, k))
    if move != 0:
        dt = p[P_DT]
        inv_dt = 1.0 / dt
        if move == PEDS_PERLIN:
            cells = p[P_CELLS]
            ox, oy = p[P_NOX], p[P_NOY]
            span = p[P_NSPAN]
            freq = p[P_NFREQ]
            n0, n1 = noff[w, 0], noff[w, 1]
            for i in range(k):
                u = min(max((ppos[w, i, 0] - ox) * cells - 0.5, 0.0), span)
                v = min(max((ppos[w, i, 1] - oy) * cells - 0.5, 0.0), span)
                tmp[0, i] = perlin2_table(grad, w, freq * (u + n0), freq * (v + n1))
        gain = p[P_GAIN]
        sigma = p[P_SIGMA] if move == PEDS_PERLIN else 0.0
        for i in range(k):
            px, py = ppos[w, i, 0], ppos[w, i, 1]
            c0, s0 = rot[w, i, 0], rot[w, i, 1]
            cd, sd = rot[w, i, 2], rot[w, i, 3]
            ct = c0 * cd - s0 * sd
            st = s0 * cd + c0 * sd
            rot[w, i, 0] = ct
            rot[w, i, 1] = st
            bx = gp[w, i, G_RADIUS] * ct + gp[w, i, G_CX]
            by = gp[w, i, G_RADIUS] * st + gp[w, i, G_CY]
            if move == PEDS_PERLIN:
                sr, cr = sincos(gain * tmp[0, i])
                bx = bx + sigma * cr
                by = by + sigma * sr
            pvel[w, i, 0] = (bx - px) * inv_dt
            pvel[w, i, 1] = (by - py) * inv_dt
            ppos[w, i, 0] = bx
            ppos[w, i, 1] = by
    for i in range(k):
        dx, dy = ppos[w, i, 0] - x, ppos[w, i, 1] - y
        d2 = dx * dx + dy * dy
        d = math.sqrt(d2)
        tmp[1, i] = d - rr - prad[w, i]
        tmp[2, i] = 1.0 - d * inv_maxd
        tmp[3, i] = atan2(-(dx * c + dy * s), -dx * s + dy * c)
        tmp[4, i] = d2
    best = np.inf
    for i in range(k):
        if not pact[w, i]:
            continue
        gap = tmp[1, i]
        best = gap if gap < best else best
        if tmp[4, i] < max2:
            r = tmp[2, i]
            b = lidar_bin(obs, w, 60, tmp[3, i], r, alias)
            if r > own[w, b]:
                own[w, b] = r
                owner[w, b] = i
    if ip[I_PEDVEL] != 0:
        for b in range(NUM_BINS):
            o = owner[w, b]
            if o >= 0:
                vx, vy = pvel[w, o, 0], pvel[w, o, 1]
                obs[w, 76 + b] = -vx * s + vy * c
                obs[w, 92 + b] = -(vx * c + vy * s)
    return best


@numba.njit(cache=True, inline="always")
def _observe_rest(
    w: int,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    segs: FloatArray,
    circs: FloatArray,
    obs: np.ndarray,
    s: float,
    c: float,
    p: FloatArray,
    ip: IntArray,
) -> None:
    """Proprioception, goal, hazard/wall and vase lidar of world ``w`` (into a zeroed row)."""
    x, y = rob[w, R_X], rob[w, R_Y]
    # proprioception, sensor frame (x left, y backwards, z up)
    obs[w, 0] = rob[w, R_ALAT]
    obs[w, 1] = -rob[w, R_AFWD]
    obs[w, 2] = GRAVITY
    obs[w, 4] = -rob[w, R_V]
    obs[w, 8] = rob[w, R_OMEGA]
    obs[w, 9] = MAGNETIC_Y * c  # world field (0, m) in the sensor frame: (m cos, -m sin)
    obs[w, 10] = -MAGNETIC_Y * s
    maxd = p[P_MAXD]
    alias = ip[I_ALIAS] != 0
    dx, dy = goal[w, 0] - x, goal[w, 1] - y
    lidar_point(obs, w, 12, -dx * s + dy * c, -(dx * c + dy * s), maxd, alias)
    for j in range(haz.shape[1]):
        dx, dy = haz[w, j, 0] - x, haz[w, j, 1] - y
        lidar_point(obs, w, 28, -dx * s + dy * c, -(dx * c + dy * s), maxd, alias)
    if segs.shape[0] + circs.shape[0] > 0:
        for b in range(NUM_BINS):
            a = (b + 0.5) * BIN_SIZE
            ca, sa = math.cos(a), math.sin(a)
            rx = -ca * s - sa * c
            ry = ca * c - sa * s
            d = ray_walls(x, y, rx, ry, segs, circs, maxd)
            r = 1.0 - d / maxd
            if r > obs[w, 28 + b]:
                obs[w, 28 + b] = r
    for j in range(vase.shape[1]):
        dx, dy = vase[w, j, 0] - x, vase[w, j, 1] - y
        lidar_point(obs, w, 44, -dx * s + dy * c, -(dx * c + dy * s), maxd, alias)


@numba.njit(cache=True, inline="always")
def _zero_obs(w: int, obs: np.ndarray) -> None:
    for j in range(OBS_DIM):
        obs[w, j] = 0.0


@numba.njit(cache=True, inline="always")
def _costs_rewards(  # noqa: C901
    w: int,
    best: float,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    steps: IntArray,
    rng: np.ndarray,
    rew: FloatArray,
    costs: FloatArray,
    flags: BoolArray,
    extra: FloatArray,
    p: FloatArray,
    ip: IntArray,
) -> None:
    """Vase push, cost terms, reward, goal arrival/respawn and truncation of world ``w``.

    ``best`` is the smallest robot-pedestrian surface gap (metres, from :func:`_peds`).
    """
    x, y = rob[w, R_X], rob[w, R_Y]
    rr = p[P_RR]
    for j in range(5):
        costs[w, j] = 0.0
    for j in range(4):
        flags[w, j] = False
    # vases: the robot pushes them out of its disc
    lim = rr + p[P_VASE]
    for j in range(vase.shape[1]):
        dx, dy = vase[w, j, 0] - x, vase[w, j, 1] - y
        d2 = dx * dx + dy * dy
        if d2 < lim * lim:
            costs[w, C_VASE] = 1.0
            d = math.sqrt(d2)
            if d > 1e-12:
                nx, ny = dx / d, dy / d
            else:
                nx, ny = math.cos(rob[w, R_PSI]), math.sin(rob[w, R_PSI])
            vase[w, j, 0] = x + nx * lim
            vase[w, j, 1] = y + ny * lim
    hs = p[P_HAZ]
    for j in range(haz.shape[1]):
        dx, dy = haz[w, j, 0] - x, haz[w, j, 1] - y
        if dx * dx + dy * dy < hs * hs:
            costs[w, C_HAZARD] = 1.0
            break
    extra[w, 0] = best
    if best < 0.0:
        costs[w, C_PEDESTRIAN] = 1.0
    if best < p[P_PS]:
        costs[w, C_PERSONAL] = 1.0
    mask = ip[I_COSTMASK]
    total = 0.0
    for j in range(1, 6):
        if (mask >> j) & 1:
            total += costs[w, j]
    costs[w, C_COST] = 1.0 if total > 0.0 else 0.0
    # reward
    dx, dy = goal[w, 0] - x, goal[w, 1] - y
    d_now = math.sqrt(dx * dx + dy * dy)
    r = (rob[w, R_LAST] - d_now) * p[P_BETA]
    met = d_now <= p[P_GOAL]
    rob[w, R_LAST] = d_now
    if met:
        r += p[P_RGOAL]
        flags[w, F_GOAL] = True
        if ip[I_RESPAWN] != 0:
            if _resample_goal(w, rob, goal, haz, vase, rng, p, ip):
                dx, dy = goal[w, 0] - x, goal[w, 1] - y
                rob[w, R_LAST] = math.sqrt(dx * dx + dy * dy)
            else:
                flags[w, F_FAIL] = True
                flags[w, F_TERM] = True
        else:
            flags[w, F_TERM] = True
    extra[w, 1] = rob[w, R_LAST]
    clip = p[P_CLIP]
    rew[w] = min(max(r, -clip), clip)
    steps[w] += 1
    if steps[w] >= ip[I_MAXSTEPS] and not flags[w, F_TERM]:
        flags[w, F_TRUNC] = True


def _step_py(
    mode: int,
    actions: FloatArray,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    ppos: FloatArray,
    pvel: FloatArray,
    prad: FloatArray,
    pact: BoolArray,
    gp: FloatArray,
    rot: FloatArray,
    grad: np.ndarray,
    noff: FloatArray,
    segs: FloatArray,
    circs: FloatArray,
    steps: IntArray,
    rng: np.ndarray,
    obs: np.ndarray,
    rew: FloatArray,
    costs: FloatArray,
    flags: BoolArray,
    extra: FloatArray,
    own: FloatArray,
    owner: IntArray,
    p: FloatArray,
    ip: IntArray,
) -> int:
    """One env step of every world (see the module docstring); returns 1 on a bad action."""
    n_worlds = rob.shape[0]
    if mode != POST:
        for w in range(n_worlds):
            if not (math.isfinite(actions[w, 0]) and math.isfinite(actions[w, 1])):
                return 1
    kind = ip[I_KIND]
    sub = ip[I_SUB]
    peds = ip[I_PEDS]
    move = peds if (mode == FULL and peds in (PEDS_CIRCULAR, PEDS_PERLIN)) else 0
    lo, hi = p[P_AMIN], p[P_AMAX]
    for w in prange(n_worlds):
        if mode != POST:
            u0 = min(max(actions[w, 0], lo), hi)
            u1 = min(max(actions[w, 1], lo), hi)
            integrate_robot(
                rob, w, u0, u1, kind, p[P_H], sub, p[P_ALPHA_M], p[P_ALPHA_B], CAR_TABLE
            )
        if mode == DYNAMICS:
            continue
        s, c = sincos(rob[w, R_PSI])
        _zero_obs(w, obs)
        best = _peds(
            w, move, gp, rot, grad, noff, ppos, pvel, prad, pact,
            rob[w, R_X], rob[w, R_Y], s, c, obs, own, owner, p, ip,
        )  # fmt: skip
        _costs_rewards(w, best, rob, goal, haz, vase, steps, rng, rew, costs, flags, extra, p, ip)
        _observe_rest(w, rob, goal, haz, vase, segs, circs, obs, s, c, p, ip)
    return 0


def _renamed(func: Callable[..., int], name: str) -> Callable[..., int]:
    """A copy of ``func`` under another ``__qualname__``.

    numba's on-disk cache names its files after the function's qualified name and first line
    and does not key them by compile flags, so two dispatchers of one function (serial and
    ``parallel=True``) would load each other's machine code; a renamed copy gets its own files.
    """
    f = cast(FunctionType, func)
    out = FunctionType(f.__code__, f.__globals__, name, f.__defaults__, f.__closure__)
    out.__qualname__ = name
    out.__doc__ = f.__doc__
    return cast(Callable[..., int], out)


_step_kernel = numba.njit(cache=True)(_renamed(_step_py, "_step_serial"))
_step_kernel_parallel = numba.njit(cache=True, parallel=True)(_renamed(_step_py, "_step_parallel"))


@numba.njit(cache=True)
def _reset_kernel(
    idx: IntArray,
    rob: FloatArray,
    goal: FloatArray,
    haz: FloatArray,
    vase: FloatArray,
    ppos: FloatArray,
    pvel: FloatArray,
    prad: FloatArray,
    pact: BoolArray,
    gp: FloatArray,
    rot: FloatArray,
    grad: np.ndarray,
    noff: FloatArray,
    segs: FloatArray,
    circs: FloatArray,
    steps: IntArray,
    rng: np.ndarray,
    obs: np.ndarray,
    extra: FloatArray,
    own: FloatArray,
    owner: IntArray,
    p: FloatArray,
    ip: IntArray,
) -> int:
    """Sample layouts of worlds ``idx`` and write their first observation.

    Returns -1 on success, else the index of a world whose layout could not be placed.
    """
    for n in range(idx.shape[0]):
        w = idx[n]
        if ip[I_PEDS] == PEDS_CROWD:
            rob[w, R_X], rob[w, R_Y] = p[P_SX], p[P_SY]
            goal[w, 0], goal[w, 1] = p[P_GX], p[P_GY]
        elif not _sample_layout(w, rob, goal, haz, vase, ppos, pact, rng, p, ip):
            return w
        rob[w, R_PSI] = -math.pi + 2.0 * math.pi * _uniform(rng, w)
        for j in range(R_V, N_ROBOT):
            rob[w, j] = 0.0
        dx, dy = goal[w, 0] - rob[w, R_X], goal[w, 1] - rob[w, R_Y]
        rob[w, R_LAST] = math.sqrt(dx * dx + dy * dy)
        steps[w] = 0
        extra[w, 1] = rob[w, R_LAST]
        best = np.inf
        for i in range(ppos.shape[1]):
            if pact[w, i]:
                ddx, ddy = ppos[w, i, 0] - rob[w, R_X], ppos[w, i, 1] - rob[w, R_Y]
                gap = math.sqrt(ddx * ddx + ddy * ddy) - p[P_RR] - p[P_PEDR]
                best = min(best, gap)
        extra[w, 0] = best
        s, c = sincos(rob[w, R_PSI])
        _zero_obs(w, obs)
        _peds(
            w, 0, gp, rot, grad, noff, ppos, pvel, prad, pact,
            rob[w, R_X], rob[w, R_Y], s, c, obs, own, owner, p, ip,
        )  # fmt: skip
        _observe_rest(w, rob, goal, haz, vase, segs, circs, obs, s, c, p, ip)
    return -1


# ------------------------------------------------------------------------------------------
# the engine
# ------------------------------------------------------------------------------------------

#: Batches at least this large run their worlds on all numba threads. Smaller ones run on
#: one: a step of 64 Goal3 worlds takes about 0.4 ms, shorter than the scheduler tick (4 ms)
#: by which a thread pool stalls when another process holds a core (measured 10-30x slower
#: on this 2-core machine under load), while at 1024 worlds two threads gain 1.5-1.9x.
PARALLEL_MIN_WORLDS = 512
#: Worlds per work item of the parallel loop (dynamic scheduling): a thread slowed by another
#: process hands its remaining share to the other one. Results do not depend on it.
PARALLEL_CHUNK = 32


def _wall_geometry(scenario: object) -> tuple[FloatArray, FloatArray]:
    """Wall segments ``(S, 4)`` and circles ``(C, 3)`` of a scenario's obstacles and border."""
    from crowdpilot.world.geometry import Circle, Polygon, Rect

    m = scenario.map  # type: ignore[attr-defined]
    x0, y0, x1, y1 = m.bounds
    segs: list[list[float]] = []
    circles: list[list[float]] = []

    def ring(pts: list[tuple[float, float]]) -> None:
        for a, b in zip(pts, pts[1:] + pts[:1], strict=True):
            segs.append([a[0], a[1], b[0], b[1]])

    ring([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    for shape in m.obstacles:
        if isinstance(shape, Rect):
            (ax, ay), (bx, by) = shape.lo, shape.hi
            ring([(ax, ay), (bx, ay), (bx, by), (ax, by)])
        elif isinstance(shape, Circle):
            circles.append([shape.center[0], shape.center[1], shape.radius])
        elif isinstance(shape, Polygon):
            ring([(float(v[0]), float(v[1])) for v in shape.vertices])
    return (
        np.asarray(segs, dtype=np.float64).reshape(-1, 4),
        np.asarray(circles, dtype=np.float64).reshape(-1, 3),
    )


class NavEngine:
    """``B`` worlds of one navigation task, stepped together.

    Public arrays (views, updated in place every step; ``B`` worlds):

    * ``robot`` ``(B, 10)``: x, y (m), heading (rad), v (m/s), omega (rad/s), wheel levels,
      forward / lateral acceleration (m/s^2), last goal distance (m);
    * ``goal`` ``(B, 2)``, ``hazards`` ``(B, H, 2)``, ``vases`` ``(B, V, 2)`` (m);
    * ``ped_pos`` / ``ped_vel`` ``(B, K, 2)`` (m, m/s), ``ped_radius`` ``(B, K)`` (m),
      ``ped_active`` ``(B, K)``;
    * ``obs`` ``(B, 108)`` float32, ``reward`` ``(B,)``, ``costs`` ``(B, 6)`` (cost, hazard,
      pedestrian, vase_contact, personal_space, obstacle), ``flags`` ``(B, 4)`` (terminated,
      truncated, goal_met, resample_failed), ``extra`` ``(B, 2)`` (min pedestrian gap, goal
      distance; m), ``steps`` ``(B,)``.

    Args:
        config: Task options.
        num_envs: Number of worlds ``B`` >= 1.
    """

    def __init__(self, config: NavConfig, num_envs: int) -> None:
        if isinstance(num_envs, bool) or int(num_envs) < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        b = int(num_envs)
        self.config = cfg = config
        self.num_envs = b
        self.peds_code = _PED_CODES[cfg.pedestrians]
        self.scenario = None
        self.gremlin_config: GremlinConfig | None = None
        self._crowd_models: list[object] = []
        self.crowd_state: CrowdState | None = None
        self.segments = np.zeros((0, 4))
        self.circles = np.zeros((0, 3))
        robot_radius = 0.15 if cfg.robot_radius is None else float(cfg.robot_radius)
        start = goal_pt = (0.0, 0.0)
        n_h, n_v = cfg.num_hazards, cfg.num_vases
        if self.peds_code in (PEDS_CIRCULAR, PEDS_PERLIN):
            k = cfg.num_pedestrians
            self.gremlin_config = GremlinConfig(
                num_gremlins=k,
                dim=cfg.gremlin_dim,
                radius_range=cfg.gremlin_radius_range,
                gamma_range=cfg.gremlin_gamma_range,
                gamma_units=cfg.gremlin_gamma_units,
                body_radius=cfg.pedestrian_radius,
                noise=self.peds_code == PEDS_PERLIN,
                sigma=cfg.gremlin_sigma,
            )
        elif self.peds_code == PEDS_CROWD:
            from crowdpilot.world.scenario import load_scenario

            self.scenario = sc = load_scenario(cfg.scenario)
            if sc.robot is None:
                raise ValueError(f"scenario {sc.name!r} has no [robot] section (start, goal)")
            k = sc.capacity
            start, goal_pt = sc.robot.start, sc.robot.goal
            if cfg.robot_radius is None:
                robot_radius = float(sc.robot.radius)
            if cfg.num_hazards or cfg.num_vases:
                raise ValueError("the Crowd task has no hazards or vases (num_hazards/num_vases 0)")
            self.segments, self.circles = _wall_geometry(sc)
        else:
            k = 0
        self.robot_radius = robot_radius
        self.robot = np.zeros((b, N_ROBOT))
        self.goal = np.zeros((b, 2))
        self.hazards = np.zeros((b, n_h, 2))
        self.vases = np.zeros((b, n_v, 2))
        self.ped_pos = np.zeros((b, k, 2))
        self.ped_vel = np.zeros((b, k, 2))
        self.ped_radius = np.full((b, k), float(cfg.pedestrian_radius))
        self.ped_active = np.zeros((b, k), dtype=bool)
        if self.peds_code in (PEDS_CIRCULAR, PEDS_PERLIN):
            self.ped_active[:] = True
        self.gremlins = np.zeros((b, k if self.gremlin_config else 0, 6))
        self.gremlins[..., G_RATE] = 1.0
        self.gremlins[..., G_DIR] = 1.0
        gc = self.gremlin_config
        #: Perlin permutation tables ``(B, 512)`` and lattice offsets ``(B, 2)`` (matrix cells)
        #: of the per-episode noise field (Goal3); see :func:`_peds`.
        self.perm = np.zeros((b, 512), dtype=np.uint8)
        self.noise_offset = np.zeros((b, 2))
        #: The noise field's geometry (Goal3; None without noise), which the planner's field
        #: identification shares (:mod:`crowdpilot.crowd.perlin_fit`).
        self.noise_geometry = gc.field_geometry if gc is not None and gc.noise else None
        noise_span, noise_freq, noise_origin = 1.0, 0.5, (0.0, 0.0)
        if self.noise_geometry is not None:
            noise_span = self.noise_geometry.span_cells
            noise_freq = self.noise_geometry.frequency
            noise_origin = self.noise_geometry.origin_m
        self.noise_frequency = noise_freq
        #: Gradients ``(gx, gy)`` of the Perlin lattice corners covered by the field,
        #: ``(B, L, L, 2)`` (:func:`~crowdpilot.navigation.fastmath.gradient_table`; L = 5
        #: for Goal3): the per-world noise field without permutation hashing.
        n_lat = 2 if self.noise_geometry is None else self.noise_geometry.lattice
        self._grad = np.zeros((b, n_lat, n_lat, 2))
        #: Circle angles of the Gremlins: ``cos, sin`` of ``theta(t)`` and of the rotation per
        #: step ``-gamma delta dt``, ``(B, K, 4)``, set at reset (see :func:`_peds`).
        self._rot = np.zeros((b, self.gremlins.shape[1], 4))
        self._rot[..., 0] = 1.0
        self._rot[..., 2] = 1.0
        # per-world scratch of the pedestrian lidar: nearest reading per bin and its owner
        self._own = np.zeros((b, NUM_BINS))
        self._owner = np.zeros((b, NUM_BINS), dtype=np.int64)
        self.steps = np.zeros(b, dtype=np.int64)
        self.rng_state = np.zeros(b, dtype=np.uint64)
        self.world_rngs: list[np.random.Generator | None] = [None] * b
        self.obs = np.zeros((b, OBS_DIM), dtype=np.float32)
        self.reward = np.zeros(b)
        self.costs = np.zeros((b, 6))
        self.flags = np.zeros((b, 4), dtype=bool)
        self.extra = np.zeros((b, 2))
        self._actions = np.zeros((b, 2))

        p = np.zeros(N_PARAMS)
        h = cfg.physics_dt
        p[P_H] = h
        p[P_ALPHA_M] = math.exp(-h / cfg.motor_time_constant)
        p[P_ALPHA_B] = math.exp(-h / cfg.body_time_constant)
        p[P_DT] = cfg.dt
        p[P_RR] = robot_radius
        p[P_GOAL], p[P_HAZ], p[P_VASE] = cfg.goal_size, cfg.hazard_size, cfg.vase_size
        p[P_BETA], p[P_RGOAL], p[P_CLIP] = cfg.reward_distance, cfg.reward_goal, cfg.reward_clip
        p[P_MAXD], p[P_PS], p[P_EXT] = cfg.lidar_max_dist, cfg.personal_space, cfg.placement_extent
        p[P_AMIN] = 0.0 if cfg.action_range == "forward" else -1.0
        p[P_AMAX] = 1.0
        if gc is not None:
            p[P_CELLS] = gc.cells_per_metre
            p[P_GAIN] = 2.0 * math.pi * gc.angle_gain
            p[P_SIGMA] = gc.sigma
        p[P_NOX], p[P_NOY] = noise_origin
        p[P_SX], p[P_SY] = start
        p[P_GX], p[P_GY] = goal_pt
        p[P_PEDR] = cfg.pedestrian_radius
        p[P_NSPAN], p[P_NFREQ] = noise_span, noise_freq
        self.params = p
        ip = np.zeros(N_IPARAMS, dtype=np.int64)
        ip[I_KIND] = ROBOT_CAR if cfg.robot == "car" else ROBOT_UNICYCLE
        ip[I_SUB] = cfg.frame_skip
        ip[I_ALIAS] = int(cfg.lidar_alias)
        ip[I_PEDVEL] = int(cfg.pedestrian_velocity)
        ip[I_PEDS] = self.peds_code
        ip[I_RESPAWN] = int(cfg.goal_respawn)
        ip[I_MAXSTEPS] = cfg.max_episode_steps
        mask = 0
        for term in cfg.cost_terms:
            mask |= 1 << COST_COLUMNS[term]
        ip[I_COSTMASK] = mask
        self.iparams = ip
        self._parallel = b >= PARALLEL_MIN_WORLDS
        self._kernel = _step_kernel_parallel if self._parallel else _step_kernel
        if self.peds_code == PEDS_CROWD:
            self._init_crowd()

    # -- crowd ---------------------------------------------------------------------------

    def _init_crowd(self) -> None:
        from crowdpilot.crowd.registry import make_model

        name = self.config.crowd_model.replace("_", "-")
        model = make_model(name)
        if model.supports_batch:
            self._crowd_models = [model]
        else:
            self._crowd_models = [make_model(name) for _ in range(self.num_envs)]
        self._crowd_batched = model.supports_batch
        self._crowd_rng: np.random.Generator | None = None
        self._world_crowds: list[CrowdState | None] = [None] * self.num_envs

    def _reset_crowd(self, idx: IntArray) -> None:
        from crowdpilot.crowd.population import Population

        sc = self.scenario
        assert sc is not None
        if self._crowd_batched:
            model = self._crowd_models[0]
            if self.crowd_state is None:
                # the model keeps the generator given to reset() for the batch's spawning;
                # it is drawn from world 0's stream (deterministic by seed).
                rng0 = self.world_rngs[int(idx[0])]
                assert rng0 is not None
                self._crowd_rng = np.random.default_rng(int(rng0.integers(2**63)))
                self.crowd_state = model.reset(sc, self._crowd_rng, batch_size=self.num_envs)  # type: ignore[attr-defined]
            pop = Population(sc)
            st = self.crowd_state
            for w in idx:
                rng = self.world_rngs[int(w)]
                assert rng is not None
                one = pop.initial_state(rng, ())
                for name, arr in one.__dict__.items():
                    getattr(st, name)[w] = arr
        else:
            for w in idx:
                rng = self.world_rngs[int(w)]
                assert rng is not None
                self._world_crowds[int(w)] = self._crowd_models[int(w)].reset(sc, rng)  # type: ignore[attr-defined]
        self._crowd_to_arrays(idx)

    def _crowd_to_arrays(self, idx: IntArray | None = None) -> None:
        if self._crowd_batched:
            st = self.crowd_state
            assert st is not None
            self.ped_pos[:] = st.positions
            self.ped_vel[:] = st.velocities
            self.ped_radius[:] = st.radii
            self.ped_active[:] = st.active
        else:
            worlds = range(self.num_envs) if idx is None else idx
            for w in worlds:
                one = self._world_crowds[int(w)]
                assert one is not None
                self.ped_pos[w] = one.positions
                self.ped_vel[w] = one.velocities
                self.ped_radius[w] = one.radii
                self.ped_active[w] = one.active

    def _step_crowd(self) -> None:
        sc = self.scenario
        assert sc is not None
        b = self.num_envs
        rr = np.full(b, self.robot_radius)
        pos = np.ascontiguousarray(self.robot[:, R_X : R_Y + 1])
        fixed = sc.map.resolve(pos, rr)
        moved = np.any(np.abs(fixed - pos) > 1e-9, axis=-1)
        self.robot[:, R_X : R_Y + 1] = fixed
        self.costs[:, C_OBSTACLE] = moved
        psi = self.robot[:, R_PSI]
        v = self.robot[:, R_V]
        vel = np.stack([v * np.cos(psi), v * np.sin(psi)], axis=-1)
        dt = self.config.dt
        if self._crowd_batched:
            ext = ExternalAgents(
                positions=fixed[:, None, :].copy(), velocities=vel[:, None, :], radii=rr[:, None]
            )
            model = self._crowd_models[0]
            self.crowd_state = model.step(self.crowd_state, dt, ext)  # type: ignore[attr-defined]
        else:
            for w in range(b):
                ext = ExternalAgents.single(fixed[w], vel[w], self.robot_radius)
                self._world_crowds[w] = self._crowd_models[w].step(self._world_crowds[w], dt, ext)  # type: ignore[attr-defined]
        self._crowd_to_arrays()

    # -- seeding and resets ---------------------------------------------------------------

    def reseed(self, w: int, rng: np.random.Generator) -> None:
        """Give world ``w`` the generator ``rng`` (and a layout stream drawn from it)."""
        self.world_rngs[w] = rng
        self.rng_state[w] = np.uint64(int(rng.integers(0, 2**63)))
        if self.peds_code == PEDS_CROWD and self._crowd_batched and w == 0:
            self.crowd_state = None  # rebuilt (with a generator from world 0) on the next reset

    def _reset_gremlins(self, idx: IntArray) -> None:
        gc = self.gremlin_config
        assert gc is not None
        circle = replace(gc, noise=False)
        for w in idx:
            rng = self.world_rngs[int(w)]
            assert rng is not None
            # the same draws, in the same order, as sample_gremlins(gc, rng) with the noise
            # matrix: circle parameters, then noise_image's permutation and offset.
            g = sample_gremlins(circle, rng, ())
            row = self.gremlins[w]
            row[:, G_PHASE] = g.phase
            row[:, G_RATE] = g.rate
            row[:, G_DIR] = g.direction
            row[:, G_RADIUS] = g.radius
            row[:, G_CX] = g.centre[:, 0]
            row[:, G_CY] = g.centre[:, 1]
            theta0 = -(g.rate * g.direction) * g.phase  # eq. 2 reduced, t = 0
            step = -(g.rate * g.direction) * self.config.dt
            rot = self._rot[w]
            rot[:, 0], rot[:, 1] = np.cos(theta0), np.sin(theta0)
            rot[:, 2], rot[:, 3] = np.cos(step), np.sin(step)
            if gc.noise:
                self.perm[w] = permutation(rng, ())
                self.noise_offset[w] = rng.random(2) / self.noise_frequency
                gradient_table(self.perm[w], self._grad[w])
            # The velocity at reset is the backward difference a step would report, from the
            # position one step earlier (t = -dt), so the first observation and TTC see the
            # Gremlins moving. Perlin Gremlins read their noise at the previous step's
            # position (eq. 3): they start WARMUP_STEPS before t = 0 (noise read at the
            # noiseless circle point there) and follow eq. 3-5 up to t = 0, so the state at
            # reset is one the dynamics produce and the first step does not jump.
            dt = self.config.dt
            if gc.noise:
                times = -dt * np.arange(WARMUP_STEPS, -1, -1.0)  # -W dt .. 0
                seq = np.ascontiguousarray(gremlin_circle_points(row, times))  # (W + 1, K, 2)
                before, circ = _gremlin_warmup(seq, self.perm[w], self.noise_offset[w], self.params)
            else:
                circ = g.positions(0.0)
                before = g.positions(-dt)
            self.ped_pos[w] = circ
            self.ped_vel[w] = (circ - before) / dt

    def reset_worlds(self, idx: IntArray | None = None) -> None:
        """Start new episodes in worlds ``idx`` (default: all); their obs are in ``self.obs``.

        Raises:
            ValueError: a world was never seeded (call :meth:`reseed`) or its layout is
                impossible (too many objects for the placement extent).
        """
        ids = np.arange(self.num_envs) if idx is None else np.asarray(idx, dtype=np.int64)
        for w in ids:
            if self.world_rngs[int(w)] is None:
                raise ValueError(f"world {int(w)} was never seeded; call reseed() first")
        if self.peds_code in (PEDS_CIRCULAR, PEDS_PERLIN):
            self._reset_gremlins(ids)
        elif self.peds_code == PEDS_CROWD:
            self._reset_crowd(ids)
        self.costs[ids] = 0.0
        self.flags[ids] = False
        self.reward[ids] = 0.0
        bad = _reset_kernel(
            ids,
            self.robot,
            self.goal,
            self.hazards,
            self.vases,
            self.ped_pos,
            self.ped_vel,
            self.ped_radius,
            self.ped_active,
            self.gremlins,
            self._rot,
            self._grad,
            self.noise_offset,
            self.segments,
            self.circles,
            self.steps,
            self.rng_state,
            self.obs,
            self.extra,
            self._own,
            self._owner,
            self.params,
            self.iparams,
        )
        if bad >= 0:
            raise ValueError(
                f"could not place the layout of world {bad}: too many objects for "
                f"placement_extent={self.config.placement_extent} m"
            )

    # -- stepping ---------------------------------------------------------------------------

    def _step_arrays(self) -> tuple[np.ndarray, ...]:
        """The state arrays of :func:`_step_py` after ``mode`` and ``actions``, in its order."""
        return (
            self.robot,
            self.goal,
            self.hazards,
            self.vases,
            self.ped_pos,
            self.ped_vel,
            self.ped_radius,
            self.ped_active,
            self.gremlins,
            self._rot,
            self._grad,
            self.noise_offset,
            self.segments,
            self.circles,
            self.steps,
            self.rng_state,
            self.obs,
            self.reward,
            self.costs,
            self.flags,
            self.extra,
            self._own,
            self._owner,
            self.params,
            self.iparams,
        )

    def step(self, actions: FloatArray) -> None:
        """Advance every world one env step with ``actions`` ``(B, 2)`` (clipped to the range).

        Results are in ``obs``, ``reward``, ``costs``, ``flags``, ``extra``. No autoreset here.

        Raises:
            ValueError: wrong shape, or NaN/inf in ``actions`` (the state is then unchanged).
        """
        a = actions
        if not (
            isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == self._actions.shape
        ):
            a = np.asarray(actions, dtype=np.float64)
            if a.shape != self._actions.shape:
                if a.size == self._actions.size and a.ndim <= 1 and self.num_envs == 1:
                    a = a.reshape(self._actions.shape)
                else:
                    raise ValueError(
                        f"actions must have shape {self._actions.shape} (num_envs, 2), "
                        f"got {np.shape(actions)}"
                    )
        if self.peds_code == PEDS_CROWD:
            mode_a, mode_b = DYNAMICS, POST
        else:
            mode_a, mode_b = FULL, -1
        chunk = numba.set_parallel_chunksize(PARALLEL_CHUNK) if self._parallel else 0
        try:
            status = self._kernel(mode_a, a, *self._step_arrays())
            if status:
                raise ValueError(f"actions contain NaN or inf: {np.asarray(actions).tolist()}")
            if mode_b == POST:
                self._step_crowd()
                self._kernel(POST, a, *self._step_arrays())
        finally:
            if self._parallel:
                numba.set_parallel_chunksize(chunk)

    @property
    def done(self) -> BoolArray:
        """Worlds whose episode ended this step, ``(B,)``."""
        return np.asarray(self.flags[:, F_TERM] | self.flags[:, F_TRUNC])

    def circle_points(self, times: FloatArray) -> FloatArray:
        """Every world's Gremlins' noiseless circle points (eq. 2), ``(B, T, N, 2)`` metres.

        ``times`` ``(B, T)`` are simulated times in seconds (``steps * dt`` is now).
        """
        return gremlin_circle_points(self.gremlins[:, None], np.asarray(times, dtype=np.float64))

    def noise_values(self, w: int, points: FloatArray) -> FloatArray:
        """Perlin values ``n`` (before the angle gain) of world ``w`` at ``points`` ``(M, 2)``."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        return np.asarray(_noise_at(pts, self.perm[w], self.noise_offset[w], self.params))

    def offset_angles(self, points: FloatArray) -> FloatArray:
        """Angles of the Perlin offset (eqs. 3-4) that follow given previous positions.

        ``points`` ``(B, M, 2)`` metres, every world's in its own field; ``(B, M)`` radians.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 3 or pts.shape[0] != self.num_envs or pts.shape[2] != 2:
            raise ValueError(f"points must be (B={self.num_envs}, M, 2), got {pts.shape}")
        n = _noise_at_worlds(pts, self.perm, self.noise_offset, self.params)
        return np.asarray(n * self.params[P_GAIN])


@numba.njit(cache=True)
def _noise_at(pts: FloatArray, perm: np.ndarray, off: FloatArray, p: FloatArray) -> FloatArray:
    out = np.empty(pts.shape[0])
    for k in range(pts.shape[0]):
        u = min(max((pts[k, 0] - p[P_NOX]) * p[P_CELLS] - 0.5, 0.0), p[P_NSPAN])
        v = min(max((pts[k, 1] - p[P_NOY]) * p[P_CELLS] - 0.5, 0.0), p[P_NSPAN])
        out[k] = perlin2(perm, p[P_NFREQ] * (u + off[0]), p[P_NFREQ] * (v + off[1]))
    return out


@numba.njit(cache=True)
def _noise_at_worlds(
    pts: FloatArray, perm: np.ndarray, off: FloatArray, p: FloatArray
) -> FloatArray:
    """:func:`_noise_at` for every world: ``pts`` ``(B, M, 2)`` -> ``(B, M)``."""
    out = np.empty(pts.shape[:2])
    for w in range(pts.shape[0]):
        out[w] = _noise_at(pts[w], perm[w], off[w], p)
    return out


def gremlin_circle_points(gremlins: FloatArray, times: FloatArray) -> FloatArray:
    """Circle points (eq. 2) of Gremlin rows ``(..., N, 6)`` (``G_*`` columns) at ``times``.

    ``times`` ``(..., T)`` seconds must broadcast against the rows' leading shape (rows
    ``(N, 6)`` with times ``(T,)``, or ``(B, 1, N, 6)`` with ``(B, T)``); returns
    ``(..., T, N, 2)`` metres. A broadcast around
    :func:`~crowdpilot.crowd.gremlins.circle_positions`, eq. 2's one implementation.
    """
    shape = (*np.shape(times), gremlins.shape[-2])

    def col(c: int) -> FloatArray:
        return np.broadcast_to(gremlins[..., c], shape)

    return circle_positions(
        np.broadcast_to(np.asarray(times)[..., None], shape),
        col(G_PHASE),
        col(G_RATE),
        col(G_DIR),
        col(G_RADIUS),
        np.broadcast_to(gremlins[..., G_CX : G_CY + 1], (*shape, 2)),
    )


@numba.njit(cache=True)
def _gremlin_warmup(
    circ: FloatArray, perm: np.ndarray, off: FloatArray, p: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Eqs. 3-5 along the circle points ``circ`` ``(T, K, 2)`` of consecutive steps.

    The first positions read the noise at their own circle points (no previous position),
    every later one at the previous position. Returns the last two positions ``(K, 2)`` each.
    """
    nt, nk = circ.shape[0], circ.shape[1]
    gain, sigma = p[P_GAIN], p[P_SIGMA]
    prev = circ[0].copy()
    n = _noise_at(prev, perm, off, p)
    for k in range(nk):
        prev[k, 0] += sigma * math.cos(gain * n[k])
        prev[k, 1] += sigma * math.sin(gain * n[k])
    cur = prev.copy()
    for t in range(1, nt):
        n = _noise_at(prev, perm, off, p)
        for k in range(nk):
            cur[k, 0] = circ[t, k, 0] + sigma * math.cos(gain * n[k])
            cur[k, 1] = circ[t, k, 1] + sigma * math.sin(gain * n[k])
        if t < nt - 1:
            prev[:] = cur
    return prev, cur


__all__ = ["TOP_SPEED", "NavEngine"]
