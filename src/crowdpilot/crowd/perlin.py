"""Improved Perlin gradient noise (Perlin 2002), vectorised with numpy.

The noise is the ``z = 0`` slice of Ken Perlin's *improved noise*:

1. a permutation table ``p`` of ``0..255`` (here a seeded shuffle, see :func:`permutation`)
   concatenated with itself, so nested lookups need no modulo;
2. lattice cell ``X = floor(x) & 255`` and fractional offset ``x - floor(x)`` (same for ``y``);
3. the quintic fade ``6t^5 - 15t^4 + 10t^3`` (continuous second derivative);
4. corner hashes ``p[p[X] + Y]`` (with ``+1`` offsets per corner; ``Z = 0``);
5. the low 4 bits of a hash select one of the 12 cube-edge gradients (16 entries, 4 repeated),
   dotted with the offset from the corner to the point;
6. bilinear interpolation of the four corner values with the faded weights (the ``z`` weight
   of the 3-D algorithm is ``fade(0) = 0``, so only the ``z = 0`` face contributes).

Properties (tested in ``tests/crowd/test_perlin.py``): exactly 0 at every integer lattice
point, continuous (indeed C2) across cell borders, period 256 in each axis, values in
``[-1, 1]`` (on a 2-D slice about ``[-0.9, 0.9]``, mean 0, standard deviation about 0.25).

Because the noise vanishes on the lattice, sampling it at integer coordinates (for example at
``10 * position`` with positions on a 0.1 m grid) gives 0 everywhere; :func:`noise_image`
therefore samples at a non-integer ``frequency`` and a random sub-lattice offset.

>>> import numpy as np
>>> perm = permutation(np.random.default_rng(0))
>>> float(perlin2(np.array(3.0), np.array(7.0), perm))
0.0
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Period of the noise in lattice units (size of the permutation table).
PERIOD = 256


def permutation(rng: np.random.Generator, batch_shape: tuple[int, ...] = ()) -> IntArray:
    """Seeded permutation tables for :func:`perlin2`.

    Args:
        rng: Source of the shuffle.
        batch_shape: ``()`` for one table, ``(B,)`` (or any shape) for one table per world.

    Returns:
        Tables of shape ``(*batch_shape, 512)``: a permutation of ``0..255`` repeated twice.
    """
    b = tuple(batch_shape)
    keys = rng.random((*b, PERIOD))
    p = np.argsort(keys, axis=-1).astype(np.int64)
    return np.concatenate([p, p], axis=-1)


def _fade(t: FloatArray) -> FloatArray:
    """Perlin's 2002 quintic fade ``6t^5 - 15t^4 + 10t^3``."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def _grad(h: IntArray, x: FloatArray, y: FloatArray) -> FloatArray:
    """Dot product of the hashed cube-edge gradient with ``(x, y, 0)``."""
    h = h & 15
    u = np.where(h < 8, x, y)
    # For h >= 4 the second component is x (h = 12, 14) or z = 0 (every other h >= 4).
    v = np.where(h < 4, y, np.where((h == 12) | (h == 14), x, 0.0))
    return np.where(h & 1 == 0, u, -u) + np.where(h & 2 == 0, v, -v)


def _lookup(perm: IntArray, idx: IntArray) -> IntArray:
    """``perm[..., idx]`` where ``perm`` is one table or one table per leading batch index."""
    if perm.ndim == 1:
        return perm[idx]
    lead = perm.shape[:-1]
    if idx.shape[: len(lead)] != lead:
        raise ValueError(
            f"coordinates of shape {idx.shape} do not start with the permutation batch shape {lead}"
        )
    flat = perm.reshape(-1, perm.shape[-1])
    i = idx.reshape(flat.shape[0], -1)
    return np.take_along_axis(flat, i, axis=1).reshape(idx.shape)


def perlin2(x: FloatArray, y: FloatArray, perm: IntArray) -> FloatArray:
    """Improved Perlin noise on the plane ``z = 0``, evaluated elementwise.

    Args:
        x: Coordinates in lattice units, any shape (broadcast with ``y``).
        y: Coordinates in lattice units, broadcastable with ``x``.
        perm: A table from :func:`permutation`, shape ``(512,)``, or one table per world,
            shape ``(*batch, 512)``; then the broadcast coordinates must have shape
            ``(*batch, ...)`` and world ``b`` uses table ``perm[b]``.

    Returns:
        Noise values in ``[-1, 1]``, the broadcast shape of ``x`` and ``y``.
    """
    perm = np.asarray(perm)
    if perm.shape[-1:] != (2 * PERIOD,) or not np.issubdtype(perm.dtype, np.integer):
        raise ValueError(f"perm must be an integer table of shape (..., 512), got {perm.shape}")
    xb, yb = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    if not (np.all(np.isfinite(xb)) and np.all(np.isfinite(yb))):
        raise ValueError("perlin2 coordinates contain NaN or inf")
    fx, fy = np.floor(xb), np.floor(yb)
    xi = fx.astype(np.int64) & (PERIOD - 1)
    yi = fy.astype(np.int64) & (PERIOD - 1)
    xf, yf = xb - fx, yb - fy
    u, v = _fade(xf), _fade(yf)
    a = _lookup(perm, xi) + yi
    b = _lookup(perm, xi + 1) + yi
    aa, ab = _lookup(perm, a), _lookup(perm, a + 1)
    ba, bb = _lookup(perm, b), _lookup(perm, b + 1)
    # Third lookup of the 3-D algorithm with Z = 0: p[AA + 0] etc.
    g_aa = _grad(_lookup(perm, aa), xf, yf)
    g_ba = _grad(_lookup(perm, ba), xf - 1.0, yf)
    g_ab = _grad(_lookup(perm, ab), xf, yf - 1.0)
    g_bb = _grad(_lookup(perm, bb), xf - 1.0, yf - 1.0)
    bottom = g_aa + u * (g_ba - g_aa)
    top = g_ab + u * (g_bb - g_ab)
    return np.asarray(bottom + v * (top - bottom))


