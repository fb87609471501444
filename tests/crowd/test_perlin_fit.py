"""Identification of Goal3's Perlin lattice (crowdpilot.crowd.perlin_fit)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.crowd.gremlins import FieldGeometry, GremlinConfig, sample_gremlins
from crowdpilot.crowd.offset_field import OffsetFieldMap
from crowdpilot.crowd.perlin import perlin2, permutation
from crowdpilot.crowd.perlin_fit import (
    PerlinLatticeFit,
    _usable_samples,
    _weighted_solve,
    lattice_design,
    wrap_angle,
)
from crowdpilot.navigation.planner import exact_future

GEO = GremlinConfig().field_geometry


def _field(seed: int, shift: tuple[float, float] | None = None):
    """A Goal3 field as the engine reads it: ``angles(points (M, 2)) -> (M,)`` radians."""
    rng = np.random.default_rng(seed)
    perm = permutation(rng)
    s = rng.random(2) if shift is None else np.asarray(shift)

    def angles(points):
        x = GEO.lattice_coordinates(points) + s
        return GEO.angle_gain_rad * perlin2(x[:, 0], x[:, 1], perm)

    return angles


def _annulus_points(seed: int, m: int) -> np.ndarray:
    """Points on the four Gremlin annuli (centres (+-1.5, +-1.5), radii 0.8-2.7 m), metres."""
    rng = np.random.default_rng(seed)
    c = np.array([[1.5, 1.5], [1.5, -1.5], [-1.5, 1.5], [-1.5, -1.5]])[rng.integers(0, 4, m)]
    r, t = rng.uniform(0.8, 2.7, m), rng.uniform(0, 2 * np.pi, m)
    return c + r[:, None] * np.stack([np.cos(t), np.sin(t)], -1)


def _tracks(seed: int, n: int = 40, length: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """Samples as Gremlins leave them: ``n`` arcs of ``length`` points 0.04 m apart.

    Returns points ``(n length, 2)`` metres and each point's arc ``(n length,)``.
    """
    rng = np.random.default_rng(seed)
    c = np.array([[1.5, 1.5], [1.5, -1.5], [-1.5, 1.5], [-1.5, -1.5]])[rng.integers(0, 4, n)]
    r, a0, d = rng.uniform(1.0, 2.5, n), rng.uniform(0, 2 * np.pi, n), rng.choice([-1, 1], n)
    ang = a0[:, None] + d[:, None] * np.arange(length)[None] * 0.04 / r[:, None]
    pts = c[:, None] + r[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    return pts.reshape(-1, 2), np.repeat(np.arange(n), length)


def _with_bad_arcs(rho: np.ndarray, arc: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Angles of a ``fraction`` of the arcs turned by a smooth error of 0.3-3.1 rad, as the
    samples of a Gremlin whose circle was fitted wrongly (its offsets all turned alike)."""
    rng = np.random.default_rng(seed)
    n = arc.max() + 1
    bad = (rng.random(n) < fraction)[arc]
    turn = (rng.uniform(0.3, np.pi, n) * rng.choice([-1, 1], n))[arc]
    wobble = 0.5 * np.sin(np.arange(len(rho)) / 5.0)
    return np.where(bad, wrap_angle(rho + turn + wobble), rho)


def _solution_fit(sol) -> PerlinLatticeFit:
    fit = PerlinLatticeFit(1, GEO)
    fit.exact[0], fit.shift[0], fit.gradients[0], fit.determined[0] = (
        sol.exact, sol.shift, sol.gradients, sol.determined,
    )  # fmt: skip
    return fit


