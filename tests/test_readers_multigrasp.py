"""Crop folders in the grasp_multiObject_multiGrasp layout: the line -> rectangle reading
(against Cornell corners encoded by the format's own rule), scenes, bad input by reason, the
block split keeping a scene's crops together, and eval / train reading such a folder."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.data import shards
from graspformer_jax.data.prepare import folder_layout, prepare_folder, prepare_multigrasp
from graspformer_jax.data.readers import multigrasp
from graspformer_jax.data.readers.sample import DataError, ReadReport
from graspformer_jax.evaluation import report as report_lib

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "cornell_crops"


def encode_cornell_rectangle(corners) -> list[float]:
    """A Cornell rectangle (corner 1 -> 2 the closing direction) written as the format's
    authors wrote it (shared/data/SOURCES.md, "cornell_crops"): the angle of the first edge
    counter-clockwise on screen in [-90, 90] deg, ``cls = round((theta + 90) / 10) + 1``, the
    opening and jaw size as an axis-aligned box about the centre."""
    p = np.asarray(corners, np.float64)
    dx, dy = p[1] - p[0]
    theta = np.rad2deg(np.arctan2(-dy, dx))
    theta = (theta + 90.0) % 180.0 - 90.0
    w, h = np.hypot(dx, dy), np.linalg.norm(p[2] - p[1])
    cx, cy = p.mean(axis=0)
    return [round((theta + 90.0) / 10.0) + 1, cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2]


def _corners(cx, cy, w, h, theta_deg):
    """Corners with the closing edge 1 -> 2 at ``theta_deg`` counter-clockwise on screen."""
    t = np.deg2rad(theta_deg)
    d = np.array([np.cos(t), -np.sin(t)]) * w / 2  # rows grow downwards
    n = np.array([np.sin(t), np.cos(t)]) * h / 2
    c = np.array([cx, cy])
    return np.array([c - d - n, c + d - n, c + d + n, c - d + n])


def write_crop(root: Path, stem: str, lines: str, image=None, suffix: str = ".png") -> None:
    (root / "Images").mkdir(parents=True, exist_ok=True)
    (root / "Annotations").mkdir(parents=True, exist_ok=True)
    (root / "Annotations" / f"{stem}.txt").write_text(lines)
    if image is not False:
        cv2.imwrite(str(root / "Images" / f"{stem}{suffix}"),
                    np.full((64, 64, 3), 200, np.uint8) if image is None else image)


GOOD = "10 20.0 28.0 44.0 36.0\n4 10 10 30 18\n"


def crop_folder(root: Path, scenes=(201, 202, 204, 207, 208, 230), crops=2) -> Path:
    for scene in scenes:
        for k in range(1, crops + 1):
            write_crop(root, f"pcd{scene:04d}r_preprocessed_{k}", GOOD)
    return root


@pytest.mark.parametrize("theta", [-90.0, -60.0, -10.0, 0.0, 30.0, 80.0])
def test_line_reads_back_the_cornell_rectangle_it_encodes(theta):
    corners = _corners(31.0, 40.5, 26.0, 9.0, theta)
    grasp = multigrasp.line_to_grasp(*encode_cornell_rectangle(corners))
    reference = geometry.rectangles_to_grasps(corners[None])[0]
    np.testing.assert_allclose(grasp[:4], reference[:4], atol=1e-9)
    assert abs(np.rad2deg(geometry.angle_difference(grasp[4], reference[4]))) < 1e-9
    drawn = geometry.grasp_polygons(grasp[None])[0]
    assert drawn.symmetric_difference(shapely.Polygon(corners)).area < 1e-6


def test_angle_classes_are_ten_degrees_from_minus_ninety():
    thetas = [np.rad2deg(multigrasp.line_to_grasp(c, 0, 0, 10, 4)[4]) for c in (1, 2, 10, 18, 19)]
    np.testing.assert_allclose(thetas, [-90, -80, 0, 80, -90], atol=1e-9)  # 19 == 1 (wrapped)
    g = multigrasp.line_to_grasp(10, 20, 28, 44, 36)
    np.testing.assert_allclose(g, [32, 32, 24, 8, 0], atol=1e-12)  # w = opening = xmax - xmin


def test_scenes_from_stems():
    assert multigrasp.scene_of("pcd0201r_preprocessed_2") == "pcd0201"
    assert multigrasp.scene_of("shelf_3") == "shelf"
    assert multigrasp.scene_of("lonely") == "lonely"
    keys = sorted(["pcd0300", "pcd0201", "zebra"], key=multigrasp.scene_key)
    assert keys == ["pcd0201", "pcd0300", "zebra"]


def test_a_crop_reads_with_its_scene(tmp_path):
    write_crop(tmp_path, "pcd0201r_preprocessed_1", GOOD, suffix=".jpg")
    s = multigrasp.read_multigrasp_sample(tmp_path, "pcd0201r_preprocessed_1")
    assert s.image.shape == (64, 64, 3) and len(s.grasps) == 2
    assert s.source_id == "multigrasp/pcd0201r_preprocessed_1" and s.object_id == "pcd0201"
    assert folder_layout(tmp_path) == "multigrasp"


BAD_LINES = {
    "bad_class": ["0 1 1 5 5", "20 1 1 5 5", "2.5 1 1 5 5"],
    "nan_value": ["3 nan 1 5 5", "3 1 1 inf 5"],
    "degenerate": ["3 5 1 5 5", "3 1 6 5 5"],
    "out_of_range": ["3 1 1 5e7 5"],
}


@pytest.mark.parametrize("reason", sorted(BAD_LINES))
def test_bad_rectangles_are_skipped_and_counted_or_strict_errors(tmp_path, reason):
    lines = "\n".join([*BAD_LINES[reason], "10 20 28 44 36"]) + "\n"
    write_crop(tmp_path, "c_1", lines)
    report = ReadReport()
    s = multigrasp.read_multigrasp_sample(tmp_path, "c_1", report=report)
    assert len(s.grasps) == 1
    assert report.skipped_rectangles == {reason: len(BAD_LINES[reason])}
    assert all("c_1.txt:" in m for m in report.messages)
    with pytest.raises(DataError, match="c_1.txt:1"):
        multigrasp.read_multigrasp_sample(tmp_path, "c_1", strict=True)


def test_bad_files_skip_the_image_by_reason(tmp_path):
    write_crop(tmp_path, "a_1", GOOD)
    write_crop(tmp_path, "empty_1", "\n")
    write_crop(tmp_path, "short_1", "3 1 1 5\n")
    write_crop(tmp_path, "noimage_1", GOOD, image=False)
    write_crop(tmp_path, "corrupt_1", GOOD, image=False)
    (tmp_path / "Images" / "corrupt_1.png").write_bytes(b"not a png")
    write_crop(tmp_path, "allbad_1", "0 1 1 5 5\n")
    report = ReadReport()
    kept = list(multigrasp.iter_multigrasp(tmp_path, report=report))
    assert [s.source_id for s in kept] == ["multigrasp/a_1"]
    assert report.skipped_images == {"empty_label": 1, "malformed_label": 1,
                                     "missing_image": 1, "corrupt_image": 1,
                                     "no_positive_grasp": 1}
    assert any("empty_1.txt: empty annotation file" in m for m in report.messages)
    with pytest.raises(DataError):
        list(multigrasp.iter_multigrasp(tmp_path, strict=True))


def test_image_set_file_picks_the_stems(tmp_path):
    crop_folder(tmp_path, scenes=(201, 202))
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "train.txt").write_text("pcd0202r_preprocessed_1\n\n")
    assert multigrasp.find_multigrasp_stems(tmp_path) == ["pcd0202r_preprocessed_1"]


def _scenes_of(split_dir: Path) -> list[str]:
    ids = shards.ShardSet(split_dir).all_source_ids()
    return sorted({multigrasp.scene_of(i.split("/", 1)[1]) for i in ids})


def test_block_split_keeps_scenes_whole_and_sets_the_last_apart(tmp_path):
    src = crop_folder(tmp_path / "crops")
    report = prepare_multigrasp(src, tmp_path / "out", size=32, rotations=2, split="block",
                                fold=1, folds=2, test_fraction=0.2, progress=False)
    # six scenes: the last ceil(0.2 * 6) = 2 by id are the test set; 4 left, 2 blocks of 2
    assert _scenes_of(tmp_path / "out" / "test") == ["pcd0208", "pcd0230"]
    assert _scenes_of(tmp_path / "out" / "val") == ["pcd0204", "pcd0207"]
    assert _scenes_of(tmp_path / "out" / "train") == ["pcd0201", "pcd0202"]
    assert report["splits"]["train"]["num_samples"] == 2 * 2 * 2  # scenes x crops x rotations
    assert report["test_images"] == 4


def test_random_splits_of_a_crop_folder_are_scene_wise(tmp_path):
    src = crop_folder(tmp_path / "crops")
    for seed in range(4):
        out = tmp_path / f"out{seed}"
        prepare_folder(src, out, split="image", size=32, rotations=1, val_fraction=0.3,
                       seed=seed, progress=False)
        train, val = _scenes_of(out / "train"), _scenes_of(out / "val")
        assert val and not set(train) & set(val)


def test_eval_reads_a_crop_folder_whole(tmp_path):
    src = crop_folder(tmp_path / "crops", scenes=(201,), crops=1)
    source = report_lib.open_source(src)
    assert source.layout == "multigrasp" and len(source) == 1
    item = source.item(0, 32)
    assert item.crop_box == (0, 0, 64) and item.image.shape == (32, 32, 3)
    np.testing.assert_allclose(item.grasps[0], [32, 32, 24, 8, 0])  # source pixels


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared cornell_crops not present")
def test_the_shared_crops_read_whole():
    stems = multigrasp.find_multigrasp_stems(SHARED)
    assert len(stems) == 1056 and len({multigrasp.scene_of(s) for s in stems}) == 528
    s = multigrasp.read_multigrasp_sample(SHARED, stems[0], strict=True)
    lines = (SHARED / "Annotations" / f"{stems[0]}.txt").read_text().split("\n")
    assert s.image.shape == (224, 224, 3) and len(s.grasps) == len([x for x in lines if x])
    assert json.dumps(s.object_id) == '"pcd0201"'
