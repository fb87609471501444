"""Online map of the Goal3 Gremlins' Perlin offset field (eqs. 3-5), learned from their motion.

Design:
    On Goal3 a Gremlin at step ``j`` is at ``circle_j + sigma (cos rho_j, sin rho_j)`` with the
    angle ``rho_j`` read from the episode's static noise field at its *previous* position
    ``p_(j-1)`` (eq. 3; :mod:`crowdpilot.crowd.gremlins`). The robot is not given the field, but
    every Gremlin whose circle has been identified exactly
    (:class:`~crowdpilot.crowd.gremlin_fit.CircleIdentifier`) shows one sample of it per step:
    at ``p_(j-1)`` the field's angle is the direction of ``p_j - circle_j``. With 20-80
    Gremlins that is 20-80 samples per 0.04 s step, along the annuli the Gremlins keep to, which
    is also where they will be read again.

    :class:`OffsetFieldMap` keeps per world the latest sample that fell in each cell of a grid
    (``cell_m``). A lookup returns the angle of the nearest sample within ``radius_m``. The
    Perlin field is smooth on its 3 m lattice scale and its angle turns by a few radians per
    metre where it is steep, so a sample 3 cm away is about 0.1 rad off, which moves the
    predicted Gremlin by about 0.02 m (``sigma`` = 0.2 m).

    :meth:`OffsetFieldMap.predict` iterates eq. 5 with the map: ``p_(j+1) = circle_(j+1) +
    sigma u(rho(p_j))`` from the present positions, and says for each step whether every
    lookup so far found a sample (``known``). Once a lookup misses, that Gremlin's later steps
    are unknown (its circle point, with the full ``sigma`` of uncertainty, as without the
    map). Where the field is steep the map ``p -> circle + sigma u(rho(p))`` amplifies errors
    (there the offset flickers with period 2; 1.6 % of Goal3's steps), and a prediction many
    steps ahead is only as good as the samples along the way.

Shapes: ``B`` worlds, ``N`` Gremlins, ``M`` samples, ``H`` predicted steps.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowdpilot.crowd.perlin_fit import PerlinLatticeFit, geometry_params, lattice_angle
from crowdpilot.crowd.state import FloatArray


class OffsetFieldMap:
    """Per-world samples of the Perlin offset's direction, by position (see module doc).

    Args:
        num_envs: Worlds ``B``.
        sigma: Length of the offset, metres (> 0).
        half_width_m: The map covers ``[-half_width_m, half_width_m]^2``, metres.
        cell_m: Grid cell, metres (one sample kept per cell: the latest).
        radius_m: A lookup uses the nearest sample within this distance, metres.
        turn_per_m: Assumed steepness of the field's angle, radians per metre, for the
            predictions' error estimate (see :meth:`predict`).
    """

    def __init__(
        self,
        num_envs: int,
        sigma: float,
        half_width_m: float = 4.5,
        cell_m: float = 0.05,
        radius_m: float = 0.1,
        turn_per_m: float = 3.0,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        for name, v in (("sigma", sigma), ("half_width_m", half_width_m), ("cell_m", cell_m)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive length in metres, got {v!r}")
        if not (math.isfinite(radius_m) and radius_m >= 0):
            raise ValueError(f"radius_m must be a length >= 0 metres, got {radius_m!r}")
        self.sigma = float(sigma)
        self.half_width = float(half_width_m)
        self.cell = float(cell_m)
        self.radius = float(radius_m)
        if not (math.isfinite(turn_per_m) and turn_per_m >= 0):
            raise ValueError(f"turn_per_m must be >= 0 radians per metre, got {turn_per_m!r}")
        self.turn = float(turn_per_m)
        n = max(1, math.ceil(2.0 * self.half_width / self.cell))
        #: ``(B, n, n, 3)``: sample position x, y (metres) and angle (radians); NaN where empty.
        self.samples = np.full((num_envs, n, n, 3), np.nan)

    def reset(self, worlds: np.ndarray) -> None:
        """Forget the samples of ``worlds`` (bool ``(B,)``), e.g. at an episode's start."""
        self.samples[np.asarray(worlds, dtype=bool)] = np.nan

    def known_fraction(self) -> FloatArray:
        """Fraction of each world's cells holding a sample, ``(B,)``."""
        return np.asarray(np.isfinite(self.samples[..., 2]).mean(axis=(1, 2)))

    def record(self, points: FloatArray, angles: FloatArray, valid: np.ndarray) -> None:
        """Add samples of the field's angle.

        ``angles`` ``(B, M)`` radians at ``points`` ``(B, M, 2)`` metres, where ``valid``
        ``(B, M)``; points off the map and non-finite values are ignored.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        ang = np.ascontiguousarray(angles, dtype=np.float64)
        ok = np.ascontiguousarray(valid, dtype=np.bool_)
        b = self.samples.shape[0]
        if pts.ndim != 3 or pts.shape[0] != b or pts.shape[2] != 2:
            raise ValueError(f"points must be (B={b}, M, 2), got {pts.shape}")
        if ang.shape != pts.shape[:2] or ok.shape != pts.shape[:2]:
            raise ValueError(
                f"angles and valid must be {pts.shape[:2]}, got {ang.shape} and {ok.shape}"
            )
        ok = ok & np.isfinite(pts).all(-1) & np.isfinite(ang)
        _record(self.samples, -self.half_width, self.cell, pts, ang, ok)

    def lookup(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The nearest sample's angle and distance at each point.

        ``points`` ``(B, M, 2)`` metres; returns angles (radians) and distances (metres),
        ``(B, M)`` each, NaN / inf where no sample is within ``radius_m``.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        return _lookup_many(self.samples, -self.half_width, self.cell, self.radius, pts)

    def samples_flat(self) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """Every world's samples, one slot per map cell (``C`` cells).

        Points ``(B, C, 2)`` metres, angles ``(B, C)`` radians and which slots hold a sample
        ``(B, C)``: the input of :meth:`~crowdpilot.crowd.perlin_fit.PerlinLatticeFit.update`.
        """
        flat = self.samples.reshape(self.samples.shape[0], -1, 3)
        return flat[..., :2], flat[..., 2], np.isfinite(flat[..., 2])

    def predict(
        self,
        present: FloatArray,
        circle: FloatArray,
        usable: np.ndarray,
        lattice: PerlinLatticeFit | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Positions by eq. 5 with the map, and their uncertainty.

        Args:
            present: Positions now, ``(B, N, 2)`` metres.
            circle: Circle points of the next ``H`` steps, ``(B, H, N, 2)`` metres.
            usable: Gremlins whose circle is trusted, ``(B, N)`` bool (others: unknown).
            lattice: An identified field (:class:`~crowdpilot.crowd.perlin_fit.
                PerlinLatticeFit`): where it knows a point its angle is used, as a sample at
                distance 0; elsewhere the map's.

        Returns:
            Positions ``(B, H, N, 2)`` metres and their error estimate ``(B, H, N)`` metres:
            ``sigma`` where unknown (the position is then the circle point), else
            ``e_t = sigma * min(1, turn_per_m * (d_t + e_(t-1)))`` with ``d_t`` the lookup's
            distance to its sample and ``e_0 = 0`` (an angle error of ``turn_per_m`` radians
            per metre of position error). Once ``e_t`` reaches ``sigma`` or a lookup finds
            no sample, that Gremlin's remaining steps are unknown. It is an estimate, not a
            bound: where the field is steeper than ``turn_per_m`` (it flickers there) the
            error can exceed it (docs/planner.md: 91-95 % of the errors within it + 1 cm).
        """
        p0 = np.ascontiguousarray(present, dtype=np.float64)
        c = np.ascontiguousarray(circle, dtype=np.float64)
        u = np.ascontiguousarray(usable, dtype=np.bool_)
        if c.ndim != 4 or p0.shape != (c.shape[0], c.shape[2], 2) or u.shape != p0.shape[:2]:
            raise ValueError(
                f"need present (B, N, 2), circle (B, H, N, 2), usable (B, N); got {p0.shape}, "
                f"{c.shape}, {u.shape}"
            )
        nb = p0.shape[0]
        if lattice is None:  # an empty fit: no world exact
            grads, shift = np.zeros((nb, 2, 2, 2)), np.zeros((nb, 2))
            det, exact, geo = np.zeros((nb, 2, 2), np.bool_), np.zeros(nb, np.bool_), np.ones(6)
        else:
            if lattice.exact.shape[0] != nb:
                raise ValueError(f"lattice fit has {lattice.exact.shape[0]} worlds, not {nb}")
            grads, shift, det = lattice.gradients, lattice.shift, lattice.determined
            exact, geo = lattice.exact, geometry_params(lattice.geometry)
        return _predict(
            self.samples, -self.half_width, self.cell, self.radius, self.sigma, self.turn,
            p0, c, u, np.ascontiguousarray(grads), np.ascontiguousarray(shift),
            np.ascontiguousarray(det), np.ascontiguousarray(exact), np.ascontiguousarray(geo),
        )  # fmt: skip