def test_geometry_of_goal3_and_its_validation():
    assert GEO.lattice == 5 and GEO.origin_m == (-4.2, -4.2)
    assert GEO.frequency == pytest.approx(1 / 30) and GEO.span_cells == 83
    assert GEO.angle_gain_rad == pytest.approx(4 * math.pi)
    with pytest.raises(ValueError, match="lattice must have at least 5"):
        FieldGeometry((-4.2, -4.2), 10.0, 83.0, 1 / 30, 4 * math.pi, 4)
    with pytest.raises(ValueError, match="frequency"):
        FieldGeometry((-4.2, -4.2), 10.0, 83.0, 0.0, 4 * math.pi, 5)
    with pytest.raises(ValueError, match="min_inliers"):
        PerlinLatticeFit(1, GEO, min_inliers=0.0)


def test_one_geometry_for_the_sampled_matrix_and_the_engine(watch_gremlins):
    # the sampler's matrix, the engine's field and the fit all read GremlinConfig.field_geometry
    params = sample_gremlins(GremlinConfig(), np.random.default_rng(0))
    assert params.noise is not None and params.noise.shape == (GEO.cells, GEO.cells) == (84, 84)
    assert params.noise_origin == GEO.origin_m
    e, _ = watch_gremlins("Goal3", 1, seed=1, worlds=1)
    assert e.noise_geometry == e.gremlin_config.field_geometry
    assert e._grad.shape[1:3] == (e.noise_geometry.lattice, e.noise_geometry.lattice)
    g2, _ = watch_gremlins("Goal2", 1, seed=1, worlds=1)
    assert g2.noise_geometry is None


def test_design_rows_times_the_true_gradients_are_perlins_noise():
    # known answer: n(p) = a(p; s) . G with G the hashed corner gradients
    rng = np.random.default_rng(4)
    perm = permutation(rng)
    s = np.array([0.37, 0.81])
    base = rng.uniform(0.0, 2.7, (200, 2))
    rows, valid = lattice_design(base, s[None], GEO.lattice)
    # the gradients of corner (X, Y): the noise's slope at the corner (the noise is 0 there)
    grads = np.zeros((5, 5, 2))
    for cx in range(5):
        for cy in range(5):
            h = 1e-6
            grads[cx, cy, 0] = perlin2(np.array(cx + h), np.array(cy + 0.0), perm) / h
            grads[cx, cy, 1] = perlin2(np.array(cx + 0.0), np.array(cy + h), perm) / h
    assert np.allclose(grads, np.round(grads), atol=1e-4)
    x = base + s
    assert valid.all()
    assert np.allclose(rows[0] @ np.round(grads).reshape(-1), perlin2(x[:, 0], x[:, 1], perm))


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_the_field_is_recovered_exactly_from_the_gremlins_samples(seed):
    angles = _field(seed)
    pts, _ = _tracks(seed + 1)
    sol = PerlinLatticeFit(1, GEO).fit_world(pts, wrap_angle(angles(pts)))
    assert sol.exact and sol.inlier_fraction == 1.0
    test = _annulus_points(seed + 3, 2000)
    got, known = _solution_fit(sol).angles(test[None])
    assert known.mean() > 0.6
    assert np.abs(wrap_angle(got[0] - angles(test)))[known[0]].max() < 1e-6


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_the_field_is_recovered_with_a_quarter_of_the_arcs_wrong(seed):
    angles = _field(seed)
    pts, arc = _tracks(seed + 1)
    rho = _with_bad_arcs(wrap_angle(angles(pts)), arc, 0.25, seed + 2)
    sol = PerlinLatticeFit(1, GEO).fit_world(pts, rho)
    assert sol.exact and 0.6 < sol.inlier_fraction < 0.9
    got, known = _solution_fit(sol).angles(_annulus_points(seed + 3, 2000)[None])
    assert known.mean() > 0.3
    assert (
        np.abs(wrap_angle(got[0] - angles(_annulus_points(seed + 3, 2000))))[known[0]].max() < 1e-6
    )


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), fraction=st.floats(0.0, 0.6))
def test_where_the_fit_claims_to_know_the_field_it_is_right(seed, fraction):
    # whatever the outliers, a field called exact is right wherever it says it knows it
    angles = _field(seed)
    pts, arc = _tracks(seed + 1)
    rho = _with_bad_arcs(wrap_angle(angles(pts)), arc, fraction, seed + 2)
    sol = PerlinLatticeFit(1, GEO).fit_world(pts, rho)
    test = _annulus_points(seed + 3, 2000)
    got, known = _solution_fit(sol).angles(test[None])
    assert sol.exact or not known.any()
    assert np.abs(wrap_angle(got[0] - angles(test)))[known[0]].max(initial=0.0) < 1e-6


