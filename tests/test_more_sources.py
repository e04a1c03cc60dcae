"""A run over several sources: a Cornell folder and a crop folder split by blocks of scene
ids with a test block set apart, the small source weighted by ``data.repeats``, and each
source's validation scored apart in the run's records; ``train --data`` replaces them all."""

from __future__ import annotations

import json
from pathlib import Path

from test_readers_multigrasp import crop_folder
from tiny import FOUR_STEPS, TINY_ONE_ROTATION

from experiments import train
from graspformer_jax import configs as C
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.shards import ShardSet
from graspformer_jax.studies import cv
from graspformer_jax.training import loop
from graspformer_jax.training.logging import read_jsonl


def test_a_run_validates_each_source_apart(tmp_path):
    crops = crop_folder(tmp_path / "crops", scenes=range(300, 320))
    cfg = C.build_config("default", [
        *TINY_ONE_ROTATION, FOUR_STEPS, f"data.source={EMBEDDED_CORNELL}",
        f"data.more_sources={crops}", "data.split=block", "data.test_fraction=0.2",
        "data.repeats=3,1"])
    lines = []
    result = loop.train(cfg, tmp_path / "run", log=lines.append)
    run = tmp_path / "run"
    more = run / "data_more" / "0-crops"
    # 20 scenes: the last 4 by id are the test set; the rest in 5 blocks, the first validates
    test_ids = sorted(ShardSet(more / "test").all_source_ids())
    assert [i.split("/")[1][:7] for i in test_ids[::2]] == [f"pcd{n:04d}" for n in range(316, 320)]
    n_cornell = ShardSet(run / "data" / "train").num_samples
    n_crops = ShardSet(more / "train").num_samples
    assert n_crops == 2 * 13  # scenes 300..315 less the validation block of 3, two crops each
    assert (run / "data" / "test").is_dir() and (run / "data" / "val").is_dir()
    val = [r for r in read_jsonl(run / "metrics.jsonl") if r["kind"] == "val"][-1]
    assert val["parts"] == ["cornell_mini", "crops"]
    assert val["crops/n_images"] == 6 and val["cornell_mini/n_images"] >= 1
    assert val["accuracy"] == (val["cornell_mini/accuracy"] + val["crops/accuracy"]) / 2
    assert any(" = mean of cornell_mini " in line for line in lines)
    assert f"{3 * n_cornell + n_crops} train" in next(x for x in lines if x.startswith("model:"))
    assert result.val_accuracy == val["accuracy"]


def test_data_replaces_the_recipes_sources(tmp_path, capsys):
    crops = crop_folder(tmp_path / "crops")
    recipe = ["--recipe", "cornell_full_cpu"]
    assert C.get_recipe("cornell_full_cpu").data.more_sources  # what --data must replace
    assert train.main([*recipe, "--data", str(crops), "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)["data"]
    assert data["source"] == str(crops) and data["more_sources"] == []
    assert data["repeats"] == [] and data["split"] == "block"  # a crop folder takes blocks
    assert train.main([*recipe, "--data", str(Path(__file__).parent / "fixtures" / "vmrd"),
                       "--print-config"]) == 0
    data = json.loads(capsys.readouterr().out)["data"]
    assert data["split"] == "official" and data["test_fraction"] == 0


def test_block_cv_of_several_sources_scores_each_apart(tmp_path):
    crops = crop_folder(tmp_path / "crops", scenes=range(300, 310))
    overrides = [*TINY_ONE_ROTATION, FOUR_STEPS, f"data.more_sources={crops}",
                 "data.test_fraction=0.2", "data.split=block"]
    plan = cv.make_plan("default", overrides, src=str(EMBEDDED_CORNELL), split="block",
                        n_folds=2)
    (more,) = plan.more
    tested = [i for f in plan.folds for i in f.test_ids]
    numbers = sorted(int(s.name[3:7]) for s in EMBEDDED_CORNELL.glob("01/*cpos.txt"))
    kept = [f"pcd{n:04d}" for n in numbers[:-4]]
    assert sorted(tested) == kept  # 20 images: the last ceil(0.2 * 20) = 4 are the test block
    assert plan.folds[0].test_ids == tuple(kept[:8])  # the first block of consecutive ids
    assert [sorted({i[:7] for i in ids}) for ids in more.test_ids] == [
        ["pcd0300", "pcd0301", "pcd0302", "pcd0303"], ["pcd0304", "pcd0305", "pcd0306",
                                                       "pcd0307"]]  # 308, 309: test block
    summary = cv.run_cv(plan, tmp_path / "cv", folds=[1], log=lambda text: None)
    record = json.loads((tmp_path / "cv" / "fold1" / cv.FOLD_FILENAME).read_text())
    assert sorted(record["parts"]) == ["cornell_mini", "crops"]
    assert record["parts"]["crops"]["n_images"] == 8 and record["n_images"] == 8
    assert record["parts"]["cornell_mini"]["accuracy"] == record["accuracy"]
    assert summary["parts"]["crops"]["pooled"]["n_images"] == 8
    md = (tmp_path / "cv" / cv.CV_MD).read_text()
    assert "| crops | 8 |" in md and f"and `{more.src}`" in md  # every source is named
    assert "| test scenes |" in md  # blocks hold scenes, not objects
    assert cv.load_plan(tmp_path / "cv") == plan


def test_block_cv_variants_score_each_source_apart_too(tmp_path):
    """A variant added to a finished fold scores every source, and a variant recorded before
    variants had parts (the main source only) is scored again rather than kept half."""
    crops = crop_folder(tmp_path / "crops", scenes=range(300, 310))
    overrides = [*TINY_ONE_ROTATION, FOUR_STEPS, f"data.more_sources={crops}",
                 "data.test_fraction=0.2", "data.split=block"]
    plan = cv.make_plan("default", overrides, src=str(EMBEDDED_CORNELL), split="block",
                        n_folds=2)
    fold_file = tmp_path / "cv" / "fold0" / cv.FOLD_FILENAME
    cv.run_cv(plan, tmp_path / "cv", folds=[0], log=lambda text: None)
    cv.run_cv(plan, tmp_path / "cv", folds=[0], variants=["tta:flip"], log=lambda text: None)
    variant = json.loads(fold_file.read_text())["variants"]["tta:flip"]
    assert sorted(variant["parts"]) == ["cornell_mini", "crops"]
    assert variant["parts"]["crops"]["n_images"] == 8
    assert variant["parts"]["cornell_mini"]["accuracy"] == variant["accuracy"]
    record = json.loads(fold_file.read_text())
    del record["variants"]["tta:flip"]["parts"]
    fold_file.write_text(json.dumps(record))
    summary = cv.run_cv(plan, tmp_path / "cv", folds=[0], variants=["tta:flip"],
                        log=lambda text: None)
    assert json.loads(fold_file.read_text())["variants"]["tta:flip"]["parts"] == variant["parts"]
    assert summary["variants"]["tta:flip"]["parts"]["crops"]["pooled"]["n_images"] == 8
    assert "| tta:flip | crops | 8 |" in (tmp_path / "cv" / cv.CV_MD).read_text()
