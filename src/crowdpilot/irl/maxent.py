"""Maximum-entropy IRL (Ziebart et al., AAAI 2008) in cost form on the lattice.

Model: ``P(path) ~ exp(-theta . f_path)`` over paths from the start that enter the goal cell
within a fixed horizon ``T`` (the finite-horizon form of Ziebart et al.'s backward pass).
The goal cell's 8 states absorb (value 0, no outgoing moves). Time index = steps taken.

Backward pass (soft value iteration, log space): ``V_T = 0`` on the goal, ``-inf`` elsewhere;
``V_t(s) = logsumexp_a(-c(s, a) + V_{t+1}(nxt(s, a)))``; ``log Z = V_0(s_0)``;
``pi_t(a|s) = exp(Q_t(s, a) - V_t(s))``.

Implementation (exact, not an approximation of the recursion):

* The recursion is run on ``Zhat_t(s) = exp(V_t(s) - phi(s))`` with a potential ``phi``: the
  hard cost-to-go ``-J(s)`` from a reverse Dijkstra pass. The transition weights
  ``exp(-c + phi(s') - phi(s))`` are then <= 1 and computed once per pass, so each of the
  ``T`` steps is a multiply-add gather over the ``S x A`` table (no ``exp``/``log`` per step),
  and ``Zhat`` stays within float64 range: it is a sum over paths of ``exp(-excess cost)``,
  bounded by ``A^T`` (an overflow raises FloatingPointError; keep ``T`` below about
  ``700 / ln A`` steps when costs are near 0).
* Convergence: once ``Zhat_t == Zhat_{t+1}`` to relative tolerance ``tol`` everywhere, every
  earlier ``V`` is the same, so the policy is stationary for ``t < t_conv``. The forward pass
  runs with that stationary policy until all but ``tol_mass`` of the probability has been
  absorbed; only if mass survives to ``t_conv`` is the backward pass re-run storing the
  time-dependent values ``t >= t_conv``. With ``tol = 0`` the result is exactly variant (a).
* :func:`maxent_pass` (and the local learner) run the passes with :func:`solve_lattice`, which
  uses the vectorised stencil kernels of :mod:`crowdpilot.irl.kernels` (same values bit for
  bit; the forward pass's sums in another order). :func:`solve_soft` is the generic version
  for any sparse ``nxt``/``prev`` tables.

Forward pass: expected edge visitation counts ``D[s, a] = sum_t D_t(s) pi_t(a|s)`` from the
start distribution; expected feature counts ``E = sum D f``; gradient of the average negative
log-likelihood ``L = theta . f_demo + log Z`` is ``f_demo - E``. Counted on both sides: every
transition taken (the start state is not counted, the goal-entering move is).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy import optimize

from crowdpilot.irl import kernels
from crowdpilot.irl.astar import cost_to_go
from crowdpilot.irl.features import LatticeFeatures
from crowdpilot.irl.lattice import FloatArray, IntArray, Lattice

_MAX_HISTORY_BYTES = 1 << 30


@njit(cache=True)
def _bstep(
    w: FloatArray,
    nxt: NDArray[np.int32],
    keep: FloatArray,
    fixed: FloatArray,
    zn: FloatArray,
    zc: FloatArray,
    tol: float,
) -> tuple[float, float]:
    """One step ``zc = keep * (W zn) + fixed`` (sentinel index S reads 0).

    Returns (max of ``|zc - zn| - tol * zc``, max of ``zc``).
    """
    n_s, n_a = w.shape
    diff = -np.inf
    big = 0.0
    for s in range(n_s):
        acc = 0.0
        for a in range(n_a):
            acc += w[s, a] * zn[nxt[s, a]]
        v = keep[s] * acc + fixed[s]
        zc[s] = v
        diff = max(diff, abs(v - zn[s]) - tol * v)
        big = max(big, v)
    return diff, big


@njit(cache=True)
def _backward(
    w: FloatArray,
    nxt: NDArray[np.int32],
    absorb: NDArray[np.bool_],
    absorb_val: FloatArray,
    z_term: FloatArray,
    horizon: int,
    tol: float,
    hist: FloatArray,
) -> tuple[FloatArray, int, bool]:
    """Scaled backward recursion. hist[k] = Zhat at t = T - k for k < len(hist).

    ``nxt`` must use index ``S`` (a sentinel) for invalid moves. Stationarity is tested every
    step (relative change <= tol everywhere); tol < 0 disables the test.
    Returns (Zhat_{t_conv}, t_conv, overflow).
    """
    n_s, _n_a = w.shape
    zn = np.zeros(n_s + 1)
    zc = np.zeros(n_s + 1)
    keep = np.empty(n_s)
    fixed = np.empty(n_s)
    for s in range(n_s):
        keep[s] = 0.0 if absorb[s] else 1.0
        fixed[s] = absorb_val[s] if absorb[s] else 0.0
        zn[s] = absorb_val[s] if absorb[s] else z_term[s]
    if hist.shape[0] > 0:
        hist[0] = zn[:n_s]
    for k in range(1, horizon + 1):
        diff, big = _bstep(w, nxt, keep, fixed, zn, zc, tol)
        if k < hist.shape[0]:
            hist[k] = zc[:n_s]
        if big > 1e280:
            return zc[:n_s].copy(), horizon - k, True
        zn, zc = zc, zn
        if tol >= 0.0 and diff <= 0.0:
            return zn[:n_s].copy(), horizon - k, False
    return zn[:n_s].copy(), 0, False


@njit(cache=True)
def _fstep(
    prev: NDArray[np.int32],
    pin: FloatArray,
    keep: FloatArray,
    d: FloatArray,
    dn: FloatArray,
    visits: FloatArray,
    end: FloatArray,
) -> float:
    """One forward step in gather form; d has a trailing sentinel 0. Returns alive mass."""
    n_s, n_a = pin.shape
    alive = 0.0
    for s in range(n_s):
        visits[s] += d[s]
        acc = 0.0
        for a in range(n_a):
            acc += d[prev[s, a]] * pin[s, a]
        v = keep[s] * acc
        end[s] += acc - v
        dn[s] = v
        alive += v
    return alive


@njit(cache=True)
def _forward_stationary(
    w: FloatArray,
    nxt: NDArray[np.int32],
    prev: NDArray[np.int32],
    absorb: NDArray[np.bool_],
    z: FloatArray,
    d0: FloatArray,
    n_steps: int,
    tol_mass: float,
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Stationary-policy forward pass; returns (edge counts, absorbed mass, alive mass, steps).

    ``nxt`` and ``prev`` use the sentinel index ``S`` for missing moves.
    """
    n_s, n_a = w.shape
    if n_steps <= 0:
        return np.zeros((n_s, n_a)), np.zeros(n_s), d0.copy(), 0
    p = np.zeros((n_s, n_a))
    for s in range(n_s):
        if absorb[s] or z[s] <= 0.0:
            continue
        inv = 1.0 / z[s]
        for a in range(n_a):
            j = nxt[s, a]
            if j < n_s:
                p[s, a] = w[s, a] * z[j] * inv
    pin = np.zeros((n_s, n_a))
    for s in range(n_s):
        for a in range(n_a):
            j = prev[s, a]
            if j < n_s:
                pin[s, a] = p[j, a]
    d = np.zeros(n_s + 1)
    d[:n_s] = d0
    dn = np.zeros(n_s + 1)
    visits = np.zeros(n_s)
    end = np.zeros(n_s)
    steps = 0
    alive = d0.sum()
    keep = np.empty(n_s)
    for s in range(n_s):
        keep[s] = 0.0 if absorb[s] else 1.0
    while steps < n_steps and alive > tol_mass:
        alive = _fstep(prev, pin, keep, d, dn, visits, end)
        d, dn = dn, d
        steps += 1
    edge = np.empty((n_s, n_a))
    for s in range(n_s):
        for a in range(n_a):
            edge[s, a] = visits[s] * p[s, a]
    return edge, end, d[:n_s].copy(), steps


