"""Transition features for crowd-navigation IRL (Henry et al., ICRA 2010), with a registry.

A transition ``(s, a)`` enters state ``s' = nxt[s, a] = (iy', ix', o')``. Its feature vector is

    f_k(s, a) = scale_k(s, a) * (phi[s', k] + psi[a, k] + edge[s, a, k])

with ``scale_k = length(s, a)`` (metres) for *per-metre* features and 1 otherwise. ``phi`` comes
from ``"cell"`` features (functions of the entered cell and, optionally, its heading), ``psi``
from ``"action"`` features (functions of the turn) and ``edge`` from general ``"edge"`` features
(``(S, A)`` arrays). With per-metre indicators the cost ``theta . f`` is a cost per metre
travelled in each situation. All values are float64 and >= 0 for the built-in features, so
``theta >= 0`` gives non-negative costs (required by A*).

Built-in features (registered under these names; factories take the bin edges):

=====================  =====  ============================================================
name                   cols   definition (entered cell ``c'``, new heading ``o'``)
=====================  =====  ============================================================
``distance``           1      1 per metre travelled.
``density``            3      density bins low / medium / high (people per cell; default
                              edges 0.05, 0.25, 0.6; below 0.05 = empty, no column).
``flow``               9      flow speed bin (slow [0.05, 0.4), medium [0.4, 0.9), fast
                              >= 0.9 m/s) x direction of the mean velocity relative to
                              ``o'``: with (< 45 deg), across (45-135 deg), against (> 135
                              deg). Only in non-empty cells (density >= 0.05).
``density_direction``  6      density bin x {across, against} (the "against the flow only
                              matters when dense" conjunction). "with" is omitted: it is
                              the complement and would make the set collinear with
                              ``density``. Needs speed >= 0.05 m/s.
``turn``               2      1 per metre for a 45-degree (``turn_45``) or 90-degree
                              (``turn_90``) turn of the action.
``obstacle``           2      clearance of ``c'`` (metres from its centre to the nearest
                              blocked cell or map edge, minus h/2): ``< 0.5`` (near) and
                              ``[0.5, 1.0)`` (close).
``constant``           1      1 per step (not per metre; distinguishes diagonal moves).
=====================  =====  ============================================================

Add a feature with :func:`register_feature` (a :class:`FeatureDef`) and list its name in a
:class:`FeatureSet`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy import ndimage

from crowdpilot.irl.lattice import HEADING_UNIT, FloatArray, IntArray, Lattice

FeatureKind = Literal["cell", "action", "edge"]


@dataclass(frozen=True)
class FieldContext:
    """Crowd fields on a rectangular (sub-)grid, the input of feature functions.

    Attributes:
        density: ``(h, w)`` people per cell (Continuum-Crowds splatted density).
        velocity: ``(h, w, 2)`` mean crowd velocity ``(vx, vy)``, m/s.
        blocked: ``(h, w)`` bool obstacle mask.
        clearance: ``(h, w)`` metres from each cell centre to the nearest blocked cell or
            map edge, minus ``cell_size / 2`` (0 in blocked cells).
        cell_size: Cell edge, metres.
        lattice: The lattice over this (sub-)grid (for ``"edge"`` and ``"action"`` features).
    """

    density: FloatArray
    velocity: FloatArray
    blocked: NDArray[np.bool_]
    clearance: FloatArray
    cell_size: float
    lattice: Lattice


@dataclass(frozen=True)
class FeatureDef:
    """A named feature group.

    Attributes:
        name: Registry key.
        kind: ``"cell"``: ``fn(ctx) -> (h, w, n)`` or ``(h, w, 8, n)`` values of the entered
            cell (and heading); ``"action"``: ``fn(ctx) -> (A, n)`` values per action (turn);
            ``"edge"``: ``fn(ctx) -> (S_sub, A, n)`` values per transition.
        fn: The feature function (must return float arrays, no NaN).
        labels: Names of the ``n`` columns.
        per_metre: Multiply by the move length (metres) so the weight is a cost per metre.
        doc: Units and bins, for humans.
    """

    name: str
    kind: FeatureKind
    fn: Callable[[FieldContext], NDArray[np.float64]]
    labels: tuple[str, ...]
    per_metre: bool = True
    doc: str = ""

    def __post_init__(self) -> None:
        """Validate kind and labels."""
        if self.kind not in ("cell", "action", "edge"):
            raise ValueError(f"kind must be 'cell', 'action' or 'edge', got {self.kind!r}")
        if not self.labels:
            raise ValueError(f"feature {self.name!r}: labels must not be empty")


_REGISTRY: dict[str, FeatureDef] = {}


def register_feature(defn: FeatureDef, overwrite: bool = False) -> None:
    """Add a feature group to the registry under ``defn.name``."""
    if defn.name in _REGISTRY and not overwrite:
        raise ValueError(f"feature {defn.name!r} already registered (pass overwrite=True)")
    _REGISTRY[defn.name] = defn


def get_feature(name: str) -> FeatureDef:
    """Look up a registered feature group."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown feature {name!r}; registered: {sorted(_REGISTRY)}") from None