def test_a_shift_near_one_lattice_unit_is_found_modulo_the_lattice():
    angles = _field(7, shift=(0.995, 0.01))
    pts, _ = _tracks(8)
    fit = PerlinLatticeFit(1, GEO)
    fit.update(pts[None], wrap_angle(angles(pts))[None], np.ones((1, len(pts)), bool))
    assert fit.exact[0]
    test = _annulus_points(9, 2000)
    got, known = fit.angles(test[None])
    assert known.mean() > 0.7
    assert np.abs(wrap_angle(got[0] - angles(test)))[known[0]].max() < 1e-6


@pytest.mark.parametrize("kind", ["uniform", "other field"])
def test_samples_no_lattice_explains_are_not_called_exact(kind):
    pts, arc = _tracks(11)
    rng = np.random.default_rng(12)
    if kind == "uniform":
        rho = rng.uniform(-np.pi, np.pi, len(pts))
    else:  # half the arcs from one field, half from another: neither is a clear majority
        rho = np.where(arc % 2 == 0, _field(1)(pts), _field(2)(pts))
    fit = PerlinLatticeFit(1, GEO, min_inliers=0.6)
    fit.update(pts[None], rho[None], np.ones((1, len(pts)), bool))
    assert fit.fits == 1 and not fit.exact[0]
    assert not fit.angles(pts[None])[1].any()


def test_update_schedule_recheck_and_reset():
    angles = _field(21)
    pts, _ = _tracks(22, n=60)
    rho = wrap_angle(angles(pts))
    fit = PerlinLatticeFit(2, GEO, min_samples=60, growth=1.5, retry_every=3, recheck_every=2)
    valid = np.zeros((2, len(pts)), bool)
    valid[0, :40] = True  # too few samples: no try
    both = np.stack([pts, pts]), np.stack([rho, rho])
    fit.update(*both, valid)
    assert fit.fits == 0
    valid[0, :300] = True
    fit.update(*both, valid)
    assert fit.fits == 1 and fit.exact[0] and not fit.exact[1]
    # samples of another field: the recheck drops the fit, then it is fitted again later
    other = wrap_angle(_field(23)(pts))
    fit.update(np.stack([pts, pts]), np.stack([other, other]), valid)
    assert fit.exact[0]  # rechecked every 2 updates
    fit.update(np.stack([pts, pts]), np.stack([other, other]), valid)
    assert not fit.exact[0]
    fit.reset(np.array([True, False]))
    assert not fit.determined[0].any()
    with pytest.raises(ValueError, match="angles and valid"):
        fit.update(pts[None], rho[None], np.ones((1, len(pts)), bool))


def test_goal3_field_from_the_gremlins_predicts_their_exact_future(watch_gremlins):
    # end to end: the map's samples from identified circles -> the lattice -> eq. 5 exactly
    e, idf = watch_gremlins("Goal3", 60, seed=5, worlds=3, num_pedestrians=80)
    fmap = OffsetFieldMap(3, sigma=0.2, half_width_m=4.5, radius_m=0.1)
    fmap.record(*idf.field_samples(0.005, 5))
    fit = PerlinLatticeFit(3, e.noise_geometry)
    fit.update(*fmap.samples_flat())
    assert fit.exact.all()
    probe = _annulus_points(31, 500)[None].repeat(3, 0)
    got, known = fit.angles(probe)
    assert known.mean() > 0.8
    assert np.abs(wrap_angle(got - e.offset_angles(probe)))[known].max() < 1e-6
    dt = e.config.dt
    times = (e.steps * dt)[:, None] + dt * np.arange(1, 51)[None]
    circle = np.asarray(e.circle_points(times))
    _, _, rms = idf.fit()
    usable = rms < 0.005
    out, err = fmap.predict(e.ped_pos, circle, usable, lattice=fit)
    _, base_err = fmap.predict(e.ped_pos, circle, usable)
    truth = exact_future(e, times)
    exact = err == 0.0
    assert exact[:, -1].mean() > 0.7  # 2 s ahead
    assert np.abs(out - truth)[exact].max() < 1e-6
    assert exact.mean() > (base_err == 0).mean() + 0.3


