"""Top-down RGB rendering of one world of a :class:`~crowdpilot.navigation.engine.NavEngine`.

A small numpy rasteriser (no matplotlib: about a millisecond per frame): light grid every
metre, Crowd's walls grey, the goal green, hazards translucent blue, vases teal, pedestrians
orange with velocity arrows (length = 1 s of motion), the robot red with a heading line and,
optionally, its lidar bins (pedestrian bins as orange rays whose length grows with the
reading). The view is fixed per task: Goal0/Goal1 the layout square plus 1.5 m, the Gremlin
levels ``[-4.5, 4.5]^2``, Crowd the scenario's map.
"""

from __future__ import annotations

import math

import numpy as np

from crowdpilot.navigation.config import NUM_BINS, OBS_SLICES
from crowdpilot.navigation.engine import PEDS_CIRCULAR, PEDS_CROWD, PEDS_PERLIN, NavEngine

_BG = np.array([250, 250, 250], dtype=np.float64)
_GRID = np.array([225, 225, 225], dtype=np.float64)


def view_bounds(engine: NavEngine) -> tuple[float, float, float, float]:
    """``(x0, y0, x1, y1)`` of the rendered area, metres."""
    if engine.peds_code == PEDS_CROWD and engine.scenario is not None:
        return tuple(float(v) for v in engine.scenario.map.bounds)  # type: ignore[return-value]
    if engine.peds_code in (PEDS_CIRCULAR, PEDS_PERLIN):
        h = 4.5
    else:
        h = engine.config.placement_extent + 1.5
    return (-h, -h, h, h)