def feature_names() -> list[str]:
    """Names of all registered feature groups."""
    return sorted(_REGISTRY)


def _bins(x: FloatArray, edges: Sequence[float]) -> FloatArray:
    """One-hot ``(..., len(edges))``: column i is ``edges[i] <= x < edges[i+1]``."""
    xf = np.ascontiguousarray(x, dtype=np.float64)
    e = np.asarray([*list(edges), np.inf], dtype=np.float64)
    return _one_hot(xf.ravel(), e).reshape(*xf.shape, len(e) - 1)


@njit(cache=True)
def _one_hot(x: FloatArray, e: FloatArray) -> FloatArray:
    """``(n, m)`` one-hot of ``x (n,)`` in bins ``[e[k], e[k+1])``, ``e (m + 1,)``."""
    n, m = x.shape[0], e.shape[0] - 1
    out = np.zeros((n, m))
    for i in range(n):
        for k in range(m):
            if x[i] >= e[k] and x[i] < e[k + 1]:
                out[i, k] = 1.0
    return out


@njit(cache=True)
def _directions(vx: float, vy: float, unit: FloatArray, min_speed: float, out: IntArray) -> bool:
    """Flow direction vs each heading into ``out (8,)``: 0 with, 1 across, 2 against.

    Returns False (``out`` untouched) when the speed is below ``min_speed`` (no direction).
    """
    speed = math.sqrt(vx * vx + vy * vy)
    if not speed >= min_speed:
        return False
    c45 = math.cos(math.pi / 4) - 1e-9
    den = max(speed, 1e-12)
    for o in range(8):
        cos = (vx * unit[o, 0] + vy * unit[o, 1]) / den
        out[o] = 0 if cos > c45 else (2 if cos < -c45 else 1)
    return True


@njit(cache=True)
def _direction_one_hot(v: FloatArray, unit: FloatArray, min_speed: float) -> FloatArray:
    """``(n, 8, 3)`` with / across / against one-hot of velocities ``v (n, 2)`` per heading."""
    n = v.shape[0]
    out = np.zeros((n, 8, 3))
    dirs = np.empty(8, dtype=np.int64)
    for i in range(n):
        if _directions(v[i, 0], v[i, 1], unit, min_speed, dirs):
            for o in range(8):
                out[i, o, dirs[o]] = 1.0
    return out


def _direction_bins(velocity: FloatArray, min_speed: float) -> FloatArray:
    """``(h, w, 8, 3)`` one-hot with / across / against of the flow relative to each heading."""
    v = np.ascontiguousarray(velocity, dtype=np.float64)
    out = _direction_one_hot(v.reshape(-1, 2), HEADING_UNIT, float(min_speed))
    return out.reshape(*v.shape[:-1], 8, 3)


@njit(cache=True)
def _binned_directions(
    x: FloatArray,
    v: FloatArray,
    e: FloatArray,
    gate: FloatArray,
    gate_min: float,
    min_speed: float,
    unit: FloatArray,
    first_dir: int,
) -> FloatArray:
    """``(n, 8, m * nd)`` indicators ``bin_k(x) * dir_d(v, o)`` where ``gate >= gate_min``.

    ``bin_k(x)`` is ``e[k] <= x < e[k + 1]`` (``e (m + 1,)``) and ``dir_d`` the one-hot flow
    direction (:func:`_directions`) restricted to ``d >= first_dir`` (``nd = 3 - first_dir``).
    """
    n, m = x.shape[0], e.shape[0] - 1
    nd = 3 - first_dir
    out = np.zeros((n, 8, m * nd))
    dirs = np.empty(8, dtype=np.int64)
    for i in range(n):
        if not gate[i] >= gate_min:
            continue
        if not _directions(v[i, 0], v[i, 1], unit, min_speed, dirs):
            continue
        for k in range(m):
            if x[i] >= e[k] and x[i] < e[k + 1]:
                for o in range(8):
                    if dirs[o] >= first_dir:
                        out[i, o, k * nd + dirs[o] - first_dir] = 1.0
    return out


