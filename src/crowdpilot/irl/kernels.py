"""Heading-major stencil kernels for the soft backward / forward passes on a :class:`Lattice`.

The generic kernels of :mod:`crowdpilot.irl.maxent` gather through the ``nxt`` / ``prev``
tables state by state (``s = cell * 8 + o``), which the compiler cannot vectorise. On a lattice
every move of a given (heading ``o``, action ``a``) pair shifts the cell by the same offset, so
in a *heading-major, padded* layout each (o, a) pair is one contiguous shifted slice:

* A field ``x`` over states is stored as ``X[o, p]``, shape ``(8, P)``, with
  ``p = (iy + 1) * (nx + 2) + (ix + 1)`` the cell index in the grid padded by a one-cell ring
  of zeros (``P = (ny + 2) * (nx + 2)``). The pad and every invalid move carry weight 0.
* Weights, policies and edge counts are ``(8, A, P)``; action ``a`` from heading ``o`` enters
  heading ``o2 = (o + turns[a]) % 8`` at cell ``p + dp[o2]``.

Every kernel does the same floating-point operations per element as the generic one, in the
same order for the backward pass and the stationary forward pass (so those results are
bit-identical); the time-dependent forward pass and the alive-mass sums add in a different
order (rounding-level differences). Work is restricted to the band of padded grid rows that
can hold non-zero values (it grows by one row per step), which skips only exact zeros.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from crowdpilot.irl.lattice import HEADING_DX, HEADING_DY, FloatArray, IntArray, Lattice

#: Elements per chunk of the accumulation loops (keeps the accumulator in L1).
_CHUNK = 1024


@dataclass(frozen=True, eq=False)
class Layout:
    """Heading-major padded layout of a lattice (see module docstring).

    Attributes:
        ny: Grid rows.
        nx: Grid columns.
        width: Padded row length ``nx + 2``.
        size: Padded cells per heading ``P = (ny + 2) * (nx + 2)``.
        cells: ``(ny * nx,)`` int64 padded index ``p`` of every grid cell.
        heads: ``(8, A)`` int64 heading entered by action ``a`` from heading ``o``.
        offs: ``(8, A)`` int64 padded-cell offset of that move.
        src_heads: ``(8, A)`` int64 heading from which action ``a`` enters heading ``o2``.
        src_offs: ``(8,)`` int64 padded-cell offset of a move entering heading ``o2``.
    """

    ny: int
    nx: int
    width: int
    size: int
    cells: IntArray
    heads: IntArray
    offs: IntArray
    src_heads: IntArray
    src_offs: IntArray


_LAYOUTS: weakref.WeakKeyDictionary[Lattice, Layout] = weakref.WeakKeyDictionary()


def layout_of(lattice: Lattice) -> Layout:
    """The :class:`Layout` of ``lattice`` (memoised per lattice object; lattices are immutable)."""
    hit = _LAYOUTS.get(lattice)
    if hit is not None:
        return hit
    ny, nx = lattice.shape
    width = nx + 2
    cell = np.arange(ny * nx, dtype=np.int64)
    dp = (HEADING_DY * width + HEADING_DX).astype(np.int64)
    turns = np.array(lattice.turns, dtype=np.int64)
    heads = (np.arange(8)[:, None] + turns[None, :]) % 8
    src_heads = (np.arange(8)[:, None] - turns[None, :]) % 8
    lay = Layout(
        ny,
        nx,
        width,
        (ny + 2) * width,
        (cell // nx + 1) * width + cell % nx + 1,
        heads.astype(np.int64),
        dp[heads].astype(np.int64),
        src_heads.astype(np.int64),
        dp.copy(),
    )
    _LAYOUTS[lattice] = lay
    return lay


# --------------------------------------------------------------------------------------------
# Layout conversions and small helpers
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def from_states(x: FloatArray, cells: IntArray, size: int) -> FloatArray:
    """State field ``(S,)`` -> heading-major ``(8, size)`` (zero pad)."""
    out = np.zeros((8, size))
    for c in range(cells.shape[0]):
        p = cells[c]
        for o in range(8):
            out[o, p] = x[c * 8 + o]
    return out


@njit(cache=True)
def to_states(x: FloatArray, cells: IntArray) -> FloatArray:
    """Heading-major ``(8, P)`` -> state field ``(S,)``."""
    out = np.empty(cells.shape[0] * 8)
    for c in range(cells.shape[0]):
        p = cells[c]
        for o in range(8):
            out[c * 8 + o] = x[o, p]
    return out


@njit(cache=True)
def edges_to_states(x: FloatArray, cells: IntArray) -> FloatArray:
    """Heading-major ``(8, A, P)`` -> ``(S, A)``."""
    n_a = x.shape[1]
    out = np.empty((cells.shape[0] * 8, n_a))
    for c in range(cells.shape[0]):
        p = cells[c]
        for o in range(8):
            for a in range(n_a):
                out[c * 8 + o, a] = x[o, a, p]
    return out


@njit(cache=True)
def end_mass(
    end: FloatArray,
    alive: FloatArray,
    absorb: NDArray[np.bool_],
    p0: FloatArray,
    cells: IntArray,
) -> FloatArray:
    """``(S,)`` end mass: absorbed + start mass on absorbing states + alive at the horizon."""
    out = np.empty(cells.shape[0] * 8)
    for c in range(cells.shape[0]):
        p = cells[c]
        for o in range(8):
            s = c * 8 + o
            v = end[o, p] + (p0[s] if absorb[s] else 0.0)
            out[s] = v + (0.0 if absorb[s] else alive[o, p])
    return out


@njit(cache=True, fastmath={"reassoc", "nsz"})
def _sum(x: FloatArray) -> float:
    """Sum of a 1-D array (vectorised; the order of the additions is the compiler's)."""
    acc = 0.0
    for i in range(x.shape[0]):
        acc += x[i]
    return acc


@njit(cache=True)
def _row_band(x: FloatArray, width: int, ny: int) -> tuple[int, int]:
    """First and last padded row (1..ny) holding a non-zero of ``x (8, P)``; (1, 0) if none."""
    r0, r1 = ny + 1, 0
    for o in range(8):
        for p in range(x.shape[1]):
            if x[o, p] != 0.0:
                r = p // width
                r0 = min(r0, r)
                r1 = max(r1, r)
    if r1 == 0:
        return 1, 0
    return max(r0, 1), min(r1, ny)


@njit(cache=True)
def _band(r0: int, r1: int, width: int) -> tuple[int, int]:
    """Flat padded range ``[start, stop)`` covering the cells of padded rows ``r0..r1``."""
    start = r0 * width + 1
    return start, max(start, (r1 + 1) * width - 1)


@njit(cache=True)
def _exp(x: float) -> float:
    """``exp(x)``, with the exact values at 0 and -inf without calling the library."""
    if x == 0.0:
        return 1.0
    if x == -np.inf:
        return 0.0
    return np.exp(x)


# --------------------------------------------------------------------------------------------
# Set-up
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def setup(
    nxt: NDArray[np.int32],
    cost: FloatArray,
    potential: FloatArray,
    absorb: NDArray[np.bool_],
    absorb_value: FloatArray,
    terminal_value: FloatArray,
    cells: IntArray,
    size: int,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], FloatArray, FloatArray, FloatArray, bool]:
    """Inputs of the passes in the heading-major layout.

    Returns:
        ``logw (8, A, P)``: ``-c + phi(s') - phi(s)``, ``-inf`` (weight 0) on the pad, on
        invalid moves and where either end has a non-finite potential; ``phi (S,)`` (the
        potential, 0 where not finite); ``fin (S,)``; ``keep (8, P)`` (0 on absorbing
        states and the pad, else 1); ``fixed (8, P)`` (scaled absorbing values); ``z0 (8, P)``
        (scaled values at ``t = T``); whether the scaled absorbing / terminal values are finite.
    """
    n_s, n_a = nxt.shape
    phi = np.zeros(n_s)
    fin = np.empty(n_s, dtype=np.bool_)
    for s in range(n_s):
        fin[s] = np.isfinite(potential[s])
        if fin[s]:
            phi[s] = potential[s]
    x = np.full((8, n_a, size), -np.inf)
    keep = np.zeros((8, size))
    fixed = np.zeros((8, size))
    z0 = np.zeros((8, size))
    ok = True
    for c in range(cells.shape[0]):
        p = cells[c]
        for o in range(8):
            s = c * 8 + o
            if not fin[s]:
                keep[o, p] = 0.0 if absorb[s] else 1.0
                continue
            if absorb[s]:
                v = _exp(absorb_value[s] - phi[s])
                fixed[o, p] = v
            else:
                keep[o, p] = 1.0
                v = _exp(terminal_value[s] - phi[s])
            z0[o, p] = v
            ok = ok and np.isfinite(v)
            for a in range(n_a):
                j = nxt[s, a]
                if j >= 0 and fin[j]:
                    x[o, a, p] = -cost[s, a] + phi[j] - phi[s]
    return x, phi, fin, keep, fixed, z0, ok


