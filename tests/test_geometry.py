"""Geometry tests against values computed by hand and by shapely directly."""

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from graspformer_jax import geometry as geo


def test_axis_aligned_rectangle_by_hand():
    # Closing direction along +x: corners (0,0)->(10,0)->(10,4)->(0,4).
    rect = np.array([[[0, 0], [10, 0], [10, 4], [0, 4]]], float)
    g = geo.rectangles_to_grasps(rect)[0]
    np.testing.assert_allclose(g, [5, 2, 10, 4, 0], atol=1e-12)
    np.testing.assert_allclose(geo.grasps_to_rectangles(g[None]), rect, atol=1e-12)


def test_angle_is_counter_clockwise_on_screen():
    # First edge goes right and *up* on screen (row decreases): +45 degrees.
    rect = np.array([[[0, 10], [10, 0], [12, 2], [2, 12]]], float)
    g = geo.rectangles_to_grasps(rect)[0]
    assert g[4] == pytest.approx(math.pi / 4)
    assert g[2] == pytest.approx(math.hypot(10, 10))
    assert g[3] == pytest.approx(math.hypot(2, 2))


def test_round_trip_random():
    rng = np.random.default_rng(0)
    n = 200
    g = np.stack(
        [
            rng.uniform(0, 200, n),
            rng.uniform(0, 200, n),
            rng.uniform(1, 80, n),
            rng.uniform(1, 40, n),
            rng.uniform(-np.pi / 2, np.pi / 2, n),
        ],
        axis=1,
    )
    np.testing.assert_allclose(geo.rectangles_to_grasps(geo.grasps_to_rectangles(g)), g, atol=1e-9)


@pytest.mark.parametrize(
    "theta, expected",
    [
        (math.pi / 2, -math.pi / 2),
        (-math.pi / 2, -math.pi / 2),
        (math.pi, 0.0),
        (3.0, 3.0 - math.pi),
        (-2.0, math.pi - 2.0),
    ],
)
def test_wrap_angle(theta, expected):
    assert geo.wrap_angle(theta) == pytest.approx(expected)
    assert -math.pi / 2 <= geo.wrap_angle(theta) < math.pi / 2


def test_angle_difference_folds_mod_pi():
    assert geo.angle_difference(math.radians(85), math.radians(-85)) == pytest.approx(
        math.radians(10)
    )
    assert geo.angle_difference(0.0, math.pi) == pytest.approx(0.0, abs=1e-12)
    assert geo.angle_difference(0.0, math.pi / 2) == pytest.approx(math.pi / 2)


def test_angle_bins():
    n = 18
    edges = np.radians(np.arange(-90, 90, 10))
    np.testing.assert_array_equal(geo.angle_to_bin(edges + 1e-9, n), np.arange(n))
    np.testing.assert_array_equal(geo.angle_to_bin(edges + np.radians(9.99), n), np.arange(n))
    assert geo.angle_to_bin(math.radians(90), n) == 0  # +90 is -90
    np.testing.assert_allclose(
        np.degrees(geo.bin_to_angle(np.arange(n), n)), np.arange(-85, 90, 10)
    )


def test_iou_against_shapely_and_by_hand():
    a = np.array([50, 50, 20, 10, 0.0])
    b = np.array([55, 50, 20, 10, 0.0])  # shifted by 5: inter 15*10, union 250
    assert geo.iou(a, b) == pytest.approx(150 / 250)
    # Same centre, rotated 90 degrees: a 20x10 and a 10x20 cross: inter 100, union 300.
    c = np.array([50, 50, 20, 10, math.pi / 2])
    assert geo.iou(a, c) == pytest.approx(100 / 300)
    # Independent shapely polygons from hand-written corners.
    rng = np.random.default_rng(1)
    ga = np.array([[30, 40, 25, 12, 0.3], [10, 10, 5, 5, -1.0]])
    gb = np.array([[33, 38, 20, 15, -0.2], [100, 100, 5, 5, 0.0]])
    m = geo.iou_matrix(ga, gb)
    for i in range(2):
        for j in range(2):
            pa = Polygon(geo.grasps_to_rectangles(ga[i : i + 1])[0])
            pb = Polygon(geo.grasps_to_rectangles(gb[j : j + 1])[0])
            expect = pa.intersection(pb).area / pa.union(pb).area
            assert m[i, j] == pytest.approx(expect, abs=1e-12)
    assert m[1, 1] == 0.0
    del rng


def test_iou_matrix_empty():
    assert geo.iou_matrix(np.zeros((0, 5)), np.ones((3, 5))).shape == (0, 3)