def distance_feature() -> FeatureDef:
    """Distance travelled: 1 per metre (column ``distance``)."""
    return FeatureDef(
        "distance",
        "cell",
        lambda ctx: np.ones((*ctx.density.shape, 1)),
        ("distance",),
        doc="metres travelled",
    )


def density_feature(edges: Sequence[float] = (0.05, 0.25, 0.6)) -> FeatureDef:
    """Density of the entered cell (people per cell), one-hot low / medium / high per metre."""
    e = tuple(float(x) for x in edges)
    if len(e) != 3 or list(e) != sorted(e) or e[0] <= 0:
        raise ValueError(f"density edges must be 3 increasing positive numbers, got {edges}")
    return FeatureDef(
        "density",
        "cell",
        lambda ctx: _bins(ctx.density, e),
        ("density_low", "density_medium", "density_high"),
        doc=f"people per cell; bins [{e[0]},{e[1]}), [{e[1]},{e[2]}), >= {e[2]}; per metre",
    )


def flow_feature(
    speed_edges: Sequence[float] = (0.05, 0.4, 0.9), min_density: float = 0.05
) -> FeatureDef:
    """Flow speed bin x direction (with / across / against) relative to the new heading."""
    e = tuple(float(x) for x in speed_edges)
    if len(e) != 3 or list(e) != sorted(e) or e[0] <= 0:
        raise ValueError(f"speed edges must be 3 increasing positive numbers, got {speed_edges}")

    def fn(ctx: FieldContext) -> FloatArray:
        h, w = ctx.density.shape
        v = np.ascontiguousarray(ctx.velocity, dtype=np.float64).reshape(h * w, 2)
        speed = np.linalg.norm(v, axis=-1)
        rho = np.ascontiguousarray(ctx.density, dtype=np.float64).ravel()
        out = _binned_directions(speed, v, bin_e, rho, min_density, e[0], HEADING_UNIT, 0)
        return out.reshape(h, w, 8, 9)  # (speed bin, direction)

    bin_e = np.array([*e, np.inf])

    labels = tuple(f"flow_{s}_{d}" for s in ("slow", "medium", "fast") for d in _DIRS)
    return FeatureDef(
        "flow",
        "cell",
        fn,
        labels,
        doc=f"speed bins (m/s) {e}, direction vs heading <45 / 45-135 / >135 deg; per metre",
    )


_DIRS = ("with", "across", "against")


def density_direction_feature(
    edges: Sequence[float] = (0.05, 0.25, 0.6), min_speed: float = 0.05
) -> FeatureDef:
    """Density bin x {across, against} the flow, per metre."""
    e = tuple(float(x) for x in edges)

    def fn(ctx: FieldContext) -> FloatArray:
        h, w = ctx.density.shape
        v = np.ascontiguousarray(ctx.velocity, dtype=np.float64).reshape(h * w, 2)
        rho = np.ascontiguousarray(ctx.density, dtype=np.float64).ravel()
        out = _binned_directions(rho, v, bin_e, rho, -np.inf, min_speed, HEADING_UNIT, 1)
        return out.reshape(h, w, 8, 2 * len(e))  # (density bin, across / against)

    bin_e = np.array([*e, np.inf])

    labels = tuple(
        f"density_{b}_{d}" for b in ("low", "medium", "high") for d in ("across", "against")
    )
    return FeatureDef(
        "density_direction", "cell", fn, labels, doc="density bin x across/against; per metre"
    )


def turn_feature(magnitudes: Sequence[int] = (1, 2)) -> FeatureDef:
    """Turn indicators per metre, one column per turn magnitude (units of 45 degrees)."""
    mags = tuple(int(m) for m in magnitudes)

    def fn(ctx: FieldContext) -> FloatArray:
        t = np.abs(np.array(ctx.lattice.turns))
        t = np.minimum(t, 8 - t)
        return (t[:, None] == np.array(mags)[None, :]).astype(np.float64)

    return FeatureDef(
        "turn",
        "action",
        fn,
        tuple(f"turn_{45 * m}" for m in mags),
        doc="turn of the action, per metre",
    )


