"""The training loop prepares every raw layout that a recipe can name (Cornell, VMRD scenes,
Jacquard) through one call, with each layout's own split and grouping keywords."""

import dataclasses
import json
from pathlib import Path

import pytest

from graspformer_jax.configs import build_config
from graspformer_jax.training.loop import prepare_data

FIXTURES = Path(__file__).parent / "fixtures"
JACQUARD = Path(__file__).parents[1].parent / "shared" / "data" / "jacquard_sample"


def _config(recipe: str, source, **data):
    cfg = build_config(recipe)
    return dataclasses.replace(cfg, data=dataclasses.replace(
        cfg.data, source=str(source), image_size=64, rotations=1, **data))


def _ids(root: Path, split: str) -> list[str]:
    return json.loads((root / split / "manifest.json").read_text())["source_ids"]


def test_scenes_recipe_prepares_a_vmrd_folder(tmp_path):
    """The scenes recipe's official split on a VMRD-layout folder (it once failed here)."""
    out = prepare_data(_config("jacquard_scenes_cpu", FIXTURES / "vmrd"), tmp_path, log=print)
    assert _ids(out, "train") == ["vmrd/01076", "vmrd/01121"]
    assert _ids(out, "val") == ["vmrd/02382"]


def test_object_map_is_the_scene_map_of_a_vmrd_folder(tmp_path):
    scene_map = tmp_path / "scenes.txt"
    scene_map.write_text("01076 table_a\n01121 table_a\n02382 table_b\n")
    cfg = _config("jacquard_scenes_cpu", FIXTURES / "vmrd", split="scene",
                  object_map=str(scene_map), val_fraction=0.5)
    out = prepare_data(cfg, tmp_path / "run", log=print)
    train, val = set(_ids(out, "train")), set(_ids(out, "val"))
    assert train.isdisjoint(val) and len(train | val) == 3
    table_a = {"vmrd/01076", "vmrd/01121"}
    assert table_a <= train or table_a <= val


@pytest.mark.skipif(not JACQUARD.is_dir(), reason="needs ../shared/data/jacquard_sample")
def test_a_jacquard_folder_is_prepared_and_refuses_an_object_map(tmp_path):
    out = prepare_data(_config("default", JACQUARD, split="object"), tmp_path / "a", log=print)
    train, val = _ids(out, "train"), _ids(out, "val")
    assert train and val and set(train).isdisjoint(val)
    with pytest.raises(ValueError, match="object_map does not apply"):
        prepare_data(_config("default", JACQUARD, split="object", object_map="m.txt"),
                     tmp_path / "b", log=print)
