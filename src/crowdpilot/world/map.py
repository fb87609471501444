"""A rectangular 2D world with static obstacles, and its rasterisations.

Conventions used everywhere in crowdpilot:

* World frame in metres, x to the right (east), y up (north). The map covers
  ``[xmin, xmax] x [ymin, ymax]``; everything outside is treated as a wall.
* Grids are indexed ``[iy, ix]`` (row = y), cell ``(iy, ix)`` covers
  ``[xmin + ix*h, xmin + (ix+1)*h) x [ymin + iy*h, ymin + (iy+1)*h)`` and its centre is
  ``(xmin + (ix + 0.5) h, ymin + (iy + 0.5) h)``. A grid has ``nx = ceil(width / h)`` columns.
* A cell is *blocked* when its centre lies inside an obstacle inflated by ``inflate`` metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crowdpilot.world.geometry import FloatArray, Shape

BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Grid:
    """A raster over a map: geometry of the cells plus a blocked mask.

    Attributes:
        origin: World coordinates ``(xmin, ymin)`` of the grid's lower-left corner, metres.
        cell_size: Cell edge ``h``, metres.
        blocked: ``(ny, nx)`` bool, True where the cell centre is inside an obstacle.
    """

    origin: tuple[float, float]
    cell_size: float
    blocked: BoolArray

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``."""
        return (int(self.blocked.shape[0]), int(self.blocked.shape[1]))

    def centers(self) -> FloatArray:
        """Cell centres, shape ``(ny, nx, 2)``, metres."""
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.cell_size
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.cell_size
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx, gy], axis=-1)

    def cell_of(self, points: FloatArray) -> NDArray[np.int64]:
        """Cell ``(iy, ix)`` containing each point, shape ``(..., 2)``, clipped to the grid."""
        p = np.asarray(points, dtype=np.float64)
        ny, nx = self.shape
        ix = np.clip(np.floor((p[..., 0] - self.origin[0]) / self.cell_size), 0, nx - 1)
        iy = np.clip(np.floor((p[..., 1] - self.origin[1]) / self.cell_size), 0, ny - 1)
        return np.stack([iy, ix], axis=-1).astype(np.int64)


