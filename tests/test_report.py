"""The evaluation loop on real folders, with oracle predictors whose answers are known."""

import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import geometry
from graspformer_jax.data import transforms
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.evaluation import report as rep

VMRD_FIXTURE = Path(__file__).parent / "fixtures" / "vmrd"
SIZE = 64


class Oracle:
    """Returns, for each known input image, rows prepared in model-input pixels."""

    description = "oracle"
    class_names = None

    def __init__(self, answers: dict, image_size=SIZE, n_classes=1):
        self.answers, self.image_size, self.n_classes = answers, image_size, n_classes
        self.settings = None

    def detect_batch(self, images, settings=None):
        rows = [self.answers.get(im.tobytes(), np.zeros((0, 7))) for im in images]
        return rows, np.zeros((len(images), SIZE // 8, SIZE // 8))


def input_space_gt(source, i, *, one_per_object=False, turn=0.0):
    """Ground truth of item i in model-input pixels as ranked rows (class, descending score)."""
    item = source.item(i, SIZE)
    g = item.grasps
    if source.space == "source":
        g = geometry.transform_grasps(g, transforms.sample_matrix(item.crop_box, SIZE))
    keep = np.ones(len(g), bool)
    if one_per_object:
        keep[:] = False
        keep[np.unique(item.instances, return_index=True)[1]] = True
    g, cls = g[keep].copy(), item.classes[keep]
    g[:, 4] = geometry.wrap_angle(g[:, 4] + turn)
    scores = np.linspace(0.9, 0.5, len(g))
    return item.image.tobytes(), np.concatenate([g, cls[:, None], scores[:, None]], axis=1)


def oracle_for(source, n_classes=1, **kwargs):
    return Oracle(dict(input_space_gt(source, i, **kwargs) for i in range(len(source))),
                  n_classes=n_classes)


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    prepare_cornell(EMBEDDED_CORNELL, out, size=SIZE, rotations=1, progress=False)
    return out


def test_open_source_layouts(shard_dir, tmp_path):
    assert rep.open_source(shard_dir).layout == "shards"             # folder of shard sets
    assert rep.open_source(shard_dir / "train").directory == shard_dir / "train"
    cornell = rep.open_source(EMBEDDED_CORNELL)
    assert cornell.layout == "cornell" and len(cornell) == 20 and cornell.crop == (140, 60, 360)
    vmrd = rep.open_source(VMRD_FIXTURE)
    assert vmrd.layout == "vmrd" and vmrd.ids == ["vmrd/02382"] and vmrd.crop == "pad"
    assert len(rep.open_source(VMRD_FIXTURE, vmrd_set="all")) == 3
    with pytest.raises(rep.SourceError, match="no such data directory"):
        rep.open_source(tmp_path / "missing")
    with pytest.raises(rep.SourceError, match="not a shard set"):
        rep.open_source(tmp_path)


def test_oracle_on_raw_cornell_maps_back_exactly(tmp_path):
    source = rep.open_source(EMBEDDED_CORNELL)
    res = rep.evaluate(oracle_for(source), source, batch_size=8, limit=10, progress=False,
                       pictures_dir=tmp_path, n_pictures=2)
    assert res["n_images"] == 10 and res["space"] == "source"
    assert res["accuracy"] == 1.0 and res["top_k_accuracy"] == 1.0 and res["failures"] == []
    assert np.all(np.asarray(res["grid"]["accuracy"]) == 1.0)
    assert len(res["pictures"]["best"]) == 2 and res["pictures"]["worst"] == []
    assert all(Path(p).is_file() for p in res["pictures"]["best"])
    assert res["images_per_s"] > 0 and res["mapg"] is None
    assert "top-1 accuracy 100.0 %" in rep.format_summary(res)


def test_turned_oracle_fails_on_angle(shard_dir):
    source = rep.open_source(shard_dir)
    res = rep.evaluate(oracle_for(source, turn=math.radians(40)), source, progress=False)
    assert res["accuracy"] == 0.0 and res["space"] == "input"
    assert {f["reason"] for f in res["failures"]} <= {"angle", "angle and jaccard on different "
                                                      "rectangles"}
    # 40 deg off: still wrong at 30 deg, and the grid has no cell above 30 deg.
    assert np.all(np.asarray(res["grid"]["accuracy"]) == 0.0)


def test_config_mismatch_is_a_clear_error(shard_dir):
    source = rep.open_source(shard_dir)
    with pytest.raises(rep.SourceError, match="64 px, the model takes 96 px"):
        rep.evaluate(Oracle({}, image_size=96), source, progress=False)


def test_vmrd_mapg_with_a_perfect_multiclass_oracle():
    source = rep.open_source(VMRD_FIXTURE, vmrd_set="all")
    res = rep.evaluate(oracle_for(source, n_classes=31, one_per_object=True), source,
                       progress=False)
    assert res["n_images"] == 3 and res["accuracy"] == 1.0
    assert res["mapg"]["mapg"] == pytest.approx(1.0)
    n_objects = sum(len(np.unique(source.item(i, SIZE).instances)) for i in range(3))
    assert sum(c["n_positives"] for c in res["mapg"]["per_category"].values()) == n_objects
    single = rep.evaluate(oracle_for(source, n_classes=1, one_per_object=True), source,
                          progress=False)
    assert single["mapg"] is None and "n_classes > 1" in single["mapg_note"]


def test_pick_best_and_worst():
    best, worst = rep.pick_best_and_worst([True, False, True, False], [0.2, 0.9, 0.8, -1.0], 1)
    assert best == [2] and worst == [1]


class ShapeSpy(Oracle):
    """An oracle that records the batch shapes it is run on (a jitted model compiles once per
    shape)."""

    def __init__(self, answers):
        super().__init__(answers)
        self.shapes = []

    def detect_batch(self, images, settings=None):
        self.shapes.append(images.shape[0])
        return super().detect_batch(images, settings)


def test_the_last_smaller_batch_is_padded_and_its_padding_not_scored(shard_dir):
    source = rep.open_source(shard_dir / "train")  # 16 images: batches 6, 6, 4 (+2 padded)
    spy = ShapeSpy(oracle_for(source).answers)
    res = rep.evaluate(spy, source, batch_size=6, progress=False)
    assert spy.shapes == [6, 6, 6]
    assert res["n_images"] == 16 and len(res["per_image"]) == 16 and res["accuracy"] == 1.0


def test_tta_is_what_eval_runs(shard_dir):
    """A TTA wrapper's run_batch is its base's single view: eval must call its detect_batch."""
    from graspformer_jax.inference import DecodeSettings
    from graspformer_jax.inference.tta import with_tta

    class Base(Oracle):
        seen = []

        def run_batch(self, images):
            Base.seen += [im.tobytes() for im in images]
            b = len(images)
            return {"grasps": np.tile([[[30.0, 30, 10, 5, 0]]], (b, 1, 1)),
                    "classes": np.zeros((b, 1), np.int32), "scores": np.ones((b, 1)),
                    "heatmap": np.zeros((b, SIZE // 8, SIZE // 8))}

    base = Base({})
    base.settings = DecodeSettings()
    source = rep.open_source(shard_dir)  # 4 images: two batches, no extra warm timing run
    rep.evaluate(with_tta(base, "flip"), source, batch_size=2, progress=False,
                 sensitivity=False)
    flipped = source.item(0, SIZE).image[:, ::-1].tobytes()
    assert flipped in Base.seen


def test_training_overlap_is_counted_and_can_be_excluded(shard_dir):
    from graspformer_jax.data.shards import ShardSet

    source = rep.open_source(EMBEDDED_CORNELL)  # the raw folder: train and val images
    train_ids = sorted(set(ShardSet(shard_dir / "train", verify=False).all_source_ids()))
    overlap = rep.training_overlap(source, train_ids)
    assert overlap == {"checked": True, "n_images": 16, "n_eval_images": 20, "n_items": 16,
                       "ids": train_ids}
    held_out = rep.without_ids(source, train_ids)
    assert len(held_out) == 4 and not set(held_out.ids) & set(train_ids)
    assert held_out.crop == source.crop and held_out.layout == "cornell"
    res = rep.evaluate(oracle_for(held_out), held_out, progress=False)
    assert res["n_images"] == 4 and res["accuracy"] == 1.0
    assert rep.training_overlap(source, [])["checked"] is False
    res["train_overlap"] = overlap
    assert "16 of 20 images trained the model" in rep.format_summary(res)
    with pytest.raises(rep.SourceError, match="every image in it trained the model"):
        rep.without_ids(source, source.ids)


# ----------------------------------------------------------------------------- nothing to score


def cornell_copy(root: Path, stems, *, labels=True) -> Path:
    """Cornell images of the embedded sample copied into ``root/01`` (with their label files
    when ``labels``)."""
    folder = root / "01"
    folder.mkdir(parents=True)
    for stem in stems:
        shutil.copy(EMBEDDED_CORNELL / "01" / f"{stem}r.png", folder)
        if labels:
            for suffix in ("cpos.txt", "cneg.txt"):
                shutil.copy(EMBEDDED_CORNELL / "01" / f"{stem}{suffix}", folder)
    return folder


STEMS = ("pcd0103", "pcd0105", "pcd0110", "pcd0111", "pcd0119", "pcd0120")


def test_a_folder_without_labels_is_an_error_naming_the_reason(tmp_path):
    cornell_copy(tmp_path / "cornell", STEMS, labels=False)
    with pytest.raises(rep.SourceError, match=r"6 Cornell images.*no label file"):
        rep.open_source(tmp_path / "cornell")


def test_every_image_skipped_is_an_error_not_zero_accuracy(tmp_path):
    folder = cornell_copy(tmp_path / "cornell", STEMS[:2])
    for stem in STEMS[:2]:
        (folder / f"{stem}r.png").write_bytes(b"not a png")
    source = rep.open_source(tmp_path / "cornell")
    with pytest.raises(rep.SourceError, match=r"nothing to score: all 2 images were skipped"
                                              r".*cannot be decoded"):
        rep.evaluate(Oracle({}), source, progress=False)


def test_the_progress_count_never_passes_the_total(tmp_path, capsys):
    """Six images in batches of four, the last two unreadable: the count ends at 6/6."""
    folder = cornell_copy(tmp_path / "cornell", STEMS)
    for stem in STEMS[4:]:
        (folder / f"{stem}r.png").write_bytes(b"not a png")
    source = rep.open_source(tmp_path / "cornell")
    capsys.readouterr()
    report = rep.evaluate(oracle_for_readable(source), source, batch_size=4, progress=True)
    err = capsys.readouterr().err
    counts = [tuple(map(int, m)) for m in re.findall(r"(\d+)/(\d+) \(", err)]
    assert counts and all(done <= total for done, total in counts), err
    assert counts[-1] == (6, 6) and report["n_images"] == 4 and len(report["skipped"]) == 2


def oracle_for_readable(source):
    answers = {}
    for i in range(len(source)):
        try:
            key, rows = input_space_gt(source, i)
        except rep.DataError:
            continue
        answers[key] = rows
    return Oracle(answers)