def shapely_iou(a, b):
    """The reference: shapely's overlay of the (N, 4, 2) corner polygons, every pair."""
    pa = shapely.polygons(geo.grasps_to_rectangles(a))[:, None]
    pb = shapely.polygons(geo.grasps_to_rectangles(b))[None, :]
    inter = shapely.area(shapely.intersection(pa, pb))
    union = shapely.area(pa) + shapely.area(pb) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def random_grasps(rng, n, centre=(0, 100), size=(1, 60)):
    return np.column_stack([rng.uniform(*centre, n), rng.uniform(*centre, n),
                            rng.uniform(*size, n), rng.uniform(*size, n),
                            rng.uniform(-math.pi, math.pi, n)])


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_iou_matrix_matches_shapely_on_random_rectangles(scale):
    """Every pair of 120 x 150 random rectangles, about a third overlapping, at three scales
    (sizes and offsets scaled together, around a centre 300 px from the origin)."""
    rng = np.random.default_rng(int(scale * 1000) % 97)
    a, b = random_grasps(rng, 120), random_grasps(rng, 150)
    for g in (a, b):
        g[:, :4] *= scale
        g[:, :2] += 300
    want = shapely_iou(a, b)
    assert 0.15 < (want > 0).mean() < 0.6  # a real mix of overlapping and disjoint pairs
    np.testing.assert_allclose(geo.iou_matrix(a, b), want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(geo.paired_iou(a[:, None], b[None, :]), want, rtol=0, atol=1e-9)


def _rot(dx, dy, theta):
    """(dx, dy) along a grasp's closing / jaw axes at ``theta`` -> image pixels."""
    return (dx * math.cos(theta) + dy * math.sin(theta),
            -dx * math.sin(theta) + dy * math.cos(theta))


AWKWARD = {  # name: (grasp a, grasp b, IoU by hand)
    "identical": ([50, 50, 20, 10, 0.3], [50, 50, 20, 10, 0.3], 1.0),
    "theta + pi": ([50, 50, 20, 10, 0.3], [50, 50, 20, 10, 0.3 + math.pi], 1.0),
    "contained": ([50, 50, 20, 10, 0.3], [51, 50, 5, 4, 1.0], 20 / 200),
    "same centre, crossing": ([50, 50, 20, 10, 0.0], [50, 50, 20, 10, math.pi / 2], 1 / 3),
    "edges touch": ([0, 0, 10, 10, 0.0], [10, 0, 10, 10, 0.0], 0.0),
    "rotated edges touch": ([0, 0, 10, 6, 0.4], [*_rot(10, 0, 0.4), 10, 6, 0.4], 0.0),
    "corners touch": ([0, 0, 10, 10, 0.0], [10, 10, 10, 10, 0.0], 0.0),
    "corner on an edge": ([0, 0, 10, 10, 0.0], [5 + 5 * math.sqrt(2), 0, 10, 10, math.pi / 4],
                          0.0),
    "half overlap": ([0, 0, 10, 10, 0.0], [5, 0, 10, 10, 0.0], 1 / 3),
    "zero width": ([0, 0, 0, 10, 0.0], [0, 0, 10, 10, 0.2], 0.0),
    "both zero area": ([0, 0, 10, 0, 0.0], [0, 0, 0, 10, 0.2], 0.0),
    "far apart": ([0, 0, 10, 10, 0.0], [1e4, 1e4, 10, 10, 0.2], 0.0),
    "huge": ([300, 200, 1e5, 3e4, 0.1], [300, 200, 3e4, 1e5, 0.1 + math.pi / 2], 1.0),
    "tiny inside huge": ([300, 200, 1e5, 3e4, 0.1], [3e4, 2e3, 1e-3, 1e-3, 0.3], 1e-6 / 3e9),
    "tiny": ([300.123, 200.456, 1e-3, 2e-3, 0.1], [300.123, 200.456, 2e-3, 1e-3, 0.1], 1 / 3),
}


@pytest.mark.parametrize("name", sorted(AWKWARD))
def test_iou_of_awkward_pairs_by_hand_and_by_shapely(name):
    """Both orders of each pair agree with the value by hand and with shapely to 1e-9; far
    apart and touching pairs are exactly 0."""
    a, b, by_hand = (np.asarray(v, float) if i < 2 else v for i, v in enumerate(AWKWARD[name]))
    ref = shapely_iou(a[None], b[None])[0, 0] if min(a[2] * a[3], b[2] * b[3]) > 0 else 0.0
    for x, y in ((a, b), (b, a)):
        got = geo.iou(x, y)
        assert got == pytest.approx(by_hand, abs=1e-9) and got == pytest.approx(ref, abs=1e-9)
        if by_hand == 0:
            assert got == 0.0


def test_intersection_area_broadcasts_and_is_symmetric():
    rng = np.random.default_rng(5)
    a, b = random_grasps(rng, 3)[:, None], random_grasps(rng, 4)[None]
    area = geo.intersection_area(a, b)
    assert area.shape == (3, 4)
    np.testing.assert_allclose(area, geo.intersection_area(b, a), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(geo.intersection_area(a[:, 0], a[:, 0]),
                               a[:, 0, 2] * a[:, 0, 3], rtol=1e-12)


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.5, 0.9])
def test_bounds_never_drop_a_pair_above_the_threshold(threshold):
    """``iou_upper_bound`` is never below the exact IoU, and ``pairs_may_exceed`` keeps every
    pair (first < later, same group) whose exact IoU exceeds the threshold."""
    rng = np.random.default_rng(7)
    g = random_grasps(rng, 150, centre=(0, 60), size=(2, 30))
    g = np.concatenate([g, g[:50] + rng.normal(0, 0.2, (50, 5))])  # near copies: IoU ~0.9+
    groups = rng.integers(0, 3, 200)
    exact = shapely_iou(g, g)
    assert np.all(geo.iou_upper_bound(g[:, None], g[None]) >= exact - 1e-12)
    first, later = geo.pairs_may_exceed(g, threshold, groups)
    assert np.all(first < later) and np.all(groups[first] == groups[later])
    want = np.triu((exact > threshold) & (groups[:, None] == groups[None, :]), 1)
    found = np.zeros_like(want)
    found[first, later] = True
    assert want.sum() > 0 and not np.any(want & ~found)
    assert found.sum() < 0.5 * np.triu(np.ones_like(want), 1).sum()  # it does prune