# --------------------------------------------------------------------------------------------
# Backward pass
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _bstep(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    keep: FloatArray,
    fixed: FloatArray,
    zn: FloatArray,
    zc: FloatArray,
    start: int,
    stop: int,
    tol: float,
) -> tuple[bool, bool]:
    """``zc = keep * (W zn) + fixed`` on flat cells ``[start, stop)``, zero elsewhere.

    Returns (some state changed by more than ``tol`` relative, some value > 1e280).
    """
    n_a = w.shape[1]
    acc = np.empty(_CHUNK)
    bad = False
    over = False
    for o in range(8):
        zc[o, :start] = 0.0
        zc[o, stop:] = 0.0
        for c0 in range(start, stop, _CHUNK):
            m = min(_CHUNK, stop - c0)
            wr = w[o, 0, c0 : c0 + m]
            src = zn[heads[o, 0], c0 + offs[o, 0] : c0 + offs[o, 0] + m]
            for i in range(m):
                acc[i] = wr[i] * src[i]
            for a in range(1, n_a):
                wr = w[o, a, c0 : c0 + m]
                src = zn[heads[o, a], c0 + offs[o, a] : c0 + offs[o, a] + m]
                for i in range(m):
                    acc[i] += wr[i] * src[i]
            kr = keep[o, c0 : c0 + m]
            fr = fixed[o, c0 : c0 + m]
            old = zn[o, c0 : c0 + m]
            row = zc[o, c0 : c0 + m]
            for i in range(m):
                v = kr[i] * acc[i] + fr[i]
                row[i] = v
                bad |= abs(v - old[i]) - tol * v > 0.0
                over |= v > 1e280
    return bad, over