@dataclass(frozen=True)
class Map:
    """A rectangular world with static obstacles.

    Attributes:
        width: Extent along x, metres.
        height: Extent along y, metres.
        origin: ``(xmin, ymin)`` of the lower-left corner, metres.
        obstacles: Static shapes (``Rect``, ``Circle``, ``Polygon`` of :mod:`.geometry`).

    >>> from crowdpilot.world.geometry import Rect
    >>> m = Map(width=4.0, height=2.0, obstacles=(Rect((1.0, 0.0), (2.0, 1.0)),))
    >>> m.rasterize(1.0).blocked.astype(int)
    array([[0, 1, 0, 0],
           [0, 0, 0, 0]])
    """

    width: float
    height: float
    origin: tuple[float, float] = (0.0, 0.0)
    obstacles: tuple[Shape, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        """Reject empty or non-finite extents."""
        if not (math.isfinite(self.width) and math.isfinite(self.height)):
            raise ValueError("map width and height must be finite")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"map width and height must be > 0, got {self.width} x {self.height}")

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)``, metres."""
        x0, y0 = self.origin
        return (x0, y0, x0 + self.width, y0 + self.height)

    def obstacle_distance(self, points: FloatArray) -> FloatArray:
        """Signed distance to the nearest obstacle (not the map edge), shape ``(...)``, metres.

        Returns ``+inf`` everywhere when the map has no obstacles.
        """
        p = np.asarray(points, dtype=np.float64)
        d = np.full(p.shape[:-1], np.inf)
        for shape in self.obstacles:
            d = np.minimum(d, shape.signed_distance(p))
        return d

    def boundary_distance(self, points: FloatArray) -> FloatArray:
        """Distance from each point to the map edge (negative outside the map), metres."""
        p = np.asarray(points, dtype=np.float64)
        x0, y0, x1, y1 = self.bounds
        return np.asarray(
            np.minimum.reduce([p[..., 0] - x0, x1 - p[..., 0], p[..., 1] - y0, y1 - p[..., 1]])
        )

    def clearance(self, points: FloatArray) -> FloatArray:
        """Distance to the nearest obstacle or map edge (negative if inside either), metres."""
        return np.minimum(self.obstacle_distance(points), self.boundary_distance(points))

    def is_free(self, points: FloatArray, radius: float | FloatArray = 0.0) -> BoolArray:
        """True where a disc of ``radius`` metres at each point touches no obstacle or edge."""
        return np.asarray(self.clearance(points) >= np.asarray(radius))

    def rasterize(self, cell_size: float, inflate: float = 0.0) -> Grid:
        """Occupancy grid with cells of ``cell_size`` metres (centre rule, see module doc).

        Args:
            cell_size: Cell edge ``h`` in metres, > 0.
            inflate: Obstacles are grown by this many metres before rasterising.

        Returns:
            A :class:`Grid` with ``nx = ceil(width / h)``, ``ny = ceil(height / h)`` cells; cells
            whose centre falls outside the map are blocked.
        """
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        nx = math.ceil(self.width / cell_size - 1e-9)
        ny = math.ceil(self.height / cell_size - 1e-9)
        grid = Grid(self.origin, float(cell_size), np.zeros((ny, nx), dtype=bool))
        c = grid.centers()
        blocked = (self.obstacle_distance(c) < inflate) | (self.boundary_distance(c) < 0)
        return Grid(self.origin, float(cell_size), blocked)

    def resolve(self, points: FloatArray, radii: FloatArray, iterations: int = 4) -> FloatArray:
        """Move discs to free space: out of obstacles and inside the map edge.

        Each disc (centre ``points[..., :]``, radius ``radii[...]``, metres) that overlaps an
        obstacle is moved along the outward normal of the nearest obstacle (central differences
        of the signed distance) until it just touches, and clamped inside the map; this repeats
        up to ``iterations`` times. Discs still not free after that (e.g. wedged where two
        obstacles touch) move to the nearest free point found on rings of 32 directions around
        them, 2 cm apart, up to the map's diagonal. Cost is O(points x obstacles) per iteration
        and only touches overlapping discs.

        Returns:
            New positions, same shape as ``points``.

        Raises:
            ValueError: a disc fits nowhere near its position (no free space in the map).
        """
        p = np.array(points, dtype=np.float64, copy=True)
        r = np.broadcast_to(np.asarray(radii, dtype=np.float64), p.shape[:-1])
        eps = 1e-5
        ex, ey = np.array([eps, 0.0]), np.array([0.0, eps])
        for _ in range(iterations):
            if self.obstacles:
                d = self.obstacle_distance(p)
                bad = d < r
                if np.any(bad):
                    q = p[bad]
                    gx = self.obstacle_distance(q + ex) - self.obstacle_distance(q - ex)
                    gy = self.obstacle_distance(q + ey) - self.obstacle_distance(q - ey)
                    g = np.stack([gx, gy], axis=-1)
                    norm = np.linalg.norm(g, axis=-1, keepdims=True)
                    g = np.where(norm > 1e-12, g / np.maximum(norm, 1e-12), [1.0, 0.0])
                    p[bad] = q + g * (r[bad] - d[bad] + 1e-6)[:, None]
            p = self._clamp(p, r)
            if not self.obstacles or np.all(self.obstacle_distance(p) >= r - 1e-9):
                return p
        stuck = self.clearance(p) < r - 1e-9
        if np.any(stuck):
            p[stuck] = self._nearest_free(p[stuck], r[stuck])
        return p

    def _clamp(self, p: FloatArray, r: FloatArray) -> FloatArray:
        x0, y0, x1, y1 = self.bounds
        lo_x, hi_x = x0 + r, x1 - r
        lo_y, hi_y = y0 + r, y1 - r
        p[..., 0] = np.clip(p[..., 0], lo_x, np.maximum(hi_x, lo_x))
        p[..., 1] = np.clip(p[..., 1], lo_y, np.maximum(hi_y, lo_y))
        return p

    def _nearest_free(self, p: FloatArray, r: FloatArray) -> FloatArray:
        """Nearest point with clearance >= r on rings around each point (shape ``(K, 2)``)."""
        angles = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
        dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
        out = p.copy()
        todo = np.ones(p.shape[0], dtype=bool)
        step = 0.02
        for k in range(1, int(math.hypot(self.width, self.height) / step) + 2):
            idx = np.flatnonzero(todo)
            if idx.size == 0:
                break
            cand = p[idx, None, :] + k * step * dirs[None]
            ok = self.clearance(cand) >= r[idx, None] + 1e-6
            hit = ok.any(axis=1)
            first = np.argmax(ok, axis=1)
            out[idx[hit]] = cand[hit, first[hit]]
            todo[idx[hit]] = False
        if np.any(todo):
            raise ValueError(
                f"no free space for a disc of radius {float(r[todo][0])} m near "
                f"{p[todo][0].tolist()}"
            )
        return out