def obstacle_feature(edges: Sequence[float] = (0.5, 1.0)) -> FeatureDef:
    """Nearness of the entered cell to obstacles: clearance bins ``[0, e0)``, ``[e0, e1)``."""
    e = tuple(float(x) for x in edges)
    if len(e) != 2 or not 0 < e[0] < e[1]:
        raise ValueError(f"obstacle edges must be 0 < e0 < e1, got {edges}")

    def fn(ctx: FieldContext) -> FloatArray:
        c = ctx.clearance
        return np.stack([c < e[0], (c >= e[0]) & (c < e[1])], axis=-1).astype(np.float64)

    return FeatureDef(
        "obstacle",
        "cell",
        fn,
        ("obstacle_near", "obstacle_close"),
        doc=f"clearance (m) < {e[0]} and [{e[0]}, {e[1]}); per metre",
    )


def constant_feature() -> FeatureDef:
    """1 per step (not scaled by the move length)."""
    return FeatureDef(
        "constant",
        "cell",
        lambda ctx: np.ones((*ctx.density.shape, 1)),
        ("constant",),
        per_metre=False,
        doc="1 per step",
    )


for _f in (
    distance_feature(),
    density_feature(),
    flow_feature(),
    density_direction_feature(),
    turn_feature(),
    obstacle_feature(),
    constant_feature(),
):
    register_feature(_f)

DEFAULT_FEATURES: tuple[str, ...] = (
    "distance",
    "density",
    "flow",
    "density_direction",
    "turn",
    "obstacle",
    "constant",
)


