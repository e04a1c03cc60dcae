"""Extra training data: MixedShardSet reads like the sets it joins, the iterator visits every
sample of both once per epoch, and prepare_extra turns Jacquard views into a training set."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import configs as C
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.data.prepare import prepare_cornell, prepare_jacquard
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.shards import ShardSet
from graspformer_jax.data.sources import MixedShardSet, prepare_extra

JACQUARD = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "jacquard_sample"
needs_jacquard = pytest.mark.skipif(not JACQUARD.is_dir(), reason="no shared Jacquard sample")


@pytest.fixture(scope="module")
def jacquard_two(tmp_path_factory):
    """Two Jacquard views (copied from the shared sample)."""
    root = tmp_path_factory.mktemp("jacquard")
    for folder in sorted(JACQUARD.iterdir())[:2]:
        shutil.copytree(folder, root / folder.name)
    return root


@needs_jacquard
def test_mixed_set_reads_like_its_parts(tmp_path, jacquard_two):
    prepare_cornell(EMBEDDED_CORNELL, tmp_path / "c", size=32, rotations=1, progress=False)
    prepare_jacquard(jacquard_two, tmp_path / "j", size=32, rotations=2, val_fraction=0.0,
                     crop=(192, 192, 640), progress=False)
    a, b = ShardSet(tmp_path / "c" / "train"), ShardSet(tmp_path / "j" / "train")
    mixed = MixedShardSet([tmp_path / "c" / "train", tmp_path / "j" / "train"])
    assert mixed.num_samples == a.num_samples + b.num_samples == 16 + 4
    assert mixed.max_grasps == max(a.max_grasps, b.max_grasps) > a.max_grasps  # Jacquard: dense
    index = np.array([17, 0, 19, 3])
    got = mixed.gather(index)
    want_a = a.gather([0, 3], max_grasps=mixed.max_grasps)
    want_b = b.gather([1, 3], max_grasps=mixed.max_grasps)
    for name in ("image", "grasps", "count", "classes"):
        np.testing.assert_array_equal(got[name][[1, 3]], want_a[name])
        np.testing.assert_array_equal(got[name][[0, 2]], want_b[name])
    assert mixed.all_source_ids()[-1].startswith("jacquard/")
    with pytest.raises(IndexError):
        mixed.gather([20])
    it = ShardIterator(mixed, 4, shuffle=True, seed=1, prefetch=0)
    seen = np.concatenate([it.batch_at(0, p)["index"] for p in range(it.steps_per_epoch)])
    assert sorted(seen) == list(range(20))  # every Cornell and Jacquard sample once


@needs_jacquard
def test_prepare_extra_from_the_config(tmp_path, jacquard_two):
    cfg = C.build_config("default", [f"data.extra_train={jacquard_two}", "data.image_size=32",
                                     "data.extra_rotations=3"])
    assert cfg.data.extra_train == (str(jacquard_two),)
    messages = []
    dirs = prepare_extra(cfg.data, tmp_path, messages.append)
    assert [d.parent.name for d in dirs] == [f"0-{jacquard_two.name}"]
    extra = ShardSet(dirs[0])
    assert extra.num_samples == 2 * 3 and extra.image_size == 32
    assert all(sid.startswith("jacquard/") for sid in extra.all_source_ids())
    assert "written" in messages[0]
    assert "up to date" in (prepare_extra(cfg.data, tmp_path, messages.append) and messages[-1])
    assert prepare_extra(C.build_config("default", []).data, tmp_path, messages.append) == []


def test_repeats_weight_a_source_and_parts_are_named(tmp_path):
    prepare_cornell(EMBEDDED_CORNELL, tmp_path / "c", size=32, rotations=1, progress=False)
    a = ShardSet(tmp_path / "c" / "train")
    mixed = MixedShardSet([a, tmp_path / "c" / "val"], repeats=[3, 1], names=["x", "y"])
    n_a, n_b = a.num_samples, ShardSet(tmp_path / "c" / "val").num_samples
    assert mixed.num_samples == 3 * n_a + n_b
    # index n_a + 2 is the second visit of a's sample 2; the last index is val's last sample
    got = mixed.gather([n_a + 2, 2, 3 * n_a + n_b - 1])
    np.testing.assert_array_equal(got["image"][0], got["image"][1])
    np.testing.assert_array_equal(got["image"][2], ShardSet(tmp_path / "c" / "val")
                                  .gather([n_b - 1])["image"][0])
    np.testing.assert_array_equal(mixed.part_of([0, 3 * n_a - 1, 3 * n_a]), [0, 0, 1])
    assert mixed.names == ["x", "y"]
    it = ShardIterator(mixed, 4, shuffle=True, seed=0, prefetch=0)
    seen = np.concatenate([it.batch_at(0, p)["index"] for p in range(it.steps_per_epoch)])
    assert np.bincount(mixed.part_of(seen)).tolist()[0] >= 3 * n_a - 4  # the weight holds
    with pytest.raises(ValueError):
        MixedShardSet([a], repeats=[0])