@njit(cache=True)
def _forward_varying(
    w: FloatArray,
    nxt: NDArray[np.int32],
    absorb: NDArray[np.bool_],
    hist: FloatArray,
    horizon: int,
    t_start: int,
    d: FloatArray,
    edge: FloatArray,
    end: FloatArray,
    tol_mass: float,
) -> tuple[FloatArray, int]:
    """Time-dependent forward pass from t_start to T (in place on edge/end).

    Stops early once the alive mass is <= tol_mass. Returns (alive D, time reached).
    """
    n_s, n_a = w.shape
    d = d.copy()
    dn = np.zeros(n_s)
    for t in range(t_start, horizon):
        alive = 0.0
        for s in range(n_s):
            alive += d[s]
        if alive <= tol_mass:
            return d, t
        zt = hist[horizon - t]
        zt1 = hist[horizon - t - 1]
        for s in range(n_s):
            ds = d[s]
            if ds == 0.0 or zt[s] <= 0.0:
                continue
            scale = ds / zt[s]
            for a in range(n_a):
                j = nxt[s, a]
                if j < 0:
                    continue
                f = scale * w[s, a] * zt1[j]
                if f == 0.0:
                    continue
                edge[s, a] += f
                if absorb[j]:
                    end[j] += f
                else:
                    dn[j] += f
        d, dn = dn, d
        dn[:] = 0.0
    return d, horizon


