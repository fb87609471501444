"""Continuum Crowds (Treuille, Cooper & Popović, SIGGRAPH 2006).

People are grouped by goal (one group per :class:`~crowdpilot.world.scenario.GroupSpec`).
Every step all people share one density field and one average-velocity field on a uniform
grid; each group solves one anisotropic eikonal equation for a potential ``phi`` (0 on its goal
cells) and its members walk down the potential's gradient. Other people act as obstacles only
through the density-dependent, direction-dependent speed: walking *against* a dense flow is
slow and therefore expensive, which makes the opposing flows segregate into lanes. A final
minimum-distance push keeps bodies from overlapping.

Per step (all kernels compiled with numba, no per-agent Python loops):

1. :func:`splat_density_velocity`: every person (and every external agent, e.g. the robot)
   adds ``min(1 - dx, 1 - dy)^lambda``-type weights to the four cells whose centres surround it
   (``lambda = log(rho_bar) / log(1/2)``), and the same weights times its velocity (last step's
   velocity), giving the density ``rho`` and the average velocity ``v_bar``.
2. Face fields, shape ``(4, ny, nx)`` in the order ``E, N, W, S`` of
   :mod:`crowdpilot.crowd.eikonal`: the density weight
   ``w = clip((rho' - rho_min) / (rho_max - rho_min), 0, 1)`` and the flow speed
   ``f_v = max(v_bar' . n_d, f_min)``, both read in the neighbour cell ahead (``'``).
3. Per group, the speed ``f = f_T + w (f_v - f_T)`` with the terrain speed ``f_T`` equal to the
   group's reference speed (mean of its preferred speed range; the map is flat, so there is no
   slope term), the unit cost ``C = (alpha f + beta + gamma g) / f`` (``g``: discomfort of the
   cell entered: predictive discomfort, splatted along the next ``predictive_horizon`` seconds
   of the paths of people of *other* groups and of external agents) and ``C = inf`` into
   blocked cells.
4. Per group, ``phi`` from :func:`~crowdpilot.crowd.eikonal.solve_eikonal` with the group's
   goal region rasterised to cells (cells whose centre lies in the region) as ``phi = 0``.
5. Per group and cell, the walking direction ``-grad phi / ||grad phi||`` by upwind differences
   (per axis, the neighbour with the smaller ``phi + h C``, as in the eikonal update).
6. Per person: the direction is bilinearly interpolated from the four surrounding cell
   centres (only cells with a valid direction take part, weights renormalised; then the vector
   is normalised). The speed uses the person's *own* preferred speed as terrain speed:
   ``f_x = clip(s + w (f_v - s), f_min, s)`` read on the x-face (E or W, by the sign of the
   direction) of the cell containing the person, likewise ``f_y``; the velocity is
   ``(u_x f_x, u_y f_y)``. Reading the speed in the person's own cell means the person only
   sees the density of the cells ahead, to which it contributes at most ``rho_bar < rho_min``,
   so a lone walker moves at exactly its preferred speed. Where no valid direction exists
   (inside goal cells) a person heads straight to its goal point ``state.goals``.
   Advection is sub-stepped so nobody moves more than ``cfl * cell_size`` per sub-step.
7. Minimum distance: pairs whose centres are closer than ``r_i + r_j + min_distance_margin``
   are pushed apart symmetrically along the line joining them (Gauss-Seidel sweeps over a
   uniform cell list); external agents are never moved, the pedestrian takes the whole push.
   Then ``Map.resolve`` pushes people out of obstacles and inside the map.

The last computed fields are kept in :attr:`ContinuumCrowdsModel.last_fields`
(:class:`ContinuumFields`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numba import njit
from numpy.typing import NDArray

from crowdpilot.crowd.base import batch_shape_for, check_step_args
from crowdpilot.crowd.eikonal import _fast_march
from crowdpilot.crowd.population import Population
from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.world.map import Grid
from crowdpilot.world.scenario import Region, Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "ContinuumConfig",
    "ContinuumCrowdsModel",
    "ContinuumFields",
    "density_exponent",
    "rasterize_region",
    "splat_density_velocity",
]


@dataclass(frozen=True)
class ContinuumConfig:
    """Parameters of Continuum Crowds (metric units; the paper's symbols in brackets).

    The paper's own numeric settings are not reproduced (we could not re-read them); the
    defaults are a consistent metric setting: one cell about one person, ``rho_bar = 0.5``
    (``lambda = 1``), ``rho_min = 0.6``, ``rho_max = 1.0`` people-weights per cell and unit
    weights ``alpha = beta = gamma = 1``.

    Attributes:
        cell_size: Grid cell edge ``h``, metres, > 0.
        rho_bar: Density a person puts in each of the four cells when it stands at a cell
            corner (``rho_bar``), in (0, 1); fixes the density exponent
            ``lambda = log(rho_bar) / log(1/2)``. Keep it below ``rho_min``.
        rho_min: Density (people-weights per cell) at or below which people walk at terrain
            speed (``rho_min``), >= 0.
        rho_max: Density at or above which people walk at the flow speed (``rho_max``),
            > ``rho_min``.
        f_min: Smallest speed, m/s, > 0 (``f_min``); flow speeds are clamped to it so the cost
            stays finite.
        alpha: Weight of path length in the cost (``alpha``), per metre, >= 0.
        beta: Weight of travel time (``beta``), per second, >= 0.
        gamma: Weight of discomfort time (``gamma``), per second, >= 0.
            ``alpha + beta`` must be > 0.
        min_distance_margin: Extra gap added to ``r_i + r_j`` in the minimum-distance
            enforcement, metres, >= 0.
        min_distance_iterations: Gauss-Seidel sweeps of the minimum-distance push, >= 0.
        cfl: Largest displacement per advection sub-step, in cells, in (0, 1].
        predictive_horizon: Seconds ahead along each person's (and external agent's) velocity
            over which predictive discomfort ``g`` is splatted, >= 0 (0 turns it off). Default
            4 s as in the public Unity implementation. Without it, a lone person is often
            invisible to others (its cell density can stay below ``rho_min``), so sparse
            opposing flows would not form lanes.
        predictive_samples: Number of points splatted along the predicted path (at
            ``horizon * k / samples``, ``k = 1..samples``), >= 1.
        predictive_weight: Discomfort weight of each predicted point, >= 0 (Unity: 2).
        predictive_others_only: If True, a group feels only the predictive discomfort of
            people of *other* groups and of external agents (its own members' predicted paths
            do not repel it, so following is free); if False, everybody's.
        obstacle_inflation: Obstacles are grown by this many metres when rasterised, >= 0.
    """

    cell_size: float = 0.5
    rho_bar: float = 0.5
    rho_min: float = 0.6
    rho_max: float = 1.0
    f_min: float = 0.05
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 1.0
    min_distance_margin: float = 0.0
    min_distance_iterations: int = 3
    cfl: float = 1.0
    predictive_horizon: float = 4.0
    predictive_samples: int = 4
    predictive_weight: float = 2.0
    predictive_others_only: bool = True
    obstacle_inflation: float = 0.0

    def __post_init__(self) -> None:
        """Validate every field; raises ``ValueError`` naming the field."""
        floats = {
            "cell_size": self.cell_size,
            "rho_bar": self.rho_bar,
            "rho_min": self.rho_min,
            "rho_max": self.rho_max,
            "f_min": self.f_min,
            "alpha": self.alpha,
            "beta": self.beta,
            "gamma": self.gamma,
            "min_distance_margin": self.min_distance_margin,
            "cfl": self.cfl,
            "predictive_horizon": self.predictive_horizon,
            "predictive_weight": self.predictive_weight,
            "obstacle_inflation": self.obstacle_inflation,
        }
        for name, value in floats.items():
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        for name in ("cell_size", "f_min"):
            if floats[name] <= 0:
                raise ValueError(f"{name} must be > 0, got {floats[name]}")
        for name in (
            "rho_min",
            "alpha",
            "beta",
            "gamma",
            "min_distance_margin",
            "predictive_horizon",
            "predictive_weight",
            "obstacle_inflation",
        ):
            if floats[name] < 0:
                raise ValueError(f"{name} must be >= 0, got {floats[name]}")
        if not 0.0 < self.rho_bar < 1.0:
            raise ValueError(f"rho_bar must be in (0, 1), got {self.rho_bar}")
        if self.rho_max <= self.rho_min:
            raise ValueError(f"rho_max must be > rho_min ({self.rho_min}), got {self.rho_max}")
        if self.alpha + self.beta <= 0:
            raise ValueError("alpha + beta must be > 0 (otherwise free space costs nothing)")
        if not 0.0 < self.cfl <= 1.0:
            raise ValueError(f"cfl must be in (0, 1], got {self.cfl}")
        if (
            int(self.min_distance_iterations) != self.min_distance_iterations
            or self.min_distance_iterations < 0
        ):
            raise ValueError(
                f"min_distance_iterations must be an integer >= 0, got "
                f"{self.min_distance_iterations}"
            )
        if int(self.predictive_samples) != self.predictive_samples or self.predictive_samples < 1:
            raise ValueError(
                f"predictive_samples must be an integer >= 1, got {self.predictive_samples}"
            )

    @property
    def density_exponent(self) -> float:
        """``lambda = log(rho_bar) / log(1/2)`` (1 for ``rho_bar = 0.5``)."""
        return density_exponent(self.rho_bar)


@dataclass(frozen=True)
class ContinuumFields:
    """Fields of the last step, for rendering and inspection (all on the model's grid).

    Attributes:
        origin: Lower-left corner of the grid ``(x, y)``, metres.
        cell_size: Cell edge ``h``, metres.
        blocked: Obstacle cells, shape ``(ny, nx)``.
        goal_masks: Goal cells of each group, shape ``(G, ny, nx)``.
        density: People-weights per cell ``rho``, shape ``(ny, nx)``.
        mean_velocity: Average velocity ``v_bar``, shape ``(ny, nx, 2)``, m/s.
        density_weight: ``w`` in ``[0, 1]`` per face (density ahead), shape ``(4, ny, nx)``.
        flow_speed: ``f_v`` per face, shape ``(4, ny, nx)``, m/s.
        discomfort: Discomfort ``g`` per group and cell, shape ``(G, ny, nx)``.
        speeds: Speed ``f`` per group and face at the group's reference speed, shape
            ``(G, 4, ny, nx)``, m/s.
        costs: Unit cost ``C`` per group and face, shape ``(G, 4, ny, nx)``, per metre.
        potentials: ``phi`` per group, shape ``(G, ny, nx)`` (``inf`` where unreachable).
        directions: Unit walking direction per group and cell, shape ``(G, ny, nx, 2)``
            (0 where undefined: goal, blocked or unreachable cells).
        velocities: Cell velocity per group at its reference speed, shape ``(G, ny, nx, 2)``,
            m/s.
        reference_speeds: Terrain speed used for each group's cost field, shape ``(G,)``, m/s.
    """

    origin: tuple[float, float]
    cell_size: float
    blocked: BoolArray
    goal_masks: BoolArray
    density: FloatArray
    mean_velocity: FloatArray
    density_weight: FloatArray
    flow_speed: FloatArray
    discomfort: FloatArray
    speeds: FloatArray
    costs: FloatArray
    potentials: FloatArray
    directions: FloatArray
    velocities: FloatArray
    reference_speeds: FloatArray


def density_exponent(rho_bar: float) -> float:
    """Density exponent ``lambda = log(rho_bar) / log(1/2)`` for ``rho_bar`` in (0, 1)."""
    if not 0.0 < rho_bar < 1.0:
        raise ValueError(f"rho_bar must be in (0, 1), got {rho_bar}")
    return math.log(rho_bar) / math.log(0.5)


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _splat_point(
    x: float,
    y: float,
    weight: float,
    ox: float,
    oy: float,
    h: float,
    lam: float,
    out: FloatArray,
    cells: IntArray,
    wts: FloatArray,
) -> int:
    """Four splat cells (``cells[k] = iy * nx + ix``) and weights of one point; returns count."""
    ny, nx = out.shape[-2], out.shape[-1]
    gx = (x - ox) / h - 0.5
    gy = (y - oy) / h - 0.5
    ax = math.floor(gx)
    ay = math.floor(gy)
    dx = gx - ax
    dy = gy - ay
    n = 0
    for k in range(4):
        ex = 1 if (k == 1 or k == 2) else 0
        ey = 1 if k >= 2 else 0
        cx = int(ax) + ex
        cy = int(ay) + ey
        if cx < 0 or cx >= nx or cy < 0 or cy >= ny:
            continue
        m = min(dx if ex == 1 else 1.0 - dx, dy if ey == 1 else 1.0 - dy)
        if m <= 0.0:
            continue
        cells[n] = cy * nx + cx
        wts[n] = weight * m**lam
        n += 1
    return n


@njit(cache=True)
def _splat_kernel(
    pos: FloatArray,
    vel: FloatArray,
    mask: BoolArray,
    ox: float,
    oy: float,
    h: float,
    lam: float,
    density: FloatArray,
    momentum: FloatArray,
) -> None:
    """Add each masked point's four weights to ``density``, weights x velocity to ``momentum``."""
    nx = density.shape[1]
    cells = np.empty(4, dtype=np.int64)
    wts = np.empty(4)
    for i in range(pos.shape[0]):
        if not mask[i]:
            continue
        n = _splat_point(pos[i, 0], pos[i, 1], 1.0, ox, oy, h, lam, density, cells, wts)
        for k in range(n):
            cy = cells[k] // nx
            cx = cells[k] - cy * nx
            density[cy, cx] += wts[k]
            momentum[cy, cx, 0] += wts[k] * vel[i, 0]
            momentum[cy, cx, 1] += wts[k] * vel[i, 1]


@njit(cache=True)
def _discomfort_kernel(
    pos: FloatArray,
    vel: FloatArray,
    layer: IntArray,
    horizon: float,
    samples: int,
    weight: float,
    ox: float,
    oy: float,
    h: float,
    lam: float,
    out: FloatArray,
) -> None:
    """Splat ``weight`` at ``samples`` points along each point's path up to ``horizon`` s.

    Point ``i`` adds to ``out[layer[i]]`` (shape of ``out``: ``(L, ny, nx)``).
    """
    nx = out.shape[2]
    cells = np.empty(4, dtype=np.int64)
    wts = np.empty(4)
    for i in range(pos.shape[0]):
        for s in range(1, samples + 1):
            tau = horizon * s / samples
            n = _splat_point(
                pos[i, 0] + tau * vel[i, 0],
                pos[i, 1] + tau * vel[i, 1],
                weight,
                ox,
                oy,
                h,
                lam,
                out[0],
                cells,
                wts,
            )
            for k in range(n):
                cy = cells[k] // nx
                cx = cells[k] - cy * nx
                out[layer[i], cy, cx] += wts[k]


def splat_density_velocity(
    positions: FloatArray,
    velocities: FloatArray,
    weights_mask: BoolArray | None,
    grid_origin: tuple[float, float],
    cell_size: float,
    shape: tuple[int, int],
    rho_bar: float = 0.5,
) -> tuple[FloatArray, FloatArray]:
    """Density and average-velocity fields of a set of people (paper Sec. 4.1).

    A person at ``x`` adds ``min(1 - dx, 1 - dy)^lambda``, ``min(dx, 1 - dy)^lambda``,
    ``min(dx, dy)^lambda`` and ``min(1 - dx, dy)^lambda`` to the cells ``A`` (the cell whose
    centre is nearest to the lower left of ``x``), ``A + e_x``, ``A + e_x + e_y`` and
    ``A + e_y``, where ``dx, dy in [0, 1)`` are the offsets from ``A``'s centre in cells and
    ``lambda = log(rho_bar) / log(1/2)``. At a cell centre a person adds exactly 1 to that cell;
    at a corner ``rho_bar`` to each of the four. Contributions outside the grid are dropped.

    Args:
        positions: Points, shape ``(N, 2)``, metres.
        velocities: Their velocities, shape ``(N, 2)``, m/s.
        weights_mask: ``(N,)`` bool, which points count (``None``: all).
        grid_origin: World ``(x, y)`` of the grid's lower-left corner, metres.
        cell_size: Cell edge ``h``, metres.
        shape: Grid shape ``(ny, nx)``.
        rho_bar: Corner density, in (0, 1).

    Returns:
        ``(density, mean_velocity)``: shapes ``(ny, nx)`` (people-weights per cell) and
        ``(ny, nx, 2)`` (m/s; ``sum rho_i v_i / rho``, 0 where ``rho = 0``).
    """
    p = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 2)
    v = np.ascontiguousarray(velocities, dtype=np.float64).reshape(-1, 2)
    if v.shape != p.shape:
        raise ValueError(f"velocities shape {v.shape} != positions shape {p.shape}")
    if weights_mask is None:
        mask = np.ones(p.shape[0], dtype=np.bool_)
    else:
        mask = np.ascontiguousarray(weights_mask, dtype=np.bool_).reshape(-1)
        if mask.shape[0] != p.shape[0]:
            raise ValueError(f"weights_mask has {mask.shape[0]} entries, expected {p.shape[0]}")
    if not cell_size > 0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    ny, nx = (int(shape[0]), int(shape[1]))
    density = np.zeros((ny, nx))
    momentum = np.zeros((ny, nx, 2))
    _splat_kernel(
        p,
        v,
        mask,
        float(grid_origin[0]),
        float(grid_origin[1]),
        float(cell_size),
        density_exponent(rho_bar),
        density,
        momentum,
    )
    return density, _mean_velocity(density, momentum)