def noise_image(
    shape: tuple[int, int],
    frequency: float,
    rng: np.random.Generator,
    octaves: int = 1,
    batch_shape: tuple[int, ...] = (),
    persistence: float = 0.5,
    dtype: type = np.float64,
) -> FloatArray:
    """A Perlin noise matrix (the per-episode noise field), one per world.

    Entry ``[..., i, j]`` (row ``i`` = y) is
    ``sum_k a^k perlin2(f 2^k (j + ox), f 2^k (i + oy)) / sum_k a^k`` with ``f = frequency``
    lattice units per matrix cell, ``a = persistence`` and a random offset ``(ox, oy)`` in
    ``[0, 1/f)^2`` cells drawn per world. The random offset keeps the lattice points (where the
    noise is exactly 0) off the matrix's regular grid; each world also gets its own permutation.
    Dividing by ``sum_k a^k`` keeps values in ``[-1, 1]`` for any number of octaves.
    The matrix is filled by a numba-compiled scalar twin of :func:`perlin2` (same arithmetic,
    tested equal to it), about 0.3 s for 1024 matrices of 110 x 110 cells.

    Args:
        shape: ``(rows, cols)`` of each matrix, both >= 1.
        frequency: Lattice units per matrix cell, > 0; e.g. ``0.05`` gives noise features about
            20 cells wide. Integer values would put every cell on the lattice (all zeros) and
            are rejected.
        rng: Source of the permutations and offsets.
        octaves: Number of octaves (fBm), >= 1.
        batch_shape: ``()`` for one matrix, ``(B,)`` for one per world.
        persistence: Amplitude ratio between successive octaves, in ``(0, 1]``.
        dtype: Floating dtype of the result (``np.float32`` halves the memory).

    Returns:
        Array of shape ``(*batch_shape, rows, cols)`` with values in ``[-1, 1]``.
    """
    rows, cols = (int(shape[0]), int(shape[1]))
    if rows < 1 or cols < 1:
        raise ValueError(f"shape must be two positive sizes, got {shape}")
    if not (np.isfinite(frequency) and frequency > 0):
        raise ValueError(f"frequency must be > 0 lattice units per cell, got {frequency}")
    if float(frequency).is_integer():
        raise ValueError(
            f"frequency must not be an integer (noise is 0 on the lattice), got {frequency}"
        )
    if octaves < 1:
        raise ValueError(f"octaves must be >= 1, got {octaves}")
    if not (0 < persistence <= 1):
        raise ValueError(f"persistence must be in (0, 1], got {persistence}")
    b = tuple(batch_shape)
    perm = permutation(rng, b)
    offset = rng.random((*b, 2)) / frequency  # cells
    flat = _image_kernel(
        perm.reshape(-1, 2 * PERIOD),
        offset.reshape(-1, 2),
        rows,
        cols,
        float(frequency),
        int(octaves),
        float(persistence),
    )
    return np.asarray(flat.reshape(*b, rows, cols), dtype=dtype)


@numba.njit(cache=True, inline="always")
def _grad_nb(h: int, x: float, y: float) -> float:
    """Scalar twin of :func:`_grad` for the compiled image kernel."""
    h &= 15
    u = x if h < 8 else y
    if h < 4:
        v = y
    elif h == 12 or h == 14:
        v = x
    else:
        v = 0.0
    return (u if (h & 1) == 0 else -u) + (v if (h & 2) == 0 else -v)


@numba.njit(cache=True, inline="always")
def _perlin_nb(p: IntArray, x: float, y: float) -> float:
    """Scalar twin of :func:`perlin2` (same arithmetic, so the same values)."""
    fx, fy = np.floor(x), np.floor(y)
    xi, yi = int(fx) & 255, int(fy) & 255
    xf, yf = x - fx, y - fy
    u = xf * xf * xf * (xf * (xf * 6.0 - 15.0) + 10.0)
    v = yf * yf * yf * (yf * (yf * 6.0 - 15.0) + 10.0)
    a, b = p[xi] + yi, p[xi + 1] + yi
    g_aa = _grad_nb(p[p[a]], xf, yf)
    g_ba = _grad_nb(p[p[b]], xf - 1.0, yf)
    g_ab = _grad_nb(p[p[a + 1]], xf, yf - 1.0)
    g_bb = _grad_nb(p[p[b + 1]], xf - 1.0, yf - 1.0)
    bottom = g_aa + u * (g_ba - g_aa)
    top = g_ab + u * (g_bb - g_ab)
    return bottom + v * (top - bottom)


@numba.njit(cache=True)
def _image_kernel(
    perm: IntArray,
    offset: FloatArray,
    rows: int,
    cols: int,
    frequency: float,
    octaves: int,
    persistence: float,
) -> FloatArray:
    """Fill ``(W, rows, cols)`` noise matrices, world ``w`` with table ``perm[w]``."""
    n_worlds = perm.shape[0]
    out = np.zeros((n_worlds, rows, cols))
    norm = 0.0
    amp = 1.0
    for _ in range(octaves):
        norm += amp
        amp *= persistence
    for w in range(n_worlds):
        p = perm[w]
        for i in range(rows):
            for j in range(cols):
                total = 0.0
                amp = 1.0
                f = frequency
                for _ in range(octaves):
                    total += amp * _perlin_nb(p, f * (j + offset[w, 0]), f * (i + offset[w, 1]))
                    amp *= persistence
                    f *= 2.0
                out[w, i, j] = total / norm
    return out
