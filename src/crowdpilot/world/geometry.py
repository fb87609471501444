"""Static obstacle shapes with vectorized signed distances.

Each shape answers :meth:`Shape.signed_distance` for an array of points of shape ``(..., 2)``
(metres), negative inside the shape, positive outside, zero on the boundary. Everything else
(containment, pushing agents out, rasterisation) is derived from it in :mod:`crowdpilot.world.map`.

>>> import numpy as np
>>> Circle(center=(0.0, 0.0), radius=1.0).signed_distance(np.array([[2.0, 0.0]]))
array([1.])
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Shape(Protocol):
    """A closed 2D region in metres."""

    def signed_distance(self, points: FloatArray) -> FloatArray:
        """Signed distance from ``points`` (shape ``(..., 2)``) to the boundary, metres."""
        ...

    def bounding_box(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` in metres."""
        ...


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangle from ``lo`` (lower-left) to ``hi`` (upper-right), metres."""

    lo: tuple[float, float]
    hi: tuple[float, float]

    def __post_init__(self) -> None:
        """Reject empty or inverted rectangles."""
        if not (self.hi[0] > self.lo[0] and self.hi[1] > self.lo[1]):
            raise ValueError(
                f"rectangle needs max > min on both axes, got min={self.lo} max={self.hi}"
            )

    def signed_distance(self, points: FloatArray) -> FloatArray:
        """Signed distance to the rectangle boundary, metres."""
        p = np.asarray(points, dtype=np.float64)
        c = 0.5 * (np.asarray(self.lo) + np.asarray(self.hi))
        half = 0.5 * (np.asarray(self.hi) - np.asarray(self.lo))
        q = np.abs(p - c) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(np.max(q, axis=-1), 0.0)
        return np.asarray(outside + inside, dtype=np.float64)

    def bounding_box(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` in metres."""
        return (self.lo[0], self.lo[1], self.hi[0], self.hi[1])


@dataclass(frozen=True)
class Circle:
    """Disc of ``radius`` metres around ``center``."""

    center: tuple[float, float]
    radius: float

    def __post_init__(self) -> None:
        """Reject non-positive radii."""
        if not self.radius > 0:
            raise ValueError(f"circle radius must be > 0, got {self.radius}")

    def signed_distance(self, points: FloatArray) -> FloatArray:
        """Signed distance to the circle, metres."""
        p = np.asarray(points, dtype=np.float64)
        return np.asarray(np.linalg.norm(p - np.asarray(self.center), axis=-1) - self.radius)

    def bounding_box(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` in metres."""
        x, y = self.center
        r = self.radius
        return (x - r, y - r, x + r, y + r)


def _crossing_edges(v: FloatArray) -> tuple[int, int] | None:
    """The first two non-adjacent edges of the closed polygon ``v`` ``(N, 2)`` that meet.

    ``None`` for a simple polygon. O(N^2): for the few vertices of a map obstacle.
    """
    n = len(v)
    a, b = v, np.roll(v, -1, axis=0)

    def orient(p: FloatArray, q: FloatArray, r: FloatArray) -> FloatArray:
        return np.sign((q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1])
                       - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0]))  # fmt: skip

    for i in range(n):
        j = np.arange(i + 2, n)
        if i == 0:
            j = j[j != n - 1]  # the last edge shares vertex 0 with the first
        if not j.size:
            continue
        o1 = orient(a[i], b[i], a[j])
        o2 = orient(a[i], b[i], b[j])
        o3 = orient(a[j], b[j], a[i][None])
        o4 = orient(a[j], b[j], b[i][None])
        hits = (o1 * o2 <= 0) & (o3 * o4 <= 0)
        # collinear edges only touch if their extents overlap
        collinear = (o1 == 0) & (o2 == 0)
        if collinear.any():
            lo = np.minimum(a[j], b[j])
            hi = np.maximum(a[j], b[j])
            seg_lo, seg_hi = np.minimum(a[i], b[i]), np.maximum(a[i], b[i])
            overlap = np.all((lo <= seg_hi) & (seg_lo <= hi), axis=-1)
            hits = np.where(collinear, overlap, hits)
        if hits.any():
            return i, int(j[np.argmax(hits)])
    return None


@dataclass(frozen=True)
class Polygon:
    """Simple polygon (convex or not) given by its vertices in order, metres."""

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        """Reject polygons with fewer than 3 vertices or zero area."""
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[0] < 3 or v.shape[1] != 2:
            raise ValueError(f"polygon needs at least 3 vertices [x, y], got {self.vertices}")
        x, y = v[:, 0], v[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        if area <= 1e-12:
            raise ValueError("polygon has zero area")
        same = np.flatnonzero(np.all(v == np.roll(v, -1, axis=0), axis=1))
        if same.size:
            k = int(same[0])
            raise ValueError(
                f"polygon repeats vertex {list(self.vertices[k])} (vertices {k} and "
                f"{(k + 1) % len(v)}; a closed ring lists its first vertex once)"
            )
        crossing = _crossing_edges(v)
        if crossing is not None:
            i, j = crossing
            raise ValueError(
                f"polygon is not simple: edge {i} ({list(self.vertices[i])} to "
                f"{list(self.vertices[(i + 1) % len(v)])}) meets edge {j} "
                f"({list(self.vertices[j])} to {list(self.vertices[(j + 1) % len(v)])})"
            )

    def signed_distance(self, points: FloatArray) -> FloatArray:
        """Signed distance to the polygon boundary (even-odd rule for inside), metres."""
        p = np.asarray(points, dtype=np.float64)
        flat = p.reshape(-1, 1, 2)
        a = np.asarray(self.vertices, dtype=np.float64)[None]
        b = np.roll(a, -1, axis=1)
        ab = b - a
        ap = flat - a
        t = np.clip(np.sum(ap * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
        closest = a + t[..., None] * ab
        dist = np.min(np.linalg.norm(flat - closest, axis=-1), axis=1)
        px, py = flat[..., 0], flat[..., 1]
        ay, by = a[..., 1], b[..., 1]
        crosses = (ay > py) != (by > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = a[..., 0] + (py - ay) * ab[..., 0] / ab[..., 1]
        inside = np.sum(crosses & (px < x_at), axis=1) % 2 == 1
        return np.where(inside, -dist, dist).reshape(p.shape[:-1])

    def bounding_box(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` in metres."""
        v = np.asarray(self.vertices)
        return (
            float(v[:, 0].min()),
            float(v[:, 1].min()),
            float(v[:, 0].max()),
            float(v[:, 1].max()),
        )