def test_an_exact_field_extends_to_the_corners_new_samples_reach():
    angles = _field(31)
    pts, _ = _tracks(32, n=80)
    rho = wrap_angle(angles(pts))
    east = pts[:, 0] > 0.5  # first only the samples of the east half
    fit = PerlinLatticeFit(1, GEO, growth=1.3)
    fit.update(pts[None], rho[None], east[None])
    assert fit.exact[0]
    before = fit.determined[0].copy()
    grads = fit.gradients[0].copy()
    fit.update(pts[None], rho[None], np.ones((1, len(pts)), bool))
    assert fit.exact[0] and fit.fits == 2
    assert fit.determined[0][before].all() and fit.determined[0].sum() > before.sum() + 3
    assert np.array_equal(fit.gradients[0][before], grads[before])
    test = _annulus_points(33, 3000)
    got, known = fit.angles(test[None])
    assert (test[known[0], 0] < 0).any()  # the west is known now
    assert np.abs(wrap_angle(got[0] - angles(test)))[known[0]].max() < 1e-6


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), b=st.integers(1, 4), m=st.integers(0, 30))
def test_usable_samples_are_the_valid_finite_ones_and_their_counts(seed, b, m):
    rng = np.random.default_rng(seed)
    flat = rng.normal(size=(b, m, 3))
    flat[rng.random((b, m, 3)) < 0.2] = np.nan  # empty slots and damaged coordinates
    flat[rng.random((b, m, 3)) < 0.05] = np.inf
    valid = rng.random((b, m)) < 0.8
    pts, ang = flat[..., :2], flat[..., 2]  # the map's strided view, as update() gets it
    ok, count = _usable_samples(pts, ang, valid)
    want = valid & np.isfinite(ang) & np.isfinite(pts).all(-1)
    np.testing.assert_array_equal(ok, want)
    np.testing.assert_array_equal(count, want.sum(axis=1))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), shifts=st.integers(1, 5))
def test_the_sparse_weighted_solve_equals_the_dense_normal_equations(seed, shifts):
    rng = np.random.default_rng(seed)
    lattice = GEO.lattice
    base = rng.uniform(0.0, lattice - 1.0, (300, 2))  # samples over the whole lattice
    rows, valid = lattice_design(base, rng.random((shifts, 2)), lattice)
    truth = rng.normal(size=(shifts, rows.shape[-1]))
    target = (rows @ truth[..., None])[..., 0] + 1e-3 * rng.normal(size=rows.shape[:2])
    weight = valid * rng.uniform(0.5, 2.0, valid.shape)
    aw = rows * weight[..., None]
    normal = np.swapaxes(aw, 1, 2) @ rows
    rhs = (np.swapaxes(aw, 1, 2) @ target[..., None])[..., 0]
    scale = np.trace(normal, axis1=1, axis2=2) / rows.shape[-1]
    normal += (1e-9 * scale)[:, None, None] * np.eye(rows.shape[-1])
    dense = np.linalg.solve(normal, rhs[..., None])[..., 0]
    sparse = _weighted_solve(rows, target, weight)
    np.testing.assert_allclose(sparse, dense, rtol=1e-5, atol=1e-6)  # ill-conditioned corners
    covered = np.abs(aw).sum(axis=1) > 0.5  # well-sampled gradient components
    np.testing.assert_allclose(sparse[covered], truth[covered], atol=0.05)
