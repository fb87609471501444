"""Gremlins: scripted circular movers with an optional Perlin-noise perturbation.

Bhargava & Bush (eqs. 2-5) move each Gremlin ``i`` on a circle with its own phase
``phi_i``, rate ``gamma_i`` in ``[0.75, 1.5]``, direction ``delta_i`` in ``{-1, +1}``, radius
``r_i`` and centre ``C_i`` in ``{-dim, +dim}^2``, optionally perturbed by a unit vector whose
angle is read from a per-episode Perlin noise matrix at the Gremlin's previous position::

    theta_i(t) = 2 pi (1 + delta_i) - gamma_i delta_i (t + phi_i)            (eq. 2)
    rho_i(t_j) = Perlin(position_i(t_{j-1}) * 10)                             (eq. 3)
    v_noise    = (cos rho_i, sin rho_i)                                       (eq. 4)
    position_i = r_i (cos theta_i, sin theta_i) + sigma v_noise + C_i         (eq. 5)

``2 pi (1 + delta)`` is 0 or ``4 pi``, so eq. 2 is ``theta = -delta gamma (t + phi)`` modulo
``2 pi``: ``delta = +1`` turns clockwise, ``delta = -1`` counter-clockwise, at ``gamma`` rad/s.
The kernel evaluates that reduced form (identical positions). Unlike Safety-Gymnasium's own
Gremlins, which all circle in phase at 1 rad/s, every Gremlin here gets its own direction, rate,
phase, radius and centre.

Interpretation choices where the paper is ambiguous (each is tested):

* **gamma is a speed** by default (``GremlinConfig.gamma_units = "m/s"``): the paper calls
  ``gamma_i in [0.75, 1.5]`` a "speed modifier" that emulates "different walking speeds", but
  eq. 2 uses it as an angular rate. Read literally (``"rad/s"``), a Gremlin on a 1-2.5 m
  circle walks at ``r gamma`` = 0.75-3.75 m/s, up to three times walking speed and almost
  five times the robot's 0.78 m/s. With ``"m/s"`` the angular rate of eq. 2 is
  ``gamma / r``, so every Gremlin walks at ``gamma`` = 0.75-1.5 m/s along its circle (the
  scenario :class:`GremlinsModel` does the same with its preferred speeds). ``"rad/s"`` keeps
  the literal reading; :class:`GremlinParams` always stores the angular rate.

* **Time** ``t`` is simulated time in seconds (not steps): at 0.75-1.5 rad per *step* a
  Gremlin would circle in 4-8 steps.
* **The noise is positional**, as eq. 5 writes it (despite the name ``v_noise``): it is added
  to the circle point and never integrated, so a Gremlin stays within ``[r - sigma, r + sigma]``
  of its centre and nothing drifts. ``sigma`` (metres) scales it; ``sigma = 1`` is the paper's
  formula. Because the angle is read at the previous *noisy* position (below), a large
  ``sigma`` feeds back: with ``sigma = 1`` m the perturbation jumps by most of its length
  every 0.04 s step (measured median step speed 15x the circle speed), so the defaults use
  ``sigma = 0.2`` m (:class:`GremlinConfig`) and 0.15 m (:class:`GremlinsScenarioConfig`).
  With 0.2 m the motion is a property of the field, not of the step: speeds over 0.2 s are
  distributed alike at 0.04 s and 0.01 s steps (median about 1.1 m/s, p90 about 2 m/s:
  the fast moments are the offset turning where the field is steep, the intended "chaotic"
  crowd; tested), while with ``sigma = 1`` the median is 4-5 m/s and changes with the step.
  Per step the map ``p_t = c_t + sigma u(rho(p_{t-1}))`` is unstable where
  ``sigma * 2 pi angle_gain |grad n|`` exceeds 1: there it flickers with period 2 (on Goal3,
  measured: the offset turns by more than 90 degrees in 1.6 % of the steps and 69 % of
  those turn back the next step), so per-step speeds reach p99 ~7.7 m/s.
* **Previous position** (eq. 3): the noise is read at the Gremlin's position of the previous
  step (noise included), so the Perlin variant carries the previous positions as state
  (``prev_positions``). At the first step, when there is no previous position, the noiseless
  circle point at the current time is used.
* **Noise matrix**: "a matrix 10x the state space" is a per-world image with
  ``cells_per_metre = 10`` cells per metre (cell ``[iy, ix]`` covers
  ``[ox + ix / 10, ox + (ix + 1) / 10) x [oy + iy / 10, ...)``, the
  :class:`~crowdpilot.world.map.Grid` convention), read by bilinear interpolation between
  cell centres and clamped at its border.
  Analytic Perlin noise sampled at ``10 * position`` on a unit lattice would be exactly 0 on a
  0.1 m grid (the lattice points), giving every Gremlin the same angle; the matrix is instead
  filled at ``noise_scale`` metres per Perlin lattice unit (default 3 m, i.e. 1/30 lattice
  units per cell; 4 m for the scenario model) with a random sub-lattice offset
  (:func:`~crowdpilot.crowd.perlin.noise_image`), so Gremlins a metre or more apart read
  clearly different values.
* **Value to angle**: the paper calls the Perlin value an angle. Taken literally (``rho = n``
  radians, ``n`` in about ``[-0.9, 0.9]``) every perturbation points within 52 degrees of +x;
  ``rho = 2 pi n`` still clusters near 0 (36 % of angles within 45 degrees of +x instead of
  25 %), because Perlin values concentrate near 0 (std 0.25). We use
  ``rho = 2 pi * angle_gain * n`` with ``angle_gain = 2`` by default, which is measured to be
  nearly uniform (25.5 % within 45 degrees of +x). ``angle_gain = 1 / (2 pi)`` gives the
  literal reading.

Two ways to use this module:

* :func:`sample_gremlins` + :func:`gremlin_positions` (or :meth:`GremlinParams.positions`): the
  paper's Gremlins for Safety-Gymnasium-style tasks, fully batched over worlds and Gremlins.
* :class:`GremlinsModel`: a :class:`~crowdpilot.crowd.base.CrowdModel` for scenarios, in which
  each member walks a circular arc (eqs. 2-5) from its spawn point to its goal point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar, Literal

import numba
import numpy as np

from crowdpilot.crowd.base import batch_shape_for, check_step_args
from crowdpilot.crowd.perlin import noise_image
from crowdpilot.crowd.population import Population
from crowdpilot.crowd.state import BoolArray, CrowdState, ExternalAgents, FloatArray, IntArray
from crowdpilot.world.scenario import Scenario

TWO_PI = 2.0 * math.pi

#: Units of ``gamma``: a speed along the circle (metres/s) or eq. 2's angular rate (rad/s).
GAMMA_UNITS = ("m/s", "rad/s")

#: Default noise-value-to-angle gain: ``rho = 2 pi * angle_gain * n``.
DEFAULT_ANGLE_GAIN = 2.0

# --------------------------------------------------------------------------------------------
# Batched kernel (eqs. 2-5)
# --------------------------------------------------------------------------------------------


def _time_like(t: FloatArray | float, like: FloatArray) -> FloatArray:
    """Broadcast a time of shape ``()``, ``(...)`` or ``(..., K)`` against ``like`` (..., K)."""
    ta = np.asarray(t, dtype=np.float64)
    if ta.ndim == 0 or ta.shape == like.shape:
        return ta
    if ta.shape == like.shape[:-1]:
        return ta[..., None]
    raise ValueError(
        f"time t must have the batch shape {like.shape[:-1]} or the per-gremlin shape "
        f"{like.shape}, got {ta.shape}"
    )


def circle_positions(
    t: FloatArray | float,
    phase: FloatArray,
    rate: FloatArray,
    direction: FloatArray | IntArray,
    radius: FloatArray,
    centre: FloatArray,
) -> FloatArray:
    """Noiseless Gremlin positions ``C + r (cos theta, sin theta)`` (eqs. 2 and 5, no noise).

    Args:
        t: Simulated time, seconds; a scalar, shape ``(...)`` (one per world) or ``(..., K)``.
        phase: Phase offsets ``phi``, shape ``(..., K)``, seconds.
        rate: Angular rates ``gamma``, shape ``(..., K)``, rad/s.
        direction: ``delta`` in ``{-1, +1}`` (+1 clockwise), shape ``(..., K)``.
        radius: Circle radii ``r``, shape ``(..., K)``, metres.
        centre: Circle centres ``C``, shape ``(..., K, 2)``, metres.

    Returns:
        Positions, shape ``(..., K, 2)``, metres.
    """
    phase = np.asarray(phase, dtype=np.float64)
    tt = _time_like(t, phase)
    # eq. 2 reduced modulo 2 pi: 2 pi (1 + delta) is 0 or 4 pi.
    theta = -(np.asarray(rate) * np.asarray(direction)) * (tt + phase)
    r = np.asarray(radius, dtype=np.float64)
    out = np.empty((*theta.shape, 2))
    out[..., 0] = r * np.cos(theta)
    out[..., 1] = r * np.sin(theta)
    out += centre
    return out


def noise_angles(
    noise: FloatArray,
    points: FloatArray,
    cells_per_metre: float = 10.0,
    origin: tuple[float, float] = (0.0, 0.0),
    angle_gain: float = DEFAULT_ANGLE_GAIN,
) -> FloatArray:
    """Noise angle ``rho = 2 pi angle_gain n`` with ``n`` read from a noise matrix (eq. 3).

    ``n`` is the bilinear interpolation of the matrix between cell centres at the point; points
    beyond the outermost cell centres take the border values (clamped).

    Args:
        noise: Noise matrices, shape ``(Hn, Wn)`` (shared) or ``(..., Hn, Wn)`` (one per world,
            leading shape equal to that of ``points`` without its last two axes); Hn, Wn >= 2.
        points: Positions, shape ``(..., K, 2)``, metres.
        cells_per_metre: Matrix cells per metre (10 = "10x the state space").
        origin: World coordinates of the matrix's lower-left corner, metres.
        angle_gain: Gain of the value-to-angle map (see the module docstring).

    Returns:
        Angles, shape ``(..., K)``, radians.
    """
    p = np.asarray(points, dtype=np.float64)
    nz = np.asarray(noise)
    hn, wn = nz.shape[-2:]
    if hn < 2 or wn < 2:
        raise ValueError(f"noise matrix must be at least 2 x 2, got {nz.shape}")
    batch = p.shape[:-2]
    if nz.ndim > 2 and nz.shape[:-2] != batch:
        raise ValueError(f"noise batch shape {nz.shape[:-2]} does not match the gremlins' {batch}")
    u = np.clip((p[..., 0] - origin[0]) * cells_per_metre - 0.5, 0.0, wn - 1.0)
    v = np.clip((p[..., 1] - origin[1]) * cells_per_metre - 0.5, 0.0, hn - 1.0)
    j0 = np.minimum(u.astype(np.int64), wn - 2)
    i0 = np.minimum(v.astype(np.int64), hn - 2)
    fu, fv = u - j0, v - i0
    idx = i0 * wn + j0
    if nz.ndim == 2:
        flat = nz.reshape(-1)

        def at(k: IntArray) -> FloatArray:
            return np.asarray(flat[k], dtype=np.float64)
    else:
        flat2 = nz.reshape(-1, hn * wn)
        shape = idx.shape

        def at(k: IntArray) -> FloatArray:
            got = np.take_along_axis(flat2, k.reshape(flat2.shape[0], -1), axis=1)
            return np.asarray(got.reshape(shape), dtype=np.float64)

    n00, n01 = at(idx), at(idx + 1)
    n10, n11 = at(idx + wn), at(idx + wn + 1)
    bottom = n00 + fu * (n01 - n00)
    top = n10 + fu * (n11 - n10)
    n = bottom + fv * (top - bottom)
    return np.asarray(TWO_PI * angle_gain * n)


def gremlin_positions(
    t: FloatArray | float,
    phase: FloatArray,
    rate: FloatArray,
    direction: FloatArray | IntArray,
    radius: FloatArray,
    centre: FloatArray,
    noise: FloatArray | None = None,
    prev_positions: FloatArray | None = None,
    sigma: float | FloatArray = 1.0,
    cells_per_metre: float = 10.0,
    noise_origin: tuple[float, float] = (0.0, 0.0),
    angle_gain: float = DEFAULT_ANGLE_GAIN,
) -> FloatArray:
    """Gremlin positions at time ``t`` (eqs. 2-5), batched over worlds and Gremlins.

    Without ``noise`` these are the circular Gremlins; with it each is displaced by
    ``sigma * (cos rho, sin rho)``, ``rho`` read at ``prev_positions`` (or, when that is
    ``None``, at the noiseless circle point at ``t``). Pure function: no state, no randomness.
    Compiled with numba (one pass, no temporaries); it computes exactly what
    :func:`circle_positions` followed by :func:`noise_angles` compute with numpy.

    Args:
        t: Simulated time, seconds; a scalar, shape ``(...)`` (one per world, e.g. ``(B,)``)
            or ``(..., K)``.
        phase: ``phi``, shape ``(..., K)``, seconds.
        rate: ``gamma``, shape ``(..., K)``, rad/s.
        direction: ``delta`` in ``{-1, +1}``, shape ``(..., K)``; +1 turns clockwise.
        radius: ``r``, shape ``(..., K)``, metres.
        centre: ``C``, shape ``(..., K, 2)``, metres.
        noise: ``None`` (circular Gremlins) or noise matrices ``(Hn, Wn)`` / ``(..., Hn, Wn)``.
        prev_positions: Positions of the previous step, shape ``(..., K, 2)``, metres.
        sigma: Perturbation length, metres, scalar or shape ``(..., K)`` (1 = the paper).
        cells_per_metre: Noise matrix cells per metre.
        noise_origin: World coordinates of the noise matrix's lower-left corner, metres.
        angle_gain: Value-to-angle gain (``rho = 2 pi angle_gain n``).

    Returns:
        Positions, shape ``(..., K, 2)``, metres.
    """
    ph = np.asarray(phase, dtype=np.float64)
    shape = ph.shape
    if (
        shape == ()
        or any(np.shape(a) != shape for a in (rate, direction, radius))
        or np.shape(centre) != (*shape, 2)
    ):
        raise ValueError(
            f"phase, rate, direction, radius must share one shape (..., K) and centre be "
            f"(..., K, 2); got {shape}, {np.shape(rate)}, {np.shape(direction)}, "
            f"{np.shape(radius)}, {np.shape(centre)}"
        )
    k = shape[-1]
    n_worlds = math.prod(shape[:-1])
    tt = np.broadcast_to(_time_like(t, ph), shape).reshape(n_worlds, k)

    def flat(a: FloatArray | IntArray | float, dims: tuple[int, ...] = ()) -> FloatArray:
        return np.ascontiguousarray(
            np.broadcast_to(np.asarray(a, dtype=np.float64), (*shape, *dims))
        ).reshape(n_worlds, k, *dims)

    args = (tt, flat(ph), flat(rate), flat(direction), flat(radius), flat(centre, (2,)))
    if noise is None:
        return _circle_kernel(*args).reshape(*shape, 2)
    nz = np.asarray(noise)
    if nz.ndim < 2 or min(nz.shape[-2:]) < 2:
        raise ValueError(
            f"noise matrix must have shape (..., Hn, Wn) with Hn, Wn >= 2, got {nz.shape}"
        )
    if nz.ndim > 2 and nz.shape[:-2] != shape[:-1]:
        raise ValueError(
            f"noise batch shape {nz.shape[:-2]} does not match the gremlins' {shape[:-1]}"
        )
    nz3 = nz.reshape(-1, *nz.shape[-2:])
    if prev_positions is None:
        use_prev = False
        prev = np.zeros((n_worlds, k, 2))
    else:
        use_prev = True
        if np.shape(prev_positions) != (*shape, 2):
            raise ValueError(
                f"prev_positions shape {np.shape(prev_positions)} != gremlin shape {(*shape, 2)}"
            )
        prev = flat(prev_positions, (2,))
    out, _ = _noise_kernel(
        *args,
        nz3,
        prev,
        use_prev,
        flat(sigma),
        float(cells_per_metre),
        float(noise_origin[0]),
        float(noise_origin[1]),
        float(angle_gain),
    )
    return out.reshape(*shape, 2)


@numba.njit(cache=True)
def _circle_kernel(
    t: FloatArray,
    phase: FloatArray,
    rate: FloatArray,
    direction: FloatArray,
    radius: FloatArray,
    centre: FloatArray,
) -> FloatArray:
    """Compiled eqs. 2 and 5 without noise; all inputs ``(W, K)`` / ``(W, K, 2)``."""
    n_worlds, k = phase.shape
    out = np.empty((n_worlds, k, 2))
    for w in range(n_worlds):
        for i in range(k):
            theta = -(rate[w, i] * direction[w, i]) * (t[w, i] + phase[w, i])
            out[w, i, 0] = radius[w, i] * np.cos(theta) + centre[w, i, 0]
            out[w, i, 1] = radius[w, i] * np.sin(theta) + centre[w, i, 1]
    return out


@numba.njit(cache=True)
def _noise_kernel(
    t: FloatArray,
    phase: FloatArray,
    rate: FloatArray,
    direction: FloatArray,
    radius: FloatArray,
    centre: FloatArray,
    noise: FloatArray,
    prev: FloatArray,
    use_prev: bool,
    sigma: FloatArray,
    cells_per_metre: float,
    ox: float,
    oy: float,
    angle_gain: float,
) -> tuple[FloatArray, float]:
    """Compiled eqs. 2-5: the same arithmetic as :func:`circle_positions` + :func:`noise_angles`.

    Returns the positions ``(W, K, 2)`` and a checksum of the cache warm-up reads: before its
    gremlins, each world's matrix is read sequentially once (one value per 64-byte line), which
    the hardware prefetcher streams, so the gremlins' scattered reads hit the cache. With
    per-world matrices larger than the cache this is several times faster than cold reads.
    """
    n_worlds, k = phase.shape
    hn, wn = noise.shape[1], noise.shape[2]
    shared = noise.shape[0] == 1
    out = np.empty((n_worlds, k, 2))
    gain = 2.0 * np.pi * angle_gain
    warm = 0.0
    for w in range(n_worlds):
        nw = 0 if shared else w
        if not shared or w == 0:
            for r in range(hn):
                for c in range(0, wn, 8):
                    warm += noise[nw, r, c]
        for i in range(k):
            theta = -(rate[w, i] * direction[w, i]) * (t[w, i] + phase[w, i])
            bx = radius[w, i] * np.cos(theta) + centre[w, i, 0]
            by = radius[w, i] * np.sin(theta) + centre[w, i, 1]
            px, py = (prev[w, i, 0], prev[w, i, 1]) if use_prev else (bx, by)
            u = min(max((px - ox) * cells_per_metre - 0.5, 0.0), wn - 1.0)
            v = min(max((py - oy) * cells_per_metre - 0.5, 0.0), hn - 1.0)
            j0 = min(int(u), wn - 2)
            i0 = min(int(v), hn - 2)
            fu, fv = u - j0, v - i0
            n00 = np.float64(noise[nw, i0, j0])
            n01 = np.float64(noise[nw, i0, j0 + 1])
            n10 = np.float64(noise[nw, i0 + 1, j0])
            n11 = np.float64(noise[nw, i0 + 1, j0 + 1])
            bottom = n00 + fu * (n01 - n00)
            top = n10 + fu * (n11 - n10)
            rho = gain * (bottom + fv * (top - bottom))
            out[w, i, 0] = bx + sigma[w, i] * np.cos(rho)
            out[w, i, 1] = by + sigma[w, i] * np.sin(rho)
    return out, warm


# --------------------------------------------------------------------------------------------
# The paper's Gremlins: configuration and sampler
# --------------------------------------------------------------------------------------------


def _check_range(name: str, rng: tuple[float, float], positive: bool = True) -> None:
    lo, hi = rng
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi or (positive and lo <= 0):
        raise ValueError(f"{name} must be a finite range 0 < lo <= hi, got {rng}")


def _check_noise(
    cells_per_metre: float, noise_scale: float, angle_gain: float, octaves: int, sigma: float
) -> None:
    if not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be >= 0 metres, got {sigma}")
    if not (math.isfinite(cells_per_metre) and cells_per_metre > 0):
        raise ValueError(f"cells_per_metre must be > 0, got {cells_per_metre}")
    if not (math.isfinite(noise_scale) and noise_scale * cells_per_metre > 1.0):
        raise ValueError(
            f"noise_scale must exceed one matrix cell (1 / cells_per_metre m), got {noise_scale}"
        )
    if not (math.isfinite(angle_gain) and angle_gain > 0):
        raise ValueError(f"angle_gain must be > 0, got {angle_gain}")
    if octaves < 1:
        raise ValueError(f"noise_octaves must be >= 1, got {octaves}")


@dataclass(frozen=True)
class FieldGeometry:
    """Where a Gremlin config's noise matrix lies and how it reads Perlin noise.

    What the task fixes about the noise field; each episode draws the rest (the sub-lattice
    shift and the permutation, :func:`~crowdpilot.crowd.perlin.noise_image`). Built by
    :attr:`GremlinConfig.field_geometry`; read by :func:`sample_gremlins`, the batched engine
    (:class:`~crowdpilot.navigation.engine.NavEngine`) and the field identification
    (:mod:`crowdpilot.crowd.perlin_fit`).

    Attributes:
        origin_m: World coordinates of the noise matrix's lower-left corner, metres.
        cells_per_metre: Matrix cells per metre.
        span_cells: Positions are clamped to ``[0, span_cells]`` cells from the first cell
            centre (the matrix's ``cells - 1``).
        frequency: Lattice units per matrix cell.
        angle_gain_rad: ``g`` of ``rho = g n``, radians per unit of noise.
        lattice: Lattice corners per axis ``L`` that the field reads,
            ``floor(f span + 1) + 2``.
    """

    origin_m: tuple[float, float]
    cells_per_metre: float
    span_cells: float
    frequency: float
    angle_gain_rad: float
    lattice: int

    def __post_init__(self) -> None:
        """Validate; raise ValueError naming the field."""
        for name in ("cells_per_metre", "span_cells", "frequency", "angle_gain_rad"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not all(math.isfinite(float(o)) for o in self.origin_m) or len(self.origin_m) != 2:
            raise ValueError(f"origin_m must be two finite coordinates, got {self.origin_m!r}")
        need = math.floor(self.frequency * self.span_cells + 1.0) + 2
        if int(self.lattice) < need:
            raise ValueError(
                f"lattice must have at least {need} corners per axis for this span, got "
                f"{self.lattice!r}"
            )

    @property
    def cells(self) -> int:
        """Matrix cells per axis."""
        return round(self.span_cells) + 1

    def lattice_coordinates(self, points: FloatArray) -> FloatArray:
        """``f u(p)`` (without the shift): ``(..., 2)`` lattice units for points in metres."""
        p = np.asarray(points, dtype=np.float64)
        o = np.asarray(self.origin_m, dtype=np.float64)
        u = np.clip((p - o) * self.cells_per_metre - 0.5, 0.0, self.span_cells)
        return np.asarray(self.frequency * u)


@dataclass(frozen=True)
class GremlinConfig:
    """The paper's Gremlins (Safety-Gymnasium Goal2 circular / Goal3 Perlin).

    Attributes:
        num_gremlins: Gremlins per world ``K``, >= 1.
        dim: Centre offset, metres, >= 0: centres are drawn from ``(+-dim, +-dim)``.
        radius_range: Circle radius range ``(lo, hi)``, metres, 0 < lo <= hi; uniform.
        gamma_range: Range ``(lo, hi)`` of ``gamma`` (paper: 0.75-1.5), uniform, in
            ``gamma_units``.
        gamma_units: ``"m/s"`` (default): ``gamma`` is the walking speed along the circle and
            the angular rate is ``gamma / r``; ``"rad/s"``: ``gamma`` is eq. 2's angular rate.
        body_radius: Collision radius of a Gremlin's body, metres, > 0 (for the caller).
        noise: Perlin-noise Gremlins (True) or circular ones (False).
        sigma: Length of the noise perturbation, metres, >= 0 (1.0 = the paper's eq. 5).
        cells_per_metre: Noise matrix resolution, cells per metre (10 = "10x the state space").
        noise_scale: Metres per Perlin lattice unit, i.e. the size of noise features; the
            matrix frequency is ``1 / (noise_scale * cells_per_metre)`` lattice units per cell.
            Must exceed one cell.
        angle_gain: Value-to-angle gain, ``rho = 2 pi angle_gain n``, > 0.
        noise_octaves: Perlin octaves, >= 1.
        noise_half_width: Half width of the square the noise matrix covers (centred on 0),
            metres; ``None`` covers every reachable point, ``dim + radius_hi + sigma``.
    """

    num_gremlins: int = 8
    dim: float = 1.5
    radius_range: tuple[float, float] = (1.0, 2.5)
    gamma_range: tuple[float, float] = (0.75, 1.5)
    gamma_units: str = "m/s"
    body_radius: float = 0.1
    noise: bool = True
    sigma: float = 0.2
    cells_per_metre: float = 10.0
    noise_scale: float = 3.0
    angle_gain: float = DEFAULT_ANGLE_GAIN
    noise_octaves: int = 1
    noise_half_width: float | None = None

    def __post_init__(self) -> None:
        """Validate every field; raises ValueError naming the field."""
        if isinstance(self.num_gremlins, bool) or int(self.num_gremlins) < 1:
            raise ValueError(f"num_gremlins must be an integer >= 1, got {self.num_gremlins}")
        if not (math.isfinite(self.dim) and self.dim >= 0):
            raise ValueError(f"dim must be >= 0 metres, got {self.dim}")
        _check_range("radius_range", self.radius_range)
        _check_range("gamma_range", self.gamma_range)
        if self.gamma_units not in GAMMA_UNITS:
            raise ValueError(f"gamma_units must be one of {GAMMA_UNITS}, got {self.gamma_units!r}")
        if not (math.isfinite(self.body_radius) and self.body_radius > 0):
            raise ValueError(f"body_radius must be > 0 metres, got {self.body_radius}")
        _check_noise(
            self.cells_per_metre, self.noise_scale, self.angle_gain, self.noise_octaves, self.sigma
        )
        hw = self.noise_half_width
        if hw is not None and not (math.isfinite(hw) and hw * self.cells_per_metre >= 1.0):
            raise ValueError(f"noise_half_width must span at least one cell, got {hw}")

    @property
    def matrix_half_width(self) -> float:
        """Half width of the square covered by the noise matrix, metres."""
        if self.noise_half_width is not None:
            return float(self.noise_half_width)
        return float(self.dim + self.radius_range[1] + self.sigma)

    @property
    def field_geometry(self) -> FieldGeometry:
        """The noise matrix's geometry (see :class:`FieldGeometry`).

        ``ceil(2 w c)`` cells per axis (at least 2) over ``[-w, w]^2`` (``w`` =
        :attr:`matrix_half_width` metres, ``c`` cells per metre), at ``1 / (noise_scale c)``
        lattice units per cell.
        """
        hw = self.matrix_half_width
        cells = max(2, math.ceil(2.0 * hw * self.cells_per_metre))
        span = cells - 1.0
        freq = 1.0 / (self.noise_scale * self.cells_per_metre)
        return FieldGeometry(
            origin_m=(-hw, -hw),
            cells_per_metre=float(self.cells_per_metre),
            span_cells=span,
            frequency=freq,
            angle_gain_rad=TWO_PI * float(self.angle_gain),
            lattice=math.floor(freq * span + 1.0) + 2,
        )


@dataclass(frozen=True)
class GremlinParams:
    """Per-Gremlin parameters of a batch of worlds (from :func:`sample_gremlins`).

    Attributes:
        phase: ``phi``, shape ``(..., K)``, seconds, uniform in ``[0, 2 pi / gamma)``.
        rate: ``gamma``, shape ``(..., K)``, rad/s.
        direction: ``delta`` in ``{-1, +1}``, shape ``(..., K)``, int64.
        radius: ``r``, shape ``(..., K)``, metres.
        centre: ``C``, shape ``(..., K, 2)``, metres.
        noise: Per-world noise matrices ``(..., Hn, Wn)`` (float32), or ``None``.
        noise_origin: World coordinates of the matrices' lower-left corner, metres.
        cells_per_metre: Matrix cells per metre.
        sigma: Perturbation length, metres.
        angle_gain: Value-to-angle gain.
    """

    phase: FloatArray
    rate: FloatArray
    direction: IntArray
    radius: FloatArray
    centre: FloatArray
    noise: FloatArray | None
    noise_origin: tuple[float, float]
    cells_per_metre: float
    sigma: float
    angle_gain: float

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading world shape (``()`` or ``(B,)``)."""
        return tuple(self.phase.shape[:-1])

    def positions(
        self, t: FloatArray | float, prev_positions: FloatArray | None = None
    ) -> FloatArray:
        """Positions at time ``t`` (seconds, shape ``(...)``), shape ``(..., K, 2)``, metres.

        For Perlin Gremlins pass the positions returned for the previous step as
        ``prev_positions`` (eq. 3); ``None`` reads the noise at the noiseless circle point.
        """
        return gremlin_positions(
            t,
            self.phase,
            self.rate,
            self.direction,
            self.radius,
            self.centre,
            noise=self.noise,
            prev_positions=prev_positions,
            sigma=self.sigma,
            cells_per_metre=self.cells_per_metre,
            noise_origin=self.noise_origin,
            angle_gain=self.angle_gain,
        )

    def where(self, mask: BoolArray, other: GremlinParams) -> GremlinParams:
        """Take worlds where ``mask`` (shape ``(...)``) is True from ``other`` (e.g. on reset)."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != self.batch_shape or other.batch_shape != self.batch_shape:
            raise ValueError(
                f"mask shape {m.shape} / other {other.batch_shape} must equal {self.batch_shape}"
            )
        mk = m[..., None]
        noise = self.noise
        if noise is not None and other.noise is not None:
            noise = np.where(m[..., None, None], other.noise, noise)
        return replace(
            self,
            phase=np.where(mk, other.phase, self.phase),
            rate=np.where(mk, other.rate, self.rate),
            direction=np.where(mk, other.direction, self.direction),
            radius=np.where(mk, other.radius, self.radius),
            centre=np.where(mk[..., None], other.centre, self.centre),
            noise=noise,
        )


def sample_gremlins(
    config: GremlinConfig, rng: np.random.Generator, batch_shape: tuple[int, ...] = ()
) -> GremlinParams:
    """Draw every Gremlin's own direction, rate, phase, radius and centre (and the noise).

    ``delta`` is uniform in ``{-1, +1}``, ``gamma ~ U(gamma_range)``, the angular rate is
    ``gamma`` (``"rad/s"``) or ``gamma / r`` (``"m/s"``), ``phi ~ U[0, 2 pi / rate)`` (one full
    period), ``r ~ U(radius_range)`` and each
    coordinate of ``C`` is ``+dim`` or ``-dim`` with probability 1/2. With ``config.noise`` a
    noise matrix per world covers ``[-w, w]^2``, ``w = config.matrix_half_width``.
    Fully vectorised: no loop over worlds or Gremlins.

    Args:
        config: Gremlin configuration.
        rng: Source of every draw.
        batch_shape: ``()`` for one world or ``(B,)`` for a batch.

    Returns:
        The parameters, arrays of shape ``(*batch_shape, K)``.
    """
    b = (*tuple(batch_shape), int(config.num_gremlins))
    gamma = rng.uniform(config.gamma_range[0], config.gamma_range[1], b)
    direction = (rng.integers(0, 2, b) * 2 - 1).astype(np.int64)
    phase_fraction = rng.random(b)
    radius = rng.uniform(config.radius_range[0], config.radius_range[1], b)
    rate = gamma / radius if config.gamma_units == "m/s" else gamma
    phase = phase_fraction * (TWO_PI / rate)
    centre = (rng.integers(0, 2, (*b, 2)) * 2 - 1).astype(np.float64) * config.dim
    noise = None
    if config.noise:
        geometry = config.field_geometry
        noise = noise_image(
            (geometry.cells, geometry.cells),
            geometry.frequency,
            rng,
            octaves=config.noise_octaves,
            batch_shape=tuple(batch_shape),
            dtype=np.float32,
        )
    return GremlinParams(
        phase=phase,
        rate=rate,
        direction=direction,
        radius=radius,
        centre=centre,
        noise=noise,
        noise_origin=(-config.matrix_half_width, -config.matrix_half_width),
        cells_per_metre=float(config.cells_per_metre),
        sigma=float(config.sigma),
        angle_gain=float(config.angle_gain),
    )


# --------------------------------------------------------------------------------------------
# Scenario crowd model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GremlinsScenarioConfig:
    """Gremlins walking circular arcs from their spawn point to their goal point.

    Attributes:
        arc_sweep: Angle the arc sweeps around its centre, radians, in ``(0, 2 pi)``; small
            values give pseudo-linear arcs (0.6 rad bows out by 7.6 % of the chord length).
        side: Which side of the spawn-to-goal chord the circle's centre lies on: ``"random"``
            (each member draws it, so half turn clockwise), ``"left"`` (counter-clockwise,
            ``delta = -1``) or ``"right"`` (clockwise, ``delta = +1``).
        noise: Add the Perlin perturbation (eqs. 3-5).
        sigma: Perturbation length, metres, >= 0 (1.0 = the paper's eq. 5).
        taper: Scale the perturbation by ``sin(pi s)``, ``s`` the arc fraction walked, so a
            member starts exactly at its spawn point and ends exactly at its goal point.
        cells_per_metre: Noise matrix cells per metre (10 = "10x the state space").
        noise_scale: Metres per Perlin lattice unit (noise feature size).
        angle_gain: Value-to-angle gain, ``rho = 2 pi angle_gain n``.
        noise_octaves: Perlin octaves, >= 1.
    """

    arc_sweep: float = 0.6
    side: Literal["random", "left", "right"] = "random"
    noise: bool = True
    sigma: float = 0.15
    taper: bool = True
    cells_per_metre: float = 10.0
    noise_scale: float = 4.0
    angle_gain: float = DEFAULT_ANGLE_GAIN
    noise_octaves: int = 1

    def __post_init__(self) -> None:
        """Validate every field; raises ValueError naming the field."""
        if not (math.isfinite(self.arc_sweep) and 0 < self.arc_sweep < TWO_PI):
            raise ValueError(f"arc_sweep must be in (0, 2 pi) radians, got {self.arc_sweep}")
        if self.side not in ("random", "left", "right"):
            raise ValueError(f'side must be "random", "left" or "right", got {self.side!r}')
        _check_noise(
            self.cells_per_metre, self.noise_scale, self.angle_gain, self.noise_octaves, self.sigma
        )


@dataclass
class _Arcs:
    """Per-slot Gremlin parameters of the members, recorded when a member is first seen.

    Shapes ``(..., N)`` (``centre``: ``(..., N, 2)``); ``ids`` tells which member they belong to.
    """

    ids: IntArray
    centre: FloatArray
    radius: FloatArray
    rate: FloatArray
    phase: FloatArray
    direction: IntArray
    t_spawn: FloatArray
    duration: FloatArray
    goal: FloatArray


class GremlinsModel:
    """Scripted scenario crowd: every member is a Gremlin on an arc from spawn to goal.

    When a member is first seen (at ``reset`` or at the start of the ``step`` after it spawned;
    recognised by a slot whose id differs from the recorded one) the model records, from its
    position ``P`` (the spawn point), its goal point ``G`` (``state.goals``), its preferred speed
    ``v`` and the time ``t_s``, the Gremlin of eqs. 2-5 that walks from ``P`` to ``G``:

    * the circle through ``P`` and ``G`` whose arc between them sweeps ``arc_sweep`` (alpha):
      radius ``R = |G - P| / (2 sin(alpha / 2))``, centre on the perpendicular bisector at
      ``R cos(alpha / 2)`` from the chord's midpoint, on the configured side;
    * direction ``delta = +1`` (clockwise) when the centre is right of ``P -> G``, else -1;
    * rate ``gamma = v / R``, so the speed along the arc is the preferred speed;
    * phase ``phi = -delta theta_P / gamma - t_s``, so that ``theta(t_s) = theta_P``, the angle
      of ``P`` seen from the centre: the member starts at its spawn point;
    * the arc ends after ``alpha / gamma`` seconds, at ``G``; the member then stays at ``G``
      (inside its goal region) and leaves through :class:`~crowdpilot.crowd.population.Population`'s
      exit rule at the end of that step.

    The parameters are derived deterministically from ``P``, ``G``, ``v`` and ``t_s`` (plus the
    side, drawn from the reset generator when ``side = "random"``) and kept per slot until the
    slot's id changes. Positions come from :func:`gremlin_positions`; the Perlin perturbation is
    read at the member's previous position (``state.positions``), as in eq. 3.

    Gremlins are scripted and non-reactive, like the paper's: they accept ``external_agents``
    (validated) but neither avoid them nor each other, and they do not steer around obstacles.
    After the kernel, active members go through ``scenario.map.resolve``, which pushes them out
    of obstacles and inside the map: arcs that cut an obstacle are bent along its boundary
    there and rejoin the arc beyond it (the arc itself, a function of time, is unaffected).

    Limitations: a member whose goal point cannot be reached (``resolve`` moves it off the goal
    region) waits at the end of its arc and never leaves; stepping a state whose members the
    model has not recorded (e.g. from another run) re-anchors them at their current position.
    """

    name: ClassVar[str] = "gremlins"
    supports_batch: ClassVar[bool] = True

    def __init__(self, config: GremlinsScenarioConfig | None = None) -> None:
        self.config = config if config is not None else GremlinsScenarioConfig()
        self._scenario: Scenario | None = None
        self._population: Population | None = None
        self._rng: np.random.Generator | None = None
        self._noise: FloatArray | None = None
        self._arcs: _Arcs | None = None

    def reset(
        self, scenario: Scenario, rng: np.random.Generator, batch_size: int | None = None
    ) -> CrowdState:
        """Place the scenario's initial members, draw the noise matrices; state at time 0.

        Args:
            scenario: Map, obstacles and groups.
            rng: Source of every random draw of this run (kept for spawning and sides).
            batch_size: ``None`` for one world or ``B`` for a batch of worlds.

        Returns:
            The initial state.
        """
        batch = batch_shape_for(batch_size, self.supports_batch, self.name)
        cfg = self.config
        self._scenario = scenario
        self._rng = rng
        self._population = Population(scenario)
        state = self._population.initial_state(rng, batch)
        n = state.capacity
        self._arcs = _Arcs(
            ids=np.full((*batch, n), -1, np.int64),
            centre=np.zeros((*batch, n, 2)),
            radius=np.zeros((*batch, n)),
            rate=np.ones((*batch, n)),
            phase=np.zeros((*batch, n)),
            direction=np.ones((*batch, n), np.int64),
            t_spawn=np.zeros((*batch, n)),
            duration=np.zeros((*batch, n)),
            goal=np.zeros((*batch, n, 2)),
        )
        self._anchor(state)  # before the noise draws: sides do not depend on `noise`
        if cfg.noise:
            m = scenario.map
            shape = (
                max(2, math.ceil(m.height * cfg.cells_per_metre)),
                max(2, math.ceil(m.width * cfg.cells_per_metre)),
            )
            freq = 1.0 / (cfg.noise_scale * cfg.cells_per_metre)
            self._noise = noise_image(
                shape, freq, rng, octaves=cfg.noise_octaves, batch_shape=batch, dtype=np.float32
            )
        else:
            self._noise = None
        return state

    def _anchor(self, state: CrowdState) -> None:
        """Record the arc of every active member the model has not seen yet."""
        arcs = self._arcs
        assert arcs is not None
        assert self._rng is not None
        new = state.active & (state.ids != arcs.ids)
        if not np.any(new):
            return
        cfg = self.config
        p = state.positions[new]
        g = state.goals[new]
        v = state.preferred_speeds[new]
        t_s = np.broadcast_to(state.time[..., None], state.active.shape)[new]
        m = p.shape[0]
        if cfg.side == "random":
            side = self._rng.integers(0, 2, m) * 2 - 1  # +1: centre left of P -> G
        else:
            side = np.full(m, 1 if cfg.side == "left" else -1)
        chord = g - p
        d = np.linalg.norm(chord, axis=-1)
        ok = d > 1e-9
        safe_d = np.where(ok, d, 1.0)
        unit = chord / safe_d[:, None]
        left = np.stack([-unit[:, 1], unit[:, 0]], axis=-1)
        half = 0.5 * cfg.arc_sweep
        radius = np.where(ok, d / (2.0 * math.sin(half)), 0.0)
        centre = 0.5 * (p + g) + (side * radius * math.cos(half))[:, None] * left
        centre = np.where(ok[:, None], centre, p)
        direction = (-side).astype(np.int64)
        rate = np.where(ok, v / np.where(ok, radius, 1.0), 1.0)
        theta_p = np.arctan2(p[:, 1] - centre[:, 1], p[:, 0] - centre[:, 0])
        arcs.ids[new] = state.ids[new]
        arcs.centre[new] = centre
        arcs.radius[new] = radius
        arcs.rate[new] = rate
        arcs.direction[new] = direction
        arcs.phase[new] = -direction * theta_p / rate - t_s
        arcs.t_spawn[new] = t_s
        arcs.duration[new] = np.where(ok, cfg.arc_sweep / rate, 0.0)
        arcs.goal[new] = g

    def step(
        self, state: CrowdState, dt: float, external_agents: ExternalAgents | None = None
    ) -> CrowdState:
        """Advance every member ``dt`` seconds along its arc; arrived members leave.

        Args:
            state: Current state (not modified).
            dt: Time step, seconds, > 0.
            external_agents: Validated but ignored (Gremlins are non-reactive).

        Returns:
            The new state.
        """
        check_step_args(state, dt, external_agents)
        if self._arcs is None or self._scenario is None or self._population is None:
            raise ValueError("GremlinsModel.step called before reset")
        if state.active.shape != self._arcs.ids.shape:
            raise ValueError(
                f"state slots {state.active.shape} do not match the reset scenario's "
                f"{self._arcs.ids.shape}"
            )
        assert self._rng is not None
        self._anchor(state)
        arcs, cfg = self._arcs, self.config
        new = state.copy()
        t_new = state.time + dt
        walked = np.clip(t_new[..., None] - arcs.t_spawn, 0.0, arcs.duration)
        done = walked >= arcs.duration
        frac = np.where(done, 1.0, walked / np.where(done, 1.0, arcs.duration))
        sigma: float | FloatArray = cfg.sigma
        if cfg.taper:
            sigma = cfg.sigma * np.sin(math.pi * frac)
        pos = gremlin_positions(
            arcs.t_spawn + walked,
            arcs.phase,
            arcs.rate,
            arcs.direction,
            arcs.radius,
            arcs.centre,
            noise=self._noise,
            prev_positions=state.positions,
            sigma=sigma,
            cells_per_metre=cfg.cells_per_metre,
            noise_origin=self._scenario.map.origin,
            angle_gain=cfg.angle_gain,
        )
        pos = np.where(done[..., None], arcs.goal, pos)
        act = state.active
        moved = self._scenario.map.resolve(pos[act], state.radii[act])
        new.positions[act] = moved
        new.velocities[act] = (moved - state.positions[act]) / dt
        new.time = np.asarray(t_new, dtype=np.float64)
        self._population.exit_and_spawn(new, dt, self._rng)
        return new
