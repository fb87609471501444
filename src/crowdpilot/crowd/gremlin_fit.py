"""Online identification of the Gremlins' circles (eq. 2) from their observed positions.

Design:
    A Gremlin of :mod:`crowdpilot.crowd.gremlins` is at ``c + r u(a + omega t) + sigma v(t)``:
    a point on a circle of centre ``c``, radius ``r``, phase ``a`` and angular rate ``omega``
    (``u(theta) = (cos theta, sin theta)``), plus the Perlin offset ``sigma v(t)`` with
    ``|v| = 1`` whose direction the episode's noise field sets and that cannot be predicted
    far ahead (measured in docs/results.md). What the task's definition tells an observer is
    the structure: ``c`` is one of ``(+-dim, +-dim)``, ``r`` and the speed (``|omega| r`` with
    ``gamma`` in m/s, ``|omega|`` in rad/s) lie in known ranges, and ``|offset| = sigma``.

    :class:`CircleIdentifier` keeps each world's last ``window`` observed positions (reset when
    a world's episode restarts) and, for each of the four centres, fits ``(r, a, omega)`` to
    them by Gauss-Newton on the residual ``|p_k - c - r u(a + omega t_k)| - sigma`` (for
    ``sigma = 0`` the 2-D residual ``p_k - c - r u``), started from a least-squares line
    through the unwrapped angles. The centre with the smallest RMS residual among the fits
    whose radius and speed are in range wins. On noise-free circles (Goal2) or with the offset
    of exactly ``sigma`` (Goal3) the residual of the true parameters is zero, so the fit is
    exact once the history disambiguates the centre (docs/planner.md, 32 Goal3 worlds: the
    circle point 1 s ahead exact for 83 % of the Gremlins after 0.32 s of history, 96 % after
    1 s, 98 % after 2 s; the others are local minima or wrong centres).

    Refits are warm (``exact_tolerance``): once a world has 1 s of history, a Gremlin whose
    last fit still matches its present history within 1e-6 m RMS keeps it, and so do its
    centres that fitted 0.1 m or worse; every world is refitted from scratch each 25
    observations. On Goal3 with 80 Gremlins (16 worlds, 150 steps) that made the fits 3.4
    times faster with the same best centre everywhere and predictions of the exact fits
    within 0.02 mm of a refit's; 0.03 % of the (Gremlin, centre) plausibility flags differed,
    mostly where a refit of the true centre came out just outside the speed range.

Shapes: ``B`` worlds, ``N`` Gremlins, ``K`` = ``window`` samples, ``T`` query times.
Everything is numpy over ``(K, B, N)``; no per-Gremlin Python loop; the fit kernel runs its worlds
in parallel (``numba.prange``; results do not depend on the thread count).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from crowdpilot.crowd.state import FloatArray, IntArray


class CircleIdentifier:
    """Fits every Gremlin's circle (eq. 2) to its recent positions; predicts circle points.

    Args:
        num_envs: Worlds ``B``.
        num_gremlins: Gremlins per world ``N``.
        dim: Centres are ``(+-dim, +-dim)``, metres.
        radius_range: Circle radius range, metres.
        speed_range: Range of ``gamma``: metres/s along the circle (``gamma_units="m/s"``) or
            the angular rate in rad/s (``"rad/s"``).
        gamma_units: ``"m/s"`` or ``"rad/s"``.
        sigma: Length of the Perlin offset, metres (0 for Goal2's plain circles).
        window: Positions kept per world (the fit's history), env steps.
        iterations: Gauss-Newton iterations per start.
        starts: Extra starting rates per centre (spread over the speed range), besides the
            angle regression's.
        smooth: Weight of the smoothness residuals ``smooth * (d_k - d_(k-1))`` (the offset
            ``d`` of consecutive samples, which the Perlin field turns slowly except where it
            flickers), used while a history has fewer than ``smooth_samples`` samples: with
            few samples every centre fits the radial residuals exactly, and smoothness says
            which circle moves like the Gremlin. 0 disables it.
        smooth_samples: History length below which the smoothness residuals are used.
        exact_tolerance: Warm start, metres: a Gremlin whose last fit still matches the
            present history within this RMS residual keeps it without a refit, and so do its
            other centres whose last RMS was at least ``stale_rms`` metres (they are refitted
            anyway after ``refit_every`` observations). Exact fits (Goal2, and Goal3's
            offsets of exactly ``sigma``) have residuals near 1e-9 m, so the fits are those of
            a refit to within that; most Gremlins are exact after 1 s of history (module
            docstring), which makes a fit about N times cheaper. 0 refits everything.
        stale_rms: See ``exact_tolerance``, metres.
        refit_every: Observations after which a world is refitted from scratch.
        warm_history: Least history (samples) of a world whose fits are kept: a short one
            fits several circles exactly (0.3 s of history still leaves 17 % of Goal3's
            Gremlins ambiguous, docs/planner.md).
    """

    def __init__(
        self,
        num_envs: int,
        num_gremlins: int,
        dim: float = 1.5,
        radius_range: tuple[float, float] = (1.0, 2.5),
        speed_range: tuple[float, float] = (0.75, 1.5),
        gamma_units: str = "m/s",
        sigma: float = 0.2,
        window: int = 75,
        iterations: int = 12,
        starts: int = 4,
        smooth: float = 0.5,
        smooth_samples: int = 3,
        exact_tolerance: float = 1e-6,
        stale_rms: float = 0.1,
        refit_every: int = 25,
        warm_history: int = 25,
    ) -> None:
        if num_envs < 1 or num_gremlins < 0:
            raise ValueError(
                f"need num_envs >= 1 and num_gremlins >= 0, got {num_envs}, {num_gremlins}"
            )
        if window < 2:
            raise ValueError(f"window must be >= 2 samples, got {window}")
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"sigma must be a finite length >= 0 metres, got {sigma!r}")
        if gamma_units not in ("m/s", "rad/s"):
            raise ValueError(f"gamma_units must be 'm/s' or 'rad/s', got {gamma_units!r}")
        self.centres = np.array([[dim, dim], [dim, -dim], [-dim, dim], [-dim, -dim]], float)
        self.radius_range = (float(radius_range[0]), float(radius_range[1]))
        self.speed_range = (float(speed_range[0]), float(speed_range[1]))
        self.gamma_units = gamma_units
        self.sigma = float(sigma)
        self.window = int(window)
        self.iterations = int(iterations)
        self.starts = int(starts)
        if not (math.isfinite(smooth) and smooth >= 0):
            raise ValueError(f"smooth must be a finite weight >= 0, got {smooth!r}")
        self.smooth = float(smooth)
        self.smooth_samples = int(smooth_samples)
        for name, v in (("exact_tolerance", exact_tolerance), ("stale_rms", stale_rms)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite length >= 0 metres, got {v!r}")
        if refit_every < 1:
            raise ValueError(f"refit_every must be >= 1 observation, got {refit_every!r}")
        if warm_history < max(2, smooth_samples):
            raise ValueError(
                f"warm_history must be >= max(2, smooth_samples) samples, got {warm_history!r}"
            )
        self.warm_history = int(warm_history)
        self.exact_tolerance = float(exact_tolerance)
        self.stale_rms = float(stale_rms)
        self.refit_every = int(refit_every)
        # observations since each world's last fit from scratch (a large number: none yet)
        self._since_full = np.full(num_envs, np.iinfo(np.int64).max // 2, dtype=np.int64)
        #: Fraction of the last fit's (Gremlin, centre) fits kept without a refit.
        self.kept_fraction = 0.0
        self.positions = np.zeros((window, num_envs, num_gremlins, 2))
        self.times = np.zeros((window, num_envs))
        self.count = np.zeros(num_envs, dtype=np.int64)
        self._version = 0
        self._fits: tuple[int, FloatArray, FloatArray] | None = None
        #: Circles known from elsewhere (:meth:`set_known_circles`): found ``(B, N)`` bool,
        #: centre index ``(B, N)`` and parameters ``(B, N, 3)``.
        self.known: tuple[np.ndarray, IntArray, FloatArray] | None = None
        self._raw: tuple[FloatArray, FloatArray] | None = None

    @classmethod
    def for_task(
        cls,
        config: Any,
        num_envs: int,
        num_gremlins: int,
        **options: Any,
    ) -> CircleIdentifier:
        """An identifier for a navigation task's Gremlins.

        Reads the ``gremlin_*`` options of ``config`` (a
        :class:`~crowdpilot.navigation.config.NavConfig`); sigma is 0 unless the task's
        pedestrians are ``"perlin"``. ``options`` are the remaining constructor arguments
        (``window``, ``smooth``, ...).
        """
        sigma = float(config.gremlin_sigma) if config.pedestrians == "perlin" else 0.0
        return cls(
            num_envs,
            num_gremlins,
            float(config.gremlin_dim),
            tuple(config.gremlin_radius_range),
            tuple(config.gremlin_gamma_range),
            str(config.gremlin_gamma_units),
            sigma,
            **options,
        )

    def reset(self, worlds: np.ndarray) -> None:
        """Forget the history of ``worlds`` (bool ``(B,)``), e.g. at an episode's start."""
        worlds = np.asarray(worlds, dtype=bool)
        if worlds.any():
            if self.known is not None:
                self.known[0][worlds] = False
            self.count[worlds] = 0
            self._since_full[worlds] = np.iinfo(np.int64).max // 2  # the last fit is stale
            self._version += 1

    def observe(
        self, positions: FloatArray, times: FloatArray, worlds: np.ndarray | None = None
    ) -> None:
        """Add one observation: ``positions`` ``(B, N, 2)`` metres at ``times`` ``(B,)`` s.

        With ``worlds`` (bool ``(B,)``) only those worlds' histories take it.
        """
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != self.positions.shape[1:]:
            raise ValueError(f"positions must be {self.positions.shape[1:]}, got {pos.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("Gremlin positions contain NaN or inf")
        t = np.broadcast_to(np.asarray(times, dtype=np.float64), self.times.shape[1:])
        w: slice | np.ndarray = slice(None) if worlds is None else np.asarray(worlds, bool)
        self.positions[:, w] = np.roll(self.positions[:, w], -1, axis=0)
        self.times[:, w] = np.roll(self.times[:, w], -1, axis=0)
        self.positions[-1, w] = pos[w]
        self.times[-1, w] = t[w]
        self.count[w] = np.minimum(self.count[w] + 1, self.window)
        self._since_full[w] += 1
        self._version += 1

    def fit(self) -> tuple[IntArray, FloatArray, FloatArray]:
        """The best centre's fit: index, parameters and residual.

        Returns centre index ``(B, N)``, parameters ``(B, N, 3)`` = ``(r, a, omega)`` (metres,
        radians, rad/s; ``theta(t) = a + omega t``) and RMS residual ``(B, N)`` metres.

        Worlds with fewer than two observations get a zero rate (a standing Gremlin).
        """
        rms_c, params_c = self.fit_all()
        best = rms_c.argmin(-1)
        params = np.take_along_axis(params_c, best[..., None, None], -2)[..., 0, :]
        return best, params, np.take_along_axis(rms_c, best[..., None], -1)[..., 0]

    def fit_all(self) -> tuple[FloatArray, FloatArray]:
        """The fit for each of the four centres.

        Returns RMS residuals ``(B, N, 4)`` metres (plus 10 where the radius or speed is out
        of range) and parameters ``(B, N, 4, 3)``, read-only: they are kept until the next
        :meth:`observe` or :meth:`reset`, so asking again costs nothing (the cache knows the
        history only: change no fit setting such as ``sigma`` or ``smooth`` after a fit).
        Fits still exact are kept rather than refitted (``exact_tolerance``).
        """
        if self._fits is not None and self._fits[0] == self._version:
            return self._fits[1], self._fits[2]
        k_all = self.window
        first = k_all - np.maximum(self.count, 1)
        speeds = np.linspace(self.speed_range[0], self.speed_range[1], self.starts)
        lo = np.array([self.radius_range[0] - 0.1, self.speed_range[0] - 0.1])
        hi = np.array([self.radius_range[1] + 0.1, self.speed_range[1] + 0.1])
        shape = (self.count.shape[0], self.positions.shape[2], self.centres.shape[0])
        if self._raw is None or self._raw[0].shape != shape or self.exact_tolerance <= 0:
            warm = np.zeros(shape[0], dtype=bool)
            prev_rms, prev_par = np.zeros(shape), np.zeros((*shape, 3))
        else:  # the last fit (its zeroed rates are of short histories, never warm)
            prev_rms, prev_par = self._raw
            # a short history fits several circles exactly: only long ones are kept
            warm = (self._since_full < self.refit_every) & (self.count >= self.warm_history)
        rms, params, kept = _fit_circles(
            self.positions, self.times, first, self.centres, self.sigma, speeds,
            self.gamma_units == "m/s", self.iterations, lo, hi, self.smooth,
            self.smooth_samples, warm, prev_rms, prev_par, self.exact_tolerance,
            self.stale_rms,
        )  # fmt: skip
        self._since_full[~warm] = 0
        self.kept_fraction = float(kept.mean()) if kept.size else 0.0
        params[self.count < 2, :, :, 2] = 0.0
        self._raw = (rms, params)  # the warm start's, without the known circles
        if self.known is not None and self.known[0].any():
            rms, params = rms.copy(), params.copy()
            found, centre, par = self.known
            # a known circle: its centre fits exactly, no other centre is plausible
            rms[found] = 10.0
            b, n = np.nonzero(found)
            rms[b, n, centre[b, n]] = 0.0
            params[b, n, centre[b, n]] = par[b, n]
        rms.flags.writeable = False
        params.flags.writeable = False
        self._fits = (self._version, rms, params)
        return rms, params

    def field_samples(
        self, tolerance: float, min_history: int = 5
    ) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """Samples of the Perlin offset field (eq. 3) from the history of the exact fits.

        For every Gremlin whose best fit's RMS residual is below ``tolerance`` metres over a
        history of at least ``min_history`` samples (a short one fits wrong circles too), each
        pair of consecutive samples ``(p_(k-1), p_k)`` gives the field's angle at ``p_(k-1)``:
        the direction of ``p_k`` minus its circle point (see
        :mod:`crowdpilot.crowd.offset_field`). Returns points ``(B, M, 2)`` metres, angles
        ``(B, M)`` radians and which are valid ``(B, M)``, ``M = (window - 1) N``.
        """
        best, x, rms = self.fit()
        c = self.centres[best]  # (B, N, 2)
        the = x[None, :, :, 1] + x[None, :, :, 2] * self.times[1:, :, None]  # (K-1, B, N)
        off = (
            self.positions[1:]
            - c[None]
            - x[None, :, :, 0, None] * np.stack([np.cos(the), np.sin(the)], -1)
        )
        k = np.arange(1, self.window)[:, None]
        valid = (k - 1 >= self.window - self.count[None]) & (self.count[None] >= min_history)
        valid = valid[..., None] & (rms < tolerance)[None]
        b, n = self.count.shape[0], rms.shape[1]
        pts = np.moveaxis(self.positions[:-1], 0, 1).reshape(b, -1, 2)
        ang = np.moveaxis(np.arctan2(off[..., 1], off[..., 0]), 0, 1).reshape(b, -1)
        return pts, ang, np.moveaxis(valid, 0, 1).reshape(b, (self.window - 1) * n)

    def set_known_circles(self, found: np.ndarray, centre: IntArray, params: FloatArray) -> None:
        """Circles known exactly by other means (e.g. :func:`circles_from_points`).

        ``found`` ``(B, N)`` bool, ``centre`` ``(B, N)`` index into ``centres``, ``params``
        ``(B, N, 3)`` = ``(r, a, omega)``: the fits then report exactly these for the found
        Gremlins (residual 0, their other centres implausible) until the next call or a
        reset of their world. The warm start keeps the history's own fits: the fits run as
        before and are overridden afterwards.
        """
        f = np.asarray(found, dtype=bool)
        shape = self.positions.shape[1:3]
        if f.shape != shape or np.shape(centre) != shape or np.shape(params) != (*shape, 3):
            raise ValueError(
                f"need found and centre {shape} and params {(*shape, 3)}; got {f.shape}, "
                f"{np.shape(centre)}, {np.shape(params)}"
            )
        self.known = (f.copy(), np.asarray(centre, np.int64).copy(), np.array(params, float))
        self._version += 1

    def predict_hypotheses(
        self, times: FloatArray, tolerance: float
    ) -> tuple[FloatArray, np.ndarray]:
        """Circle points of every centre's fit, and which fits are plausible.

        Returns the points at ``times`` ``(B, T)``: ``(B, T, N, 4, 2)`` metres, and which are
        plausible ``(B, N, 4)``: in range with an RMS residual within
        ``tolerance`` metres of the best centre's (the best is always plausible).
        """
        rms_c, x = self.fit_all()
        best = rms_c.min(-1, keepdims=True)
        plausible = (rms_c <= best + tolerance) & (rms_c < 10.0)
        plausible |= rms_c == best
        the = x[:, None, ..., 1] + x[:, None, ..., 2] * np.asarray(times)[..., None, None]
        u = np.stack([np.cos(the), np.sin(the)], -1)
        pts = self.centres[None, None, None] + x[:, None, ..., 0, None] * u
        return np.asarray(pts), plausible

    def predict(self, times: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Fitted circle points and the fits' residuals.

        Returns the points at ``times`` ``(B, T)`` seconds: ``(B, T, N, 2)`` metres, and the
        fits' RMS residuals ``(B, N)`` metres.
        """
        best, x, rms = self.fit()
        c = self.centres[best]  # (B, N, 2)
        the = x[:, None, :, 1] + x[:, None, :, 2] * np.asarray(times)[..., None]
        pts = c[:, None] + x[:, None, :, 0, None] * np.stack([np.cos(the), np.sin(the)], -1)
        return np.asarray(pts), rms


def circles_from_points(
    points: FloatArray,
    times: FloatArray,
    valid: np.ndarray,
    centres: FloatArray,
    radius_range: tuple[float, float],
    speed_range: tuple[float, float],
    gamma_units: str = "m/s",
    tolerance: float = 1e-4,
) -> tuple[np.ndarray, IntArray, FloatArray]:
    """Circles (eq. 2) through exact circle points, in closed form.

    On Goal3 a Gremlin's circle point is its position minus its Perlin offset; once the
    episode's field is identified (:class:`~crowdpilot.crowd.perlin_fit.PerlinLatticeFit`)
    the offset is known, and ``K >= 3`` circle points determine the circle: for the centre
    ``c`` among ``centres`` their distances are all ``r`` and their angles ``a + omega t``.
    A Gremlin is found when exactly one centre fits every point within ``tolerance`` metres
    with radius and speed in range (0.1 of slack, as the iterative fit). The default 0.1 mm
    allows for the identified field's own error (circle points within about 1e-6 m on Goal3);
    over the 0.12-0.24 m that four points 0.04 s apart span, a wrong centre misses by
    centimetres.

    Args:
        points: Circle points ``(K, B, N, 2)`` metres.
        times: Their times ``(K, B)`` seconds.
        valid: Which points are known ``(K, B, N)`` (a Gremlin needs all ``K``).
        centres: Candidate centres ``(C, 2)`` metres.
        radius_range: Radius range, metres.
        speed_range: Range of ``gamma`` in ``gamma_units`` (``"m/s"`` or ``"rad/s"``).
        gamma_units: Units of ``speed_range``.
        tolerance: Largest distance of a point from the fitted circle point, metres.

    Returns:
        Found ``(B, N)`` bool, centre index ``(B, N)`` and ``(r, a, omega)`` ``(B, N, 3)``
        (metres, radians, rad/s; zeros where not found).
    """
    pts = np.asarray(points, dtype=np.float64)
    k = pts.shape[0]
    if k < 3 or pts.ndim != 4 or pts.shape[-1] != 2:
        raise ValueError(f"need circle points (K >= 3, B, N, 2), got {pts.shape}")
    t = np.asarray(times, dtype=np.float64)[:, :, None, None]  # (K, B, 1, 1)
    rel = pts[..., None, :] - np.asarray(centres, dtype=np.float64)  # (K, B, N, C, 2)
    r_k = np.linalg.norm(rel, axis=-1)
    r = r_k.mean(axis=0)
    theta = np.unwrap(np.arctan2(rel[..., 1], rel[..., 0]), axis=0)
    tm = t.mean(axis=0)
    var = ((t - tm) ** 2).sum(axis=0)
    omega = ((t - tm) * (theta - theta.mean(axis=0))).sum(axis=0) / np.maximum(var, 1e-300)
    a = theta.mean(axis=0) - omega * tm
    fit = np.stack([np.cos(a + omega * t), np.sin(a + omega * t)], -1) * r[None, ..., None]
    miss = np.linalg.norm(rel - fit, axis=-1).max(axis=0)  # (B, N, C)
    speed = np.abs(omega) * (r if gamma_units == "m/s" else 1.0)
    ok = (
        (miss < tolerance)
        & (r >= radius_range[0] - 0.1)
        & (r <= radius_range[1] + 0.1)
        & (speed >= speed_range[0] - 0.1)
        & (speed <= speed_range[1] + 0.1)
        & np.all(np.asarray(valid, dtype=bool), axis=0, keepdims=True)[0, ..., None]
    )
    found = ok.sum(axis=-1) == 1
    centre = np.where(found, ok.argmax(axis=-1), 0)
    par = np.stack([r, a, omega], -1)
    params = np.take_along_axis(par, centre[..., None, None], axis=-2)[..., 0, :]
    return found, centre, np.where(found[..., None], params, 0.0)


@numba.njit(cache=True, parallel=True)
def _fit_circles(  # noqa: C901
    positions: FloatArray,
    times: FloatArray,
    first: IntArray,
    centres: FloatArray,
    sigma: float,
    speeds: FloatArray,
    speed_is_mps: bool,
    iterations: int,
    lo: FloatArray,
    hi: FloatArray,
    smooth: float,
    smooth_samples: int,
    warm: np.ndarray,
    prev_rms: FloatArray,
    prev_par: FloatArray,
    exact_tolerance: float,
    stale_rms: float,
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Gauss-Newton fits of ``(r, a, omega)`` for every world, Gremlin and centre.

    ``positions`` ``(K, B, N, 2)`` and ``times`` ``(K, B)``, of which samples ``first[b]:``
    are valid. Each fit starts from the angle regression's rate and from ``speeds`` (with the
    regression's sign) and keeps the lowest RMS residual; out-of-range fits (``lo``/``hi``
    bounds on radius and speed) get 10 m added. Returns ``(B, N, 4)`` RMS,
    ``(B, N, 4, 3)`` parameters and which fits were kept ``(B, N, 4)`` (below).

    Warm worlds (``warm`` ``(B,)``; their previous fits ``prev_rms``, ``prev_par`` are of the
    same episode): a Gremlin whose previous best centre's parameters still fit the present
    window within ``exact_tolerance`` metres RMS keeps them, and its other centres whose
    previous RMS (without the out-of-range 10 m) was at least ``stale_rms`` keep theirs too,
    unrefitted.
    """
    nk, nb, nn = positions.shape[0], positions.shape[1], positions.shape[2]
    nc = centres.shape[0]
    rms_out = np.zeros((nb, nn, nc))
    par_out = np.zeros((nb, nn, nc, 3))
    kept = np.zeros((nb, nn, nc), dtype=np.bool_)
    for b in numba.prange(nb):  # worlds are independent: the result is thread-count free
        theta = np.zeros(nk)
        k0 = first[b]
        m = nk - k0
        keep = np.zeros(nc, dtype=np.bool_)
        lam = smooth if (sigma > 0.0 and m < smooth_samples) else 0.0
        tm = 0.0
        for k in range(k0, nk):
            tm += times[k, b]
        tm /= m
        den = 0.0
        for k in range(k0, nk):
            den += (times[k, b] - tm) ** 2
        den = max(den, 1e-12)
        for q in range(nn):
            keep[:] = False
            if warm[b]:
                cb = 0
                for c in range(1, nc):
                    if prev_rms[b, q, c] < prev_rms[b, q, cb]:
                        cb = c
                now = _window_rms(
                    positions, times, b, q, k0, centres[cb, 0], centres[cb, 1],
                    prev_par[b, q, cb, 0], prev_par[b, q, cb, 1], prev_par[b, q, cb, 2], sigma,
                )  # fmt: skip
                if prev_rms[b, q, cb] < 10.0 and now <= exact_tolerance:
                    for c in range(nc):  # the residual without the out-of-range 10 m
                        raw = prev_rms[b, q, c] - (10.0 if prev_rms[b, q, c] >= 10.0 else 0.0)
                        keep[c] = c == cb or raw >= stale_rms
                    rms_out[b, q, cb] = now
                    for c in range(nc):
                        if keep[c] and c != cb:
                            rms_out[b, q, c] = prev_rms[b, q, c]
                        if keep[c]:
                            for j in range(3):
                                par_out[b, q, c, j] = prev_par[b, q, c, j]
            for c in range(nc):
                kept[b, q, c] = keep[c]
                if keep[c]:
                    continue
                cx, cy = centres[c, 0], centres[c, 1]
                r0 = 0.0
                prev = 0.0
                for k in range(k0, nk):
                    dx = positions[k, b, q, 0] - cx
                    dy = positions[k, b, q, 1] - cy
                    r0 += math.sqrt(dx * dx + dy * dy)
                    th = math.atan2(dy, dx)
                    if k > k0:  # unwrap
                        th += 2.0 * math.pi * round((prev - th) / (2.0 * math.pi))
                    theta[k] = th
                    prev = th
                r0 /= m
                thm = 0.0
                for k in range(k0, nk):
                    thm += theta[k]
                thm /= m
                om_fit = 0.0
                for k in range(k0, nk):
                    om_fit += (times[k, b] - tm) * (theta[k] - thm)
                om_fit /= den
                sign = -1.0 if om_fit < 0 else 1.0
                best = 1e30
                bx0, bx1, bx2 = r0, 0.0, 0.0
                for st in range(speeds.shape[0] + 1):
                    if st == 0:
                        om = om_fit
                    else:
                        om = sign * speeds[st - 1] / (max(r0, 0.1) if speed_is_mps else 1.0)
                    x0, x1, x2 = r0, thm - om * tm, om
                    for _ in range(iterations + 1):
                        a00 = a01 = a02 = a11 = a12 = a22 = 1e-4
                        a01 = a02 = a12 = 0.0
                        g0 = g1 = g2 = 0.0
                        ss = 0.0
                        pdx = pdy = pu0 = pu1 = pt = 0.0
                        for k in range(k0, nk):
                            t = times[k, b]
                            the = x1 + x2 * t
                            u0, u1 = math.cos(the), math.sin(the)
                            dx = positions[k, b, q, 0] - cx - x0 * u0
                            dy = positions[k, b, q, 1] - cy - x0 * u1
                            # rows: two smoothness residuals lam (d_k - d_(k-1)) (the
                            # offset d changes little between samples), then one radial
                            # residual |d| - sigma, or (sigma = 0) the two components of d;
                            # J columns: d/dr, d/da, d/dom
                            nsm = 2 if (lam > 0.0 and k > k0) else 0
                            nd = math.sqrt(dx * dx + dy * dy) + 1e-9
                            for row in range(nsm + (1 if sigma > 0.0 else 2)):
                                if row == 0 and nsm:
                                    f = lam * (dx - pdx)
                                    j0 = lam * (pu0 - u0)
                                    j1 = lam * x0 * (u1 - pu1)
                                    j2 = lam * x0 * (t * u1 - pt * pu1)
                                elif row == 1 and nsm:
                                    f = lam * (dy - pdy)
                                    j0 = lam * (pu1 - u1)
                                    j1 = lam * x0 * (pu0 - u0)
                                    j2 = lam * x0 * (pt * pu0 - t * u0)
                                elif sigma > 0.0:
                                    n0, n1 = dx / nd, dy / nd
                                    f = nd - sigma
                                    j0 = -(n0 * u0 + n1 * u1)
                                    j1 = -x0 * (-n0 * u1 + n1 * u0)
                                    j2 = j1 * t
                                else:
                                    comp = row - nsm
                                    f = dx if comp == 0 else dy
                                    j0 = -u0 if comp == 0 else -u1
                                    j1 = x0 * u1 if comp == 0 else -x0 * u0
                                    j2 = j1 * t
                                ss += f * f
                                a00 += j0 * j0
                                a01 += j0 * j1
                                a02 += j0 * j2
                                a11 += j1 * j1
                                a12 += j1 * j2
                                a22 += j2 * j2
                                g0 -= j0 * f
                                g1 -= j1 * f
                                g2 -= j2 * f
                            pdx, pdy, pu0, pu1, pt = dx, dy, u0, u1, t
                        rms = math.sqrt(ss / m)
                        if _ == iterations:
                            break
                        # solve the symmetric 3x3 system by Cramer's rule
                        det = (
                            a00 * (a11 * a22 - a12 * a12)
                            - a01 * (a01 * a22 - a12 * a02)
                            + a02 * (a01 * a12 - a11 * a02)
                        )
                        if abs(det) < 1e-18:
                            break
                        d0 = (
                            g0 * (a11 * a22 - a12 * a12)
                            - a01 * (g1 * a22 - a12 * g2)
                            + a02 * (g1 * a12 - a11 * g2)
                        )
                        d1 = (
                            a00 * (g1 * a22 - a12 * g2)
                            - g0 * (a01 * a22 - a12 * a02)
                            + a02 * (a01 * g2 - g1 * a02)
                        )
                        d2 = (
                            a00 * (a11 * g2 - g1 * a12)
                            - a01 * (a01 * g2 - g1 * a02)
                            + g0 * (a01 * a12 - a11 * a02)
                        )
                        x0 += d0 / det
                        x1 += d1 / det
                        x2 += d2 / det
                    if math.isfinite(rms) and rms < best:
                        best = rms
                        bx0, bx1, bx2 = x0, x1, x2
                speed = abs(bx2) * (bx0 if speed_is_mps else 1.0)
                ok = lo[0] < bx0 < hi[0] and lo[1] < speed < hi[1]
                rms_out[b, q, c] = best if ok else best + 10.0
                par_out[b, q, c, 0] = bx0
                par_out[b, q, c, 1] = bx1
                par_out[b, q, c, 2] = bx2
    return rms_out, par_out, kept


@numba.njit(cache=True, inline="always")
def _window_rms(
    positions: FloatArray,
    times: FloatArray,
    b: int,
    q: int,
    k0: int,
    cx: float,
    cy: float,
    r: float,
    a: float,
    om: float,
    sigma: float,
) -> float:
    """RMS residual (metres) of circle ``(r, a, om)`` about ``(cx, cy)`` on samples ``k0:``."""
    nk = positions.shape[0]
    ss = 0.0
    for k in range(k0, nk):
        the = a + om * times[k, b]
        dx = positions[k, b, q, 0] - cx - r * math.cos(the)
        dy = positions[k, b, q, 1] - cy - r * math.sin(the)
        if sigma > 0.0:
            f = math.sqrt(dx * dx + dy * dy) + 1e-9 - sigma
            ss += f * f
        else:
            ss += dx * dx + dy * dy
    return math.sqrt(ss / (nk - k0))
