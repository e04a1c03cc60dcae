"""Crop -> resize -> rotate: grasps follow the pixels, round trips, dropping, to_original."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.data import transforms
from graspformer_jax.data.readers import cornell
from graspformer_jax.data.readers.sample import DataError, Sample
from graspformer_jax.errors import ConfigError


def _sample(image, grasps):
    g = np.asarray(grasps, float).reshape(-1, 5)
    return Sample(image=image, grasps=g, classes=np.zeros(len(g), np.int32),
                  instances=np.zeros(len(g), np.int32), source_id="synthetic/0")


def _hand_corners(x, y, w, h, theta_deg):
    """Corners computed independently: closing direction (cos, -sin) on screen (rows down)."""
    t = np.deg2rad(theta_deg)
    u = np.array([np.cos(t), -np.sin(t)])
    v = np.array([np.sin(t), np.cos(t)])
    c = np.array([x, y])
    return np.array([c - u * w / 2 - v * h / 2, c + u * w / 2 - v * h / 2,
                     c + u * w / 2 + v * h / 2, c - u * w / 2 + v * h / 2])


def test_rotate_by_20_and_back_is_identity():
    g = np.array([[100.0, 80.0, 50.0, 20.0, np.deg2rad(35.0)],
                  [30.0, 150.0, 10.0, 40.0, np.deg2rad(-89.0)]])
    there = geometry.transform_grasps(g, transforms.rotation_matrix(20.0, 224))
    back = geometry.transform_grasps(there, transforms.rotation_matrix(-20.0, 224))
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-9)
    assert np.all(geometry.angle_difference(back[:, 4], g[:, 4]) < 1e-9)
    # and 20 degrees counter-clockwise on screen adds 20 degrees to theta
    np.testing.assert_allclose(np.rad2deg(geometry.angle_difference(there[:, 4], g[:, 4])), 20.0)
    assert np.isclose(np.rad2deg(there[0, 4]), 55.0)


def test_rotation_moves_a_point_counter_clockwise_on_screen():
    m = transforms.rotation_matrix(90.0, 101)  # centre (50, 50)
    right_of_centre = np.array([80.0, 50.0, 1.0])
    np.testing.assert_allclose(m @ right_of_centre, [50.0, 20.0], atol=1e-9)  # now above


@pytest.mark.parametrize("degrees", [0.0, 40.0, 160.0, 300.0])
def test_drawn_rectangle_lands_where_its_label_says(degrees):
    x, y, w, h, theta = 300.0, 250.0, 90.0, 30.0, 25.0
    image = np.zeros((480, 640, 3), np.uint8)
    corners = _hand_corners(x, y, w, h, theta)
    cv2.fillPoly(image, [np.round(corners * 16).astype(np.int32)], (255, 255, 255), shift=4)
    sample = _sample(image, geometry.rectangles_to_grasps(corners[None]))
    t = transforms.transform_sample(sample, cornell.CORNELL_CROP, 224, degrees)
    assert t.image.shape == (224, 224, 3) and len(t.grasps) == 1
    g = t.grasps[0]
    ys, xs = np.nonzero(t.image[:, :, 0] > 127)
    label = geometry.grasp_polygons(t.grasps)[0]
    assert shapely.contains_xy(shapely.buffer(label, 1.0), xs, ys).mean() > 0.99
    assert np.hypot(xs.mean() - g[0], ys.mean() - g[1]) < 0.5
    s = 224 / 360
    assert np.isclose(g[2], w * s) and np.isclose(g[3], h * s)
    assert abs(len(xs) - g[2] * g[3]) < 0.6 * 2 * (g[2] + g[3])
    _, vecs = np.linalg.eigh(np.cov(np.stack([xs, ys])))
    blob_theta = np.arctan2(-vecs[1, 1], vecs[0, 1])
    assert np.rad2deg(geometry.angle_difference(blob_theta, g[4])) < 2.0
    assert np.rad2deg(geometry.angle_difference(g[4], np.deg2rad(theta + degrees))) < 1e-6


def test_crop_resize_matrix_by_hand():
    m = transforms.crop_resize_matrix((140, 60, 360), 224)
    s = 224 / 360
    # pixel (140, 60) is the first output pixel's area: its centre maps to (0.5 s - 0.5)
    np.testing.assert_allclose(m @ [140, 60, 1], [0.5 * s - 0.5, 0.5 * s - 0.5])
    np.testing.assert_allclose(m @ [319.5, 239.5, 1], [111.5, 111.5])  # centre to centre


def test_crop_outside_the_image_is_zero_padded():
    image = np.full((10, 20, 3), 200, np.uint8)
    out = transforms.crop_and_resize(image, (-5, -5, 20), 20)
    assert (out[:5] == 0).all() and (out[:, :5] == 0).all()
    assert (out[5:15, 5:20] == 200).all() and (out[15:] == 0).all()
    assert transforms.centre_crop_box(20, 10) == (5, 0, 10)
    assert transforms.centre_crop_box(20, 10, 20) == (0, -5, 20)
    with pytest.raises(ValueError, match="crop box"):
        transforms.as_crop_box((1.5, 0, 10))


def test_one_crop_parser_for_text_and_values():
    """CLI text, config values and manifest lists all go through parse_crop / resolve_crop."""
    for spec in ("140,60,360", " 140, 60, 360 ", "(140, 60, 360)", [140, 60, 360], (140, 60, 360)):
        assert transforms.parse_crop(spec) == (140, 60, 360)
    for name in ("centre", "center", "pad", "full"):
        assert transforms.parse_crop(name) == name
    assert transforms.resolve_crop("centre", 640, 480) == (80, 0, 480)
    assert transforms.resolve_crop("pad", 640, 480) == (0, -80, 640)
    assert transforms.resolve_crop("full", 64, 64) == (0, 0, 64)
    assert transforms.resolve_crop("1,2,30", 640, 480) == (1, 2, 30)
    for bad in ("middle", "1,2", "1,2,0", "1.5,2,30", "a,b,c"):
        with pytest.raises(ConfigError):
            transforms.parse_crop(bad)
    with pytest.raises(DataError, match="crop 'full' needs a square image, got 640x480"):
        transforms.resolve_crop("full", 640, 480)


def test_grasps_leaving_the_image_are_dropped():
    image = np.zeros((100, 100, 3), np.uint8)
    near_corner = [5.0, 5.0, 6.0, 4.0, 0.0]
    central = [49.5, 49.5, 10.0, 4.0, 0.3]  # the rotation centre of a 100 px image
    t = transforms.transform_sample(_sample(image, [near_corner, central]), (0, 0, 100), 100,
                                    0.0)
    assert len(t.grasps) == 2
    t = transforms.transform_sample(_sample(image, [near_corner, central]), (0, 0, 100), 100,
                                    45.0)
    assert len(t.grasps) == 1 and t.dropped_grasps == 1
    np.testing.assert_allclose(t.grasps[0, :2], [49.5, 49.5], atol=1e-9)
    outside_crop = [5.0, 50.0, 6.0, 4.0, 0.0]
    t = transforms.transform_sample(_sample(image, [outside_crop, central]), (20, 20, 60), 30)
    assert len(t.grasps) == 1


@pytest.mark.parametrize("degrees", [0.0, 20.0, 200.0])
def test_to_original_inverts_the_transform(degrees):
    rng = np.random.default_rng(1)
    g = np.column_stack([rng.uniform(200, 440, 6), rng.uniform(120, 360, 6),
                         rng.uniform(10, 80, 6), rng.uniform(5, 30, 6),
                         rng.uniform(-np.pi / 2, np.pi / 2, 6)])
    m = transforms.sample_matrix(cornell.CORNELL_CROP, 224, degrees)
    model_pixels = geometry.transform_grasps(g, m)
    extra = np.column_stack([model_pixels, np.arange(6), np.linspace(0, 1, 6)])
    back = transforms.to_original(extra, cornell.CORNELL_CROP, 224, degrees)
    np.testing.assert_allclose(back[:, :4], g[:, :4], atol=1e-9)
    assert np.all(geometry.angle_difference(back[:, 4], g[:, 4]) < 1e-9)
    np.testing.assert_array_equal(back[:, 5:], extra[:, 5:])
    assert transforms.to_original(np.zeros((0, 7)), cornell.CORNELL_CROP).shape == (0, 7)


def test_rotation_angles():
    assert transforms.rotation_angles(18)[:3] == [0.0, 20.0, 40.0]
    assert len(transforms.rotation_angles(18)) == 18 and transforms.rotation_angles(1) == [0.0]


def test_centres_inside_a_square_and_a_wide_image_by_hand():
    """Pixel centres at whole numbers: the image spans [-0.5, W - 0.5) x [-0.5, H - 0.5);
    rows may carry more columns than the five of a grasp (a decoded row's class, score)."""
    rows = np.array([[-0.5, 0, 10, 5, 0], [-0.51, 0, 10, 5, 0], [99.49, 99.49, 1, 1, 0],
                     [99.5, 10, 1, 1, 0], [10, 99.5, 1, 1, 0]])
    assert transforms.centres_inside(rows, 100).tolist() == [True, False, True, False, False]
    wide = np.array([[600, 470, 9, 9, 0, 1, 0.5], [600, 479.5, 9, 9, 0, 1, 0.5],
                     [639.4, 0, 9, 9, 0, 1, 0.5]])
    assert transforms.centres_inside(wide, 640, 480).tolist() == [True, False, True]
    assert transforms.centres_inside(np.zeros(0), 100).shape == (0,)
