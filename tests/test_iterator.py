"""ShardIterator: batch layout, determinism, exact resume, process sharding, augmentation."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.configs import Augment
from graspformer_jax.data import augment, shards, transforms
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers import cornell
from graspformer_jax.data.readers.sample import Sample


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("it")
    prepare_cornell(cornell.EMBEDDED_CORNELL, out, size=64, rotations=3, val_fraction=0.25,
                    shard_size=7, progress=False)
    return out / "train"  # 45 samples in 7 shards


def _take(it, n):
    return [next(it) for _ in range(n)]


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batch_layout(data):
    it = ShardIterator(data, 8, seed=3)
    s = shards.ShardSet(data)
    b = next(it)
    g = s.max_grasps
    assert b["image"].shape == (8, 64, 64, 3) and b["image"].dtype == np.uint8
    assert b["grasps"].shape == (8, g, 5) and b["grasps"].dtype == np.float32
    assert b["count"].dtype == np.int32 and b["classes"].shape == (8, g)
    assert b["instances"].dtype == np.int32 and b["valid"].all()
    assert b["index"].dtype == np.int64
    for row, i in enumerate(b["index"]):
        np.testing.assert_array_equal(b["image"][row], s.field(int(i), "image"))
        n = b["count"][row]
        np.testing.assert_array_equal(b["grasps"][row, :n], s.field(int(i), "grasps"))
        assert not b["grasps"][row, n:].any()
    it.close()


def test_epoch_covers_every_sample_once_and_pads(data):
    it = ShardIterator(data, 8, shuffle=True, seed=0, drop_remainder=False, epochs=1)
    batches = list(it)
    assert len(batches) == it.steps_per_epoch == 6  # ceil(45 / 8)
    index = np.concatenate([b["index"][b["valid"]] for b in batches])
    assert sorted(index.tolist()) == list(range(45))
    last = batches[-1]
    assert last["valid"].sum() == 45 - 40 and (last["index"][~last["valid"]] == -1).all()
    assert not last["image"][~last["valid"]].any() and not last["count"][~last["valid"]].any()
    dropped = ShardIterator(data, 8, seed=0, epochs=1, prefetch=0)
    assert dropped.steps_per_epoch == 5 and len(list(dropped)) == 5


def test_seeded_order(data):
    a = _take(ShardIterator(data, 8, seed=1), 7)
    b = _take(ShardIterator(data, 8, seed=1, prefetch=0), 7)
    for x, y in zip(a, b, strict=True):
        _same(x, y)
    c = _take(ShardIterator(data, 8, seed=2), 5)
    assert not all(np.array_equal(x["index"], y["index"]) for x, y in zip(a, c, strict=False))
    epochs = [np.concatenate([x["index"] for x in a[:5]]), a[5]["index"]]
    assert not np.array_equal(epochs[0][:8], epochs[1])  # a new order in epoch 1
    plain = _take(ShardIterator(data, 8, shuffle=False), 2)
    assert plain[0]["index"].tolist() == list(range(8))


@pytest.mark.parametrize("augment", [None, Augment()])
def test_resume_is_exact(data, augment):
    reference = _take(ShardIterator(data, 8, seed=5, augment=augment), 13)  # crosses 2 epochs
    first = ShardIterator(data, 8, seed=5, augment=augment)
    _take(first, 4)
    state = json.loads(json.dumps(first.get_state()))  # JSON-able, as a checkpoint stores it
    first.close()
    assert state["epoch"] == 0 and state["position"] == 4
    resumed = ShardIterator(data, 8, seed=5, augment=augment)
    resumed.set_state(state)
    for x, y in zip(reference[4:], _take(resumed, 9), strict=True):
        _same(x, y)
    resumed.close()
    with pytest.raises(ValueError, match="seed"):
        ShardIterator(data, 8, seed=6).set_state(state)


def test_process_sharding_is_disjoint(data):
    parts = []
    for p in range(3):
        it = ShardIterator(data, 4, seed=9, process_index=p, process_count=3,
                           drop_remainder=False, epochs=1)
        parts.append(np.concatenate([b["index"][b["valid"]] for b in it]))
        assert it.steps_per_epoch == 4  # ceil(15 / 4) for every process
    for i in range(3):
        for j in range(i + 1, 3):
            assert not set(parts[i]) & set(parts[j])
    assert sorted(np.concatenate(parts).tolist()) == list(range(45))
    same = [ShardIterator(data, 4, seed=9, process_index=p, process_count=3).steps_per_epoch
            for p in range(3)]
    assert same == [3, 3, 3]


def _draw(image, grasp, colour):
    corners = geometry.grasps_to_rectangles(np.array([grasp]))[0]
    cv2.fillPoly(image, [np.round(corners * 16).astype(np.int32)], colour,
                 lineType=cv2.LINE_8, shift=4)


def _drawn_shard(tmp_path, grasp, negative=None):
    """A one-sample shard set whose image is the grasp's rectangle drawn in white (and the
    optional negative rectangle in green, stored as the sample's negative)."""
    size = 96
    image = np.zeros((size, size, 3), np.uint8)
    _draw(image, grasp, (255, 255, 255))
    if negative is not None:
        _draw(image, negative, (0, 255, 0))
    sample = Sample(image=image, grasps=np.array([grasp]), classes=np.zeros(1, np.int32),
                    instances=np.zeros(1, np.int32), source_id="synthetic/0",
                    negatives=None if negative is None else np.array([negative]))
    t = transforms.transform_sample(sample, (0, 0, size), size, 0.0)
    w = shards.ShardWriter(tmp_path, config={"size": size}, source_ids=["synthetic/0"],
                           split="train", with_negatives=negative is not None)
    w.add(t, 0, 0)
    w.finish()
    return tmp_path


