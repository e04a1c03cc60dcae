"""Splits: image-wise, object-wise, k-fold, the consecutive-id fallback."""

from __future__ import annotations

import numpy as np
import pytest

from graspformer_jax.data import splits


def test_image_split_is_seeded_and_disjoint():
    train, val = splits.image_split(70, 0.2, seed=0)
    assert len(val) == 14 and len(train) == 56
    assert sorted(np.concatenate([train, val]).tolist()) == list(range(70))
    again = splits.image_split(70, 0.2, seed=0)
    assert np.array_equal(val, again[1])
    assert not np.array_equal(val, splits.image_split(70, 0.2, seed=1)[1])
    assert len(splits.image_split(3, 0.01)[1]) == 1  # at least one when asked for some
    assert len(splits.image_split(10, 0.0)[1]) == 0
    with pytest.raises(ValueError):
        splits.image_split(10, 1.0)


def test_object_split_never_shares_an_object():
    groups = [f"o{i // 3}" for i in range(30)] + ["big"] * 10
    for seed in range(5):
        train, val = splits.object_split(groups, 0.25, seed=seed)
        tg = {groups[i] for i in train}
        vg = {groups[i] for i in val}
        assert vg and not tg & vg
        assert sorted(np.concatenate([train, val]).tolist()) == list(range(40))
        assert 5 <= len(val) <= 15


def test_kfold_image_and_object():
    vals = [splits.kfold_split(23, 5, f, seed=3)[1] for f in range(5)]
    assert sorted(np.concatenate(vals).tolist()) == list(range(23))
    assert all(4 <= len(v) <= 5 for v in vals)
    train, val = splits.kfold_split(23, 5, 2, seed=3)
    assert not set(train) & set(val) and len(train) + len(val) == 23
    groups = [i // 4 for i in range(40)]
    folds = [splits.kfold_split(groups, 5, f, seed=1) for f in range(5)]
    seen = set()
    for train, val in folds:
        vg = {groups[i] for i in val}
        assert not vg & {groups[i] for i in train} and len(val) == 8
        assert not vg & seen
        seen |= vg
    assert len(seen) == 10
    with pytest.raises(ValueError):
        splits.kfold_split(10, 5, 5)
    with pytest.raises(ValueError, match="objects"):
        splits.kfold_split([1, 1, 2], 3, 0)


def test_consecutive_groups_fallback():
    numbers = [100, 101, 102, 103, 104, 110, 111, 150, 149]
    labels = splits.consecutive_groups(numbers, max_gap=1, max_run=4)
    assert labels[0] == labels[3] != labels[4]  # runs are cut every 4 images
    assert labels[4] != labels[5] and labels[5] == labels[6]  # a gap starts a new group
    assert labels[7] == labels[8] != labels[6]  # order of the input does not matter


def test_block_split_by_hand():
    keys = [5, 1, 1, 3, 9, 7]  # scenes 1 3 5 7 9; two blocks: round(linspace(0, 5, 3)) = 0 2 5
    train, val = splits.block_split(keys, 2, 0)
    np.testing.assert_array_equal(val, [1, 2, 3])  # scenes 1 and 3: both items of scene 1
    np.testing.assert_array_equal(train, [0, 4, 5])
    folds = [splits.block_split(keys, 3, f)[1] for f in range(3)]
    assert sorted(np.concatenate(folds).tolist()) == list(range(6))  # each item once
    with pytest.raises(ValueError, match="5 scenes cannot make 6 blocks"):
        splits.block_split(keys, 6, 0)
    assert splits.blocks_for_fraction(0.2) == 5 and splits.blocks_for_fraction(0.9) == 2


def test_test_block_sets_the_last_scenes_apart():
    keys = [5, 1, 1, 3, 9, 7]
    kept, test = splits.test_block(keys, 0.2)  # ceil(0.2 * 5 scenes) = 1: scene 9
    np.testing.assert_array_equal(test, [4])
    np.testing.assert_array_equal(kept, [0, 1, 2, 3, 5])
    kept, test = splits.test_block(keys, 0.5)  # ceil(2.5) = 3 scenes: 5, 7, 9
    np.testing.assert_array_equal(test, [0, 4, 5])
    assert len(splits.test_block(keys, 0.0)[1]) == 0
    with pytest.raises(ValueError):
        splits.test_block([1], 0.5)
