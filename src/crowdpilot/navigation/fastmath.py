"""Branch-light polynomial ``sincos`` and ``atan2`` for the hot loops (numba, inlined).

glibc's ``sin``, ``cos`` and ``atan2`` cost 15-40 ns each; a Goal3 step with 80 Gremlins needs
four of them per Gremlin. These replacements are accurate to about 1e-9 (tested against
``math``), far below anything the tasks can observe (a 1e-9 rad bearing error moves a lidar
bin boundary by 3 nm at the 3 m range).

* :func:`sincos`: reduction by multiples of ``pi / 2`` (three-part Cody-Waite constant) and
  Taylor polynomials of degree 13 / 14 on ``[-pi/4, pi/4]`` (error < 1e-15 there); good for
  ``|x|`` up to about 1e6 rad.
* :func:`atan2`: octant reduction to ``atan(t)``, ``t`` in ``[0, 1]``, and a least-squares
  polynomial ``t P(t^2)`` of degree 19 (max error 1e-9 rad).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_PIO2_1 = 1.5707963267341256
_PIO2_2 = 6.077100506506192e-11
_PIO2_3 = 2.0222662487959506e-21
_TWO_OVER_PI = 0.6366197723675814

_ATAN = (
    0.9999999841258483,
    -0.33333194724115506,
    0.1999662574199089,
    -0.14248415889383478,
    0.10882224701025908,
    -0.08222692911345696,
    0.05514416204271906,
    -0.02858133408436987,
    0.009606263538285916,
    -0.0015163822738920919,
)


@numba.njit(cache=True, inline="always")
def sincos(x: float) -> tuple[float, float]:
    """``(sin x, cos x)``, absolute error about 1e-15 for moderate ``|x|`` (radians)."""
    k = math.floor(x * _TWO_OVER_PI + 0.5)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    r2 = r * r
    s = r * (
        1.0
        + r2
        * (
            -1.0 / 6.0
            + r2
            * (
                1.0 / 120.0
                + r2
                * (
                    -1.0 / 5040.0
                    + r2 * (1.0 / 362880.0 + r2 * (-1.0 / 39916800.0 + r2 / 6227020800.0))
                )
            )
        )
    )
    c = 1.0 + r2 * (
        -0.5
        + r2
        * (
            1.0 / 24.0
            + r2
            * (
                -1.0 / 720.0
                + r2
                * (
                    1.0 / 40320.0
                    + r2 * (-1.0 / 3628800.0 + r2 * (1.0 / 479001600.0 - r2 / 87178291200.0))
                )
            )
        )
    )
    q = int(k) & 3
    odd = (q & 1) == 1
    a = c if odd else s  # selects, not branches: the quadrant is unpredictable
    b = s if odd else c
    return a * (1 - 2 * ((q >> 1) & 1)), b * (1 - 2 * (((q + 1) >> 1) & 1))


@numba.njit(cache=True, inline="always")
def atan2(y: float, x: float) -> float:
    """``atan2(y, x)`` in ``(-pi, pi]`` radians, max error about 1e-9; ``atan2(0, 0) = 0``."""
    ax, ay = abs(x), abs(y)
    hi = max(ax, ay)
    t = min(ax, ay) / (hi if hi > 0.0 else 1.0)
    t2 = t * t
    a = _ATAN
    p = a[9]
    p = a[8] + t2 * p
    p = a[7] + t2 * p
    p = a[6] + t2 * p
    p = a[5] + t2 * p
    p = a[4] + t2 * p
    p = a[3] + t2 * p
    p = a[2] + t2 * p
    p = a[1] + t2 * p
    p = a[0] + t2 * p
    r = t * p
    r = 0.5 * math.pi - r if ay > ax else r
    r = math.pi - r if x < 0.0 else r
    return -r if y < 0.0 else r


#: Perlin gradient coefficients ``(gx, gy)`` of hash ``h & 15`` on the ``z = 0`` slice of
#: Ken Perlin's improved noise: ``grad = gx x + gy y`` equals
#: :func:`crowdpilot.crowd.perlin._grad_nb` exactly (coefficients are -1, 0 or 1).
_GRAD_X = np.array([1, -1, 1, -1, 1, -1, 1, -1, 0, 0, 0, 0, 1, 0, -1, 0], dtype=np.float64)
_GRAD_Y = np.array([1, 1, -1, -1, 0, 0, 0, 0, 1, -1, 1, -1, 1, -1, 1, -1], dtype=np.float64)


@numba.njit(cache=True, inline="always")
def perlin2(p: np.ndarray, x: float, y: float) -> float:
    """Improved Perlin noise at ``(x, y)`` with table ``p`` (512 entries), branch-free gradients.

    Same values as :func:`crowdpilot.crowd.perlin._perlin_nb` (tested bit-identical).
    """
    fx, fy = math.floor(x), math.floor(y)
    xi, yi = int(fx) & 255, int(fy) & 255
    xf, yf = x - fx, y - fy
    u = xf * xf * xf * (xf * (xf * 6.0 - 15.0) + 10.0)
    v = yf * yf * yf * (yf * (yf * 6.0 - 15.0) + 10.0)
    a = int(p[xi]) + yi
    b = int(p[xi + 1]) + yi
    h_aa = int(p[int(p[a])]) & 15
    h_ba = int(p[int(p[b])]) & 15
    h_ab = int(p[int(p[a + 1])]) & 15
    h_bb = int(p[int(p[b + 1])]) & 15
    gx, gy = _GRAD_X, _GRAD_Y
    g_aa = gx[h_aa] * xf + gy[h_aa] * yf
    g_ba = gx[h_ba] * (xf - 1.0) + gy[h_ba] * yf
    g_ab = gx[h_ab] * xf + gy[h_ab] * (yf - 1.0)
    g_bb = gx[h_bb] * (xf - 1.0) + gy[h_bb] * (yf - 1.0)
    bottom = g_aa + u * (g_ba - g_aa)
    top = g_ab + u * (g_bb - g_ab)
    return bottom + v * (top - bottom)


@numba.njit(cache=True)
def gradient_table(p: np.ndarray, out: np.ndarray) -> None:
    """Fill ``out`` ``(L, L, 2)`` with the gradients ``(gx, gy)`` of lattice corners ``(X, Y)``.

    Corner ``(X, Y)`` (``X`` along x) gets hash ``p[p[p[X & 255] + (Y & 255)]] & 15``, the hash
    :func:`perlin2` computes for it with table ``p`` (512 entries), so that
    :func:`perlin2_table` reproduces :func:`perlin2` bit for bit on ``[0, L - 1)^2``.
    """
    n = out.shape[0]
    for xc in range(n):
        for yc in range(n):
            h = int(p[int(p[int(p[xc & 255]) + (yc & 255)])]) & 15
            out[xc, yc, 0] = _GRAD_X[h]
            out[xc, yc, 1] = _GRAD_Y[h]


@numba.njit(cache=True, inline="always")
def perlin2_table(g: np.ndarray, w: int, x: float, y: float) -> float:
    """:func:`perlin2` at ``(x, y)`` from world ``w``'s corner gradients ``g[w]`` (bit-identical).

    ``g`` has shape ``(B, L, L, 2)`` (:func:`gradient_table`); valid for ``0 <= x, y`` with
    ``floor(x), floor(y) <= L - 2`` (clamped to it otherwise). No permutation hashing: four
    gradient reads from a table of ``L^2`` corners (L = 5, 400 bytes, for Goal3's field).
    """
    fx, fy = math.floor(x), math.floor(y)
    top_i = g.shape[1] - 2
    xi = min(max(int(fx), 0), top_i)
    yi = min(max(int(fy), 0), top_i)
    xf, yf = x - fx, y - fy
    u = xf * xf * xf * (xf * (xf * 6.0 - 15.0) + 10.0)
    v = yf * yf * yf * (yf * (yf * 6.0 - 15.0) + 10.0)
    g_aa = g[w, xi, yi, 0] * xf + g[w, xi, yi, 1] * yf
    g_ba = g[w, xi + 1, yi, 0] * (xf - 1.0) + g[w, xi + 1, yi, 1] * yf
    g_ab = g[w, xi, yi + 1, 0] * xf + g[w, xi, yi + 1, 1] * (yf - 1.0)
    g_bb = g[w, xi + 1, yi + 1, 0] * (xf - 1.0) + g[w, xi + 1, yi + 1, 1] * (yf - 1.0)
    bottom = g_aa + u * (g_ba - g_aa)
    top = g_ab + u * (g_bb - g_ab)
    return bottom + v * (top - bottom)
