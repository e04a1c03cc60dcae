"""Object-aware splits of scene sets: the official ImageSets split is respected, and a random
split over scenes keeps every view of one scene on one side (VMRD fixture, 3 images)."""

import json
from pathlib import Path

import pytest

from graspformer_jax.data import splits
from graspformer_jax.data.prepare import prepare_folder, prepare_vmrd
from graspformer_jax.data.readers.sample import DataError

FIXTURE = Path(__file__).parent / "fixtures" / "vmrd"


def _ids(out, split):
    return json.loads((out / split / "manifest.json").read_text())["source_ids"]


def test_official_split_is_respected(tmp_path):
    prepare_folder(FIXTURE, tmp_path, split="official", size=64, rotations=1, progress=False)
    assert _ids(tmp_path, "train") == ["vmrd/01076", "vmrd/01121"]
    assert _ids(tmp_path, "val") == ["vmrd/02382"]


def test_scene_split_keeps_views_of_a_scene_together(tmp_path):
    scene_map = tmp_path / "scenes.txt"
    scene_map.write_text("# two views of one table, one of another\n"
                         "01076 table_a\n01121 table_a\n02382 table_b\n")
    for seed in range(6):
        out = tmp_path / f"s{seed}"
        prepare_vmrd(FIXTURE, out, split="scene", scene_map=scene_map, val_fraction=0.4,
                     seed=seed, size=64, rotations=1, progress=False)
        train, val = set(_ids(out, "train")), set(_ids(out, "val"))
        assert train | val == {"vmrd/01076", "vmrd/01121", "vmrd/02382"} and not train & val
        assert {"vmrd/01076", "vmrd/01121"} <= train or {"vmrd/01076", "vmrd/01121"} <= val
    manifest = json.loads((out / "train" / "manifest.json").read_text())
    assert manifest["config"]["scenes"] == "scene map scenes.txt"


def test_trainval_pool_leaves_the_test_images_out(tmp_path):
    prepare_vmrd(FIXTURE, tmp_path, split="scene", pool="trainval", val_fraction=0.5, seed=0,
                 size=64, rotations=1, progress=False)
    ids = _ids(tmp_path, "train") + _ids(tmp_path, "val")
    assert sorted(ids) == ["vmrd/01076", "vmrd/01121"]  # 02382 (test.txt) in neither part


def test_scene_map_errors_name_the_file(tmp_path):
    bad = tmp_path / "scenes.txt"
    bad.write_text("01076 a\n")
    with pytest.raises(DataError, match=r"scenes.txt: no scene id for images \['01121'\]"):
        splits.scene_groups(["01076", "01121"], bad)
    bad.write_text("01076\n")
    with pytest.raises(DataError, match=r"scenes.txt:1: expected '<image id> <scene id>'"):
        splits.scene_groups(["01076"], bad)
    assert splits.scene_groups(["a", "b"])[0] == ["a", "b"]
    with pytest.raises(ValueError, match="takes data.split in"):
        prepare_folder(FIXTURE, tmp_path / "x", split="object", size=64, progress=False)