def _mean_velocity(density: FloatArray, momentum: FloatArray) -> FloatArray:
    """``momentum / density`` where ``density > 0``, else 0; shape ``(ny, nx, 2)``."""
    out = np.zeros_like(momentum)
    pos = density > 0
    out[pos] = momentum[pos] / density[pos][:, None]
    return out


@njit(cache=True)
def _neighbour(d: int, iy: int, ix: int) -> tuple[int, int]:
    """Neighbour of ``[iy, ix]`` in direction ``d`` (E, N, W, S)."""
    if d == 0:
        return iy, ix + 1
    if d == 1:
        return iy + 1, ix
    if d == 2:
        return iy, ix - 1
    return iy - 1, ix


@njit(cache=True)
def _face_fields(
    density: FloatArray, vbar: FloatArray, rho_min: float, rho_max: float, f_min: float
) -> tuple[FloatArray, FloatArray]:
    """Density weight ``w`` and flow speed ``f_v`` per face, read in the cell ahead."""
    ny, nx = density.shape
    w = np.zeros((4, ny, nx))
    fv = np.full((4, ny, nx), f_min)
    inv = 1.0 / (rho_max - rho_min)
    for d in range(4):
        ux = 1.0 if d == 0 else (-1.0 if d == 2 else 0.0)
        uy = 1.0 if d == 1 else (-1.0 if d == 3 else 0.0)
        for iy in range(ny):
            for ix in range(nx):
                jy, jx = _neighbour(d, iy, ix)
                if jy < 0 or jy >= ny or jx < 0 or jx >= nx:
                    continue
                t = (density[jy, jx] - rho_min) * inv
                w[d, iy, ix] = min(max(t, 0.0), 1.0)
                fv[d, iy, ix] = max(vbar[jy, jx, 0] * ux + vbar[jy, jx, 1] * uy, f_min)
    return w, fv