@dataclass(frozen=True)
class PassResult:
    """Output of one backward + forward pass.

    Attributes:
        value: ``(S,)`` soft value ``V_0(s)`` (log partition function from each start), -inf
            where the goal is unreachable within the horizon.
        edge_counts: ``(S, A)`` expected number of uses of each move.
        end_mass: ``(S,)`` probability of ending each path at each state (absorbed there, or
            still alive at the horizon for problems with a terminal value).
        t_conv: Time index below which the policy is stationary (0 if the values never
            converged within the horizon).
        forward_steps: Steps taken by the forward pass.
    """

    value: FloatArray
    edge_counts: FloatArray
    end_mass: FloatArray
    t_conv: int
    forward_steps: int


def _weights(
    nxt: NDArray[np.int32],
    cost: FloatArray,
    potential: FloatArray,
    absorb: NDArray[np.bool_],
    absorb_value: FloatArray,
    terminal_value: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
    """Scaled weights ``exp(-c + phi(s') - phi(s))`` and scaled absorbing/terminal values."""
    fin = np.isfinite(potential)
    phi = np.where(fin, potential, 0.0)
    t = np.maximum(nxt, 0)
    valid = (nxt >= 0) & fin[:, None] & fin[t]
    with np.errstate(over="ignore", invalid="ignore"):
        w = np.where(valid, np.exp(np.where(valid, -cost + phi[t] - phi[:, None], 0.0)), 0.0)
        a_val = np.where(absorb & fin, np.exp(absorb_value - phi), 0.0)
        z_t = np.where(fin & ~absorb, np.exp(terminal_value - phi), 0.0)
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(a_val)) and np.all(np.isfinite(z_t))):
        raise FloatingPointError("weights overflow relative to the potential")
    return np.ascontiguousarray(w), a_val, z_t, phi, fin


_SENTINEL: dict[int, tuple[NDArray[np.int32], NDArray[np.int32]]] = {}


def _sentinel(table: NDArray[np.int32]) -> NDArray[np.int32]:
    """``table`` with -1 replaced by ``S`` (memoised per array object, tables are immutable)."""
    hit = _SENTINEL.get(id(table))
    if hit is not None and hit[0] is table:
        return hit[1]
    out = np.ascontiguousarray(np.where(table < 0, table.shape[0], table).astype(np.int32))
    if len(_SENTINEL) > 8192:
        _SENTINEL.clear()
    _SENTINEL[id(table)] = (table, out)
    return out