@numba.njit(cache=True)
def _record(
    grid: FloatArray, lo: float, cell: float, pts: FloatArray, ang: FloatArray, ok: np.ndarray
) -> None:
    n = grid.shape[1]
    for b in range(pts.shape[0]):
        for m in range(pts.shape[1]):
            if not ok[b, m]:
                continue
            i = math.floor((pts[b, m, 0] - lo) / cell)
            j = math.floor((pts[b, m, 1] - lo) / cell)
            if 0 <= i < n and 0 <= j < n:
                grid[b, i, j, 0] = pts[b, m, 0]
                grid[b, i, j, 1] = pts[b, m, 1]
                grid[b, i, j, 2] = ang[b, m]


@numba.njit(cache=True, inline="always")
def _nearest(
    grid: FloatArray, b: int, lo: float, cell: float, radius: float, x: float, y: float
) -> tuple[float, float]:
    """Angle and squared distance of the nearest sample within ``radius`` (NaN, inf if none)."""
    n = grid.shape[1]
    reach = math.ceil(radius / cell)
    i0 = math.floor((x - lo) / cell)
    j0 = math.floor((y - lo) / cell)
    best = radius * radius
    found = False
    angle = math.nan
    for i in range(max(0, i0 - reach), min(n, i0 + reach + 1)):
        for j in range(max(0, j0 - reach), min(n, j0 + reach + 1)):
            a = grid[b, i, j, 2]
            if a != a:  # empty cell
                continue
            d2 = (grid[b, i, j, 0] - x) ** 2 + (grid[b, i, j, 1] - y) ** 2
            if d2 <= best:
                best = d2
                angle = a
                found = True
    return angle, (best if found else math.inf)