@njit(cache=True)
def _cost_field(
    w: FloatArray,
    fv: FloatArray,
    g: FloatArray,
    blocked: BoolArray,
    f_ref: float,
    f_min: float,
    alpha: float,
    beta: float,
    gamma: float,
) -> tuple[FloatArray, FloatArray]:
    """Speed ``f`` (terrain speed ``f_ref``) and unit cost ``C`` per face."""
    _, ny, nx = w.shape
    f = np.empty((4, ny, nx))
    cost = np.full((4, ny, nx), np.inf)
    lo = min(f_min, f_ref)
    for d in range(4):
        for iy in range(ny):
            for ix in range(nx):
                s = f_ref + w[d, iy, ix] * (fv[d, iy, ix] - f_ref)
                s = min(max(s, lo), f_ref)
                f[d, iy, ix] = s
                jy, jx = _neighbour(d, iy, ix)
                if jy < 0 or jy >= ny or jx < 0 or jx >= nx or blocked[jy, jx]:
                    continue
                if blocked[iy, ix]:
                    continue
                cost[d, iy, ix] = (alpha * s + beta + gamma * g[jy, jx]) / s
    return f, cost


@njit(cache=True)
def _axis_descent(
    phi: FloatArray, cost: FloatArray, iy: int, ix: int, d_pos: int, d_neg: int, h: float
) -> float:
    """Descent of ``phi`` along one axis towards the upwind neighbour (``>0``: positive axis)."""
    ny, nx = phi.shape
    best = np.inf
    out = 0.0
    for d in (d_pos, d_neg):
        jy, jx = _neighbour(d, iy, ix)
        if jy < 0 or jy >= ny or jx < 0 or jx >= nx:
            continue
        v = phi[jy, jx] + h * cost[d, iy, ix]
        if v < best:
            best = v
            drop = phi[iy, ix] - phi[jy, jx]
            out = drop if d == d_pos else -drop
            if drop <= 0.0:
                out = 0.0
    return out