def clearance_map(blocked: NDArray[np.bool_], cell_size: float) -> FloatArray:
    """Metres from each free cell centre to the nearest blocked cell or map edge, minus h/2.

    The map edge counts as an obstacle (the grid is padded with one blocked ring). Blocked
    cells get 0. Shape ``(ny, nx)``.
    """
    pad = np.pad(~np.asarray(blocked, dtype=bool), 1, constant_values=False)
    d = ndimage.distance_transform_edt(pad)[1:-1, 1:-1]
    return np.asarray(np.maximum(d - 0.5, 0.0) * cell_size, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class LatticeFeatures:
    """Factored transition features on one lattice (see module docstring for the formula).

    Attributes:
        lattice: The lattice.
        phi: ``(S, K)`` features of the entered state.
        psi: ``(A, K)`` features of the action.
        edge: ``(S, A, K)`` general transition features, or None when there are none.
        per_metre: ``(K,)`` bool, scale by move length.
        labels: Column names.
    """

    lattice: Lattice
    phi: FloatArray
    psi: FloatArray
    edge: FloatArray | None
    per_metre: NDArray[np.bool_]
    labels: tuple[str, ...]

    @property
    def num_features(self) -> int:
        """K."""
        return len(self.labels)

    def _check_theta(self, theta: object) -> FloatArray:
        th = np.asarray(theta, dtype=np.float64)
        if th.shape != (self.num_features,) or not np.all(np.isfinite(th)):
            raise ValueError(f"theta must be finite with shape ({self.num_features},)")
        return th

    def cost(self, theta: object) -> FloatArray:
        """Cost ``theta . f(s, a)``, shape ``(S, A)``; ``+inf`` on invalid moves."""
        th = self._check_theta(theta)
        lat = self.lattice
        m = self.per_metre
        u = self.phi @ (th * m)
        v = self.phi @ (th * ~m)
        p = self.psi @ (th * m)
        q = self.psi @ (th * ~m)
        if self.edge is None:
            return _edge_cost(lat.nxt, lat.length, u, v, p, q)
        t = np.maximum(lat.nxt, 0)
        c = lat.length * (u[t] + p[None, :]) + v[t] + q[None, :]
        c = c + lat.length * (self.edge @ (th * m)) + self.edge @ (th * ~m)
        return np.where(lat.nxt >= 0, c, np.inf)

    def edge_features(self, states: object, actions: object) -> FloatArray:
        """Feature vectors of transitions ``(states[i], actions[i])``, shape ``(n, K)``."""
        s = np.asarray(states, dtype=np.int64)
        a = np.asarray(actions, dtype=np.int64)
        lat = self.lattice
        if (
            self.edge is None
            and s.ndim == 1
            and a.shape == s.shape
            and s.size > 0
            and s.min() >= 0
            and s.max() < lat.num_states
            and a.min() >= 0
            and a.max() < lat.num_actions
        ):
            out, ok = _edge_features(lat.nxt, lat.length, self.phi, self.psi, self.per_metre, s, a)
            if not ok:
                raise ValueError("edge_features: invalid transition")
            return out
        t = self.lattice.nxt[s, a]
        if np.any(t < 0):
            raise ValueError("edge_features: invalid transition")
        raw = self.phi[t] + self.psi[a]
        if self.edge is not None:
            raw = raw + self.edge[s, a]
        scale = np.where(self.per_metre[None, :], self.lattice.length[s, a][:, None], 1.0)
        return np.asarray(raw * scale)

    def path_counts(self, states: object) -> FloatArray:
        """Summed features of a state path (every transition, start excluded), ``(K,)``."""
        s = np.asarray(states, dtype=np.int64)
        a = self.lattice.actions_of(s)
        if a.size == 0:
            return np.zeros(self.num_features)
        return np.asarray(self.edge_features(s[:-1], a).sum(axis=0))

    def expected_counts(self, edge_counts: FloatArray) -> FloatArray:
        """``sum_{s,a} D[s, a] f(s, a)`` for expected edge visitation counts ``D (S, A)``."""
        lat = self.lattice
        d = np.ascontiguousarray(edge_counts, dtype=np.float64)
        tgt_l, tgt_1, sum_l, sum_1 = _target_sums(lat.nxt, lat.length, d)
        m = self.per_metre
        e_l = self.phi.T @ tgt_l + self.psi.T @ sum_l
        e_1 = self.phi.T @ tgt_1 + self.psi.T @ sum_1
        if self.edge is not None:
            d = np.where(lat.nxt >= 0, d, 0.0)
            dl = d * lat.length
            e_l = e_l + np.tensordot(dl, self.edge, axes=([0, 1], [0, 1]))
            e_1 = e_1 + np.tensordot(d, self.edge, axes=([0, 1], [0, 1]))
        return np.asarray(np.where(m, e_l, e_1))


@njit(cache=True)
def _edge_cost(
    nxt: NDArray[np.int32],
    length: FloatArray,
    u: FloatArray,
    v: FloatArray,
    p: FloatArray,
    q: FloatArray,
) -> FloatArray:
    """``length * (u[s'] + p[a]) + v[s'] + q[a]`` per move ``(S, A)``, ``+inf`` if invalid."""
    n_s, n_a = nxt.shape
    c = np.empty((n_s, n_a))
    for s in range(n_s):
        for a in range(n_a):
            j = nxt[s, a]
            if j < 0:
                c[s, a] = np.inf
            else:
                c[s, a] = length[s, a] * (u[j] + p[a]) + v[j] + q[a]
    return c


@njit(cache=True)
def _edge_features(
    nxt: NDArray[np.int32],
    length: FloatArray,
    phi: FloatArray,
    psi: FloatArray,
    per_metre: NDArray[np.bool_],
    s: NDArray[np.int64],
    a: NDArray[np.int64],
) -> tuple[FloatArray, bool]:
    """``(n, K)`` features ``(phi[s'] + psi[a]) * scale`` of moves ``(s[i], a[i])``; ok flag."""
    n, k_all = s.shape[0], phi.shape[1]
    out = np.empty((n, k_all))
    for i in range(n):
        j = nxt[s[i], a[i]]
        if j < 0:
            return out, False
        ln = length[s[i], a[i]]
        for k in range(k_all):
            out[i, k] = (phi[j, k] + psi[a[i], k]) * (ln if per_metre[k] else 1.0)
    return out, True


@njit(cache=True)
def _target_sums(
    nxt: NDArray[np.int32], length: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Edge counts ``d (S, A)`` summed per entered state and per action.

    Returns ``(sum of d * length into s', sum of d into s', sum of d * length per action,
    sum of d per action)``; invalid moves are ignored.
    """
    n_s, n_a = nxt.shape
    tgt_l = np.zeros(n_s)
    tgt_1 = np.zeros(n_s)
    sum_l = np.zeros(n_a)
    sum_1 = np.zeros(n_a)
    for s in range(n_s):
        for a in range(n_a):
            j = nxt[s, a]
            if j < 0:
                continue
            x = d[s, a]
            xl = x * length[s, a]
            tgt_l[j] += xl
            tgt_1[j] += x
            sum_l[a] += xl
            sum_1[a] += x
    return tgt_l, tgt_1, sum_l, sum_1


@njit(cache=True)
def _put_cells(phi: FloatArray, cell: FloatArray, cols: IntArray) -> None:
    """``phi[c * 8 + o, cols[j]] = cell[c, j]`` for every heading ``o`` (``phi (C * 8, K)``)."""
    for c in range(cell.shape[0]):
        for j in range(cols.shape[0]):
            v = cell[c, j]
            k = cols[j]
            for o in range(8):
                phi[c * 8 + o, k] = v


@njit(cache=True)
def _put_states(phi: FloatArray, out: FloatArray, col: int) -> None:
    """``phi[:, col:col + n] = out`` for ``out (C * 8, n)``."""
    n = out.shape[1]
    for r in range(out.shape[0]):
        dst = phi[r, col : col + n]
        src = out[r]
        for k in range(n):
            dst[k] = src[k]


class FeatureSet:
    """An ordered list of feature groups that maps crowd fields to :class:`LatticeFeatures`.

    Args:
        features: Registered names and/or :class:`FeatureDef` objects (default: all built-ins
            in :data:`DEFAULT_FEATURES`).
    """

    def __init__(self, features: Sequence[str | FeatureDef] = DEFAULT_FEATURES) -> None:
        defs = [get_feature(f) if isinstance(f, str) else f for f in features]
        if not defs:
            raise ValueError("a FeatureSet needs at least one feature")
        names = [d.name for d in defs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate feature names in {names}")
        self.defs: tuple[FeatureDef, ...] = tuple(defs)
        self.labels: tuple[str, ...] = tuple(lab for d in defs for lab in d.labels)
        self.per_metre = np.array([d.per_metre for d in defs for _ in d.labels], dtype=bool)

    @property
    def num_features(self) -> int:
        """K."""
        return len(self.labels)

    def index(self, label: str) -> int:
        """Column index of a label."""
        return self.labels.index(label)

    def compute(
        self,
        lattice: Lattice,
        density: object | None = None,
        velocity: object | None = None,
        clearance: FloatArray | None = None,
    ) -> LatticeFeatures:
        """Evaluate all features on ``lattice`` for the given fields.

        Args:
            lattice: Lattice over the (sub-)grid.
            density: ``(ny, nx)`` people per cell (default: empty crowd).
            velocity: ``(ny, nx, 2)`` m/s (default: zero).
            clearance: ``(ny, nx)`` metres (default: :func:`clearance_map` of the mask).
        """
        ny, nx = lattice.shape
        rho = np.zeros((ny, nx)) if density is None else np.asarray(density, dtype=np.float64)
        vel = np.zeros((ny, nx, 2)) if velocity is None else np.asarray(velocity, dtype=np.float64)
        if rho.shape != (ny, nx) or vel.shape != (ny, nx, 2):
            raise ValueError(
                f"fields must be density ({ny}, {nx}) and velocity ({ny}, {nx}, 2), "
                f"got {rho.shape} and {vel.shape}"
            )
        if not (np.all(np.isfinite(rho)) and np.all(np.isfinite(vel))):
            raise ValueError("crowd fields must be finite")
        if clearance is None:
            clearance = clearance_map(lattice.blocked, lattice.cell_size)
        ctx = FieldContext(rho, vel, lattice.blocked, clearance, lattice.cell_size, lattice)
        n_s, n_a, k_all = lattice.num_states, lattice.num_actions, self.num_features
        n_c = ny * nx
        phi = np.zeros((n_s, k_all))
        cells: list[FloatArray] = []
        cell_cols: list[int] = []
        psi = np.zeros((n_a, k_all))
        edge: FloatArray | None = None
        col = 0
        for d in self.defs:
            n = len(d.labels)
            out = np.asarray(d.fn(ctx), dtype=np.float64)
            if d.kind == "cell":
                if out.shape == (ny, nx, n):
                    cells.append(out.reshape(n_c, n))
                    cell_cols += range(col, col + n)
                elif out.shape == (ny, nx, 8, n):
                    _put_states(phi, np.ascontiguousarray(out).reshape(n_s, n), col)
                else:
                    raise ValueError(f"feature {d.name!r} returned shape {out.shape}")
            elif d.kind == "action":
                if out.shape != (n_a, n):
                    raise ValueError(f"feature {d.name!r} returned shape {out.shape}")
                psi[:, col : col + n] = out
            else:
                if out.shape != (n_s, n_a, n):
                    raise ValueError(f"feature {d.name!r} returned shape {out.shape}")
                if edge is None:
                    edge = np.zeros((n_s, n_a, k_all))
                edge[..., col : col + n] = out
            col += n
        if cells:
            _put_cells(phi, np.concatenate(cells, axis=1), np.array(cell_cols, dtype=np.int64))
        return LatticeFeatures(lattice, phi, psi, edge, self.per_metre.copy(), self.labels)
