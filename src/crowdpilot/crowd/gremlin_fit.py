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
    exact once the history disambiguates the centre (measured on Goal3: median error of the
    circle point 1 s ahead 0 from 0.3 s of history; p90 0.68 m with 1 s, 0 with 2 s; about 6 %
    of the Gremlins keep a residual above 2 cm, a local minimum or a wrong centre).

Shapes: ``B`` worlds, ``N`` Gremlins, ``K`` = ``window`` samples, ``T`` query times.
Everything is numpy over ``(K, B, N)``; no per-Gremlin Python loop.
"""

from __future__ import annotations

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
        iterations: Gauss-Newton iterations per centre.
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
        self.positions = np.zeros((window, num_envs, num_gremlins, 2))
        self.times = np.zeros((window, num_envs))
        self.count = np.zeros(num_envs, dtype=np.int64)

    def reset(self, worlds: np.ndarray) -> None:
        """Forget the history of ``worlds`` (bool ``(B,)``), e.g. at an episode's start."""
        self.count[np.asarray(worlds, dtype=bool)] = 0

    def observe(self, positions: FloatArray, times: FloatArray) -> None:
        """Add one observation: ``positions`` ``(B, N, 2)`` metres at ``times`` ``(B,)`` s."""
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != self.positions.shape[1:]:
            raise ValueError(f"positions must be {self.positions.shape[1:]}, got {pos.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("Gremlin positions contain NaN or inf")
        self.positions = np.roll(self.positions, -1, axis=0)
        self.times = np.roll(self.times, -1, axis=0)
        self.positions[-1] = pos
        self.times[-1] = np.asarray(times, dtype=np.float64)
        self.count = np.minimum(self.count + 1, self.window)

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
        of range) and parameters ``(B, N, 4, 3)``.
        """
        k_all = self.window
        idx = np.arange(k_all)[:, None]
        first = k_all - np.maximum(self.count, 1)
        valid = idx >= first[None, :]  # (K, B)
        take = np.where(valid, idx, first[None, :])
        pos = np.take_along_axis(self.positions, take[:, :, None, None], axis=0)
        ts = np.take_along_axis(self.times, take, axis=0)
        w = valid.astype(np.float64)[..., None]  # (K, B, 1)
        wsum = np.maximum(w.sum(0), 1.0)  # (B, 1)
        t_mean = (w[..., 0] * ts).sum(0) / wsum[:, 0]
        tc = (ts - t_mean) * valid
        denom = np.maximum((tc**2).sum(0), 1e-12)[:, None]
        rms_all, x_all = [], []
        for c in self.centres:
            d0 = pos - c
            theta = np.unwrap(np.arctan2(d0[..., 1], d0[..., 0]), axis=0)
            r = (w * np.hypot(d0[..., 0], d0[..., 1])).sum(0) / wsum
            th_mean = (w * theta).sum(0) / wsum
            om = (tc[..., None] * (theta - th_mean)).sum(0) / denom
            x = np.stack([r, th_mean - om * t_mean[:, None], om], axis=-1)
            for _ in range(self.iterations):
                x = x + self._gauss_newton_step(x, pos, ts, w, c)
            res2 = self._residual(x, pos, ts, c) ** 2
            if res2.ndim == 4:
                res2 = res2.sum(-1)
            rms = np.sqrt((res2 * w).sum(0) / wsum)
            speed = np.abs(x[..., 2]) * (x[..., 0] if self.gamma_units == "m/s" else 1.0)
            ok = (
                (x[..., 0] > self.radius_range[0] - 0.1)
                & (x[..., 0] < self.radius_range[1] + 0.1)
                & (speed > self.speed_range[0] - 0.1)
                & (speed < self.speed_range[1] + 0.1)
            )
            rms_all.append(np.where(ok & np.isfinite(rms), rms, rms + 10.0))
            x_all.append(x)
        rms_c = np.nan_to_num(np.stack(rms_all, -1), nan=1e9)
        params = np.nan_to_num(np.stack(x_all, -2))
        params[self.count < 2, :, :, 2] = 0.0
        return rms_c, params

    def _residual(
        self, x: FloatArray, pos: FloatArray, ts: FloatArray, c: FloatArray
    ) -> FloatArray:
        """``(K, B, N)`` (sigma > 0) or ``(K, B, N, 2)`` (sigma = 0) residuals, metres."""
        the = x[..., 1] + x[..., 2] * ts[..., None]
        d = pos - c - x[..., 0, None] * np.stack([np.cos(the), np.sin(the)], -1)
        if self.sigma == 0.0:
            return d
        return np.asarray(np.hypot(d[..., 0], d[..., 1]) - self.sigma)

    def _gauss_newton_step(
        self, x: FloatArray, pos: FloatArray, ts: FloatArray, w: FloatArray, c: FloatArray
    ) -> FloatArray:
        """One damped Gauss-Newton update of ``x`` ``(B, N, 3)``."""
        the = x[..., 1] + x[..., 2] * ts[..., None]
        u = np.stack([np.cos(the), np.sin(the)], -1)
        up = np.stack([-np.sin(the), np.cos(the)], -1)
        d = pos - c - x[..., 0, None] * u
        r = x[..., 0, None]
        tt = ts[..., None, None]
        if self.sigma == 0.0:
            # 2-D residual d: J = -[u, r up, r up t]
            jac = -np.stack([u, r * up, r * up * tt], -1) * w[..., None, None]
            f = d * w[..., None]
            a = np.einsum("kbnci,kbncj->bnij", jac, jac)
            g = -np.einsum("kbnci,kbnc->bni", jac, f)
        else:
            nd = np.hypot(d[..., 0], d[..., 1]) + 1e-9
            n = d / nd[..., None]
            j1 = -(n * u).sum(-1)
            j2 = -x[..., 0] * (n * up).sum(-1)
            jac = np.stack([j1, j2, j2 * ts[..., None]], -1) * w[..., None]
            f = (nd - self.sigma) * w
            a = np.einsum("kbni,kbnj->bnij", jac, jac)
            g = -np.einsum("kbni,kbn->bni", jac, f)
        a = a + 1e-4 * np.eye(3)
        return np.asarray(np.linalg.solve(a, g[..., None])[..., 0])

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