@njit(cache=True)
def _direction_field(
    phi: FloatArray, cost: FloatArray, blocked: BoolArray, f: FloatArray, h: float
) -> tuple[FloatArray, BoolArray, FloatArray]:
    """Unit direction ``-grad phi / |grad phi|`` (upwind), validity mask and cell velocity."""
    ny, nx = phi.shape
    direction = np.zeros((ny, nx, 2))
    valid = np.zeros((ny, nx), dtype=np.bool_)
    vel = np.zeros((ny, nx, 2))
    for iy in range(ny):
        for ix in range(nx):
            if blocked[iy, ix] or not np.isfinite(phi[iy, ix]):
                continue
            mx = _axis_descent(phi, cost, iy, ix, 0, 2, h)
            my = _axis_descent(phi, cost, iy, ix, 1, 3, h)
            norm = math.sqrt(mx * mx + my * my)
            if norm <= 0.0:
                continue
            ux = mx / norm
            uy = my / norm
            direction[iy, ix, 0] = ux
            direction[iy, ix, 1] = uy
            valid[iy, ix] = True
            vel[iy, ix, 0] = ux * f[0 if ux >= 0 else 2, iy, ix]
            vel[iy, ix, 1] = uy * f[1 if uy >= 0 else 3, iy, ix]
    return direction, valid, vel


