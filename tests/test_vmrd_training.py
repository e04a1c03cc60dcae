"""Multi-object training end to end on a tiny multi-class shard set (the 3-image VMRD fixture,
64 px, swin_test): n_classes comes from the manifest, the periodic validation reports mAPg and
per-category AP (logged, printed and in TensorBoard keys), and the checkpoint evaluates."""

import json
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_vmrd
from graspformer_jax.evaluation.validation import MAPG_RANK_DECAY, Validation, category_key
from graspformer_jax.training import loop
from graspformer_jax.training.logging import read_jsonl

FIXTURE = Path(__file__).parent / "fixtures" / "vmrd"
# swin_test with one block a stage: this run's program is its own (31 classes, batch 2), and
# what is tested is the multi-class reporting, not the encoder's depth.
TINY = ["model=swin_test", "model.encoder.depths=(1, 1, 1, 1)", "data.image_size=64",
        "data.batch_size=2", "data.eval_batch_size=2",
        "loop.steps=4", "loop.log_every=2", "loop.eval_every=2", "loop.checkpoint_every=4",
        "loop.eval_candidates=20", "optim.warmup_steps=1", "loop.tensorboard=false",
        "data.augment=off"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("vmrd64")
    prepare_vmrd(FIXTURE, out, size=64, rotations=2, progress=False)
    return out


@pytest.mark.slow
def test_validation_reports_mapg_and_per_category_ap(shards, tmp_path, capsys):
    said = []
    cfg = C.build_config("default", TINY + [f"data.shards={shards}"])
    assert cfg.model.n_classes == 1  # unset: the trainer takes the manifest's 31
    result = loop.train(cfg, tmp_path / "run", log=said.append)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["model"]["n_classes"] == 31
    assert any("model.n_classes=31 from the shard manifest" in s for s in said)
    val = [r for r in read_jsonl(tmp_path / "run" / "metrics.jsonl") if r["kind"] == "val"]
    assert [r["step"] for r in val] == [2, 4]
    for record in val:
        assert 0.0 <= record["mapg"] <= 1.0
        # the val image (02382) holds a box, a banana and a badminton racket
        aps = {k: v for k, v in record.items() if k.startswith("ap/")}
        assert sorted(aps) == ["ap/badminton", "ap/banana", "ap/box"]
        assert record["mapg"] == pytest.approx(np.mean(list(aps.values())))
    lines = [s for s in said if s.startswith("val step 4:")]
    assert lines and "; mAPg " in lines[0] and "3 categories, lowest" in lines[0]
    assert result.steps == 4 and result.val_accuracy is not None

    # experiments.eval on the val shards: the per-category table, its files and the pictures
    from experiments import eval as eval_cli

    out = tmp_path / "eval"
    capsys.readouterr()
    assert eval_cli.main(["--checkpoint", str(tmp_path / "run"), "--data", str(shards),
                          "--out", str(out), "--quiet", "--pictures", "1"]) == 0
    printed = capsys.readouterr().out
    assert "category" in printed and "badminton" in printed and "mAPg % by grasps kept" in printed
    report = json.loads((out / "report.json").read_text())
    assert [r["name"] for r in report["per_category"]] == ["box", "banana", "badminton"]
    assert {r["keep"] for r in report["sensitivity"]} >= {1, 20, 100}
    # multi-class data: the rank decay is the default decoding, and the report says so
    assert report["settings"]["rank_decay"] == MAPG_RANK_DECAY
    assert report["decode"]["rank_decay"] == MAPG_RANK_DECAY
    assert report["decode"]["max_per_class"] is None
    assert {r["rank_decay"] for r in report["sensitivity"]} >= {None, MAPG_RANK_DECAY}
    md = (out / "per_category.md").read_text()
    assert "| badminton |" in md and "**mAPg**" in md and "keep 20" in md
    import cv2

    chart = cv2.imread(str(out / "per_category_ap.png"))
    assert chart is not None and chart.shape[1] >= 700
    picture = cv2.imread(report["pictures"]["worst"][0] if report["pictures"]["worst"]
                         else report["pictures"]["best"][0])
    # source resolution: the fixture image is 504 x 377; the figure holds it at 1:1 twice, side
    # by side (detections, heatmap), above a bottom row only as tall as it needs
    assert picture.shape[1] >= 2 * 504 and picture.shape[0] > 377


def test_one_class_data_reports_no_mapg(tmp_path):
    from graspformer_jax.data.prepare import prepare_cornell
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

    prepare_cornell(EMBEDDED_CORNELL, tmp_path, size=64, rotations=1, progress=False)
    v = Validation(tmp_path / "val", n_classes=1)
    assert not v.with_categories
    g = np.array([[20.0, 20, 10, 5, 0]])
    out = v.metrics([np.array([[20.0, 20, 10, 5, 0, 0, 0.9]])], [g], [np.array([0])],
                    [np.array([0])])
    assert out == {"accuracy": 1.0, "top_k_accuracy": 1.0, "n_images": 1}
    assert v.mapg_text(out) == ""
    assert category_key("Mobile Phone") == "ap/mobile_phone"