def test_polygon_area_is_w_times_h():
    g = np.array([[10, 20, 7, 3, 0.7]])
    assert shapely.area(geo.grasp_polygons(g))[0] == pytest.approx(21)


def test_transform_rotation_round_trip():
    g = np.array([[120.0, 80.0, 40.0, 15.0, 0.2]])
    import cv2

    m = cv2.getRotationMatrix2D((112, 112), 20, 1.0)  # +20 deg, counter-clockwise on screen
    r = geo.transform_grasps(g, m)
    assert r[0, 4] == pytest.approx(0.2 + math.radians(20))
    np.testing.assert_allclose(r[0, 2:4], [40, 15], atol=1e-9)
    back = geo.transform_grasps(r, cv2.getRotationMatrix2D((112, 112), -20, 1.0))
    np.testing.assert_allclose(back, g, atol=1e-9)


def test_transform_flip_keeps_closing_edge():
    g = np.array([[30.0, 40.0, 20.0, 6.0, 0.5]])
    flip = np.array([[-1.0, 0, 99], [0, 1.0, 0]])  # horizontal mirror of a 100-wide image
    f = geo.transform_grasps(g, flip)
    np.testing.assert_allclose(f[0, :4], [69, 40, 20, 6], atol=1e-9)
    assert f[0, 4] == pytest.approx(-0.5)


def test_validate_grasps_names_problem():
    with pytest.raises(ValueError, match="file.txt: grasp 1 has a non-finite"):
        geo.validate_grasps([[1, 1, 1, 1, 0], [np.nan, 1, 1, 1, 0]], where="file.txt")
    with pytest.raises(ValueError, match="non-positive"):
        geo.validate_grasps([[1, 1, 0, 1, 0]])


def test_weighted_mean_grasp_by_hand():
    """Centre and size: the weighted mean; theta: the mean of 2 theta on the circle, so 0 and
    60 deg give 30 deg, and 80 and -80 deg (10 deg either side of the wrap) give -90 deg."""
    g = np.array([[10, 20, 30, 8, 0.0], [30, 40, 50, 12, math.radians(60)]])
    np.testing.assert_allclose(geo.weighted_mean_grasp(g, [1, 1]),
                               [20, 30, 40, 10, math.radians(30)], atol=1e-12)
    np.testing.assert_allclose(geo.weighted_mean_grasp(g, [3, 1])[:4], [15, 25, 35, 9])
    across = np.array([[0, 0, 10, 5, math.radians(80)], [0, 0, 10, 5, math.radians(-80)]])
    assert geo.weighted_mean_grasp(across, [1, 1])[4] == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(geo.weighted_mean_grasp(g[:1], [0.2]), g[0])
    for bad in ([1, -1], [0, 0], [1]):
        with pytest.raises(ValueError, match="weighted_mean_grasp"):
            geo.weighted_mean_grasp(g, bad)