def solve_soft(
    nxt: NDArray[np.int32],
    prev: NDArray[np.int32],
    cost: FloatArray,
    potential: FloatArray,
    absorb: NDArray[np.bool_],
    absorb_value: FloatArray,
    terminal_value: FloatArray,
    horizon: int,
    start_dist: FloatArray | None,
    tol: float = 1e-12,
    tol_mass: float = 1e-12,
) -> PassResult:
    """Generic fixed-horizon soft backward pass + forward pass on a sparse deterministic MDP.

    Args:
        nxt: ``(S, A)`` successors (-1 invalid).
        prev: ``(S, A)`` predecessors (``prev[t, a] = s`` iff ``nxt[s, a] = t``, else -1).
        cost: ``(S, A)`` move costs (finite on valid moves).
        potential: ``(S,)`` log-space offset ``phi``; any finite values give the same result,
            but ``-c(s,a) + phi(s') - phi(s) <= 0`` with ``phi`` close to the soft value keeps
            the scaled numbers in range. ``-inf`` marks states known to have value ``-inf``.
        absorb: ``(S,)`` absorbing states (their value is fixed, no outgoing moves).
        absorb_value: ``(S,)`` log value of absorbing states (0 for a goal).
        terminal_value: ``(S,)`` log value ``V_T`` of non-absorbing states (``-inf``: must have
            been absorbed by ``T``).
        horizon: ``T >= 1``.
        start_dist: ``(S,)`` start distribution, or None for a backward pass only.
        tol: Relative tolerance of the stationarity test (0 = exact, < 0 = never stationary).
        tol_mass: Forward pass stops when the alive mass is below this.
    """
    n_s, n_a = nxt.shape
    w, a_val, z_t, phi, fin = _weights(nxt, cost, potential, absorb, absorb_value, terminal_value)
    nxt_s = _sentinel(nxt)
    rows = min(horizon + 1, max(1, _MAX_HISTORY_BYTES // (8 * n_s)))
    hist = _history_buffer(rows, n_s) if start_dist is not None else np.zeros((0, n_s))
    zc, t_conv, over = _backward(w, nxt_s, absorb, a_val, z_t, horizon, tol, hist)
    if over:
        raise FloatingPointError(
            f"partition function overflow: costs too small for horizon {horizon}; "
            "use a shorter horizon or larger weights"
        )
    with np.errstate(divide="ignore"):
        value = np.where(fin & (zc > 0), phi + np.log(np.maximum(zc, 1e-300)), -np.inf)
    if start_dist is None:
        return PassResult(value, np.zeros((n_s, n_a)), np.zeros(n_s), t_conv, 0)
    p0 = np.asarray(start_dist, dtype=np.float64)
    if np.any(p0[~np.isfinite(value)] > 0):
        raise ValueError("a start state cannot reach the goal within the horizon")
    d0 = np.where(absorb, 0.0, p0)
    edge, end, alive, steps = _forward_stationary(
        w, nxt_s, _sentinel(prev), absorb, zc, d0, t_conv, tol_mass
    )
    end += np.where(absorb, p0, 0.0)
    if alive.sum() > tol_mass and steps < horizon:
        if horizon - steps >= rows:
            raise MemoryError(
                f"time-dependent values need {horizon - steps + 1} x {n_s} floats; "
                "lower the horizon or raise tol"
            )
        # hist[k] = Zhat at t = T - k for k <= T - t_conv.
        alive, steps = _forward_varying(
            w, nxt, absorb, hist, horizon, steps, alive, edge, end, tol_mass
        )
    end += np.where(absorb, 0.0, alive)
    return PassResult(value, edge, end, t_conv, steps)


def solve_lattice(
    lattice: Lattice,
    cost: FloatArray,
    potential: FloatArray,
    absorb: NDArray[np.bool_],
    absorb_value: FloatArray,
    terminal_value: FloatArray,
    horizon: int,
    start_dist: FloatArray | None,
    tol: float = 1e-12,
    tol_mass: float = 1e-12,
) -> PassResult:
    """:func:`solve_soft` on the moves of ``lattice`` with the vectorised stencil kernels.

    Same result and errors as :func:`solve_soft` (values and stationary policy bit for bit,
    forward-pass counts up to float rounding; see :mod:`crowdpilot.irl.kernels`).

    Args:
        lattice: The lattice; its ``nxt`` table defines the moves.
        cost: ``(S, A)`` move costs (finite on valid moves).
        potential: ``(S,)`` log-space offset ``phi`` (see :func:`solve_soft`).
        absorb: ``(S,)`` absorbing states.
        absorb_value: ``(S,)`` log value of absorbing states.
        terminal_value: ``(S,)`` log value ``V_T`` of non-absorbing states.
        horizon: ``T >= 1``.
        start_dist: ``(S,)`` start distribution, or None for a backward pass only.
        tol: Relative tolerance of the stationarity test (0 = exact, < 0 = never stationary).
        tol_mass: Forward pass stops when the alive mass is below this.
    """
    n_s, n_a = lattice.nxt.shape
    lay = kernels.layout_of(lattice)
    cells, size = lay.cells, lay.size
    ab = np.ascontiguousarray(absorb, dtype=np.bool_)
    w, phi, fin, keep, fixed, z0, ok = kernels.setup(
        lattice.nxt,
        np.ascontiguousarray(cost, dtype=np.float64),
        np.ascontiguousarray(potential, dtype=np.float64),
        ab,
        np.ascontiguousarray(absorb_value, dtype=np.float64),
        np.ascontiguousarray(terminal_value, dtype=np.float64),
        cells,
        size,
    )
    with np.errstate(over="ignore"):
        np.exp(w, out=w)
    if not (ok and w.max() < np.inf):
        raise FloatingPointError("weights overflow relative to the potential")
    rows = min(horizon + 1, max(1, _MAX_HISTORY_BYTES // (64 * size)))
    n_hist = rows if start_dist is not None else 0
    hist = _history_buffer(n_hist, 8 * size).reshape(n_hist, 8, size)
    zc_h, t_conv, over = kernels.backward(
        w, lay.heads, lay.offs, lay.ny, keep, fixed, z0, int(horizon), tol, hist
    )
    if over:
        raise FloatingPointError(
            f"partition function overflow: costs too small for horizon {horizon}; "
            "use a shorter horizon or larger weights"
        )
    zc = kernels.to_states(zc_h, cells)
    with np.errstate(divide="ignore"):
        value = np.where(fin & (zc > 0), phi + np.log(np.maximum(zc, 1e-300)), -np.inf)
    if start_dist is None:
        return PassResult(value, np.zeros((n_s, n_a)), np.zeros(n_s), t_conv, 0)
    p0 = np.ascontiguousarray(start_dist, dtype=np.float64)
    if np.any(p0[~np.isfinite(value)] > 0):
        raise ValueError("a start state cannot reach the goal within the horizon")
    d0 = kernels.from_states(np.where(ab, 0.0, p0), cells, size)
    edge, end, alive, steps = kernels.forward_stationary(
        w,
        lay.heads,
        lay.offs,
        lay.src_heads,
        lay.src_offs,
        lay.ny,
        keep,
        zc_h,
        d0,
        t_conv,
        tol_mass,
    )
    if alive.sum() > tol_mass and steps < horizon:
        if horizon - steps >= rows:
            raise MemoryError(
                f"time-dependent values need {horizon - steps + 1} x {n_s} floats; "
                "lower the horizon or raise tol"
            )
        alive, steps = kernels.forward_varying(
            w,
            lay.heads,
            lay.offs,
            lay.ny,
            keep,
            hist,
            int(horizon),
            steps,
            alive,
            edge,
            end,
            tol_mass,
        )
    end_s = kernels.end_mass(end, alive, ab, p0, cells)
    return PassResult(value, kernels.edges_to_states(edge, cells), end_s, t_conv, steps)


_HIST: list[FloatArray] = []


def _history_buffer(rows: int, n_s: int) -> FloatArray:
    """A reusable ``(rows, n_s)`` scratch buffer (avoids page faults on every pass).

    Its contents are garbage: callers overwrite every entry they read.

    Not thread-safe: the buffer is shared by all passes in the process.
    """
    if not _HIST or _HIST[0].size < rows * n_s:
        _HIST[:] = [np.empty(rows * n_s)]
    return _HIST[0][: rows * n_s].reshape(rows, n_s)


def _octile_potential(lattice: Lattice, cost: FloatArray, goal: tuple[int, int]) -> FloatArray:
    """``-kappa * octile`` with ``kappa`` the smallest cost per metre (a consistent bound)."""
    valid = lattice.nxt >= 0
    kappa = float(np.min(cost[valid] / lattice.length[valid])) if valid.any() else 0.0
    return -max(kappa, 0.0) * lattice.octile_distance(goal)


def maxent_pass(
    lattice: Lattice,
    cost: FloatArray,
    goal: tuple[int, int],
    start_dist: FloatArray | None,
    horizon: int,
    tol: float = 1e-12,
    tol_mass: float = 1e-12,
) -> PassResult:
    """One MaxEnt backward + forward pass to an absorbing goal cell.

    The potential is ``-kappa * octile distance`` (cheap); if that under-flows at a start
    state (very large costs), the pass is redone with the exact cost-to-go from a reverse
    Dijkstra search as the potential.

    Args:
        lattice: The lattice.
        cost: ``(S, A)`` move costs, >= 0 on valid moves.
        goal: Goal cell ``(iy, ix)``.
        start_dist: ``(S,)`` start distribution (sums to 1), or None (backward only).
        horizon: Fixed horizon ``T`` in steps.
        tol: Stationarity tolerance (see module docstring); 0 = exact variant (a).
        tol_mass: Forward pass stops when less mass than this is still travelling.

    Raises:
        ValueError: goal in an obstacle / outside, bad horizon, negative costs, or a start
            that cannot reach the goal within the horizon.
    """
    if int(horizon) < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    absorb = lattice.goal_mask(goal)
    c = np.where(lattice.nxt >= 0, np.asarray(cost, dtype=np.float64), np.inf)
    if np.any(c < 0) or np.any(np.isnan(c)):
        raise ValueError("costs must be >= 0 and not NaN")
    zero = np.zeros(lattice.num_states)
    term = np.full(lattice.num_states, -np.inf)
    args = (absorb, zero, term, int(horizon), start_dist, tol, tol_mass)
    try:
        pot = _octile_potential(lattice, c, goal)
        res = solve_lattice(lattice, c, pot, *args)
        if start_dist is None:
            return res
        on = np.asarray(start_dist) > 0
        if np.all(res.value[on] - pot[on] > -600.0):  # no underflow at the starts
            return res
    except ValueError:
        pass
    j = cost_to_go(lattice, c, goal)
    return solve_lattice(lattice, c, -j, *args)


@njit(cache=True)
def _sample(
    w: FloatArray,
    nxt: NDArray[np.int32],
    absorb: NDArray[np.bool_],
    hist: FloatArray,
    zc: FloatArray,
    t_conv: int,
    horizon: int,
    starts: NDArray[np.int64],
    u: FloatArray,
) -> NDArray[np.int64]:
    n = starts.shape[0]
    n_a = nxt.shape[1]
    out = np.full((n, horizon + 1), -1, dtype=np.int64)
    for i in range(n):
        s = starts[i]
        out[i, 0] = s
        for t in range(horizon):
            if absorb[s]:
                break
            zt = zc if t < t_conv else hist[horizon - t]
            zt1 = zc if t + 1 <= t_conv else hist[horizon - t - 1]
            r = u[i, t] * zt[s]
            acc = 0.0
            choice = -1
            for a in range(n_a):
                j = nxt[s, a]
                if j < 0:
                    continue
                q = w[s, a] * zt1[j]
                if q > 0.0:
                    choice = a
                    acc += q
                    if acc >= r:
                        break
            s = nxt[s, choice]
            out[i, t + 1] = s
    return out


def sample_paths(
    lattice: Lattice,
    cost: FloatArray,
    goal: tuple[int, int],
    starts: Sequence[int] | IntArray,
    horizon: int,
    rng: np.random.Generator,
) -> list[IntArray]:
    """Sample paths from the MaxEnt model ``P ~ exp(-cost)`` (time-dependent policy).

    Args:
        lattice: The lattice.
        cost: ``(S, A)`` move costs.
        goal: Goal cell.
        starts: Start state of each sample.
        horizon: Fixed horizon ``T``.
        rng: Random generator (the only randomness).

    Returns:
        One ``int64`` state array per start, ending in the goal cell.
    """
    absorb = lattice.goal_mask(goal)
    c = np.where(lattice.nxt >= 0, np.asarray(cost, dtype=np.float64), np.inf)
    n_s = lattice.num_states
    zero = np.zeros(n_s)
    w, a_val, z_t, _, _ = _weights(
        lattice.nxt, c, -cost_to_go(lattice, c, goal), absorb, zero, np.full(n_s, -np.inf)
    )
    nxt_s = _sentinel(lattice.nxt)
    zc, t_conv, over = _backward(w, nxt_s, absorb, a_val, z_t, horizon, 1e-12, np.zeros((0, n_s)))
    if over:
        raise FloatingPointError("partition function overflow; use a shorter horizon")
    hist = np.empty((horizon - t_conv + 1, n_s))
    _backward(w, nxt_s, absorb, a_val, z_t, horizon - t_conv, -1.0, hist)
    full_hist = np.zeros((horizon + 1, n_s))
    full_hist[: hist.shape[0]] = hist
    st = np.asarray(starts, dtype=np.int64)
    if np.any(zc[st] <= 0):
        raise ValueError("a start state cannot reach the goal within the horizon")
    u = rng.random((len(st), horizon))
    out = _sample(w, lattice.nxt, absorb, full_hist, zc, t_conv, horizon, st, u)
    paths = []
    for row in out:
        p = row[row >= 0]
        paths.append(p)
    return paths


@dataclass
class DemoGroup:
    """Demonstrations that share one world (features) and one goal cell.

    Attributes:
        features: Transition features of the (static) world.
        goal: Goal cell ``(iy, ix)``.
        paths: State sequences, each starting anywhere and ending in the goal cell.
    """

    features: LatticeFeatures
    goal: tuple[int, int]
    paths: Sequence[IntArray]
    counts: FloatArray = field(init=False, repr=False)
    start_dist: FloatArray = field(init=False, repr=False)
    max_len: int = field(init=False)

    def __post_init__(self) -> None:
        """Validate the paths and precompute the empirical statistics."""
        if len(self.paths) == 0:
            raise ValueError("a DemoGroup needs at least one demonstration path")
        lat = self.features.lattice
        gmask = lat.goal_mask(self.goal)
        total = np.zeros(self.features.num_features)
        p0 = np.zeros(lat.num_states)
        max_len = 0
        for i, p in enumerate(self.paths):
            s = np.asarray(p, dtype=np.int64)
            if s.ndim != 1 or s.size == 0:
                raise ValueError(f"demonstration {i} is empty")
            if not gmask[s[-1]]:
                raise ValueError(f"demonstration {i} does not end in the goal cell {self.goal}")
            if np.any(gmask[s[:-1]]):
                raise ValueError(f"demonstration {i} passes through the goal before its end")
            total += self.features.path_counts(s)
            p0[s[0]] += 1.0
            max_len = max(max_len, s.size - 1)
        self.counts = total / len(self.paths)
        self.start_dist = p0 / len(self.paths)
        self.max_len = max_len


@dataclass(frozen=True)
class FitResult:
    """Learning result: weights, final loss (mean NLL per path), gradient, iterations."""

    theta: FloatArray
    loss: float
    grad: FloatArray
    n_iter: int


class MaxEntIRL:
    """Full-observability MaxEnt IRL over one or more :class:`DemoGroup`.

    Args:
        groups: Demonstration groups (each: one world, one goal).
        horizon: Fixed horizon ``T`` (default ``max(ceil(1.5 * longest), 2 (nx + ny))``).
        tol: Stationarity tolerance of the backward pass.
    """

    def __init__(
        self, groups: Sequence[DemoGroup], horizon: int | None = None, tol: float = 1e-12
    ) -> None:
        if len(groups) == 0:
            raise ValueError("no demonstrations: groups is empty")
        k = {g.features.num_features for g in groups}
        if len(k) != 1:
            raise ValueError("all groups must use the same feature set")
        self.groups = list(groups)
        self.num_features = k.pop()
        longest = max(g.max_len for g in self.groups)
        ny, nx = self.groups[0].features.lattice.shape
        if horizon is None:
            horizon = max(math.ceil(1.5 * longest), 2 * (nx + ny))
        if horizon < longest:
            raise ValueError(f"horizon {horizon} is shorter than the longest demo ({longest})")
        self.horizon = int(horizon)
        self.tol = tol
        self.n_paths = sum(len(g.paths) for g in self.groups)
        self.counts = sum(len(g.paths) * g.counts for g in self.groups) / self.n_paths

    def loss_and_grad(self, theta: object) -> tuple[float, FloatArray]:
        """Mean negative log-likelihood per path and its gradient ``f_demo - E[f]``."""
        th = np.asarray(theta, dtype=np.float64)
        loss = 0.0
        expected = np.zeros(self.num_features)
        for g in self.groups:
            cost = g.features.cost(th)
            res = maxent_pass(
                g.features.lattice, cost, g.goal, g.start_dist, self.horizon, self.tol
            )
            n = len(g.paths)
            starts = g.start_dist > 0
            loss += n * float(th @ g.counts + g.start_dist[starts] @ res.value[starts])
            expected += n * g.features.expected_counts(res.edge_counts)
        expected /= self.n_paths
        return loss / self.n_paths, self.counts - expected

    def expected_counts(self, theta: object) -> FloatArray:
        """Model feature counts per path (average over groups weighted by #paths)."""
        _, g = self.loss_and_grad(theta)
        return np.asarray(self.counts - g)

    def fit(
        self,
        theta0: object | None = None,
        method: Literal["lbfgs", "adam"] = "lbfgs",
        max_iter: int = 200,
        lr: float = 0.05,
        min_weight: float = 1e-6,
        gtol: float = 1e-6,
        callback: Callable[[int, FloatArray, float], None] | None = None,
    ) -> FitResult:
        """Learn weights that keep every cost >= 0 (``theta >= min_weight``).

        Args:
            theta0: Initial weights (default all ones).
            method: ``"lbfgs"`` (L-BFGS-B with bounds, on the convex NLL) or ``"adam"``
                (Adam on log-weights, i.e. a multiplicative update).
            max_iter: Iteration limit.
            lr: Adam step size (on log-weights).
            min_weight: Lower bound on every weight (> 0 keeps costs positive for A*).
            gtol: Stop when the projected gradient's max-abs is below this (per path).
            callback: Called as ``callback(iteration, theta, loss)``.
        """
        k = self.num_features
        th = np.ones(k) if theta0 is None else np.asarray(theta0, dtype=np.float64).copy()
        if th.shape != (k,) or np.any(th <= 0):
            raise ValueError(f"theta0 must be positive with shape ({k},)")
        if method == "lbfgs":
            it = [0]

            def cb(x: FloatArray) -> None:
                it[0] += 1
                if callback is not None:
                    callback(it[0], x, float("nan"))

            res = optimize.minimize(
                self.loss_and_grad,
                np.maximum(th, min_weight),
                jac=True,
                method="L-BFGS-B",
                bounds=[(min_weight, None)] * k,
                options={"maxiter": max_iter, "gtol": gtol},
                callback=cb,
            )
            loss, grad = self.loss_and_grad(res.x)
            return FitResult(np.asarray(res.x), float(loss), grad, int(res.nit))
        if method != "adam":
            raise ValueError(f"unknown method {method!r}")
        logt = np.log(np.maximum(th, min_weight))
        m = np.zeros(k)
        v = np.zeros(k)
        loss, grad = self.loss_and_grad(th)
        for i in range(1, max_iter + 1):
            g = grad * np.exp(logt)
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            logt -= lr * (m / (1 - 0.9**i)) / (np.sqrt(v / (1 - 0.999**i)) + 1e-12)
            logt = np.maximum(logt, math.log(min_weight))
            loss, grad = self.loss_and_grad(np.exp(logt))
            if callback is not None:
                callback(i, np.exp(logt), loss)
            if np.max(np.abs(grad)) < gtol:
                return FitResult(np.exp(logt), loss, grad, i)
        return FitResult(np.exp(logt), loss, grad, max_iter)