@njit(cache=True)
def _agent_velocity(
    x: float,
    y: float,
    gx: float,
    gy: float,
    s: float,
    direction: FloatArray,
    valid: BoolArray,
    w: FloatArray,
    fv: FloatArray,
    ox: float,
    oy: float,
    h: float,
    f_min: float,
) -> tuple[float, float]:
    """Velocity of one person at ``(x, y)`` with goal point ``(gx, gy)``, speed ``s``."""
    ny, nx = valid.shape
    px = (x - ox) / h - 0.5
    py = (y - oy) / h - 0.5
    ax = math.floor(px)
    ay = math.floor(py)
    dx = px - ax
    dy = py - ay
    sx = 0.0
    sy = 0.0
    for k in range(4):
        ex = 1 if (k == 1 or k == 2) else 0
        ey = 1 if k >= 2 else 0
        cx = int(ax) + ex
        cy = int(ay) + ey
        if cx < 0 or cx >= nx or cy < 0 or cy >= ny or not valid[cy, cx]:
            continue
        wt = (dx if ex == 1 else 1.0 - dx) * (dy if ey == 1 else 1.0 - dy)
        sx += wt * direction[cy, cx, 0]
        sy += wt * direction[cy, cx, 1]
    norm = math.sqrt(sx * sx + sy * sy)
    if norm <= 1e-9:
        sx = gx - x
        sy = gy - y
        norm = math.sqrt(sx * sx + sy * sy)
        if norm <= 1e-9:
            return 0.0, 0.0
    ux = sx / norm
    uy = sy / norm
    cx = min(max(math.floor((x - ox) / h), 0), nx - 1)
    cy = min(max(math.floor((y - oy) / h), 0), ny - 1)
    lo = min(f_min, s)
    fx_face = 0 if ux >= 0 else 2
    fy_face = 1 if uy >= 0 else 3
    fx = s + w[fx_face, cy, cx] * (fv[fx_face, cy, cx] - s)
    fy = s + w[fy_face, cy, cx] * (fv[fy_face, cy, cx] - s)
    fx = min(max(fx, lo), s)
    fy = min(max(fy, lo), s)
    return ux * fx, uy * fy


@njit(cache=True)
def _advect(
    pos: FloatArray,
    goals: FloatArray,
    speeds: FloatArray,
    groups: IntArray,
    directions: FloatArray,
    valid: BoolArray,
    w: FloatArray,
    fv: FloatArray,
    ox: float,
    oy: float,
    h: float,
    f_min: float,
    dt: float,
    n_sub: int,
) -> FloatArray:
    """Move every person ``n_sub`` sub-steps of ``dt / n_sub`` along the fields."""
    out = pos.copy()
    tau = dt / n_sub
    for i in range(pos.shape[0]):
        g = groups[i]
        x = out[i, 0]
        y = out[i, 1]
        for _ in range(n_sub):
            vx, vy = _agent_velocity(
                x,
                y,
                goals[i, 0],
                goals[i, 1],
                speeds[i],
                directions[g],
                valid[g],
                w,
                fv,
                ox,
                oy,
                h,
                f_min,
            )
            x += tau * vx
            y += tau * vy
        out[i, 0] = x
        out[i, 1] = y
    return out