@njit(cache=True)
def _bstep5(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    keep: FloatArray,
    fixed: FloatArray,
    zn: FloatArray,
    zc: FloatArray,
    start: int,
    stop: int,
    tol: float,
) -> tuple[bool, bool]:
    """:func:`_bstep` unrolled for 5 actions (same operations in the same order)."""
    bad = False
    over = False
    m = stop - start
    for o in range(8):
        zc[o, :start] = 0.0
        zc[o, stop:] = 0.0
        w0 = w[o, 0, start:stop]
        w1 = w[o, 1, start:stop]
        w2 = w[o, 2, start:stop]
        w3 = w[o, 3, start:stop]
        w4 = w[o, 4, start:stop]
        z0 = zn[heads[o, 0], start + offs[o, 0] : stop + offs[o, 0]]
        z1 = zn[heads[o, 1], start + offs[o, 1] : stop + offs[o, 1]]
        z2 = zn[heads[o, 2], start + offs[o, 2] : stop + offs[o, 2]]
        z3 = zn[heads[o, 3], start + offs[o, 3] : stop + offs[o, 3]]
        z4 = zn[heads[o, 4], start + offs[o, 4] : stop + offs[o, 4]]
        kr = keep[o, start:stop]
        fr = fixed[o, start:stop]
        old = zn[o, start:stop]
        row = zc[o, start:stop]
        for i in range(m):
            acc = w0[i] * z0[i] + w1[i] * z1[i] + w2[i] * z2[i] + w3[i] * z3[i] + w4[i] * z4[i]
            v = kr[i] * acc + fr[i]
            row[i] = v
            bad |= abs(v - old[i]) - tol * v > 0.0
            over |= v > 1e280
    return bad, over


