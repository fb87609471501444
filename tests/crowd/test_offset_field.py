"""The online map of the Perlin offset field (crowdpilot.crowd.offset_field)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.crowd.offset_field import OffsetFieldMap
from crowdpilot.navigation.planner import exact_future


def _one(points, angles):
    pts = np.asarray(points, float)[None]
    return pts, np.asarray(angles, float)[None], np.ones(pts.shape[:2], bool)


def test_lookup_returns_the_nearest_sample_within_the_radius():
    fmap = OffsetFieldMap(1, sigma=0.2, radius_m=0.1)
    fmap.record(*_one([[1.0, 1.0], [1.2, 1.0]], [0.5, -2.0]))
    ang, dist = fmap.lookup(np.array([[[1.03, 1.0], [1.16, 1.0], [1.6, 1.0], [9.0, 0.0]]]))
    assert ang[0, :2] == pytest.approx([0.5, -2.0])
    assert dist[0, :2] == pytest.approx([0.03, 0.04])
    assert np.isnan(ang[0, 2:]).all() and np.isinf(dist[0, 2:]).all()  # too far, off the map
    # the latest sample in a cell replaces the earlier one; reset forgets a world
    fmap.record(*_one([[1.01, 1.01]], [1.5]))
    assert fmap.lookup(np.array([[[1.0, 1.0]]]))[0][0, 0] == pytest.approx(1.5)
    fmap.reset(np.array([True]))
    assert np.isnan(fmap.lookup(np.array([[[1.0, 1.0]]]))[0]).all()
    assert fmap.known_fraction()[0] == 0.0


def test_invalid_or_non_finite_samples_are_not_recorded():
    fmap = OffsetFieldMap(1, sigma=0.2)
    pts = np.array([[[0.0, 0.0], [1.0, 0.0], [np.nan, 0.0]]])
    fmap.record(pts, np.array([[0.1, np.nan, 0.3]]), np.array([[False, True, True]]))
    assert fmap.known_fraction()[0] == 0.0
    with pytest.raises(ValueError, match="angles and valid"):
        fmap.record(pts, np.zeros((1, 2)), np.ones((1, 3), bool))
    with pytest.raises(ValueError, match="sigma"):
        OffsetFieldMap(1, sigma=0.0)


@settings(max_examples=25, deadline=None)
@given(angle=st.floats(-3.0, 3.0), spacing=st.floats(0.01, 0.05))
def test_prediction_in_a_uniform_field_is_the_circle_point_plus_that_offset(angle, spacing):
    # every sample says the same angle: eq. 5 with the map is circle + sigma u(angle), and
    # the error bound is sigma * turn * (lookup distance + previous bound) < sigma
    fmap = OffsetFieldMap(1, sigma=0.2, radius_m=0.1, turn_per_m=3.0)
    g = np.arange(-2.0, 2.0, spacing)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx.ravel(), yy.ravel()], -1)[None]
    fmap.record(pts, np.full(pts.shape[:2], angle), np.ones(pts.shape[:2], bool))
    t = np.linspace(0.0, 2.0, 30)
    circle = np.stack([np.cos(t), np.sin(t)], -1)[None, :, None]  # (1, 30, 1, 2)
    out, err = fmap.predict(np.array([[[1.0, 0.0]]]), circle, np.array([[True]]))
    expect = circle + 0.2 * np.array([np.cos(angle), np.sin(angle)])
    assert np.abs(out - expect).max() < 1e-12
    assert (err >= 0).all() and (err < 0.2).all()
    # a lookup finds a sample in its own cell or a neighbour: within 0.05 sqrt(2) m
    assert err.max() <= 0.2 * 3.0 * (0.05 * np.sqrt(2.0) + err.max()) + 1e-12


def test_unusable_or_unmapped_gremlins_keep_their_circle_points_and_full_uncertainty():
    fmap = OffsetFieldMap(1, sigma=0.2)
    fmap.record(*_one([[1.0, 0.0]], [0.0]))  # one sample at the start point only
    circle = np.array([[[[1.0, 0.1]], [[1.0, 0.9]], [[1.0, 1.7]]]])  # (1, 3, 1, 2)
    out, err = fmap.predict(np.array([[[1.0, 0.0]]]), circle, np.array([[True]]))
    assert out[0, 0, 0] == pytest.approx([1.2, 0.1])  # mapped: offset (0.2, 0)
    assert err[0, 0, 0] == pytest.approx(0.0)  # the sample is where the Gremlin is
    assert (out[0, 1:] == circle[0, 1:]).all() and (err[0, 1:] == 0.2).all()  # unmapped
    out, err = fmap.predict(np.array([[[1.0, 0.0]]]), circle, np.array([[False]]))
    assert (out == circle).all() and (err == 0.2).all()


def test_field_samples_of_exact_fits_are_the_engines_offset_angles(watch_gremlins):
    # eq. 3: the offset at step k points along the field read at the position of step k - 1
    e, idf = watch_gremlins("Goal3", 40, seed=8, worlds=3)
    pts, ang, valid = idf.field_samples(0.005)
    assert valid.mean() > 0.5
    true = e.offset_angles(pts)
    diff = np.angle(np.exp(1j * (ang - true)))[valid]
    assert np.abs(diff).max() < 1e-6
    # too short a history gives no samples
    assert not idf.field_samples(0.005, min_history=100)[2].any()


def test_the_map_predicts_goal3_gremlins_far_better_than_their_circles(watch_gremlins):
    e, idf = watch_gremlins("Goal3", 120, seed=3, worlds=4, num_pedestrians=80)
    fmap = OffsetFieldMap(4, sigma=0.2, radius_m=0.1)
    fmap.record(*idf.field_samples(0.005))
    dt = e.config.dt
    times = (e.steps * dt)[:, None] + dt * np.arange(1, 51)[None]
    circle = np.asarray(e.circle_points(times))
    _, _, rms = idf.fit()
    out, err = fmap.predict(e.ped_pos, circle, rms < 0.005)
    miss = np.linalg.norm(out - exact_future(e, times), axis=-1)
    known = err < 0.2
    assert known[:, 9].mean() > 0.5  # 0.4 s ahead
    assert np.median(miss[known]) < 0.03  # the circle point alone is 0.2 m off
    assert np.mean(miss[known] > err[known] + 0.05) < 0.1
    assert (miss[~known] <= 0.2 + 1e-9).all()