@njit(cache=True)
def _build_cells(
    pos: FloatArray, x0: float, y0: float, cell: float, ncx: int, ncy: int
) -> tuple[IntArray, IntArray, IntArray]:
    """Counting-sort points into a uniform cell list: ``(cell_of, start, order)``."""
    n = pos.shape[0]
    cell_of = np.empty(n, dtype=np.int64)
    count = np.zeros(ncx * ncy + 1, dtype=np.int64)
    for i in range(n):
        cx = min(max(math.floor((pos[i, 0] - x0) / cell), 0), ncx - 1)
        cy = min(max(math.floor((pos[i, 1] - y0) / cell), 0), ncy - 1)
        c = cy * ncx + cx
        cell_of[i] = c
        count[c + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        c = cell_of[i]
        order[fill[c]] = i
        fill[c] += 1
    return cell_of, start, order


@njit(cache=True)
def _push_pair(
    pos: FloatArray, radii: FloatArray, n_free: int, i: int, j: int, margin: float
) -> bool:
    """Separate points ``i < j`` if they overlap; points ``>= n_free`` are fixed."""
    if j >= n_free and i >= n_free:
        return False
    need = radii[i] + radii[j] + margin
    dx = pos[j, 0] - pos[i, 0]
    dy = pos[j, 1] - pos[i, 1]
    d2 = dx * dx + dy * dy
    if d2 >= need * need:
        return False
    dist = math.sqrt(d2)
    if dist < 1e-9:
        ang = 2.399963229728653 * (i + 1) + 0.7 * j  # deterministic, index-dependent direction
        dx = math.cos(ang)
        dy = math.sin(ang)
        dist = 0.0
    else:
        dx /= dist
        dy /= dist
    overlap = need - dist
    if j >= n_free:
        si, sj = overlap, 0.0
    elif i >= n_free:
        si, sj = 0.0, overlap
    else:
        si, sj = 0.5 * overlap, 0.5 * overlap
    pos[i, 0] -= si * dx
    pos[i, 1] -= si * dy
    pos[j, 0] += sj * dx
    pos[j, 1] += sj * dy
    return True


@njit(cache=True)
def _separate(
    pos: FloatArray,
    radii: FloatArray,
    n_free: int,
    margin: float,
    iterations: int,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
) -> None:
    """Minimum-distance enforcement in place (points ``>= n_free`` never move)."""
    n = pos.shape[0]
    if n < 2:
        return
    cell = max(2.0 * radii.max() + margin, 1e-3)
    ncx = max(math.ceil((x1 - x0) / cell), 1)
    ncy = max(math.ceil((y1 - y0) / cell), 1)
    for _ in range(iterations):
        cell_of, start, order = _build_cells(pos, x0, y0, cell, ncx, ncy)
        moved = False
        for i in range(n):
            ci = cell_of[i]
            cy0 = ci // ncx
            cx0 = ci - cy0 * ncx
            for cy in range(max(cy0 - 1, 0), min(cy0 + 2, ncy)):
                for cx in range(max(cx0 - 1, 0), min(cx0 + 2, ncx)):
                    c = cy * ncx + cx
                    for k in range(start[c], start[c + 1]):
                        j = order[k]
                        if j > i and _push_pair(pos, radii, n_free, i, j, margin):
                            moved = True
        if not moved:
            break


# --------------------------------------------------------------------------------------------
# grid helpers
# --------------------------------------------------------------------------------------------


def rasterize_region(region: Region, grid: Grid) -> BoolArray:
    """Cells of ``grid`` whose centre lies in ``region`` (not blocked), shape ``(ny, nx)``.

    If no free cell centre falls inside the region (a region smaller than a cell), the free
    cells overlapping the region are used instead.

    Raises:
        ValueError: if the region covers no free cell at all.
    """
    ny, nx = grid.shape
    h = grid.cell_size
    mask = region.contains(grid.centers()) & ~grid.blocked
    if not mask.any():
        xs = grid.origin[0] + np.arange(nx) * h
        ys = grid.origin[1] + np.arange(ny) * h
        ox = (xs + h > region.lo[0]) & (xs < region.hi[0])
        oy = (ys + h > region.lo[1]) & (ys < region.hi[1])
        mask = oy[:, None] & ox[None, :] & ~grid.blocked
    if not mask.any():
        raise ValueError(f"goal region {region} covers no free grid cell")
    return np.asarray(mask)


# --------------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------------


class ContinuumCrowdsModel:
    """Continuum Crowds behind the :class:`~crowdpilot.crowd.base.CrowdModel` protocol.

    One potential per scenario group is solved every step (``G`` eikonal solves per step).
    External agents (the robot) are splatted into density and velocity like people and take
    part in the minimum-distance push (only pedestrians are moved), so the crowd reacts to them.

    Attributes:
        config: Model parameters.
        last_fields: Fields of the last ``step`` (``None`` before the first step).
    """

    name: ClassVar[str] = "continuum"
    supports_batch: ClassVar[bool] = False

    def __init__(self, config: ContinuumConfig | None = None) -> None:
        self.config = config if config is not None else ContinuumConfig()
        self.last_fields: ContinuumFields | None = None
        self._scenario: Scenario | None = None
        self._population: Population | None = None
        self._rng: np.random.Generator | None = None
        self._grid: Grid | None = None
        self._goal_masks: BoolArray = np.zeros((0, 0, 0), dtype=bool)
        self._ref_speeds: FloatArray = np.zeros(0)
        self._valid: BoolArray = np.zeros((0, 0, 0), dtype=bool)
        self._clearance: FloatArray = np.zeros((0, 0))
        self._clear_grid: Grid | None = None

    @property
    def grid(self) -> Grid:
        """The model's grid (after :meth:`reset`)."""
        if self._grid is None:
            raise RuntimeError("call reset() first")
        return self._grid

    def reset(
        self, scenario: Scenario, rng: np.random.Generator, batch_size: int | None = None
    ) -> CrowdState:
        """Rasterise the map and goals, place the initial agents, return the state at t = 0.

        Args:
            scenario: Map, obstacles and groups.
            rng: Random source for every placement (kept for spawning during ``step``).
            batch_size: Must be ``None`` (no batch support).
        """
        batch = batch_shape_for(batch_size, self.supports_batch, self.name)
        cfg = self.config
        grid = scenario.map.rasterize(cfg.cell_size, inflate=cfg.obstacle_inflation)
        masks = []
        for spec in scenario.groups:
            try:
                masks.append(rasterize_region(spec.goal, grid))
            except ValueError as exc:
                raise ValueError(f"group {spec.name!r}: {exc}") from exc
        self._scenario = scenario
        self._grid = grid
        self._goal_masks = np.stack(masks)
        # Fine raster of the obstacle distance (cell 0.1 m) to skip Map.resolve for far discs.
        hc = min(0.1, cfg.cell_size)
        w_map, h_map = scenario.map.width, scenario.map.height
        shape = (math.ceil(h_map / hc - 1e-9), math.ceil(w_map / hc - 1e-9))
        self._clear_grid = Grid(scenario.map.origin, hc, np.zeros(shape, dtype=bool))
        self._clearance = np.asarray(scenario.map.obstacle_distance(self._clear_grid.centers()))
        self._ref_speeds = np.array([0.5 * (g.speed[0] + g.speed[1]) for g in scenario.groups])
        self._population = Population(scenario)
        self._rng = rng
        self.last_fields = None
        return self._population.initial_state(rng, batch)

    def compute_fields(
        self,
        positions: FloatArray,
        velocities: FloatArray,
        groups: IntArray,
        external: ExternalAgents | None = None,
    ) -> ContinuumFields:
        """All fields for people at ``positions`` moving with ``velocities``.

        Args:
            positions: People (active only), shape ``(n, 2)``, metres.
            velocities: Their velocities, shape ``(n, 2)``, m/s.
            groups: Their group indices, shape ``(n,)``.
            external: Extra agents splatted like people (e.g. the robot), or ``None``.

        Returns:
            The fields (see :class:`ContinuumFields`).
        """
        grid = self.grid
        cfg = self.config
        n_groups = len(self._ref_speeds)
        pts, vel = positions, velocities
        layer = np.asarray(groups, dtype=np.int64).reshape(-1)
        if external is not None and external.positions.shape[-2] > 0:
            m = external.positions.shape[-2]
            pts = np.concatenate([pts, external.positions.reshape(-1, 2)])
            vel = np.concatenate([vel, external.velocities.reshape(-1, 2)])
            layer = np.concatenate([layer, np.full(m, n_groups, dtype=np.int64)])
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        vel = np.ascontiguousarray(vel, dtype=np.float64)
        ny, nx = grid.shape
        ox, oy = float(grid.origin[0]), float(grid.origin[1])
        h = grid.cell_size
        lam = cfg.density_exponent
        density = np.zeros((ny, nx))
        momentum = np.zeros((ny, nx, 2))
        _splat_kernel(
            pts, vel, np.ones(pts.shape[0], dtype=np.bool_), ox, oy, h, lam, density, momentum
        )
        vbar = _mean_velocity(density, momentum)
        discomfort = np.zeros((n_groups, ny, nx))
        if cfg.predictive_horizon > 0 and cfg.gamma > 0 and pts.shape[0] > 0:
            layers = np.zeros((n_groups + 1, ny, nx))
            _discomfort_kernel(
                pts,
                vel,
                np.ascontiguousarray(layer),
                cfg.predictive_horizon,
                int(cfg.predictive_samples),
                cfg.predictive_weight,
                ox,
                oy,
                h,
                lam,
                layers,
            )
            total = layers.sum(axis=0)
            if cfg.predictive_others_only:
                discomfort = total[None] - layers[:n_groups]
            else:
                discomfort = np.broadcast_to(total, (n_groups, ny, nx)).copy()
        w, fv = _face_fields(density, vbar, cfg.rho_min, cfg.rho_max, cfg.f_min)
        speeds = np.empty((n_groups, 4, ny, nx))
        costs = np.empty((n_groups, 4, ny, nx))
        phis = np.empty((n_groups, ny, nx))
        dirs = np.empty((n_groups, ny, nx, 2))
        cell_vel = np.empty((n_groups, ny, nx, 2))
        valid = np.empty((n_groups, ny, nx), dtype=np.bool_)
        for g in range(n_groups):
            f, c = _cost_field(
                w,
                fv,
                discomfort[g],
                grid.blocked,
                float(self._ref_speeds[g]),
                cfg.f_min,
                cfg.alpha,
                cfg.beta,
                cfg.gamma,
            )
            phi = _fast_march(
                c, self._goal_masks[g], grid.blocked, h
            )  # inputs valid by construction
            d, ok, cv = _direction_field(phi, c, grid.blocked, f, h)
            speeds[g], costs[g], phis[g], dirs[g], valid[g], cell_vel[g] = f, c, phi, d, ok, cv
        self._valid = valid
        return ContinuumFields(
            origin=(ox, oy),
            cell_size=h,
            blocked=grid.blocked,
            goal_masks=self._goal_masks,
            density=density,
            mean_velocity=vbar,
            density_weight=w,
            flow_speed=fv,
            discomfort=discomfort,
            speeds=speeds,
            costs=costs,
            potentials=phis,
            directions=dirs,
            velocities=cell_vel,
            reference_speeds=self._ref_speeds.copy(),
        )

    def step(
        self, state: CrowdState, dt: float, external_agents: ExternalAgents | None = None
    ) -> CrowdState:
        """Advance by ``dt`` seconds (see the module docstring for the pipeline).

        Args:
            state: Current state from :meth:`reset` / :meth:`step` (not modified).
            dt: Time step, seconds, > 0.
            external_agents: Agents the crowd reacts to but does not move (shape ``(M, 2)``).

        Returns:
            The new state.
        """
        check_step_args(state, dt, external_agents)
        if self._scenario is None or self._population is None or self._rng is None:
            raise RuntimeError("call reset() before step()")
        if state.batch_shape != ():
            raise ValueError(
                f"continuum model does not support a batch axis, got state batch "
                f"shape {state.batch_shape}"
            )
        if state.capacity != self._scenario.capacity:
            raise ValueError(
                f"state capacity {state.capacity} does not match the scenario's "
                f"{self._scenario.capacity}; was it made by this model's reset()?"
            )
        cfg = self.config
        grid = self.grid
        new = state.copy()
        idx = np.flatnonzero(state.active)
        pos = np.ascontiguousarray(state.positions[idx])
        fields = self.compute_fields(pos, state.velocities[idx], state.groups[idx], external_agents)
        self.last_fields = fields
        if idx.size:
            speeds = np.ascontiguousarray(state.preferred_speeds[idx])
            h = grid.cell_size
            n_sub = max(1, math.ceil(float(speeds.max()) * dt / (cfg.cfl * h) - 1e-9))
            moved = _advect(
                pos,
                np.ascontiguousarray(state.goals[idx]),
                speeds,
                np.ascontiguousarray(state.groups[idx]),
                fields.directions,
                self._valid,
                fields.density_weight,
                fields.flow_speed,
                fields.origin[0],
                fields.origin[1],
                h,
                cfg.f_min,
                float(dt),
                n_sub,
            )
            radii = np.ascontiguousarray(state.radii[idx])
            if cfg.min_distance_iterations > 0:
                moved, radii_all = self._with_external(moved, radii, external_agents)
                x0, y0, x1, y1 = self._scenario.map.bounds
                _separate(
                    moved,
                    radii_all,
                    idx.size,
                    cfg.min_distance_margin,
                    int(cfg.min_distance_iterations),
                    x0,
                    y0,
                    x1,
                    y1,
                )
                moved = moved[: idx.size]
            moved = self._resolve(moved, radii)
            new.positions[idx] = moved
            new.velocities[idx] = (moved - pos) / dt
        new.time = state.time + dt
        self._population.exit_and_spawn(new, dt, self._rng)
        return new

    def _resolve(self, pos: FloatArray, radii: FloatArray) -> FloatArray:
        """``Map.resolve`` applied only to discs that may touch an obstacle or the map edge.

        The obstacle distance is 1-Lipschitz, so a disc whose (0.1 m) raster cell centre has
        clearance ``>= r + hc / sqrt(2)`` cannot overlap an obstacle, and ``resolve`` would leave
        it unchanged; skipping it gives identical results, faster.
        """
        assert self._scenario is not None
        assert self._clear_grid is not None
        world = self._scenario.map
        cells = self._clear_grid.cell_of(pos)
        slack = 0.7072 * self._clear_grid.cell_size
        near = self._clearance[cells[:, 0], cells[:, 1]] < radii + slack
        near |= world.boundary_distance(pos) < radii
        if not near.any():
            return pos
        out = pos.copy()
        out[near] = world.resolve(pos[near], radii[near])
        return out

    @staticmethod
    def _with_external(
        pos: FloatArray, radii: FloatArray, external: ExternalAgents | None
    ) -> tuple[FloatArray, FloatArray]:
        """Append external agents (fixed) after the people for the minimum-distance push."""
        if external is None or external.positions.shape[-2] == 0:
            return np.ascontiguousarray(pos), radii
        p = np.concatenate([pos, external.positions.reshape(-1, 2)])
        r = np.concatenate([radii, external.radii.reshape(-1)])
        return np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(r)
