"""A run's data source (``data.sources.prepare_source``) prepares every raw layout that a
recipe can name (Cornell, VMRD scenes, Jacquard) through one call, with each layout's own split
and grouping keywords."""

import dataclasses
import json
from pathlib import Path

import pytest

from graspformer_jax.configs import ConfigError, build_config
from graspformer_jax.data.sources import prepare_source
from graspformer_jax.training.run_data import make_iterators
from graspformer_jax.training.rundir import RunDir


def prepare_data(cfg, workdir, log):
    """What a run's setup prepares: ``cfg.data`` into ``<workdir>/data``."""
    return prepare_source(cfg.data, RunDir(workdir).data, log)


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


# ----------------------------------------------------------------------- parallel preparation


def _set_bytes(root: Path) -> dict[str, bytes]:
    """Every file of the shard sets under ``root`` (the manifests without their write time)."""
    files = {}
    for path in sorted(root.rglob("*")):
        if not path.is_file() or path.name.startswith("."):
            continue
        data = path.read_bytes()
        if path.name == "manifest.json":
            manifest = json.loads(data)
            manifest.pop("created")
            data = json.dumps(manifest, sort_keys=True).encode()
        files[str(path.relative_to(root))] = data
    return files


@pytest.fixture
def flawed_cornell(tmp_path):
    """Six embedded Cornell samples, one with a NaN rectangle (skipped, with a message) and
    one without its image (skipped image): the reports the workers merge are not empty."""
    import shutil

    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

    folder = tmp_path / "cornell" / "01"
    folder.mkdir(parents=True)
    stems = sorted(EMBEDDED_CORNELL.rglob("pcd*cpos.txt"))[:6]
    for cpos in stems:
        for f in cpos.parent.glob(cpos.name.replace("cpos.txt", "*")):
            shutil.copy(f, folder / f.name)
    first = folder / stems[0].name
    first.write_text(first.read_text() + "nan 1.0\n2.0 3.0\n4.0 5.0\n6.0 7.0\n")
    (folder / stems[1].name.replace("cpos.txt", "r.png")).unlink()
    return folder.parent


def test_parallel_preparation_writes_the_serial_bytes(flawed_cornell, tmp_path):
    """data_prep --workers 2 (spawned worker processes) writes byte-identical shards and the
    same report as the serial path, skips and their messages included."""
    from data_prep import cornell as cornell_cli
    from graspformer_jax.data.prepare import prepare_cornell

    serial = prepare_cornell(flawed_cornell, tmp_path / "serial", size=32, rotations=3,
                             val_fraction=0.34, shard_size=4, progress=False)
    readers = [serial["splits"][name]["reader"] for name in ("train", "val")]
    assert any(r["skipped_images"] for r in readers)
    assert any(r["skipped_rectangles"] for r in readers)
    assert cornell_cli.main(["--src", str(flawed_cornell), "--out", str(tmp_path / "two"),
                             "--size", "32", "--rotations", "3", "--val-fraction", "0.34",
                             "--shard-size", "4", "--quiet", "--workers", "2"]) == 0
    one, two = _set_bytes(tmp_path / "serial"), _set_bytes(tmp_path / "two")
    assert sorted(one) == sorted(two) and len(one) > 20
    assert [k for k in one if one[k] != two[k]] == []
    messages = [m for name in ("train", "val") for m in
                json.loads(one[f"{name}/manifest.json"])["report"]["reader"]["messages"]]
    assert any("r.png" in m for m in messages) and any("cpos.txt" in m for m in messages)


def test_parallel_vmrd_preparation_and_its_resume_match_the_serial_bytes(tmp_path):
    """Object boxes too; an interrupted set (manifest and last shard record gone) resumed by
    two workers equals an uninterrupted serial one."""
    from graspformer_jax.data.prepare import prepare_vmrd

    kwargs = dict(size=32, rotations=4, shard_size=3, progress=False)
    prepare_vmrd(FIXTURES / "vmrd", tmp_path / "serial", **kwargs)
    prepare_vmrd(FIXTURES / "vmrd", tmp_path / "two", workers=2, **kwargs)
    assert _set_bytes(tmp_path / "serial") == _set_bytes(tmp_path / "two")
    train = tmp_path / "two" / "train"
    records = sorted(train.glob("shard-*.json"))
    assert len(records) >= 2
    (train / "manifest.json").unlink()
    records[-1].unlink()
    report = prepare_vmrd(FIXTURES / "vmrd", tmp_path / "two", workers=2, **kwargs)
    assert report["splits"]["train"]["resumed_shards"] == len(records) - 1
    assert _set_bytes(tmp_path / "serial") == _set_bytes(tmp_path / "two")


def test_a_strict_error_in_a_worker_names_the_file(flawed_cornell, tmp_path):
    from graspformer_jax.data.prepare import prepare_cornell
    from graspformer_jax.data.readers.sample import DataError

    with pytest.raises(DataError, match=r"pcd\d{4}(cpos\.txt|r\.png)"):
        prepare_cornell(flawed_cornell, tmp_path / "out", size=32, rotations=2, strict=True,
                        val_fraction=0.0, progress=False, workers=2)


def test_online_rotation_mode_reaches_the_shards_and_the_training_iterator(tmp_path):
    """``data.rotation_mode=online``: the run's shards hold one copy of each training image and
    the training iterator turns each into ``data.rotations`` copies, so an epoch has as many
    samples as the offline shards hold; a different ``extra_rotations`` is refused."""
    base = ("model=swin_test", "data.image_size=64", "data.rotations=3")
    sizes = {}
    for mode in ("offline", "online"):
        cfg = build_config("default", [*base, f"data.rotation_mode={mode}"])
        data_dir = prepare_source(cfg.data, RunDir(tmp_path / mode).data, lambda _: None)
        train_it, _ = make_iterators(cfg.data, 0, False, data_dir)
        stored = json.loads((data_dir / "train" / "manifest.json").read_text())["num_samples"]
        sizes[mode] = (stored, train_it.rotations, train_it.shards.num_samples * train_it.rotations)
        train_it.close()
    assert sizes["offline"] == (48, 1, 48)  # 16 training images x 3 stored rotations
    assert sizes["online"] == (16, 3, 48)
    with pytest.raises(ConfigError, match="extra_rotations=2 cannot differ"):
        build_config("default", [*base, "data.rotation_mode=online", "data.extra_rotations=2"])