def test_augmentation_moves_grasps_with_pixels(tmp_path):
    grasp = [40.0, 52.0, 34.0, 12.0, np.deg2rad(25.0)]
    path = _drawn_shard(tmp_path, grasp)
    aug = Augment(flip=True, vflip=True, shift=0.1, scale=(0.8, 1.2), rotate=30.0,
                  brightness=0.0, contrast=0.0, saturation=0.0)
    it = ShardIterator(path, 1, seed=0, augment=aug, prefetch=0)
    seen_flip = False
    for _ in range(12):
        b = next(it)
        g = b["grasps"][0, : b["count"][0]]
        assert len(g) == 1
        ys, xs = np.nonzero(b["image"][0, :, :, 0] > 127)
        poly = shapely.buffer(geometry.grasp_polygons(g)[0], 1.0)
        inside = shapely.contains_xy(poly, xs, ys)
        assert inside.mean() > 0.98
        area, perimeter = g[0, 2] * g[0, 3], 2 * (g[0, 2] + g[0, 3])
        assert abs(len(xs) - area) < 0.6 * perimeter + 0.03 * area  # edge pixels count
        assert np.hypot(xs.mean() - g[0, 0], ys.mean() - g[0, 1]) < 0.7
        # the blob's principal axis agrees with the label's closing direction (w > h)
        cov = np.cov(np.stack([xs, ys]))
        vals, vecs = np.linalg.eigh(cov)
        major = vecs[:, 1]
        blob_theta = np.arctan2(-major[1], major[0])
        assert np.rad2deg(geometry.angle_difference(blob_theta, g[0, 4])) < 4.0
        seen_flip |= abs(np.rad2deg(geometry.angle_difference(g[0, 4], -grasp[4]))) < 31
    assert seen_flip


def test_augmentation_moves_negatives_with_pixels(tmp_path):
    grasp = [30.0, 30.0, 30.0, 10.0, np.deg2rad(25.0)]
    negative = [62.0, 64.0, 24.0, 12.0, np.deg2rad(-40.0)]
    path = _drawn_shard(tmp_path, grasp, negative)
    aug = Augment(flip=True, vflip=True, shift=0.05, scale=(0.9, 1.1), rotate=30.0,
                  brightness=0.0, contrast=0.0, saturation=0.0)
    it = ShardIterator(path, 1, seed=0, augment=aug, prefetch=0, include_negatives=True)
    moved = 0
    for _ in range(12):
        b = next(it)
        n = b["negatives"][0, : b["neg_count"][0]]
        green = (b["image"][0, :, :, 1] > 127) & (b["image"][0, :, :, 0] < 128)
        if len(n) == 0:  # its centre left the image: then so did most of its pixels
            assert green.sum() < 0.5 * negative[2] * negative[3]
            continue
        ys, xs = np.nonzero(green)
        poly = shapely.buffer(geometry.grasp_polygons(n)[0], 1.0)
        assert shapely.contains_xy(poly, xs, ys).mean() > 0.98
        assert np.hypot(xs.mean() - n[0, 0], ys.mean() - n[0, 1]) < 0.7
        moved += not np.allclose(n[0, :2], negative[:2], atol=1.0)
    assert moved >= 6
    with pytest.raises(shards.ShardError, match="no negative rectangles"):
        ShardIterator(_drawn_shard(tmp_path / "plain", grasp), 1, include_negatives=True)


def test_colour_jitter_keeps_geometry_and_matches_a_float_reference(data):
    plain = next(ShardIterator(data, 8, seed=4, shuffle=False, prefetch=0))
    aug = Augment(flip=False, shift=0.0, scale=None, brightness=0.3, contrast=0.3,
                  saturation=0.3)
    jittered = next(ShardIterator(data, 8, seed=4, shuffle=False, augment=aug, prefetch=0))
    np.testing.assert_array_equal(plain["grasps"], jittered["grasps"])
    assert not np.array_equal(plain["image"], jittered["image"])
    assert augment.colour_matrix(np.random.default_rng(0), Augment(
        brightness=0, contrast=0, saturation=0), plain["image"][0]) is None
    image = plain["image"][0]
    m = augment.colour_matrix(np.random.default_rng(7), aug, image)
    b, c, s = np.random.default_rng(7).uniform(0.7, 1.3, 3)
    x = image.astype(np.float64) * b  # brightness
    grey = lambda y: y @ np.array([0.299, 0.587, 0.114])  # noqa: E731
    x = (x - grey(x).mean()) * c + grey(x).mean()  # contrast about the mean grey
    x = grey(x)[..., None] + (x - grey(x)[..., None]) * s  # saturation
    expected = np.clip(np.round(x), 0, 255)
    got = cv2.transform(image, m).astype(np.float64)
    assert np.abs(got - expected).max() <= 1.0