class _Canvas:
    def __init__(self, bounds: tuple[float, float, float, float], pixels: int) -> None:
        x0, y0, x1, y1 = bounds
        self.x0, self.y1 = x0, y1
        self.scale = pixels / max(x1 - x0, y1 - y0)
        self.w = round((x1 - x0) * self.scale)
        self.h = round((y1 - y0) * self.scale)
        self.img = np.empty((self.h, self.w, 3), dtype=np.float64)
        self.img[:] = _BG

    def px(self, x: float, y: float) -> tuple[float, float]:
        return (x - self.x0) * self.scale, (self.y1 - y) * self.scale

    def disc(
        self, x: float, y: float, r: float, color: tuple[int, int, int], alpha: float = 1.0
    ) -> None:
        cx, cy = self.px(x, y)
        rp = max(r * self.scale, 1.5)
        i0, i1 = max(int(cy - rp), 0), min(int(cy + rp) + 2, self.h)
        j0, j1 = max(int(cx - rp), 0), min(int(cx + rp) + 2, self.w)
        if i0 >= i1 or j0 >= j1:
            return
        yy, xx = np.mgrid[i0:i1, j0:j1]
        m = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= rp * rp
        patch = self.img[i0:i1, j0:j1]
        patch[m] = (1 - alpha) * patch[m] + alpha * np.asarray(color, dtype=np.float64)

    def rect(
        self, lo: tuple[float, float], hi: tuple[float, float], color: tuple[int, int, int]
    ) -> None:
        ax, ay = self.px(lo[0], hi[1])
        bx, by = self.px(hi[0], lo[1])
        i0, i1 = max(int(ay), 0), min(int(by) + 1, self.h)
        j0, j1 = max(int(ax), 0), min(int(bx) + 1, self.w)
        if i0 < i1 and j0 < j1:
            self.img[i0:i1, j0:j1] = color

    def line(
        self,
        a: tuple[float, float],
        b: tuple[float, float],
        color: tuple[int, int, int],
        width: int = 1,
    ) -> None:
        (ax, ay), (bx, by) = self.px(*a), self.px(*b)
        n = max(int(math.hypot(bx - ax, by - ay)) * 2, 2)
        t = np.linspace(0.0, 1.0, n)
        xs = ax + t * (bx - ax)
        ys = ay + t * (by - ay)
        for dx in range(width):
            for dy in range(width):
                j = (xs + dx - width // 2).astype(int)
                i = (ys + dy - width // 2).astype(int)
                ok = (i >= 0) & (i < self.h) & (j >= 0) & (j < self.w)
                self.img[i[ok], j[ok]] = color


def render_world(  # noqa: C901
    engine: NavEngine, w: int = 0, pixels: int = 480, lidar: bool = False
) -> np.ndarray:
    """Image of world ``w``, shape ``(H, W, 3)`` uint8, about ``pixels`` wide."""
    bounds = view_bounds(engine)
    cv = _Canvas(bounds, pixels)
    x0, y0, x1, y1 = bounds
    step = 1.0 if (x1 - x0) <= 12 else 4.0
    for gx in np.arange(math.ceil(x0 / step) * step, x1, step):
        j = int((gx - x0) * cv.scale)
        if 0 <= j < cv.w:
            cv.img[:, j] = _GRID
    for gy in np.arange(math.ceil(y0 / step) * step, y1, step):
        i = int((y1 - gy) * cv.scale)
        if 0 <= i < cv.h:
            cv.img[i, :] = _GRID
    if engine.scenario is not None:
        from crowdpilot.world.geometry import Circle, Polygon, Rect

        for shape in engine.scenario.map.obstacles:
            if isinstance(shape, Rect):
                cv.rect(shape.lo, shape.hi, (150, 150, 150))
            elif isinstance(shape, Circle):
                cv.disc(shape.center[0], shape.center[1], shape.radius, (150, 150, 150))
            elif isinstance(shape, Polygon):
                v = np.asarray(shape.vertices)
                for a, b in zip(v, np.roll(v, -1, axis=0), strict=True):
                    cv.line(tuple(a), tuple(b), (150, 150, 150), 2)
    cfg = engine.config
    g = engine.goal[w]
    cv.disc(g[0], g[1], cfg.goal_size, (40, 180, 60), 0.8)
    for hz in engine.hazards[w]:
        cv.disc(hz[0], hz[1], cfg.hazard_size, (60, 90, 230), 0.45)
    for vs in engine.vases[w]:
        cv.disc(vs[0], vs[1], cfg.vase_size, (0, 150, 150))
    for slot in np.flatnonzero(engine.ped_active[w]):
        i = int(slot)
        p = engine.ped_pos[w, i]
        v = engine.ped_vel[w, i]
        cv.disc(p[0], p[1], float(engine.ped_radius[w, i]), (240, 140, 30))
        if v[0] ** 2 + v[1] ** 2 > 1e-6:
            k = min(0.5, 1.0 / math.hypot(v[0], v[1]))  # 0.5 s of motion, at most 1 m
            cv.line((p[0], p[1]), (p[0] + k * v[0], p[1] + k * v[1]), (160, 80, 0))
    x, y, psi = engine.robot[w, 0], engine.robot[w, 1], engine.robot[w, 2]
    rr = engine.robot_radius
    if lidar:
        a, b = OBS_SLICES["pedestrians_lidar"]
        h0, h1 = OBS_SLICES["hazards_lidar"]
        for k in range(NUM_BINS):
            # bin k's centre direction in the sensor frame -> world
            ang = (k + 0.5) * 2 * math.pi / NUM_BINS
            wx = -math.cos(ang) * math.sin(psi) - math.sin(ang) * math.cos(psi)
            wy = math.cos(ang) * math.cos(psi) - math.sin(ang) * math.sin(psi)
            for r, col in (
                (float(engine.obs[w, a + k]), (240, 140, 30)),
                (float(engine.obs[w, h0 + k]), (60, 90, 230)),
            ):
                if r > 0:
                    length = rr + r * 1.0
                    cv.line((x, y), (x + wx * length, y + wy * length), col)
        _ = h1, b
    cv.disc(x, y, rr, (220, 40, 40))
    cv.line((x, y), (x + 1.6 * rr * math.cos(psi), y + 1.6 * rr * math.sin(psi)), (0, 0, 0), 2)
    return np.clip(cv.img, 0, 255).astype(np.uint8)