@njit(cache=True)
def backward(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    ny: int,
    keep: FloatArray,
    fixed: FloatArray,
    z0: FloatArray,
    horizon: int,
    tol: float,
    hist: FloatArray,
) -> tuple[FloatArray, int, bool]:
    """Scaled backward recursion in the heading-major layout (see ``maxent._backward``).

    Args:
        w: ``(8, A, P)`` weights.
        heads: ``(8, A)`` entered heading per (heading, action).
        offs: ``(8, A)`` padded-cell offset per (heading, action).
        ny: Grid rows.
        keep: ``(8, P)`` 0 on absorbing states and the pad, else 1.
        fixed: ``(8, P)`` scaled value of absorbing states, else 0.
        z0: ``(8, P)`` scaled values at ``t = T``.
        horizon: ``T``.
        tol: Stationarity tolerance (< 0 disables the test).
        hist: ``(rows, 8, P)`` receives ``Zhat`` at ``t = T - k`` in row ``k < rows``.

    Returns:
        (``Zhat_{t_conv}`` as ``(8, P)``, ``t_conv``, overflow).
    """
    size = z0.shape[1]
    width = size // (ny + 2)
    rows = hist.shape[0]
    scratch = np.zeros((2, 8, size))
    zn = hist[0] if rows > 0 else scratch[0]
    zn[:] = z0
    r0, r1 = _row_band(z0, width, ny)
    for k in range(1, horizon + 1):
        zc = hist[k] if k < rows else scratch[k % 2]
        r0, r1 = max(1, r0 - 1), min(ny, r1 + 1)
        start, stop = _band(r0, r1, width)
        if w.shape[1] == 5:
            bad, over = _bstep5(w, heads, offs, keep, fixed, zn, zc, start, stop, tol)
        else:
            bad, over = _bstep(w, heads, offs, keep, fixed, zn, zc, start, stop, tol)
        if over:
            return zc.copy(), horizon - k, True
        zn = zc
        if tol >= 0.0 and not bad:
            return zn.copy(), horizon - k, False
    return zn.copy(), 0, False


# --------------------------------------------------------------------------------------------
# Forward passes
# --------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _policy(
    w: FloatArray, heads: IntArray, offs: IntArray, keep: FloatArray, z: FloatArray, width: int
) -> FloatArray:
    """Stationary policy ``w * z[s'] / z[s]`` as ``(8, A, P)`` (0 on absorbing / dead states)."""
    n_a, size = w.shape[1], w.shape[2]
    pol = np.zeros((8, n_a, size))
    for o in range(8):
        for p in range(width + 1, size - width - 1):
            if keep[o, p] == 0.0 or z[o, p] <= 0.0:
                continue
            inv = 1.0 / z[o, p]
            for a in range(n_a):
                pol[o, a, p] = w[o, a, p] * z[heads[o, a], p + offs[o, a]] * inv
    return pol


