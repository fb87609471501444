"""Social force model (Helbing & Molnar 1995; circular specification of Helbing et al. 2000).

Every pedestrian ``i`` (unit mass, so all "forces" are accelerations in m/s^2) feels

* a driving term ``(v0_i e_i - v_i) / tau`` pulling its velocity toward its preferred speed
  ``v0_i`` along the unit vector ``e_i`` to its goal (Helbing & Molnar 1995, eq. 2);
* a repulsion from every other pedestrian and every external agent ``j`` (the robot) whose
  centre is closer than ``cutoff``, in the circular form of Helbing, Farkas & Vicsek (2000)
  with the anisotropy of Helbing & Johansson::

      f_ij = [w(phi_ij) A exp((r_i + r_j - d_ij) / B) + k max(0, r_i + r_j - d_ij)] n_ij
      w(phi) = lambda + (1 - lambda) * (1 + cos phi) / 2,    cos phi_ij = -n_ij . e_i

  where ``n_ij`` is the unit vector from ``j`` to ``i`` and ``d_ij`` the centre distance.
  This is the Helbing 2000 (circular, distance-only) form, not Helbing & Molnar's elliptical
  potential. Defaults are ``A = 10 m/s^2``, ``B = 0.2 m``: with Helbing & Molnar's
  ``V0 = 2.1``, ``sigma = 0.3`` plugged into this form, ``A`` is below the driving acceleration
  ``v0 / tau ~ 2.6 m/s^2``, so agents pushing toward each other overlap by ~0.3 m; Helbing
  2000's ``A = 2000 N / 80 kg = 25 m/s^2``, ``B = 0.08 m`` needs its stiff contact term and
  a time step far below 0.1 s. ``A = 10``, ``B = 0.2`` keeps overlaps within ~3 cm on the
  built-in scenarios at ``dt = 0.1 s`` without hurting flow much (measured);
  the body term ``k`` is Helbing 2000's contact force (off by default: it is stiff, and it is
  not weighted by ``w``);
* a repulsion from the nearest obstacle or map edge ``A_w exp((r_i - d_iW) / B_w) n_iW``, where
  ``d_iW`` is the clearance (:meth:`~crowdpilot.world.map.Map.clearance`) and ``n_iW`` its
  gradient, both sampled once per map on a fine node grid and interpolated bilinearly, which
  treats rectangles, circles and polygons alike.

Integration is semi-implicit Euler, ``v <- cap(v + a dt)``, ``x <- x + v dt``, with the speed
capped at ``max_speed_factor * v0_i`` (optionally split into ``substeps``). The whole update of
all worlds of a batch runs in one numba kernel; unbatched states are handled as ``B = 1``.
After the kernel, discs that may overlap an obstacle (interpolated clearance within the
interpolation error bound of their radius) are pushed out with ``Map.resolve``, velocities
become the actual displacement over ``dt`` and :meth:`Population.exit_and_spawn` runs.

External agents exert the same repulsion as pedestrians but are never moved; their velocities
are not used by this (circular) specification.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import ClassVar

import numpy as np
from numba import njit, prange

from crowdpilot.crowd.base import batch_shape_for, check_step_args
from crowdpilot.crowd.neighbors import build_world_cells, grid_shape
from crowdpilot.crowd.population import Population
from crowdpilot.crowd.state import BoolArray, CrowdState, ExternalAgents, FloatArray, IntArray
from crowdpilot.world.map import Map
from crowdpilot.world.scenario import Scenario

#: Exponent cap of the exponential repulsions (avoids overflow for deeply overlapping discs).
_EXP_CAP = 30.0

INTEGRATORS: tuple[str, ...] = ("semi-implicit-euler",)


@dataclass(frozen=True)
class SocialForceConfig:
    """Parameters of the social force model (per unit mass: forces are accelerations).

    Attributes:
        tau: Relaxation time ``tau`` of the driving term, seconds (Helbing & Molnar: 0.5 s).
        repulsion_strength: Pedestrian repulsion strength ``A`` of the circular (Helbing 2000)
            form, m/s^2 (default 10; see the module docstring for why not 2.1).
        repulsion_range: Pedestrian repulsion range ``B``, metres (default 0.2).
        anisotropy: Field-of-view weight ``lambda`` in [0, 1]: weight of an agent straight
            behind relative to one straight ahead (1 = isotropic), dimensionless.
        body_stiffness: Contact stiffness ``k`` per unit mass, 1/s^2, acting on overlapping
            discs (Helbing 2000 uses ``1.2e5 kg/s^2 / 80 kg = 1500``; stable only with
            ``k * (dt / substeps)^2 < 4``); 0 disables it.
        obstacle_strength: Obstacle/edge repulsion strength ``A_w``, m/s^2.
        obstacle_range: Obstacle/edge repulsion range ``B_w``, metres.
        cutoff: Interaction cut-off ``r_c`` on centre distance (pedestrians and external
            agents) and on surface clearance (obstacles), metres.
        max_speed_factor: Speed cap as a multiple of the preferred speed (Helbing: 1.3).
        integrator: Time integration scheme; only ``"semi-implicit-euler"``.
        substeps: Integration sub-steps per ``step`` call (>= 1).
        obstacle_grid_resolution: Node spacing ``h`` of the sampled clearance field, metres.
            Discs are kept ``h / sqrt(2)`` (the interpolation error bound) off walls.
        parallel: Run worlds of a batch on all numba threads (results are identical).
    """

    tau: float = 0.5
    repulsion_strength: float = 10.0
    repulsion_range: float = 0.2
    anisotropy: float = 0.5
    body_stiffness: float = 0.0
    obstacle_strength: float = 5.0
    obstacle_range: float = 0.2
    cutoff: float = 2.0
    max_speed_factor: float = 1.3
    integrator: str = "semi-implicit-euler"
    substeps: int = 1
    obstacle_grid_resolution: float = 0.1
    parallel: bool = False

    def __post_init__(self) -> None:
        """Validate every field; raises ``ValueError`` naming the field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "integrator":
                if value not in INTEGRATORS:
                    raise ValueError(f"integrator must be one of {INTEGRATORS}, got {value!r}")
                continue
            if f.name == "parallel":
                if not isinstance(value, bool):
                    raise ValueError(f"parallel must be a bool, got {value!r}")
                continue
            if f.name == "substeps":
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ValueError(f"substeps must be an integer >= 1, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
        positive = (
            "tau",
            "repulsion_range",
            "obstacle_range",
            "cutoff",
            "max_speed_factor",
            "obstacle_grid_resolution",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("repulsion_strength", "body_stiffness", "obstacle_strength"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.anisotropy <= 1.0:
            raise ValueError(f"anisotropy must be in [0, 1], got {self.anisotropy!r}")

    def kernel_params(self) -> FloatArray:
        """Parameters packed for the numba kernels (order fixed by ``_P_*`` indices)."""
        return np.array(
            [
                self.tau,
                self.repulsion_strength,
                self.repulsion_range,
                self.anisotropy,
                self.body_stiffness,
                self.obstacle_strength,
                self.obstacle_range,
                self.cutoff,
                self.max_speed_factor,
            ],
            dtype=np.float64,
        )


_P_TAU, _P_A, _P_B, _P_LAM, _P_K, _P_AW, _P_BW, _P_CUT, _P_VMAX = range(9)


@dataclass(frozen=True)
class ClearanceField:
    """Clearance (distance to nearest obstacle or map edge) sampled on a node grid.

    Node ``(iy, ix)`` sits at ``origin + (ix * h, iy * h)``; values between nodes are
    interpolated bilinearly, points outside the grid are clamped to it.

    Attributes:
        origin: ``(x0, y0)`` of node ``(0, 0)``, metres.
        h: Node spacing, metres.
        values: Clearance at the nodes, shape ``(ny, nx)``, metres (negative inside obstacles).
        grad_x: x-derivative of the clearance at the nodes, shape ``(ny, nx)``, dimensionless.
        grad_y: y-derivative of the clearance at the nodes, shape ``(ny, nx)``, dimensionless.
    """

    origin: tuple[float, float]
    h: float
    values: FloatArray
    grad_x: FloatArray
    grad_y: FloatArray

    @property
    def error_bound(self) -> float:
        """Bound on ``|interpolated - exact|`` clearance inside the grid, metres.

        The clearance is 1-Lipschitz and bilinear interpolation is a convex combination of the
        four surrounding nodes with weights ``w_k``, so the error is at most
        ``sum_k w_k |p - n_k| <= sqrt(sum_k w_k |p - n_k|^2) = h sqrt(u(1-u) + v(1-v))
        <= h / sqrt(2)``. Points outside the grid are outside the map and get an interpolated
        clearance <= ``h / sqrt(2)`` as well, so ``clearance < r + error_bound`` catches every
        disc of radius ``r`` that may overlap an obstacle or the map edge.
        """
        return self.h / math.sqrt(2.0)

    def interpolate(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Clearance (metres) and its gradient at ``points`` (shape ``(..., 2)``).

        Returns:
            ``(clearance (...), gradient (..., 2))``.
        """
        p = np.ascontiguousarray(points, dtype=np.float64)
        flat = p.reshape(-1, 2)
        out = np.empty((flat.shape[0], 3))
        _interp_many(
            flat, self.origin[0], self.origin[1], self.h, self.values, self.grad_x, self.grad_y, out
        )
        return out[:, 0].reshape(p.shape[:-1]), out[:, 1:].reshape(p.shape)


def clearance_field(world: Map, resolution: float) -> ClearanceField:
    """Sample ``world.clearance`` and its gradient on a node grid of ``resolution`` metres.

    Cached per ``(map, resolution)`` (when the map is hashable) so resets are cheap.

    Args:
        world: The map.
        resolution: Node spacing ``h``, metres.

    Returns:
        The sampled field; its arrays are read-only.
    """
    try:
        return _cached_field(world, resolution)
    except TypeError:  # unhashable map (e.g. obstacles built with lists)
        return _sample_field(world, resolution)


@lru_cache(maxsize=8)
def _cached_field(world: Map, resolution: float) -> ClearanceField:
    return _sample_field(world, resolution)


def _sample_field(world: Map, resolution: float) -> ClearanceField:
    x0, y0, _, _ = world.bounds
    nx = math.ceil(world.width / resolution - 1e-9) + 1
    ny = math.ceil(world.height / resolution - 1e-9) + 1
    xs = x0 + resolution * np.arange(nx)
    ys = y0 + resolution * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    values = np.ascontiguousarray(world.clearance(np.stack([gx, gy], axis=-1)))
    grad_y, grad_x = np.gradient(values, resolution)
    for a in (values, grad_x, grad_y):
        a.setflags(write=False)
    return ClearanceField(
        (float(x0), float(y0)),
        float(resolution),
        values,
        np.ascontiguousarray(grad_x),
        np.ascontiguousarray(grad_y),
    )


@njit(cache=True)
def _interp(
    x: float,
    y: float,
    x0: float,
    y0: float,
    h: float,
    values: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
) -> tuple[float, float, float]:
    """Bilinear clearance and gradient at one point (clamped to the grid)."""
    ny, nx = values.shape
    tx = min(max((x - x0) / h, 0.0), nx - 1.0)
    ty = min(max((y - y0) / h, 0.0), ny - 1.0)
    ix = min(int(tx), nx - 2)
    iy = min(int(ty), ny - 2)
    u = tx - ix
    v = ty - iy
    w00 = (1.0 - u) * (1.0 - v)
    w10 = u * (1.0 - v)
    w01 = (1.0 - u) * v
    w11 = u * v
    c = (
        w00 * values[iy, ix]
        + w10 * values[iy, ix + 1]
        + w01 * values[iy + 1, ix]
        + w11 * values[iy + 1, ix + 1]
    )
    gx = (
        w00 * gxs[iy, ix]
        + w10 * gxs[iy, ix + 1]
        + w01 * gxs[iy + 1, ix]
        + w11 * gxs[iy + 1, ix + 1]
    )
    gy = (
        w00 * gys[iy, ix]
        + w10 * gys[iy, ix + 1]
        + w01 * gys[iy + 1, ix]
        + w11 * gys[iy + 1, ix + 1]
    )
    return c, gx, gy


@njit(cache=True)
def _interp_many(
    pts: FloatArray,
    x0: float,
    y0: float,
    h: float,
    values: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
    out: FloatArray,
) -> None:
    for i in range(pts.shape[0]):
        c, gx, gy = _interp(pts[i, 0], pts[i, 1], x0, y0, h, values, gxs, gys)
        out[i, 0] = c
        out[i, 1] = gx
        out[i, 2] = gy


@njit(cache=True)
def _repulsion(
    dx: float, dy: float, rsum: float, ex: float, ey: float, side: float, prm: FloatArray
) -> tuple[float, float]:
    """Acceleration on ``i`` from ``j`` at offset ``(dx, dy) = x_i - x_j`` (metres)."""
    d = math.sqrt(dx * dx + dy * dy)
    if d > 1e-12:
        nx = dx / d
        ny = dy / d
    else:  # coincident centres: push apart along x, in opposite directions for i and j
        nx = side
        ny = 0.0
    lam = prm[_P_LAM]
    cos_phi = -(nx * ex + ny * ey)
    w = lam + (1.0 - lam) * 0.5 * (1.0 + cos_phi)
    mag = w * prm[_P_A] * math.exp(min((rsum - d) / prm[_P_B], _EXP_CAP))
    overlap = rsum - d
    if overlap > 0.0:
        mag += prm[_P_K] * overlap
    return mag * nx, mag * ny


@njit(cache=True)
def _pair_sum(
    i: int,
    pos: FloatArray,
    radii: FloatArray,
    ex: float,
    ey: float,
    prm: FloatArray,
    nx: int,
    ny: int,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
) -> tuple[float, float]:
    """Summed repulsion on ``i`` from the pedestrians in the 3 x 3 cells around it."""
    c2 = prm[_P_CUT] * prm[_P_CUT]
    ci = cell_id[i]
    cx = ci % nx
    cy = ci // nx
    fx = 0.0
    fy = 0.0
    for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
        for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
            c = gy * nx + gx
            for k in range(cell_start[c], cell_start[c + 1]):
                j = items[k]
                if j == i:
                    continue
                dx = pos[i, 0] - pos[j, 0]
                dy = pos[i, 1] - pos[j, 1]
                if dx * dx + dy * dy < c2:
                    side = 1.0 if i < j else -1.0
                    ax, ay = _repulsion(dx, dy, radii[i] + radii[j], ex, ey, side, prm)
                    fx += ax
                    fy += ay
    return fx, fy


@njit(cache=True)
def _world_accel(
    pos: FloatArray,
    vel: FloatArray,
    goals: FloatArray,
    radii: FloatArray,
    v0: FloatArray,
    act: BoolArray,
    ext_pos: FloatArray,
    ext_rad: FloatArray,
    prm: FloatArray,
    cx0: float,
    cy0: float,
    ch: float,
    cnx: int,
    cny: int,
    fx0: float,
    fy0: float,
    fh: float,
    clear: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
    acc: FloatArray,
) -> None:
    """Total acceleration of every active agent of one world into ``acc`` (N, 2)."""
    build_world_cells(pos, act, cx0, cy0, ch, cnx, cny, cell_start, items, cell_id)
    tau = prm[_P_TAU]
    cut = prm[_P_CUT]
    c2 = cut * cut
    for i in range(pos.shape[0]):
        if not act[i]:
            continue
        gdx = goals[i, 0] - pos[i, 0]
        gdy = goals[i, 1] - pos[i, 1]
        dist = math.sqrt(gdx * gdx + gdy * gdy)
        ex = gdx / dist if dist > 1e-9 else 0.0
        ey = gdy / dist if dist > 1e-9 else 0.0
        ax = (v0[i] * ex - vel[i, 0]) / tau
        ay = (v0[i] * ey - vel[i, 1]) / tau
        px, py = _pair_sum(i, pos, radii, ex, ey, prm, cnx, cny, cell_start, items, cell_id)
        ax += px
        ay += py
        for m in range(ext_pos.shape[0]):
            dx = pos[i, 0] - ext_pos[m, 0]
            dy = pos[i, 1] - ext_pos[m, 1]
            if dx * dx + dy * dy < c2:
                rx, ry = _repulsion(dx, dy, radii[i] + ext_rad[m], ex, ey, 1.0, prm)
                ax += rx
                ay += ry
        c, gx, gy = _interp(pos[i, 0], pos[i, 1], fx0, fy0, fh, clear, gxs, gys)
        if c - radii[i] < cut:
            mag = prm[_P_AW] * math.exp(min((radii[i] - c) / prm[_P_BW], _EXP_CAP))
            ax += mag * gx
            ay += mag * gy
        acc[i, 0] = ax
        acc[i, 1] = ay


@njit(cache=True)
def _accel_batch(
    pos: FloatArray,
    vel: FloatArray,
    goals: FloatArray,
    radii: FloatArray,
    v0: FloatArray,
    act: BoolArray,
    ext_pos: FloatArray,
    ext_rad: FloatArray,
    prm: FloatArray,
    cx0: float,
    cy0: float,
    ch: float,
    cnx: int,
    cny: int,
    fx0: float,
    fy0: float,
    fh: float,
    clear: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
    acc: FloatArray,
) -> None:
    n = pos.shape[1]
    cell_start = np.empty(cnx * cny + 1, dtype=np.int64)
    items = np.empty(n, dtype=np.int64)
    cell_id = np.empty(n, dtype=np.int64)
    for b in range(pos.shape[0]):
        _world_accel(
            pos[b],
            vel[b],
            goals[b],
            radii[b],
            v0[b],
            act[b],
            ext_pos[b],
            ext_rad[b],
            prm,
            cx0,
            cy0,
            ch,
            cnx,
            cny,
            fx0,
            fy0,
            fh,
            clear,
            gxs,
            gys,
            cell_start,
            items,
            cell_id,
            acc[b],
        )


@njit(cache=True)
def _keep_off_walls(
    p: FloatArray,
    r: float,
    margin: float,
    fx0: float,
    fy0: float,
    fh: float,
    clear: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
) -> bool:
    """Push one disc along the clearance gradient until ``clearance >= r + margin``.

    Works on the interpolated field (a few Newton steps); returns True when the disc is
    provably clear of obstacles and the map edge (interpolated clearance >= ``r + margin``
    with ``margin`` >= the interpolation error bound), False when it may still overlap.
    """
    for _ in range(3):
        c, gx, gy = _interp(p[0], p[1], fx0, fy0, fh, clear, gxs, gys)
        need = r + margin - c
        if need <= 0.0:
            return True
        g = math.sqrt(gx * gx + gy * gy)
        if g < 1e-6:
            return False
        t = (need + 1e-9) / max(g, 0.5)
        p[0] += t * gx / g
        p[1] += t * gy / g
    c, gx, gy = _interp(p[0], p[1], fx0, fy0, fh, clear, gxs, gys)
    return c >= r + margin


@njit(cache=True)
def _step_world(
    p: FloatArray,
    v: FloatArray,
    goals: FloatArray,
    radii: FloatArray,
    v0: FloatArray,
    a: BoolArray,
    ext_pos: FloatArray,
    ext_rad: FloatArray,
    prm: FloatArray,
    cx0: float,
    cy0: float,
    ch: float,
    cnx: int,
    cny: int,
    fx0: float,
    fy0: float,
    fh: float,
    clear: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
    dt: float,
    substeps: int,
    margin: float,
    flag: BoolArray,
    cell_start: IntArray,
    items: IntArray,
    cell_id: IntArray,
    acc: FloatArray,
    start: FloatArray,
) -> None:
    """Advance one world in place (see :func:`_step_batch`)."""
    n = p.shape[0]
    h = dt / substeps
    vmax_factor = prm[_P_VMAX]
    start[:, :] = p
    for _ in range(substeps):
        _world_accel(
            p,
            v,
            goals,
            radii,
            v0,
            a,
            ext_pos,
            ext_rad,
            prm,
            cx0,
            cy0,
            ch,
            cnx,
            cny,
            fx0,
            fy0,
            fh,
            clear,
            gxs,
            gys,
            cell_start,
            items,
            cell_id,
            acc,
        )
        for i in range(n):
            if not a[i]:
                continue
            vx = v[i, 0] + acc[i, 0] * h
            vy = v[i, 1] + acc[i, 1] * h
            speed = math.sqrt(vx * vx + vy * vy)
            vmax = vmax_factor * v0[i]
            if speed > vmax:
                k = vmax / speed
                vx *= k
                vy *= k
            v[i, 0] = vx
            v[i, 1] = vy
            p[i, 0] += vx * h
            p[i, 1] += vy * h
    for i in range(n):
        if a[i]:
            flag[i] = not _keep_off_walls(p[i], radii[i], margin, fx0, fy0, fh, clear, gxs, gys)
            v[i, 0] = (p[i, 0] - start[i, 0]) / dt
            v[i, 1] = (p[i, 1] - start[i, 1]) / dt
        else:
            flag[i] = False


def _step_batch_py(
    pos: FloatArray,
    vel: FloatArray,
    goals: FloatArray,
    radii: FloatArray,
    v0: FloatArray,
    act: BoolArray,
    ext_pos: FloatArray,
    ext_rad: FloatArray,
    prm: FloatArray,
    cx0: float,
    cy0: float,
    ch: float,
    cnx: int,
    cny: int,
    fx0: float,
    fy0: float,
    fh: float,
    clear: FloatArray,
    gxs: FloatArray,
    gys: FloatArray,
    dt: float,
    substeps: int,
    margin: float,
    flag: BoolArray,
) -> None:
    """Advance ``pos``/``vel`` (B, N, 2) in place by ``dt``.

    After integrating, discs are pushed off walls on the interpolated clearance field;
    ``flag`` (B, N) marks discs that may still overlap an obstacle or the map edge (they need
    ``Map.resolve``). Velocities end as the displacement over ``dt``. Worlds are independent,
    so the parallel build (``prange`` over worlds) gives bit-identical results.
    """
    nb, n = act.shape
    cell_start = np.empty((nb, cnx * cny + 1), dtype=np.int64)
    items = np.empty((nb, n), dtype=np.int64)
    cell_id = np.empty((nb, n), dtype=np.int64)
    acc = np.zeros((nb, n, 2))
    start = np.empty((nb, n, 2))
    for b in prange(nb):
        _step_world(
            pos[b],
            vel[b],
            goals[b],
            radii[b],
            v0[b],
            act[b],
            ext_pos[b],
            ext_rad[b],
            prm,
            cx0,
            cy0,
            ch,
            cnx,
            cny,
            fx0,
            fy0,
            fh,
            clear,
            gxs,
            gys,
            dt,
            substeps,
            margin,
            flag[b],
            cell_start[b],
            items[b],
            cell_id[b],
            acc[b],
            start[b],
        )


_step_batch = njit(cache=True)(_step_batch_py)
_step_batch_parallel = njit(cache=True, parallel=True)(_step_batch_py)


class SocialForceModel:
    """Social force crowd model (Helbing & Molnar 1995), batched, numba-accelerated.

    Attributes:
        config: Model parameters.
    """

    name: ClassVar[str] = "social-force"
    supports_batch: ClassVar[bool] = True

    def __init__(self, config: SocialForceConfig | None = None) -> None:
        self.config = config if config is not None else SocialForceConfig()
        self._params = self.config.kernel_params()
        self._scenario: Scenario | None = None
        self._population: Population | None = None
        self._rng: np.random.Generator | None = None
        self._field: ClearanceField | None = None
        self._cells: tuple[float, int, int] = (1.0, 1, 1)

    def reset(
        self, scenario: Scenario, rng: np.random.Generator, batch_size: int | None = None
    ) -> CrowdState:
        """Place the scenario's initial agents; returns the state at time 0.

        Args:
            scenario: Map and groups to simulate.
            rng: Generator for every random draw of this run (kept for spawning).
            batch_size: ``None`` for one world, ``B`` for ``B`` independent worlds.

        Returns:
            A state shaped ``(N, ...)`` or ``(B, N, ...)``.
        """
        batch = batch_shape_for(batch_size, self.supports_batch, self.name)
        self._scenario = scenario
        self._rng = rng
        self._population = Population(scenario)
        self._field = clearance_field(scenario.map, float(self.config.obstacle_grid_resolution))
        self._cells = grid_shape(scenario.map.width, scenario.map.height, self.config.cutoff)
        return self._population.initial_state(rng, batch)

    def _ready(self) -> tuple[Scenario, Population, np.random.Generator, ClearanceField]:
        if (
            self._scenario is None
            or self._population is None
            or self._rng is None
            or self._field is None
        ):
            raise RuntimeError("SocialForceModel.step/accelerations called before reset()")
        return self._scenario, self._population, self._rng, self._field

    def _flat_external(
        self, state: CrowdState, external: ExternalAgents | None
    ) -> tuple[FloatArray, FloatArray]:
        nb = int(np.prod(state.batch_shape, dtype=np.int64))
        if external is None:
            return np.zeros((nb, 0, 2)), np.zeros((nb, 0))
        m = external.positions.shape[-2]
        return (
            np.ascontiguousarray(external.positions.reshape(nb, m, 2), dtype=np.float64),
            np.ascontiguousarray(external.radii.reshape(nb, m), dtype=np.float64),
        )

    def _check_state(self, state: CrowdState, scenario: Scenario) -> None:
        if len(state.batch_shape) > 1:
            raise ValueError(f"state batch shape must be () or (B,), got {state.batch_shape}")
        if state.capacity != scenario.capacity:
            raise ValueError(
                f"state has {state.capacity} slots but scenario "
                f"{scenario.name!r} needs {scenario.capacity}"
            )

    def _kernel_geometry(
        self, field: ClearanceField, scenario: Scenario
    ) -> tuple[
        FloatArray,
        float,
        float,
        float,
        int,
        int,
        float,
        float,
        float,
        FloatArray,
        FloatArray,
        FloatArray,
    ]:
        ch, cnx, cny = self._cells
        x0, y0 = scenario.map.origin
        return (
            self._params,
            float(x0),
            float(y0),
            ch,
            cnx,
            cny,
            field.origin[0],
            field.origin[1],
            field.h,
            field.values,
            field.grad_x,
            field.grad_y,
        )

    def accelerations(
        self, state: CrowdState, external_agents: ExternalAgents | None = None
    ) -> FloatArray:
        """Total social-force acceleration of every slot, shape ``(..., N, 2)``, m/s^2.

        Inactive slots get 0. Uses the map of the scenario given to the last ``reset``.
        """
        scenario, _, _, field = self._ready()
        check_step_args(state, 1.0, external_agents)
        self._check_state(state, scenario)
        n = state.capacity
        ext_p, ext_r = self._flat_external(state, external_agents)
        acc = np.zeros((*state.batch_shape, n, 2)).reshape(-1, n, 2)
        pos, vel, goals, radii, v0, act = self._flat_arrays(state)
        _accel_batch(
            pos,
            vel,
            goals,
            radii,
            v0,
            act,
            ext_p,
            ext_r,
            *self._kernel_geometry(field, scenario),
            acc,
        )
        return acc.reshape((*state.batch_shape, n, 2))

    @staticmethod
    def _flat_arrays(
        state: CrowdState,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
        n = state.capacity
        f64 = np.float64
        return (
            np.ascontiguousarray(state.positions.reshape(-1, n, 2), dtype=f64),
            np.ascontiguousarray(state.velocities.reshape(-1, n, 2), dtype=f64),
            np.ascontiguousarray(state.goals.reshape(-1, n, 2), dtype=f64),
            np.ascontiguousarray(state.radii.reshape(-1, n), dtype=f64),
            np.ascontiguousarray(state.preferred_speeds.reshape(-1, n), dtype=f64),
            np.ascontiguousarray(state.active.reshape(-1, n), dtype=np.bool_),
        )

    def step(
        self, state: CrowdState, dt: float, external_agents: ExternalAgents | None = None
    ) -> CrowdState:
        """Advance by ``dt`` seconds and return a new state (``state`` is not modified).

        Args:
            state: Current state, shaped ``(N, ...)`` or ``(B, N, ...)``.
            dt: Time step, seconds (> 0).
            external_agents: Agents (e.g. the robot) that repel pedestrians but are not moved;
                positions ``(..., M, 2)`` with the state's batch shape.

        Returns:
            The state after moving, resolving obstacle contacts, exits and inflows.
        """
        scenario, population, rng, field = self._ready()
        check_step_args(state, dt, external_agents)
        self._check_state(state, scenario)
        new = state.copy()
        n = state.capacity
        pos, vel, goals, radii, v0, act = self._flat_arrays(new)
        ext_p, ext_r = self._flat_external(state, external_agents)
        flag = np.zeros(act.shape, dtype=np.bool_)
        kernel = _step_batch_parallel if self.config.parallel else _step_batch
        kernel(
            pos,
            vel,
            goals,
            radii,
            v0,
            act,
            ext_p,
            ext_r,
            *self._kernel_geometry(field, scenario),
            float(dt),
            int(self.config.substeps),
            field.error_bound + 1e-9,
            flag,
        )
        if flag.any():
            # Unflagged discs have interpolated clearance >= r + error bound, hence true
            # clearance >= r: resolve would leave them unchanged, so it runs on flagged only.
            fixed = scenario.map.resolve(pos[flag], radii[flag])
            pos[flag] = fixed
            vel[flag] = (fixed - state.positions.reshape(-1, n, 2)[flag]) / dt
        new.positions = pos.reshape(state.positions.shape)
        new.velocities = vel.reshape(state.velocities.shape)
        new.time = np.asarray(state.time + dt, dtype=np.float64)
        population.exit_and_spawn(new, float(dt), rng)
        return new
