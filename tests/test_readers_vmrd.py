"""VMRD reader on the hand-made fixture and generated edge cases."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.data import shards
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.data.prepare import prepare_vmrd
from graspformer_jax.data.readers import vmrd
from graspformer_jax.data.readers.sample import DataError, ReadReport

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "vmrd"


@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "vmrd"
    shutil.copytree(FIXTURE, root, ignore=shutil.ignore_patterns("*.py", "*.md"))
    return root


def test_categories():
    assert len(vmrd.VMRD_CLASSES) == 31
    assert vmrd.VMRD_CLASSES[0] == "box" and vmrd.VMRD_CLASSES[30] == "watch"
    assert vmrd.CLASS_INDEX["remote controller"] == 12 and vmrd.CLASS_INDEX["cup"] == 17


def test_fixture_objects_and_relations():
    objects = vmrd.parse_annotation(FIXTURE / "Annotations" / "01121.xml")
    assert [(o.index, o.name, o.category) for o in objects] == [
        (1, "remote controller", 12), (2, "notebook", 2), (3, "screwdriver", 3)]
    assert objects[0].box == (272.0, 62.0, 328.0, 182.0)  # 1-based 273..329 -> 0-based
    assert objects[0].fathers == (3,) and objects[2].children == (1, 2)
    for image_id in ("01076", "01121", "02382"):
        objs = {o.index: o for o in vmrd.parse_annotation(FIXTURE / "Annotations" /
                                                          f"{image_id}.xml")}
        for o in objs.values():  # father/children lists are each other's inverse
            assert all(o.index in objs[c].fathers for c in o.children)
            assert all(o.index in objs[f].children for f in o.fathers)
    hard = [o for o in vmrd.parse_annotation(FIXTURE / "Annotations" / "02382.xml")
            if o.difficult]
    assert [o.name for o in hard] == ["badminton"]


def test_sample_index_matching():
    s = vmrd.read_vmrd_sample(FIXTURE, "01076")
    assert s.image.shape == (390, 520, 3) and s.source_id == "vmrd/01076"
    assert len(s.grasps) == 8 and s.instances.tolist() == [1, 1, 2, 2, 3, 3, 4, 4]
    assert s.classes.tolist() == [0, 0, 0, 0, 17, 17, 17, 17]  # box, box, cup, cup
    assert s.box_instances.tolist() == [1, 2, 3, 4] and s.box_classes.tolist() == [0, 0, 17, 17]
    # every grasp centre lies in its own object's box (labels were drawn that way)
    for g, inst in zip(s.grasps, s.instances, strict=True):
        x0, y0, x1, y1 = s.boxes[list(s.box_instances).index(inst)]
        assert x0 <= g[0] <= x1 and y0 <= g[1] <= y1
    # the first grasp, typed by hand: centre (225, 80), opening 110 vertical, jaws 30
    np.testing.assert_allclose(s.grasps[0, :4], [225, 80, 110, 30], atol=0.06)
    assert np.rad2deg(geometry.angle_difference(s.grasps[0, 4], np.pi / 2)) < 0.1
    corners = np.array([[210, 135], [210, 25], [240, 25], [240, 135]], float)  # by hand
    drawn = shapely.Polygon(corners)
    assert drawn.symmetric_difference(geometry.grasp_polygons(s.grasps[:1])[0]).area < 1.0


def test_extra_fields_ignored(tree):
    lines = (tree / "Grasps" / "01121.txt").read_text().splitlines()
    assert lines[0].endswith(" e")
    (tree / "Grasps" / "01121.txt").write_text(
        "\n".join(line + " 0.97 extra" for line in lines) + "\n")
    xml = (tree / "Annotations" / "01121.xml").read_text()
    (tree / "Annotations" / "01121.xml").write_text(
        xml.replace("<pose>", "<note>ignored</note><pose>", 1))
    a = vmrd.read_vmrd_sample(tree, "01121")
    b = vmrd.read_vmrd_sample(FIXTURE, "01121")
    np.testing.assert_array_equal(a.grasps, b.grasps)


def test_unknown_object_index_names_file_and_line(tree):
    path = tree / "Grasps" / "01121.txt"
    lines = path.read_text().splitlines()
    lines[3] = lines[3].replace(" 3 e", " 7")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"Grasps/01121\.txt:4: object index 7 is not in "
                                        r"01121\.xml") as err:
        vmrd.read_vmrd_sample(tree, "01121")
    assert err.value.reason == "unknown_object"
    report = ReadReport()
    kept = list(vmrd.iter_vmrd(tree, report=report))
    assert [s.source_id for s in kept] == ["vmrd/01076", "vmrd/02382"]
    assert report.skipped_images == {"unknown_object": 1}
    with pytest.raises(DataError):
        list(vmrd.iter_vmrd(tree, strict=True))


def test_broken_xml_and_malformed_lines(tree):
    xml = tree / "Annotations" / "01076.xml"
    xml.write_text(xml.read_text()[:-30])
    with pytest.raises(DataError, match=r"01076\.xml: broken XML"):
        vmrd.read_vmrd_sample(tree, "01076")
    unknown = tree / "Annotations" / "02382.xml"
    unknown.write_text(unknown.read_text().replace("<name>banana", "<name>durian"))
    with pytest.raises(DataError, match=r"02382\.xml: object 1: unknown category 'durian'"):
        vmrd.parse_annotation(unknown)
    grasps = tree / "Grasps" / "01121.txt"
    grasps.write_text("1 2 3 4 5 6 7 8\n")
    with pytest.raises(DataError, match=r"01121\.txt:1: expected"):
        vmrd.read_grasps(grasps)
    grasps.write_text("1 2 3 4 5 x 7 8 1\n")
    with pytest.raises(DataError, match=r"01121\.txt:1: non-numeric"):
        vmrd.read_grasps(grasps)
    grasps.write_text("nan 2 30 4 30 40 1 40 1\n10 10 50 10 50 30 10 30 2\n")
    report = ReadReport()
    rects, idx, lines = vmrd.read_grasps(grasps, report=report)
    assert len(rects) == 1 and idx.tolist() == [2] and lines == [2]
    assert report.skipped_rectangles == {"nan_corner": 1}
    with pytest.raises(DataError, match="NaN corner"):
        vmrd.read_grasps(grasps, strict=True)
    grasps.write_text("1e308 2 -1e308 4 30 40 1 40 1\n10 10 50 10 50 30 10 30 2\n")
    report = ReadReport()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy overflow on the way to the skip
        rects, idx, _ = vmrd.read_grasps(grasps, report=report)
    assert idx.tolist() == [2] and report.skipped_rectangles == {"out_of_range": 1}


def test_difficult_objects_optional():
    report = ReadReport()
    s = vmrd.read_vmrd_sample(FIXTURE, "02382", include_difficult=False, report=report)
    assert 3 not in s.instances and 3 not in s.box_instances and len(s.grasps) == 3
    assert report.skipped_rectangles == {"difficult_object": 1}
    assert len(vmrd.read_vmrd_sample(FIXTURE, "02382").grasps) == 4


def test_image_sets_and_prepare(tmp_path):
    assert vmrd.read_image_set(FIXTURE, "trainval") == ["01076", "01121"]
    assert vmrd.read_image_set(FIXTURE, "test") == ["02382"]
    report = prepare_vmrd(FIXTURE, tmp_path, size=64, rotations=2, progress=False)
    assert report["train_images"] == 2 and report["val_images"] == 1
    train = shards.ShardSet(tmp_path / "train")
    assert train.has_boxes and train.num_samples == 4
    assert train.source_ids == ["vmrd/01076", "vmrd/01121"]
    b = next(ShardIterator(tmp_path / "val", 1, include_boxes=True, prefetch=0))
    assert b["box_count"][0] == 4 and sorted(b["box_classes"][0].tolist()) == [0, 0, 1, 19]
    # "pad" letterboxes 504x377 into a 504 square: scale 64/504, crop y0 = (377 - 504) // 2 = -64
    n = b["count"][0]
    assert sorted(b["classes"][0, :n].tolist()) == [0, 0, 1, 19]
    banana = b["grasps"][0, list(b["classes"][0, :n]).index(1)]
    s = 64 / 504
    np.testing.assert_allclose(banana[:2], [(380 + 0.5) * s - 0.5, (110 + 64 + 0.5) * s - 0.5],
                               atol=0.01)