@njit(cache=True)
def _fstep(
    pol: FloatArray,
    src_heads: IntArray,
    src_offs: IntArray,
    keep: FloatArray,
    d: FloatArray,
    dn: FloatArray,
    visits: FloatArray,
    end: FloatArray,
    start: int,
    stop: int,
) -> float:
    """One stationary forward step (gather) on flat cells ``[start, stop)``; returns alive mass."""
    n_a = pol.shape[1]
    acc = np.empty(_CHUNK)
    alive = 0.0
    for o2 in range(8):
        off = src_offs[o2]
        for c0 in range(start, stop, _CHUNK):
            m = min(_CHUNK, stop - c0)
            q = src_heads[o2, 0]
            dr = d[q, c0 - off : c0 - off + m]
            pr = pol[q, 0, c0 - off : c0 - off + m]
            for i in range(m):
                acc[i] = dr[i] * pr[i]
            for a in range(1, n_a):
                q = src_heads[o2, a]
                dr = d[q, c0 - off : c0 - off + m]
                pr = pol[q, a, c0 - off : c0 - off + m]
                for i in range(m):
                    acc[i] += dr[i] * pr[i]
            vr = visits[o2, c0 : c0 + m]
            dcur = d[o2, c0 : c0 + m]
            kr = keep[o2, c0 : c0 + m]
            er = end[o2, c0 : c0 + m]
            nr = dn[o2, c0 : c0 + m]
            for i in range(m):
                vr[i] += dcur[i]
                v = kr[i] * acc[i]
                er[i] += acc[i] - v
                nr[i] = v
            alive += _sum(nr)
    return alive


@njit(cache=True)
def _fstep5(
    pol: FloatArray,
    src_heads: IntArray,
    src_offs: IntArray,
    keep: FloatArray,
    d: FloatArray,
    dn: FloatArray,
    visits: FloatArray,
    end: FloatArray,
    start: int,
    stop: int,
) -> float:
    """:func:`_fstep` unrolled for 5 actions (same operations in the same order)."""
    alive = 0.0
    lo, hi = start, stop
    for o2 in range(8):
        q = src_heads[o2]
        sl, sh = lo - src_offs[o2], hi - src_offs[o2]
        d0, p0 = d[q[0], sl:sh], pol[q[0], 0, sl:sh]
        d1, p1 = d[q[1], sl:sh], pol[q[1], 1, sl:sh]
        d2, p2 = d[q[2], sl:sh], pol[q[2], 2, sl:sh]
        d3, p3 = d[q[3], sl:sh], pol[q[3], 3, sl:sh]
        d4, p4 = d[q[4], sl:sh], pol[q[4], 4, sl:sh]
        vr = visits[o2, lo:hi]
        dcur = d[o2, lo:hi]
        kr = keep[o2, lo:hi]
        er = end[o2, lo:hi]
        nr = dn[o2, lo:hi]
        for i in range(hi - lo):
            acc = d0[i] * p0[i] + d1[i] * p1[i] + d2[i] * p2[i] + d3[i] * p3[i] + d4[i] * p4[i]
            vr[i] += dcur[i]
            v = kr[i] * acc
            er[i] += acc - v
            nr[i] = v
        alive += _sum(nr)
    return alive