@numba.njit(cache=True)
def _lookup_many(
    grid: FloatArray, lo: float, cell: float, radius: float, pts: FloatArray
) -> tuple[FloatArray, FloatArray]:
    ang = np.full(pts.shape[:2], np.nan)
    dist = np.full(pts.shape[:2], np.inf)
    for b in range(pts.shape[0]):
        for m in range(pts.shape[1]):
            a, d2 = _nearest(grid, b, lo, cell, radius, pts[b, m, 0], pts[b, m, 1])
            ang[b, m] = a
            dist[b, m] = math.sqrt(d2)
    return ang, dist


@numba.njit(cache=True, parallel=True)
def _predict(
    grid: FloatArray,
    lo: float,
    cell: float,
    radius: float,
    sigma: float,
    turn: float,
    p0: FloatArray,
    circle: FloatArray,
    usable: np.ndarray,
    fit_grads: FloatArray,
    fit_shift: FloatArray,
    fit_determined: np.ndarray,
    fit_exact: np.ndarray,
    geo: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    nb, nh, nn = circle.shape[0], circle.shape[1], circle.shape[2]
    out = circle.copy()
    err = np.full((nb, nh, nn), sigma)
    for b in numba.prange(nb):
        for q in range(nn):
            if not usable[b, q]:
                continue
            x, y = p0[b, q, 0], p0[b, q, 1]
            e = 0.0
            for t in range(nh):
                a = math.nan
                d2 = 0.0
                if fit_exact[b]:
                    a = lattice_angle(fit_grads, fit_shift, fit_determined, geo, b, x, y)
                if a != a:
                    a, d2 = _nearest(grid, b, lo, cell, radius, x, y)
                if a != a:
                    break
                # the angle is off by about turn * (distance to the sample + position error)
                e = sigma * min(1.0, turn * (math.sqrt(d2) + e))
                if e >= sigma:
                    break
                x = circle[b, t, q, 0] + sigma * math.cos(a)
                y = circle[b, t, q, 1] + sigma * math.sin(a)
                out[b, t, q, 0] = x
                out[b, t, q, 1] = y
                err[b, t, q] = e
    return out, err
