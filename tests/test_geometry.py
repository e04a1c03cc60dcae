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