@njit(cache=True)
def forward_stationary(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    src_heads: IntArray,
    src_offs: IntArray,
    ny: int,
    keep: FloatArray,
    z: FloatArray,
    d0: FloatArray,
    n_steps: int,
    tol_mass: float,
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Stationary-policy forward pass (see ``maxent._forward_stationary``), heading-major.

    Args:
        w: ``(8, A, P)`` weights.
        heads: ``(8, A)`` entered heading per (heading, action).
        offs: ``(8, A)`` padded-cell offset per (heading, action).
        src_heads: ``(8, A)`` source heading per (entered heading, action).
        src_offs: ``(8,)`` padded-cell offset of a move entering each heading.
        ny: Grid rows.
        keep: ``(8, P)`` 0 on absorbing states and the pad, else 1.
        z: ``(8, P)`` stationary scaled values.
        d0: ``(8, P)`` start distribution (0 on absorbing states).
        n_steps: Step limit.
        tol_mass: Stop once the alive mass is <= this.

    Returns:
        (edge counts ``(8, A, P)``, absorbed mass ``(8, P)``, alive mass ``(8, P)``, steps).
    """
    n_a, size = w.shape[1], w.shape[2]
    width = size // (ny + 2)
    if n_steps <= 0:
        return np.zeros((8, n_a, size)), np.zeros((8, size)), d0.copy(), 0
    pol = _policy(w, heads, offs, keep, z, width)
    d = d0.copy()
    dn = np.zeros((8, size))
    visits = np.zeros((8, size))
    end = np.zeros((8, size))
    r0, r1 = _row_band(d0, width, ny)
    steps = 0
    alive = _sum(d0.ravel())
    while steps < n_steps and alive > tol_mass:
        r0, r1 = max(1, r0 - 1), min(ny, r1 + 1)
        start, stop = _band(r0, r1, width)
        if n_a == 5:
            alive = _fstep5(pol, src_heads, src_offs, keep, d, dn, visits, end, start, stop)
        else:
            alive = _fstep(pol, src_heads, src_offs, keep, d, dn, visits, end, start, stop)
        d, dn = dn, d
        steps += 1
    edge = np.empty((8, n_a, size))
    for o in range(8):
        for a in range(n_a):
            edge[o, a] = visits[o] * pol[o, a]
    return edge, end, d, steps


@njit(cache=True, error_model="numpy")
def _vstep(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    zt: FloatArray,
    zt1: FloatArray,
    d: FloatArray,
    inflow: FloatArray,
    edge: FloatArray,
    start: int,
    stop: int,
) -> None:
    """Scatter the mass of ``d`` on flat cells ``[start, stop)`` along the policy at ``t``.

    Adds the used edge mass to ``edge`` and the mass entering each state to ``inflow``.
    """
    n_a = w.shape[1]
    scale = np.empty(_CHUNK)
    for o in range(8):
        for c0 in range(start, stop, _CHUNK):
            m = min(_CHUNK, stop - c0)
            dr = d[o, c0 : c0 + m]
            zr = zt[o, c0 : c0 + m]
            for i in range(m):
                ok = dr[i] != 0.0 and zr[i] > 0.0
                scale[i] = dr[i] / zr[i] if ok else 0.0
            for a in range(n_a):
                lo = c0 + offs[o, a]
                wr = w[o, a, c0 : c0 + m]
                zr1 = zt1[heads[o, a], lo : lo + m]
                er = edge[o, a, c0 : c0 + m]
                ir = inflow[heads[o, a], lo : lo + m]
                for i in range(m):
                    f = scale[i] * wr[i] * zr1[i]
                    er[i] += f
                    ir[i] += f


@njit(cache=True)
def forward_varying(
    w: FloatArray,
    heads: IntArray,
    offs: IntArray,
    ny: int,
    keep: FloatArray,
    hist: FloatArray,
    horizon: int,
    t_start: int,
    d: FloatArray,
    edge: FloatArray,
    end: FloatArray,
    tol_mass: float,
) -> tuple[FloatArray, int]:
    """Time-dependent forward pass from ``t_start`` to ``T`` (in place on ``edge`` / ``end``).

    ``hist[k]`` holds ``Zhat`` at ``t = T - k`` (heading-major). Stops early once the alive
    mass is <= ``tol_mass``. Returns (alive mass ``(8, P)``, time reached).
    """
    size = d.shape[1]
    width = size // (ny + 2)
    d = d.copy()
    inflow = np.zeros((8, size))
    r0, r1 = _row_band(d, width, ny)
    for t in range(t_start, horizon):
        if _sum(d.ravel()) <= tol_mass:
            return d, t
        start, stop = _band(r0, r1, width)
        _vstep(
            w, heads, offs, hist[horizon - t], hist[horizon - t - 1], d, inflow, edge, start, stop
        )
        r0, r1 = max(1, r0 - 1), min(ny, r1 + 1)
        start, stop = _band(r0, r1, width)
        for o in range(8):
            ir = inflow[o, start:stop]
            kr = keep[o, start:stop]
            er = end[o, start:stop]
            dr = d[o, start:stop]
            for i in range(stop - start):
                v = ir[i]
                kv = kr[i] * v
                er[i] += v - kv
                dr[i] = kv
                ir[i] = 0.0
    return d, horizon
