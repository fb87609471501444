"""Safety-Gymnasium's pseudo-lidar (one 16-bin vector per object kind) and a wall ray-cast.

Sensor frame: the axes of Safety-Gymnasium's Car body, in which the robot drives along
**-y**: ``x`` points to the robot's left, ``y`` backwards. An object at world offset
``(dx, dy)`` from a robot heading ``psi`` has sensor coordinates
``zx = -dx sin(psi) + dy cos(psi)``, ``zy = -(dx cos(psi) + dy sin(psi))``.

Pseudo-lidar (``_obs_lidar_pseudo``): bin ``b = floor(ang / (2 pi / 16))`` of
``ang = atan2(zy, zx) mod 2 pi`` (bin 0 starts at the left, bins turn counter-clockwise, so
straight ahead is 270 deg, bin 12), reading ``max(0, 1 - d / max_dist)`` for the centre
distance ``d``, combined over objects with ``max``; with aliasing the bin after gets
``frac * reading`` and the bin before ``(1 - frac) * reading``, ``frac`` the position inside
the bin. Object sizes are ignored (centre-to-centre), exactly as there.

Walls (``Crowd``'s static obstacles and map border) are not points: for them each bin casts a
ray from the robot centre at the bin's centre angle and reads ``max(0, 1 - d / max_dist)`` of
the distance to the first wall surface (a natural lidar with the pseudo-lidar's encoding).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowdpilot.crowd.state import FloatArray
from crowdpilot.navigation.config import NUM_BINS
from crowdpilot.navigation.fastmath import atan2

TWO_PI = 2.0 * math.pi
BIN_SIZE = TWO_PI / NUM_BINS


@numba.njit(cache=True, inline="always")
def lidar_point(
    out: np.ndarray, w: int, off: int, zx: float, zy: float, max_dist: float, alias: bool
) -> tuple[int, float]:
    """Add one object at sensor coordinates ``(zx, zy)`` to the bins ``out[w, off:off+16]``.

    Returns:
        ``(bin, reading)``; bin -1 when the object is out of range (nothing written).
    """
    d2 = zx * zx + zy * zy
    if d2 >= max_dist * max_dist:
        return -1, 0.0
    reading = 1.0 - math.sqrt(d2) / max_dist
    return lidar_reading(out, w, off, zx, zy, reading, alias), reading


@numba.njit(cache=True, inline="always")
def lidar_reading(
    out: np.ndarray, w: int, off: int, zx: float, zy: float, reading: float, alias: bool
) -> int:
    """Max ``reading`` (in range, > 0) of an object at ``(zx, zy)`` into its bin(s); the bin.

    The second half of :func:`lidar_point`, for callers that already have the distance.
    """
    return lidar_bin(out, w, off, atan2(zy, zx), reading, alias)


@numba.njit(cache=True, inline="always")
def lidar_bin(out: np.ndarray, w: int, off: int, ang: float, reading: float, alias: bool) -> int:
    """:func:`lidar_reading` for an object at bearing ``ang = atan2(zy, zx)`` (radians)."""
    ang = ang + TWO_PI if ang < 0.0 else ang
    b = min(int(ang * (1.0 / BIN_SIZE)), NUM_BINS - 1)
    cur = out[w, off + b]
    out[w, off + b] = reading if reading > cur else cur
    if alias:
        frac = ang * (1.0 / BIN_SIZE) - b
        nxt = off + ((b + 1) & (NUM_BINS - 1))
        prv = off + ((b + NUM_BINS - 1) & (NUM_BINS - 1))
        a = frac * reading
        cur = out[w, nxt]
        out[w, nxt] = a if a > cur else cur
        a = reading - a
        cur = out[w, prv]
        out[w, prv] = a if a > cur else cur
    return b


@numba.njit(cache=True, inline="always")
def ray_walls(
    px: float,
    py: float,
    dx: float,
    dy: float,
    segments: FloatArray,
    circles: FloatArray,
    max_dist: float,
) -> float:
    """Distance (metres) along the unit ray ``(dx, dy)`` from ``(px, py)`` to the first wall.

    Args:
        px: Ray origin x, metres.
        py: Ray origin y, metres.
        dx: Unit direction x.
        dy: Unit direction y.
        segments: Wall segments ``(S, 4)``: ``x0, y0, x1, y1``, metres.
        circles: Circular obstacles ``(C, 3)``: ``cx, cy, r``, metres.
        max_dist: Returned when nothing is hit closer.
    """
    best = max_dist
    for k in range(segments.shape[0]):
        ax, ay = segments[k, 0], segments[k, 1]
        ex, ey = segments[k, 2] - ax, segments[k, 3] - ay
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        qx, qy = ax - px, ay - py
        t = (qx * ey - qy * ex) / den
        s = (qx * dy - qy * dx) / den
        if 0.0 <= t < best and 0.0 <= s <= 1.0:
            best = t
    for k in range(circles.shape[0]):
        qx, qy = px - circles[k, 0], py - circles[k, 1]
        b = qx * dx + qy * dy
        c = qx * qx + qy * qy - circles[k, 2] * circles[k, 2]
        disc = b * b - c
        if disc < 0.0:
            continue
        t = 0.0 if c < 0.0 else -b - math.sqrt(disc)  # inside the circle: distance 0
        if 0.0 <= t < best:
            best = t
    return best


@numba.njit(cache=True)
def _pseudo_lidar_kernel(zs: FloatArray, max_dist: float, alias: bool) -> FloatArray:
    out = np.zeros((1, NUM_BINS))
    for k in range(zs.shape[0]):
        lidar_point(out, 0, 0, zs[k, 0], zs[k, 1], max_dist, alias)
    return out[0]


def to_sensor_frame(
    points: FloatArray, robot_xy: tuple[float, float] | FloatArray, heading: float
) -> FloatArray:
    """World points ``(M, 2)`` to sensor coordinates ``(M, 2)`` of a robot at ``robot_xy``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    d = p - np.asarray(robot_xy, dtype=np.float64)
    c, s = math.cos(heading), math.sin(heading)
    return np.stack([-d[:, 0] * s + d[:, 1] * c, -(d[:, 0] * c + d[:, 1] * s)], axis=-1)


def pseudo_lidar(
    points: FloatArray,
    robot_xy: tuple[float, float] | FloatArray = (0.0, 0.0),
    heading: float = 0.0,
    max_dist: float = 3.0,
    alias: bool = True,
) -> FloatArray:
    """The 16 pseudo-lidar bins of objects at world ``points`` (shape ``(M, 2)``, metres).

    Same compiled code as the environments use.

    >>> ahead = pseudo_lidar([[1.5, 0.0]], heading=0.0, alias=False)  # 1.5 m straight ahead
    >>> int(ahead.argmax()), round(float(ahead.max()), 3)
    (12, 0.5)
    """
    z = to_sensor_frame(points, robot_xy, heading)
    return np.asarray(_pseudo_lidar_kernel(np.ascontiguousarray(z), float(max_dist), bool(alias)))
