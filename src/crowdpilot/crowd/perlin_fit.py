"""Identification of Goal3's Perlin noise field from the Gremlins' offsets (eqs. 3-5).

Design:
    On Goal3 a Gremlin's offset points at angle ``rho(p) = g n(p)`` read at its previous
    position ``p`` (eq. 3), where ``g = 2 pi angle_gain`` and ``n`` is Perlin's improved noise
    (:mod:`crowdpilot.crowd.perlin`) at lattice coordinates ``X(p) = f u(p) + s``: ``u`` the
    position in noise-matrix cells (clamped to the matrix, :func:`~crowdpilot.crowd.gremlins.
    noise_angles`), ``f`` lattice units per cell and ``s`` the episode's random sub-lattice
    shift in ``[0, 1)^2`` lattice units. What the task's definition fixes (``f``, the
    matrix's origin and size, ``g``) is :class:`~crowdpilot.crowd.gremlins.FieldGeometry`
    (``GremlinConfig.field_geometry``); what each episode draws is
    ``s`` and the gradient of each lattice corner, one of the eight vectors
    ``(+-1, +-1), (+-1, 0), (0, +-1)`` (its hash of the episode's permutation). The matrix of
    Goal3 spans 2.8 lattice units, so ``L x L = 5 x 5`` corners, 50 gradient components.

    For a fixed shift the noise is linear in the gradients: ``n(p) = a(p; s) . G`` with four
    corners' faded weights times ``p``'s offsets from them in ``a``. Every Gremlin whose circle
    has been identified exactly shows a sample ``(p, rho)``
    (:meth:`~crowdpilot.crowd.gremlin_fit.CircleIdentifier.field_samples`, kept one per cell
    by :class:`~crowdpilot.crowd.offset_field.OffsetFieldMap`), and ``rho = g a(p; s) . G``
    modulo ``2 pi``. :class:`PerlinLatticeFit` solves that per world:

    1. samples that disagree with most of their neighbours (by more than the field turns over
       the distance) are left out of the search; then, for each shift of a ``grid x grid``
       grid, least squares for ``G`` from the wrapped angle differences of nearest-neighbour
       samples (no ``2 pi`` ambiguity while neighbours are close), without the pairs an
       outlier spoils, then rounds that choose each sample's branch ``k`` in
       ``rho + 2 pi k`` from the present ``G`` and drop samples off by more than 1.0, 0.5,
       0.3, 0.15, then 0.08 rad (batched over the grid; the outliers are samples of circles
       fitted wrongly early in an episode, whose offsets are all turned alike);
    2. from the best ``top`` shifts, shrinking 3 x 3 searches of the shift down to about 1/300
       lattice unit, then Gauss-Newton on ``(s, G)`` over the samples within a shrinking
       threshold;
    3. the gradients rounded where the samples determine them (both components supported,
       within 0.02 of integers forming one of the eight), Gauss-Newton on ``s`` alone over
       the samples of determined corners, and the test, corner by corner: a corner stays
       determined when at least 3 of the samples it touches, and ``min_inliers`` of those
       whose corners are all determined, agree within ``exact_rad``. The field is *exact*
       when at least ``min_inliers`` of those samples (and ``min_samples``) agree. The
       residual of the true field is about 1e-8 rad, of a wrong one about 0.1-1 rad, so this
       is a sharp test, like the circle identifier's.

    Once a world's field is exact it is kept for the episode (the field is static), rechecked
    against the latest samples every ``recheck_every`` updates, and extended whenever its
    samples have grown by ``growth``: at the exact shift the undetermined corners are solved
    from the samples and kept if the field is still exact with the same gradients on the
    corners it had (:meth:`PerlinLatticeFit._extend`). Until then a fit is tried whenever
    the world's sample count has grown by ``growth`` since the last try (or ``retry_every``
    updates have passed). A point is *known* when its lattice coordinates lie on the fitted
    lattice and its four corners are determined; elsewhere the map's nearest sample is used
    (:meth:`~crowdpilot.crowd.offset_field.OffsetFieldMap.predict`).

    Measured on the samples of 8 Goal3 worlds with 80 Gremlins (validation seeds 30000+,
    the planner driving): exact in 6 worlds after 0.24 s, 7 after 0.36 s, all 8 after
    0.72 s, never wrong where it claims to know the field (tested on 3600 points per world
    and step against the engine's field); about 0.2 s per world and try on this machine. In
    the tests: exact from 600 samples on 40 arcs of every field tried; with a quarter of the
    arcs turned wrongly, in most fields; never wrong where known, whatever the outliers.

    The shift is equivalent modulo one lattice unit with the corners renumbered, so the fit may
    find ``s - 1`` for a shift near 1: a point's lattice coordinates below 0 are then not
    known (a strip of 0.03 m or less at the matrix's border).

Shapes: ``B`` worlds, ``M`` samples, ``C`` candidate shifts, ``L`` lattice corners per axis,
``K = 2 L^2`` gradient components (corner ``(X, Y)``'s ``gx`` at ``2 (X L + Y)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from crowdpilot.crowd.gremlins import FieldGeometry
from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.fastmath import perlin2_table

#: The eight corner gradients ``(gx, gy)`` of Perlin's improved noise on the ``z = 0`` plane.
GRADIENTS = np.array([[1, 1], [-1, 1], [1, -1], [-1, -1], [1, 0], [-1, 0], [0, 1], [0, -1]])


def _fade(t: FloatArray) -> FloatArray:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def lattice_design(
    base: FloatArray, shifts: FloatArray, lattice: int
) -> tuple[FloatArray, np.ndarray]:
    """Rows ``a(p; s)`` of ``n(p) = a . G`` for every shift, and where they are valid.

    Args:
        base: Unshifted lattice coordinates ``f u(p)``, ``(M, 2)`` lattice units.
        shifts: Candidate shifts ``(C, 2)`` lattice units.
        lattice: Corners per axis ``L``.

    Returns:
        Rows ``(C, M, 2 L^2)`` and ``(C, M)`` bool: the point lies on the lattice
        (``0 <= X`` and ``floor(X) <= L - 2`` on both axes), where the rows are Perlin's noise.
    """
    x = base[None, :, :] + shifts[:, None, :]  # (C, M, 2)
    fl = np.floor(x)
    valid = np.all((x >= 0.0) & (fl <= lattice - 2), axis=-1)
    fl = np.clip(fl, 0, lattice - 2)
    fr = x - fl
    w = _fade(fr)
    c, m = x.shape[:2]
    rows = np.zeros((c, m, lattice, lattice, 2))
    ci = np.arange(c)[:, None]
    mi = np.arange(m)[None, :]
    ix, iy = fl[..., 0].astype(np.int64), fl[..., 1].astype(np.int64)
    for dx in (0, 1):
        wx = w[..., 0] if dx else 1.0 - w[..., 0]
        for dy in (0, 1):
            ww = wx * (w[..., 1] if dy else 1.0 - w[..., 1])
            rows[ci, mi, ix + dx, iy + dy, 0] = ww * (fr[..., 0] - dx)
            rows[ci, mi, ix + dx, iy + dy, 1] = ww * (fr[..., 1] - dy)
    return rows.reshape(c, m, -1), valid


def wrap_angle(a: FloatArray) -> FloatArray:
    """Angles wrapped to ``[-pi, pi)`` radians."""
    return np.asarray((np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi)


def _weighted_solve(rows: FloatArray, target: FloatArray, weight: FloatArray) -> FloatArray:
    """Batched weighted least squares ``(C, M, K), (C, M), (C, M) -> (C, K)`` (tiny ridge).

    The normal equations are summed from each row's nonzeros (:func:`_sparse_normal`: a
    design row touches the 4 corners of one cell, 8 of the ``K`` entries; a pair's
    difference at most 16), not by a dense product over all ``K``.
    """
    rows = np.ascontiguousarray(rows, dtype=np.float64)
    normal, rhs = _sparse_normal(
        rows,
        np.ascontiguousarray(np.broadcast_to(target, rows.shape[:2]), dtype=np.float64),
        np.ascontiguousarray(np.broadcast_to(weight, rows.shape[:2]), dtype=np.float64),
    )
    k = rows.shape[-1]
    scale = np.maximum(np.trace(normal, axis1=1, axis2=2) / k, 1e-12)
    normal += (1e-9 * scale)[:, None, None] * np.eye(k)[None]
    return np.asarray(np.linalg.solve(normal, rhs[..., None])[..., 0])


@dataclass
class LatticeSolution:
    """One world's fit of :class:`PerlinLatticeFit`.

    Shift ``(2,)`` lattice units, gradients ``(L, L, 2)``, determined corners ``(L, L)`` bool,
    the fraction of the samples within ``exact_rad`` and whether the field is exact.
    """

    shift: FloatArray
    gradients: FloatArray
    determined: np.ndarray
    inlier_fraction: float
    exact: bool


class PerlinLatticeFit:
    """Per-world identification of the episode's Perlin field (see module doc).

    Args:
        num_envs: Worlds ``B``.
        geometry: The task's :class:`FieldGeometry`.
        grid: Candidate shifts per axis of the first stage.
        top: Best candidates refined by Gauss-Newton.
        max_samples: Samples used by the first stage (an even stride through them).
        min_samples: Least samples for a fit.
        min_inliers: Least fraction of samples the exact field must explain.
        exact_rad: Residual under which a sample agrees with the field, radians.
        support: Least summed ``|a|`` over agreeing samples for a gradient component to count
            as determined.
        growth: A fit is tried when a world's samples have grown by this factor since its
            last try.
        retry_every: ... or when this many updates have passed.
        recheck_every: Updates between rechecks of an exact field against the samples.
    """

    def __init__(
        self,
        num_envs: int,
        geometry: FieldGeometry,
        grid: int = 10,
        top: int = 3,
        max_samples: int = 400,
        min_samples: int = 60,
        min_inliers: float = 0.5,
        exact_rad: float = 1e-5,
        support: float = 0.05,
        growth: float = 1.3,
        retry_every: int = 25,
        recheck_every: int = 25,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        for name, v in (("grid", grid), ("top", top), ("min_samples", min_samples)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, got {v!r}")
        if max_samples < min_samples:
            raise ValueError(f"max_samples must be >= min_samples, got {max_samples!r}")
        if not (0 < min_inliers <= 1):
            raise ValueError(f"min_inliers must be a fraction in (0, 1], got {min_inliers!r}")
        if not (math.isfinite(exact_rad) and exact_rad > 0):
            raise ValueError(f"exact_rad must be > 0 radians, got {exact_rad!r}")
        if not (math.isfinite(support) and support > 0):
            raise ValueError(f"support must be > 0, got {support!r}")
        if not (math.isfinite(growth) and growth > 1):
            raise ValueError(f"growth must be a factor > 1, got {growth!r}")
        if retry_every < 1 or recheck_every < 1:
            raise ValueError("retry_every and recheck_every must be >= 1 update")
        self.geometry = geometry
        self.grid, self.top = int(grid), int(top)
        self.max_samples, self.min_samples = int(max_samples), int(min_samples)
        self.min_inliers, self.exact_rad, self.support = min_inliers, exact_rad, support
        self.growth, self.retry_every, self.recheck_every = growth, retry_every, recheck_every
        n = geometry.lattice
        #: ``(B,)`` bool: the world's field is identified.
        self.exact = np.zeros(num_envs, dtype=bool)
        #: ``(B, 2)`` lattice units: the fitted shift.
        self.shift = np.zeros((num_envs, 2))
        #: ``(B, L, L, 2)``: the fitted corner gradients.
        self.gradients = np.zeros((num_envs, n, n, 2))
        #: ``(B, L, L)`` bool: corners the samples determine.
        self.determined = np.zeros((num_envs, n, n), dtype=bool)
        self._tried_at = np.zeros(num_envs, dtype=np.int64)  # samples at the last try
        self._since = np.zeros(num_envs, dtype=np.int64)  # updates since the last try/check
        #: Fits tried (worlds x tries).
        self.fits = 0

    def reset(self, worlds: np.ndarray) -> None:
        """Forget the fits of ``worlds`` (bool ``(B,)``), e.g. at an episode's start."""
        w = np.asarray(worlds, dtype=bool)
        self.exact[w] = False
        self.determined[w] = False
        self.gradients[w] = 0.0
        self._tried_at[w] = 0
        self._since[w] = 0

    def update(self, points: FloatArray, angles: FloatArray, valid: np.ndarray) -> None:
        """Take in each world's present samples and fit the worlds that are due.

        ``points`` ``(B, M, 2)`` metres, ``angles`` ``(B, M)`` radians, ``valid`` ``(B, M)``:
        the field's samples so far (e.g. an :class:`~crowdpilot.crowd.offset_field.
        OffsetFieldMap`'s, :meth:`~crowdpilot.crowd.offset_field.OffsetFieldMap.samples_flat`).
        """
        pts = np.asarray(points, dtype=np.float64)
        ang = np.asarray(angles, dtype=np.float64)
        vok = np.asarray(valid, dtype=bool)
        b = self.exact.shape[0]
        if pts.ndim != 3 or pts.shape[::2] != (b, 2) or not ang.shape == vok.shape == pts.shape[:2]:
            raise ValueError(
                f"need points (B={b}, M, 2), angles and valid (B, M); got {pts.shape}, "
                f"{ang.shape}, {vok.shape}"
            )
        ok, count = _usable_samples(pts, ang, vok)
        self._since += 1
        for w in range(pts.shape[0]):
            if self.exact[w]:
                if self._since[w] >= self.recheck_every:
                    self._since[w] = 0
                    self._recheck(w, pts[w, ok[w]], ang[w, ok[w]])
                grown = count[w] >= self.growth * self._tried_at[w]
                if self.exact[w] and grown and not self.determined[w].all():
                    self._tried_at[w] = count[w]
                    self.fits += 1
                    self._extend(w, pts[w, ok[w]], ang[w, ok[w]])
                continue
            due = count[w] >= self.min_samples and (
                count[w] >= self.growth * self._tried_at[w] or self._since[w] >= self.retry_every
            )
            if not due:
                continue
            self._tried_at[w] = count[w]
            self._since[w] = 0
            self.fits += 1
            sol = self.fit_world(pts[w, ok[w]], ang[w, ok[w]])
            if sol.exact:
                self.exact[w] = True
                self.shift[w] = sol.shift
                self.gradients[w] = sol.gradients
                self.determined[w] = sol.determined

    def _extend(self, w: int, points: FloatArray, angles: FloatArray) -> None:
        """Determine more of world ``w``'s corners from its samples, at its exact shift.

        The determined corners stay; the others are solved from the samples (robustly, as
        a grid candidate) and kept if the field is still exact with at least the corners it
        had and the same gradients on them.
        """
        base = self.geometry.lattice_coordinates(points)
        pairs = _neighbour_pairs(points)
        fresh, _ = self._solve_shifts(base, angles, pairs, self.shift[w][None])
        det = np.repeat(self.determined[w].reshape(-1), 2)
        g = np.where(det, self.gradients[w].reshape(-1), fresh[0])
        sol = self._settle(base, angles, self.shift[w].copy(), g)
        old = self.determined[w]
        same = np.array_equal(sol.gradients[old], self.gradients[w][old])
        if sol.exact and same and bool(np.all(sol.determined[old])):
            self.shift[w] = sol.shift
            self.gradients[w] = sol.gradients
            self.determined[w] = sol.determined

    def _recheck(self, w: int, points: FloatArray, angles: FloatArray) -> None:
        """Drop world ``w``'s field if most known samples disagree with it."""
        ang, known = self.angles(points[None], worlds=np.array([w]))
        k = known[0]
        if k.sum() < self.min_samples:
            return
        agree = np.abs(wrap_angle(ang[0, k] - angles[k])) < self.exact_rad
        if agree.mean() < self.min_inliers:
            self.exact[w] = False
            self.determined[w] = False

    def angles(
        self, points: FloatArray, worlds: np.ndarray | None = None
    ) -> tuple[FloatArray, np.ndarray]:
        """The fitted field's angle at points, and where it is known.

        ``points`` ``(W, M, 2)`` metres for the ``W`` worlds ``worlds`` (default all ``B``);
        returns angles (radians, NaN where unknown) and known ``(W, M)`` bool.
        """
        pts = np.asarray(points, dtype=np.float64)
        idx = np.arange(self.exact.shape[0]) if worlds is None else np.asarray(worlds)
        g = self.geometry
        return _angles_many(
            np.ascontiguousarray(self.gradients[idx]), np.ascontiguousarray(self.shift[idx]),
            np.ascontiguousarray(self.determined[idx]), np.ascontiguousarray(self.exact[idx]),
            geometry_params(g), np.ascontiguousarray(pts),
        )  # fmt: skip

    def fit_world(self, points: FloatArray, angles: FloatArray) -> LatticeSolution:
        """Fit one world's field to its samples ``(M, 2)`` metres, ``(M,)`` radians."""
        n = self.geometry.lattice
        none = LatticeSolution(
            np.zeros(2), np.zeros((n, n, 2)), np.zeros((n, n), dtype=bool), 0.0, False
        )
        m = points.shape[0]
        if m < self.min_samples:
            return none
        base = self.geometry.lattice_coordinates(points)
        # the search runs on samples that agree with their neighbours, an even stride of them
        sub = np.nonzero(_consensus(points, angles))[0]
        if sub.size < self.min_samples:
            return none
        sub = sub[:: max(1, math.ceil(sub.size / self.max_samples))]
        pairs = _neighbour_pairs(points[sub])
        g = (np.arange(self.grid) + 0.5) / self.grid
        shifts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        _, score = self._solve_shifts(base[sub], angles[sub], pairs, shifts)
        best = none
        for c in np.argsort(score, kind="stable")[: self.top]:
            s0, g0 = self._pattern_search(base[sub], angles[sub], pairs, shifts[c])
            sol = self._refine(base, angles, s0, g0)
            if sol.inlier_fraction > best.inlier_fraction or (sol.exact and not best.exact):
                best = sol
            if best.exact:
                break
        return best

    def _solve_shifts(
        self, base: FloatArray, rho: FloatArray, pairs: np.ndarray, shifts: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """The gradients ``(C, K)`` that explain the samples best at each shift, and a score.

        Least squares from the neighbour pairs' wrapped differences, without the pairs an
        outlier spoils, then branch-choosing rounds without the samples off by 0.5, then
        0.1 rad. The score ``(C,)`` is the mean residual, each capped at 0.3 rad.
        """
        gain = self.geometry.angle_gain_rad
        rows, valid = lattice_design(base, shifts, self.geometry.lattice)
        i, j = pairs[:, 0], pairs[:, 1]
        diff = rows[:, i] - rows[:, j]
        d = np.broadcast_to(wrap_angle(rho[i] - rho[j]) / gain, diff.shape[:2])
        pair_ok = valid[:, i] & valid[:, j]
        grads = _weighted_solve(diff, d, pair_ok.astype(np.float64))
        for threshold in (0.5, 0.2):
            off = gain * np.abs((diff @ grads[..., None])[..., 0] - d)
            grads = _weighted_solve(diff, d, (pair_ok & (off < threshold)).astype(np.float64))
        for threshold in (math.inf, 1.0, 0.5, 0.3, 0.15, 0.08):
            pred = gain * (rows @ grads[..., None])[..., 0]
            branch = np.round((pred - rho[None]) / (2.0 * math.pi))
            inl = valid
            if math.isfinite(threshold):
                inl = valid & (np.abs(pred - rho[None] - 2.0 * math.pi * branch) < threshold)
            target = (rho[None] + 2.0 * math.pi * branch) / gain
            grads = _weighted_solve(rows, target, inl.astype(np.float64))
        pred = gain * (rows @ grads[..., None])[..., 0]
        res = np.where(valid, np.minimum(np.abs(wrap_angle(pred - rho[None])), 0.1), 0.1)
        return grads, res.mean(axis=1)

    def _pattern_search(
        self, base: FloatArray, rho: FloatArray, pairs: np.ndarray, shift: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Shrinking 3 x 3 searches around a grid shift (steps 1/20 down to 1/320 lattice unit)."""
        step = 0.5 / self.grid
        offsets = np.stack(np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]), -1).reshape(-1, 2)
        s = shift.astype(np.float64).copy()
        grads, _ = self._solve_shifts(base, rho, pairs, s[None])
        g = grads[0]
        while step > 2e-3:
            cand = s[None] + step * offsets
            grads, score = self._solve_shifts(base, rho, pairs, cand)
            k = int(np.argmin(score))
            s, g = cand[k], grads[k]
            step /= 2.0
        return s, g

    def _residual(
        self, base: FloatArray, rho: FloatArray, shift: FloatArray, grads: FloatArray
    ) -> tuple[FloatArray, FloatArray, np.ndarray]:
        rows, valid = lattice_design(base, shift[None], self.geometry.lattice)
        r = wrap_angle(self.geometry.angle_gain_rad * rows[0] @ grads - rho)
        return r, rows[0], valid[0]

    def _refine(
        self, base: FloatArray, rho: FloatArray, shift: FloatArray, grads: FloatArray
    ) -> LatticeSolution:
        """Gauss-Newton on ``(s, G)``, rounding, Gauss-Newton on ``s``, and the test."""
        s, g = shift.astype(np.float64).copy(), grads.astype(np.float64).copy()
        threshold = 0.05
        for _ in range(8):
            s, g, med = self._gauss_newton(base, rho, s, g, threshold, free_gradients=True)
            if med < threshold / 4:
                threshold = max(threshold / 2, 1e-3)
        return self._settle(base, rho, s, g)

    def _settle(
        self, base: FloatArray, rho: FloatArray, s: FloatArray, g: FloatArray
    ) -> LatticeSolution:
        """Round the gradients the samples determine, refine ``s`` and test the field."""
        n = self.geometry.lattice
        gain = self.geometry.angle_gain_rad
        r, rows, valid = self._residual(base, rho, s, g)
        agree = valid & (np.abs(r) < 1e-3)
        if agree.sum() < self.min_samples:
            return LatticeSolution(s, g.reshape(n, n, 2), np.zeros((n, n), bool), 0.0, False)
        # the gradients at this shift from the agreeing samples; round those they determine
        branch = np.round((gain * rows @ g - rho) / (2.0 * math.pi))
        target = (rho + 2.0 * math.pi * branch) / gain
        g = _weighted_solve(rows[None], target[None], agree[None].astype(np.float64))[0]
        # a corner is determined when the samples support both components and they came out
        # integers forming one of the eight gradients; those are rounded
        support = np.abs(rows[agree]).sum(axis=0).reshape(n, n, 2)
        rounded = np.round(g).reshape(n, n, 2)
        near = np.abs(g.reshape(n, n, 2) - rounded) < 0.02
        legal = (np.abs(rounded).sum(-1) >= 1) & np.all(np.abs(rounded) <= 1, axis=-1)
        determined = np.all(near & (support >= self.support), axis=-1) & legal
        comps = np.repeat(determined.reshape(-1), 2)
        g = np.where(comps, rounded.reshape(-1), g)
        touches = (np.abs(rows) > 0).reshape(-1, n * n, 2).any(-1)  # (M, L^2)
        det = determined.reshape(-1)
        inside = ~(touches & ~det[None]).any(-1)  # samples of determined corners only
        for _ in range(4):
            s, g, _ = self._gauss_newton(base, rho, s, g, 1e-3, free_gradients=False, use=inside)
        r, rows, valid = self._residual(base, rho, s, g)
        touches = (np.abs(rows) > 0).reshape(-1, n * n, 2).any(-1)
        for _ in range(n * n):
            # samples whose four corners are all determined test the field, corner by corner
            testable = valid & ~(touches & ~det[None]).any(-1)
            ok = testable & (np.abs(r) < self.exact_rad)
            n_ok = (touches & ok[:, None]).sum(axis=0)
            n_test = (touches & testable[:, None]).sum(axis=0)
            weak = det & ((n_ok < 3) | (n_ok < self.min_inliers * n_test))
            if not weak.any():
                break
            det = det & ~weak
        tested = int(testable.sum())
        fraction = float(ok.sum() / tested) if tested else 0.0
        exact = (
            bool(det.any()) and fraction >= self.min_inliers and int(ok.sum()) >= self.min_samples
        )
        return LatticeSolution(s, g.reshape(n, n, 2), det.reshape(n, n), fraction, exact)

    def _gauss_newton(
        self,
        base: FloatArray,
        rho: FloatArray,
        s: FloatArray,
        g: FloatArray,
        threshold: float,
        free_gradients: bool,
        use: np.ndarray | None = None,
    ) -> tuple[FloatArray, FloatArray, float]:
        """One Gauss-Newton step over the samples within ``threshold`` radians (of ``use``)."""
        gain = self.geometry.angle_gain_rad
        eps = 1e-6
        shifts = np.stack([s, s + np.array([eps, 0.0]), s + np.array([0.0, eps])])
        rows, valid = lattice_design(base, shifts, self.geometry.lattice)
        r = wrap_angle(gain * rows[0] @ g - rho)
        inl = valid[0] & (np.abs(r) < threshold)
        if use is not None:
            inl &= use
        if inl.sum() < self.min_samples:
            return s, g, math.inf
        ds = gain * np.stack([(rows[1] - rows[0]) @ g, (rows[2] - rows[0]) @ g], -1) / eps
        jac = np.concatenate([ds, gain * rows[0]], axis=1) if free_gradients else ds
        step = np.linalg.lstsq(jac[inl], -r[inl], rcond=None)[0]
        s = s + step[:2]
        if free_gradients:
            g = g + step[2:]
        return s, g, float(np.median(np.abs(r[inl])))


def _neighbour_pairs(points: FloatArray, radius: float = 0.15) -> np.ndarray:
    """Index pairs ``(P, 2)`` of each sample and its nearest other sample, if within ``radius``.

    ``radius`` in metres: close pairs' wrapped angle differences have no ``2 pi`` ambiguity.
    """
    dist, near = cKDTree(points).query(points, k=2)
    close = dist[:, 1] < radius
    return np.stack([np.nonzero(close)[0], near[close, 1]], -1)


def _consensus(points: FloatArray, rho: FloatArray, radius: float = 0.12) -> np.ndarray:
    """Samples ``(M,)`` whose angle agrees with at least half of their neighbours.

    Neighbours are the 8 nearest samples within ``radius`` metres; two agree when their wrapped
    difference is below ``0.25 + 6 d`` radians at distance ``d`` metres (the field turns a few
    radians per metre, up to about 6 where steep). A sample without neighbours is kept. A
    uniformly random angle agrees with a neighbour about a fifth of the time.
    """
    k = min(9, points.shape[0])
    dist, near = cKDTree(points).query(points, k=k, distance_upper_bound=radius)
    dist, near = dist[:, 1:], near[:, 1:]
    has = np.isfinite(dist)
    other = rho[np.where(has, near, 0)]
    agree = has & (np.abs(wrap_angle(other - rho[:, None])) < 0.25 + 6.0 * np.where(has, dist, 0))
    n = has.sum(axis=1)
    return np.asarray((n == 0) | (2 * agree.sum(axis=1) >= n))


def geometry_params(g: FieldGeometry) -> FloatArray:
    """The geometry as the compiled kernels take it: ``(ox, oy, cells/m, span, f, gain)``."""
    return np.array(
        [g.origin_m[0], g.origin_m[1], g.cells_per_metre, g.span_cells, g.frequency,
         g.angle_gain_rad]
    )  # fmt: skip


@numba.njit(cache=True)
def _sparse_normal(
    rows: FloatArray, target: FloatArray, weight: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``A^T W A`` ``(C, K, K)`` and ``A^T W t`` ``(C, K)`` from the nonzeros of each row of A."""
    nc, nm, nk = rows.shape
    normal = np.zeros((nc, nk, nk))
    rhs = np.zeros((nc, nk))
    nz = np.empty(nk, dtype=np.int64)
    for c in range(nc):
        for m in range(nm):
            w = weight[c, m]
            if w == 0.0:
                continue
            n = 0
            for k in range(nk):
                if rows[c, m, k] != 0.0:
                    nz[n] = k
                    n += 1
            for a in range(n):
                i = nz[a]
                wi = w * rows[c, m, i]
                rhs[c, i] += wi * target[c, m]
                for b in range(n):
                    j = nz[b]
                    normal[c, i, j] += wi * rows[c, m, j]
    return normal, rhs


@numba.njit(cache=True)
def _usable_samples(
    points: FloatArray, angles: FloatArray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Samples that are valid with a finite angle and position, ``(B, M)``, and their counts.

    One pass over the ``(B, M)`` slots (a map's samples are mostly empty slots; numpy's
    ``isfinite(points).all(-1)`` on the strided view took a quarter of a shield step).
    """
    b, m = angles.shape
    ok = np.zeros((b, m), dtype=np.bool_)
    count = np.zeros(b, dtype=np.int64)
    for w in range(b):
        c = 0
        for j in range(m):
            if (
                valid[w, j]
                and np.isfinite(angles[w, j])
                and np.isfinite(points[w, j, 0])
                and np.isfinite(points[w, j, 1])
            ):
                ok[w, j] = True
                c += 1
        count[w] = c
    return ok, count


@numba.njit(cache=True, inline="always")
def lattice_angle(
    grads: FloatArray,
    shift: FloatArray,
    determined: np.ndarray,
    geo: FloatArray,
    b: int,
    x: float,
    y: float,
) -> float:
    """World ``b``'s fitted angle at ``(x, y)`` metres, radians; NaN where not known."""
    n = grads.shape[1]
    u = min(max((x - geo[0]) * geo[2] - 0.5, 0.0), geo[3])
    v = min(max((y - geo[1]) * geo[2] - 0.5, 0.0), geo[3])
    lx = geo[4] * u + shift[b, 0]
    ly = geo[4] * v + shift[b, 1]
    if lx < 0.0 or ly < 0.0:
        return math.nan
    fx, fy = math.floor(lx), math.floor(ly)
    xi, yi = int(fx), int(fy)
    if xi > n - 2 or yi > n - 2:
        return math.nan
    if not (
        determined[b, xi, yi]
        and determined[b, xi + 1, yi]
        and determined[b, xi, yi + 1]
        and determined[b, xi + 1, yi + 1]
    ):
        return math.nan
    # the engine's own corner-table Perlin (clamps nothing here: the point is on the lattice)
    return geo[5] * perlin2_table(grads, b, lx, ly)


@numba.njit(cache=True)
def _angles_many(
    grads: FloatArray,
    shift: FloatArray,
    determined: np.ndarray,
    exact: np.ndarray,
    geo: FloatArray,
    pts: FloatArray,
) -> tuple[FloatArray, np.ndarray]:
    out = np.full(pts.shape[:2], np.nan)
    known = np.zeros(pts.shape[:2], dtype=np.bool_)
    for b in range(pts.shape[0]):
        if not exact[b]:
            continue
        for m in range(pts.shape[1]):
            a = lattice_angle(grads, shift, determined, geo, b, pts[b, m, 0], pts[b, m, 1])
            if a == a:
                out[b, m] = a
                known[b, m] = True
    return out, known
