"""Jacquard reader: the sign of theta (drawn rectangle and real object masks), bad lines."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.data import shards
from graspformer_jax.data.prepare import prepare_jacquard
from graspformer_jax.data.readers import jacquard
from graspformer_jax.data.readers.sample import DataError, ReadReport

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "jacquard_sample"


def _jacquard_corners(x, y, theta_deg, w, h):
    """Corners in Jacquard's own convention: theta measured with rows growing downwards, so
    the closing direction is (cos, sin) in (column, row) coordinates."""
    t = np.deg2rad(theta_deg)
    d = np.array([np.cos(t), np.sin(t)]) * w / 2
    n = np.array([-np.sin(t), np.cos(t)]) * h / 2
    c = np.array([x, y])
    return np.array([c - d - n, c + d - n, c + d + n, c - d + n])


def _view(root: Path, obj: str, lines: str, image=None) -> Path:
    folder = root / obj
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"0_{obj}"
    (folder / f"0_{obj}_grasps.txt").write_text(lines)
    cv2.imwrite(str(folder / f"0_{obj}_RGB.png"),
                np.zeros((64, 64, 3), np.uint8) if image is None else image)
    return stem


def test_drawn_rectangle_lands_on_its_label(tmp_path):
    x, y, theta, w, h = 120.0, 90.0, 30.0, 80.0, 24.0
    corners = _jacquard_corners(x, y, theta, w, h)
    image = np.zeros((256, 256, 3), np.uint8)
    cv2.fillPoly(image, [np.round(corners * 16).astype(np.int32)], (255, 255, 255), shift=4)
    stem = _view(tmp_path, "obj", f"{x};{y};{theta};{w};{h}\n", image)
    s = jacquard.read_jacquard_sample(stem)
    g = s.grasps[0]
    np.testing.assert_allclose(g[:4], [x, y, w, h])
    assert np.isclose(np.rad2deg(g[4]), -30.0)  # clockwise on screen = negative here
    label = geometry.grasp_polygons(s.grasps)[0]
    assert label.symmetric_difference(shapely.Polygon(corners)).area < 1e-6
    ys, xs = np.nonzero(s.image[:, :, 0] > 127)
    assert shapely.contains_xy(shapely.buffer(label, 1.0), xs, ys).mean() > 0.99
    _, vecs = np.linalg.eigh(np.cov(np.stack([xs, ys])))
    blob_theta = np.arctan2(-vecs[1, 1], vecs[0, 1])  # long axis = closing direction (w > h)
    assert np.rad2deg(geometry.angle_difference(blob_theta, g[4])) < 2.0
    assert s.source_id == "jacquard/obj/0" and s.object_id == "obj"


def _fingers_on_mask(grasps, mask) -> float:
    """Fraction of finger positions (the two ends of the closing segment) on the object."""
    rects = geometry.grasps_to_rectangles(grasps)
    ends = np.concatenate([(rects[:, 0] + rects[:, 3]) / 2, (rects[:, 1] + rects[:, 2]) / 2])
    cols = np.clip(np.round(ends[:, 0]).astype(int), 0, mask.shape[1] - 1)
    rows = np.clip(np.round(ends[:, 1]).astype(int), 0, mask.shape[0] - 1)
    return float((mask[rows, cols] > 0).mean())


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared Jacquard sample not present")
def test_sign_of_theta_on_real_masks():
    """With the right sign the fingers land beside the object, not on it."""
    ours, flipped = [], []
    for stem in jacquard.find_jacquard_views(SHARED):
        mask = cv2.imread(str(jacquard.view_file(stem, "mask.png")), cv2.IMREAD_GRAYSCALE)
        g = jacquard.read_jacquard_grasps(jacquard.view_file(stem, "grasps.txt"))
        mirrored = g.copy()
        mirrored[:, 4] = geometry.wrap_angle(-g[:, 4])
        ours.append(_fingers_on_mask(g, mask))
        flipped.append(_fingers_on_mask(mirrored, mask))
    assert len(ours) == 10
    assert np.mean(ours) < 0.15 and np.mean(flipped) > 0.3  # measured: 0.08 vs 0.40
    assert sum(o <= f for o, f in zip(ours, flipped, strict=True)) == 10


def test_bad_lines(tmp_path):
    stem = _view(tmp_path, "a", "1;2;3;4\n")
    with pytest.raises(DataError, match=r"0_a_grasps\.txt:1: expected 5 values"):
        jacquard.read_jacquard_sample(stem)
    stem = _view(tmp_path, "b", "1;2;3;4;5\n1;2;x;4;5\n")
    with pytest.raises(DataError, match=r"0_b_grasps\.txt:2: non-numeric"):
        jacquard.read_jacquard_sample(stem)
    stem = _view(tmp_path, "c", "nan;2;3;4;5\n10;20;30;0;5\n30;30;0;10;5\n")
    report = ReadReport()
    s = jacquard.read_jacquard_sample(stem, report=report)
    assert len(s.grasps) == 1 and report.skipped_rectangles == {"nan_value": 1, "degenerate": 1}
    stem = _view(tmp_path, "e", "1e308;2;3;4;5\n30;30;0;10;5\n30;30;0;1e308;5\n")
    report = ReadReport()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy overflow on the way to the skip
        s = jacquard.read_jacquard_sample(stem, report=report)
    assert len(s.grasps) == 1 and report.skipped_rectangles == {"out_of_range": 2}
    stem = _view(tmp_path, "d", "nan;2;3;4;5\n")
    with pytest.raises(DataError, match="no valid grasp"):
        jacquard.read_jacquard_sample(stem)


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared Jacquard sample not present")
def test_prepare_object_split(tmp_path):
    src = tmp_path / "src"
    for stem in jacquard.find_jacquard_views(SHARED)[:4]:
        shutil.copytree(stem.parent, src / stem.parent.name,
                        ignore=shutil.ignore_patterns("*.tiff", "*mask.png"))
    report = prepare_jacquard(src, tmp_path / "out", size=32, rotations=2, split="object",
                              val_fraction=0.25, progress=False)
    assert report["train_images"] == 3 and report["val_images"] == 1
    train = shards.ShardSet(tmp_path / "out" / "train")
    val = shards.ShardSet(tmp_path / "out" / "val")
    assert train.num_samples == 6 and val.num_samples == 1
    assert not {s.split("/")[1] for s in train.source_ids} & {s.split("/")[1]
                                                            for s in val.source_ids}


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared Jacquard sample not present")
def test_optional_depth():
    stem = jacquard.find_jacquard_views(SHARED)[0]
    s = jacquard.read_jacquard_sample(stem, with_depth=True)
    assert s.depth.shape == (1024, 1024) and s.depth.dtype == np.float32
    assert 1.2 < s.depth.min() < s.depth.max() < 1.6
