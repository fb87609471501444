import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.world import Circle, Map, Polygon, Rect

coords = st.floats(-10, 10, allow_nan=False)


def test_rect_signed_distance_known_values():
    r = Rect((0.0, 0.0), (2.0, 1.0))
    pts = np.array([[1.0, 0.5], [3.0, 0.5], [3.0, 2.0], [1.0, 0.0], [0.1, 0.5]])
    np.testing.assert_allclose(r.signed_distance(pts), [-0.5, 1.0, np.sqrt(2.0), 0.0, -0.1])


def test_polygon_square_matches_rect():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 4, (500, 2))
    sq = Polygon(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)))
    np.testing.assert_allclose(
        sq.signed_distance(pts), Rect((0, 0), (2, 1)).signed_distance(pts), atol=1e-12
    )


def test_nonconvex_polygon_inside():
    # L-shape: the notch at (1.5, 1.5) is outside.
    poly = Polygon(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (1.0, 1.0), (1.0, 2.0), (0.0, 2.0)))
    d = poly.signed_distance(np.array([[0.5, 0.5], [1.5, 1.5], [0.5, 1.5]]))
    assert d[0] < 0 and d[1] > 0 and d[2] < 0
    assert d[1] == pytest.approx(0.5)


@given(cx=coords, cy=coords, r=st.floats(0.1, 5), px=coords, py=coords)
def test_circle_distance_is_euclidean(cx, cy, r, px, py):
    d = Circle((cx, cy), r).signed_distance(np.array([px, py]))
    assert d == pytest.approx(np.hypot(px - cx, py - cy) - r, abs=1e-9)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (lambda: Rect((1, 1), (0, 2)), "max > min"),
        (lambda: Circle((0, 0), 0.0), "radius"),
        (lambda: Polygon(((0, 0), (1, 1))), "3 vertices"),
        (lambda: Polygon(((0, 0), (1, 1), (2, 2))), "zero area"),
        (lambda: Map(width=-1.0, height=2.0), "> 0"),
        (lambda: Polygon(((4, 1), (6, 4), (6, 1), (4, 2))), "edge 0 .* meets edge 2"),
        (lambda: Polygon(((0, 0), (3, 0), (3, 3), (2, 0), (1, 3))), "edge 0 .* meets edge 2"),
        (lambda: Polygon(((0, 0), (4, 0), (4, 2), (2, 2), (3, 0), (1, 0), (0, 2))), "meets"),
        (lambda: Polygon(((8, 8), (12, 8), (12, 12), (8, 12), (8, 8))), "repeats vertex"),
    ],
)
def test_invalid_shapes_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        bad()


def _star(k: int) -> tuple[float, float]:
    r = 1.0 if k % 2 == 0 else 0.4
    return (r * np.cos(k * np.pi / 6), r * np.sin(k * np.pi / 6))


@pytest.mark.parametrize(
    "points",
    [
        ((0, 0), (1, 0), (1, 1), (0, 1)),  # square, counter-clockwise
        ((0, 1), (1, 1), (1, 0), (0, 0)),  # clockwise
        ((0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)),  # L shape
        ((0, 0), (1, 0), (2, 0), (2, 2), (0, 2)),  # collinear consecutive vertices
        ((0, 0), (2, 0), (2, 2), (1, 0.5), (0, 2)),  # concave
        tuple((np.cos(a), np.sin(a)) for a in np.linspace(0, 2 * np.pi, 64, endpoint=False)),
        tuple(_star(k) for k in range(12)),  # concave at every other vertex
    ],
)
def test_simple_polygons_are_accepted(points):
    assert Polygon(tuple(tuple(float(c) for c in p) for p in points)).bounding_box()


def test_rasterize_centre_rule_and_shape():
    m = Map(width=5.0, height=3.0, obstacles=(Circle((2.5, 1.5), 0.6),))
    g = m.rasterize(0.5)
    assert g.shape == (6, 10)
    assert g.blocked[2:4, 4:6].all()  # the four cells whose centres are 0.35 m from the centre
    assert g.blocked.sum() == 4
    np.testing.assert_allclose(g.centers()[0, 0], [0.25, 0.25])
    np.testing.assert_array_equal(g.cell_of(np.array([[2.6, 1.4]])), [[2, 5]])


def test_rasterize_non_divisible_extent_blocks_outside_cells():
    g = Map(width=1.2, height=1.0).rasterize(0.5)
    assert g.shape == (2, 3)
    assert g.blocked[:, 2].all()  # centre x = 1.25 lies outside the 1.2 m map
    assert not g.blocked[:, :2].any()


@settings(max_examples=60, deadline=None)
@given(
    pts=st.lists(
        st.tuples(st.floats(-1, 11, allow_nan=False), st.floats(-1, 11, allow_nan=False)),
        min_size=1,
        max_size=30,
    ),
    r=st.floats(0.1, 0.5),
)
def test_resolve_puts_discs_in_free_space(pts, r):
    m = Map(
        width=10.0,
        height=10.0,
        obstacles=(
            Rect((2.0, 2.0), (4.0, 5.0)),
            Circle((7.0, 7.0), 1.0),
            Polygon(((6.0, 1.0), (9.0, 1.0), (7.5, 3.0))),
        ),
    )
    p = m.resolve(np.array(pts, dtype=float), np.full(len(pts), r))
    assert np.all(m.clearance(p) >= r - 1e-6)


def test_resolve_escapes_the_seam_of_two_touching_obstacles():
    # A disc wedged where two rectangles meet: pushing out of one pushes into the other.
    m = Map(
        width=8.0,
        height=4.0,
        obstacles=(Rect((1.5, 0.5), (3.5, 2.0)), Rect((2.0, 2.0), (4.0, 3.5))),
    )
    p = m.resolve(np.array([[2.31, 1.76], [3.9, 2.1]]), np.array([0.25, 0.25]))
    assert np.all(m.clearance(p) >= 0.25 - 1e-6)
    assert np.linalg.norm(p[0] - [2.31, 1.76]) < 1.5
