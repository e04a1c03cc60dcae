"""ShardIterator: batch layout, determinism, exact resume, process sharding, augmentation."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import shapely

from graspformer_jax import geometry
from graspformer_jax.configs import Augment
from graspformer_jax.data import augment, iterator, shards, transforms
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
    g = iterator.padded_rows(s.max_grasps)
    multiple = iterator.LABEL_ROWS_MULTIPLE
    assert g % multiple == 0 and s.max_grasps <= g < s.max_grasps + multiple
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


def test_label_rows_round_up_to_a_multiple_of_eight():
    # by hand: the next multiple of 8 at or above the count, and at least 8
    assert [iterator.padded_rows(n) for n in (0, 1, 6, 7, 8, 9, 16, 17)] == \
        [8, 8, 8, 8, 8, 16, 16, 24]


def test_folds_with_other_largest_counts_give_one_batch_shape(tmp_path):
    """The embedded sample's two object folds hold at most 6 and 7 grasps an image: their
    batches have one shape (so one compiled train step serves both folds)."""
    largest, layouts = [], set()
    for fold in (0, 1):
        out = tmp_path / f"fold{fold}"
        prepare_cornell(cornell.EMBEDDED_CORNELL, out, size=32, rotations=1, split="object",
                        fold=fold, folds=2, seed=0, progress=False)
        largest.append(shards.ShardSet(out / "train").max_grasps)
        it = ShardIterator(out / "train", 2, prefetch=0, include_negatives=True)
        b = next(it)
        layouts.add((b["grasps"].shape, b["classes"].shape, b["negatives"].shape))
        it.close()
    assert largest[0] != largest[1]  # the folds differ (6 and 7 when this was written)
    assert len(layouts) == 1, layouts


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


# ----------------------------------------------------------------------------- online rotation


def _angle_gap(a, b):
    """|a - b| for grasp angles, which repeat every pi."""
    d = np.mod(np.asarray(a) - np.asarray(b) + np.pi / 2, np.pi) - np.pi / 2
    return np.abs(d)


@pytest.fixture(scope="module")
def offline_and_online(tmp_path_factory):
    """The embedded sample prepared with 4 offline rotations, and with 1 (for online)."""
    root = tmp_path_factory.mktemp("rot")
    reports = [prepare_cornell(cornell.EMBEDDED_CORNELL, root / name, size=64, rotations=r,
                               val_fraction=0.25, shard_size=9, progress=False)
               for name, r in (("offline", 4), ("online", 1))]
    assert reports[0]["splits"]["train"]["samples_dropped_no_grasp"] == 0
    return root / "offline" / "train", root / "online" / "train"


def test_online_rotation_gives_the_offline_samples(offline_and_online):
    """Sample i of the online mode is the offline set's sample i: the same pixel bytes, the
    same grasps (to float rounding; angles modulo pi) and negatives."""
    offline, online = offline_and_online
    want = ShardIterator(offline, 5, shuffle=False, drop_remainder=False, prefetch=0,
                         include_negatives=True, epochs=1)
    got = ShardIterator(online, 5, shuffle=False, drop_remainder=False, prefetch=0,
                        include_negatives=True, epochs=1, rotations=4)
    assert got.num_samples == want.num_samples == 60 and got.steps_per_epoch == 12
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(a["index"], b["index"])
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["count"], b["count"])
        np.testing.assert_array_equal(a["neg_count"], b["neg_count"])
        for key, count in (("grasps", "count"), ("negatives", "neg_count")):
            for row in range(len(a["index"])):
                x, y = a[key][row, :a[count][row]], b[key][row, :b[count][row]]
                np.testing.assert_allclose(x[:, :4], y[:, :4], atol=2e-3, err_msg=key)
                assert _angle_gap(x[:, 4], y[:, 4]).max(initial=0) < 1e-4


def test_online_rotation_moves_boxes_and_keeps_unrotatable_copies(tmp_path):
    """A box turns with the image (its corners' axis-aligned box); a copy whose only grasp
    would leave the image stays unrotated."""
    size = 64
    image = np.zeros((size, size, 3), np.uint8)
    image[10:20, 40:60] = 255
    grasps = np.array([[50.0, 15.0, 12.0, 6.0, 0.0]])
    sample = transforms.TransformedSample(
        image=image, grasps=grasps, classes=np.array([3], np.int32),
        instances=np.array([1], np.int32), source_id="s/0", crop_box=(0, 0, size), size=size,
        rotation=0.0, boxes=np.array([[40.0, 10.0, 59.0, 19.0]]),
        box_classes=np.array([3], np.int32), box_instances=np.array([1], np.int32))
    corner = dataclasses.replace(sample, grasps=np.array([[62.0, 1.0, 4.0, 2.0, 0.0]]),
                                 source_id="s/1")
    writer = shards.ShardWriter(tmp_path, config={"size": size}, source_ids=["s/0", "s/1"],
                                split="train", with_boxes=True)
    writer.add(sample, 0, 0)
    writer.add(corner, 1, 0)
    writer.finish()
    it = ShardIterator(tmp_path, 16, shuffle=False, drop_remainder=False, prefetch=0,
                       include_boxes=True, rotations=8)
    batch = next(it)
    quarter = transforms.rotation_matrix(90.0, size)  # sample 2: stored 0 turned 2 x 45 deg
    turned, keep = transforms.transform_boxes(np.array([[40.0, 10.0, 59.0, 19.0]]), quarter, size)
    assert keep.all()
    np.testing.assert_allclose(batch["boxes"][2, 0], turned[0], atol=1e-4)
    np.testing.assert_array_equal(batch["image"][2], transforms.rotate_image(image, 90.0))
    np.testing.assert_allclose(batch["grasps"][2, 0, :2],
                               geometry.transform_grasps(grasps, quarter)[0, :2], atol=1e-4)
    # stored sample 1's grasp sits in a corner: odd multiples of 45 deg take it out of the
    # image (those copies stay unrotated), quarter turns take it to another corner
    for k in (9, 11, 13, 15):
        np.testing.assert_array_equal(batch["image"][k], batch["image"][8])
        np.testing.assert_allclose(batch["grasps"][k, 0], [62.0, 1.0, 4.0, 2.0, 0.0])
    assert not np.array_equal(batch["image"][10], batch["image"][8])


def test_online_rotation_is_part_of_the_state(offline_and_online):
    _, online = offline_and_online
    it = ShardIterator(online, 4, seed=1, rotations=4, augment=Augment())
    _take(it, 3)
    state = json.loads(json.dumps(it.get_state()))
    again = ShardIterator(online, 4, seed=1, rotations=4, augment=Augment())
    again.set_state(state)
    _same(next(it), next(again))
    with pytest.raises(ValueError, match="rotations"):
        ShardIterator(online, 4, seed=1, rotations=2).set_state(state)
