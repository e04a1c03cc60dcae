"""Cross-validation protocol: folds disjoint by object and covering every image once, refusal
without an object map, the final (not the best) parameters scored, and on a tiny config the
resumable fold bookkeeping of experiments.cv."""

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny import FOUR_STEPS, TINY_ONE_ROTATION, as_set_args

from experiments import cv as cli
from graspformer_jax import configs as C
from graspformer_jax import environment
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers import cornell
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.studies import cv
from graspformer_jax.studies.cv import report as cv_report
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training.optim import make_optimizer
from graspformer_jax.training.state import TrainState

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cornell_sample"
# No monitoring evaluation: a fold is scored once, at its end.
CV_TINY = [*TINY_ONE_ROTATION, "loop.eval_every=0", FOUR_STEPS]


def _objects():
    return cornell.load_object_map(cornell.EMBEDDED_CORNELL_OBJECTS)


@pytest.mark.parametrize("k,seed", [(2, 0), (3, 1), (5, 0)])
def test_object_folds_are_disjoint_and_test_every_image_once(k, seed):
    roots = [cornell.EMBEDDED_CORNELL] + ([SHARED] if SHARED.is_dir() else [])
    objects = _objects()
    for root in roots:
        stems = [s.name for s in cornell.find_cornell_stems(root)]
        folds = cv.plan_folds(root, k, "object", seed)
        tested = [i for f in folds for i in f.test_ids]
        assert sorted(tested) == sorted(stems)  # every image exactly once
        test_objects = [{objects[i[3:]] for i in f.test_ids} for f in folds]
        for f, objs in zip(folds, test_objects, strict=True):
            train_objs = {objects[i[3:]] for i in stems if i not in f.test_ids}
            assert not objs & train_objs
            assert set(f.test_objects) == objs and set(f.train_objects) == train_objs
        for a in range(k):  # no object tested in two folds either
            for b in range(a + 1, k):
                assert not test_objects[a] & test_objects[b]


def test_plan_matches_the_prepared_fold(tmp_path):
    plan = cv.make_plan("default", CV_TINY, src=str(cornell.EMBEDDED_CORNELL), n_folds=3)
    prepare_cornell(cornell.EMBEDDED_CORNELL, tmp_path, size=32, rotations=1, split="object",
                    fold=2, folds=3, seed=0, progress=False)
    cv.check_fold_data(plan, 2, tmp_path)  # the shards hold exactly the planned test images
    with pytest.raises(cv.CVError, match="prepared fold 1"):
        cv.check_fold_data(plan, 1, tmp_path)


def test_check_plan_rejects_leaks_and_gaps():
    good = cv.FoldPlan(0, ("pcd0001",), ("a",), ("b",))
    other = cv.FoldPlan(1, ("pcd0002",), ("b",), ("a",))
    cv.check_plan([good, other], ["pcd0001", "pcd0002"])
    with pytest.raises(cv.CVError, match="exactly once"):
        cv.check_plan([good, good], ["pcd0001", "pcd0002"])
    leak = cv.FoldPlan(1, ("pcd0002",), ("b",), ("a", "b"))
    with pytest.raises(cv.CVError, match="in train and test"):
        cv.check_plan([good, leak], ["pcd0001", "pcd0002"])


def test_object_split_without_a_map_is_refused(tmp_path, capsys):
    src = tmp_path / "cornell" / "01"
    src.mkdir(parents=True)
    for i, new in (("0103", "0103"), ("0105", "0105"), ("0110", "0998"), ("0111", "0999")):
        for suffix in ("r.png", "cpos.txt"):
            shutil.copy(cornell.EMBEDDED_CORNELL / "01" / f"pcd{i}{suffix}",
                        src / f"pcd{new}{suffix}")
    with pytest.raises(cv.CVError, match="no object id for 2 of the 4 images"):
        cv.plan_folds(src.parent, 2, "object", 0)
    with pytest.raises(DataError, match="needs an object id for every image"):
        prepare_cornell(src.parent, tmp_path / "out", size=32, rotations=1, split="object",
                        progress=False)
    assert len(cv.plan_folds(src.parent, 2, "image", 0)) == 2  # image-wise needs no map
    mapping = tmp_path / "map.txt"
    mapping.write_text("0103 a\n0105 a\n0998 b\n0999 b\n")
    folds = cv.plan_folds(src.parent, 2, "object", 0, object_map=str(mapping))
    assert sorted(f.test_objects for f in folds) == [("a",), ("b",)]
    assert cli.main(["--src", str(src.parent), "--workdir", str(tmp_path / "w"),
                     "--folds", "2"]) == 2
    assert "error:" in capsys.readouterr().err


def test_variants_parse_and_bad_ones_are_refused():
    assert cv.parse_variant("vote:0.5") == cv.Variant(vote_iou=0.5)
    assert cv.parse_variant("raw/tta:flip/vote:0.3") == cv.Variant(True, "flip", 0.3)
    for bad in ("vote:1", "vote:-0.1", "vote:x", "best", "tta:spin"):
        with pytest.raises((cv.CVError, ValueError)):
            cv.parse_variant(bad)


def test_variants_keep_their_per_fold_values_and_pair_them_with_the_headline():
    """cv.json's variants hold each fold's top-1 / top-k, and the paired difference is the
    mean and sample std of variant minus headline over folds (by hand: +1/4, -1/4, +2/4)."""
    heads, tta = [0.5, 0.75, 0.25], [0.75, 0.5, 0.75]
    records = [{"fold": f, "accuracy": h, "top_k_accuracy": 1.0,
                "variants": {"tta:flip": {"params": "raw", "tta": "flip", "accuracy": t,
                                          "top_k_accuracy": 1.0}}}
               for f, h, t in zip((2, 0, 1), heads, tta, strict=True)]
    v = cv_report.summarise_variants(records)["tta:flip"]
    assert v["folds"] == [{"fold": f, "accuracy": t, "top_k_accuracy": 1.0}
                          for f, t in zip((2, 0, 1), tta, strict=True)]
    assert v["accuracy"]["diff_mean"] == pytest.approx(1 / 6)
    assert v["accuracy"]["diff_std"] == pytest.approx(np.std([0.25, -0.25, 0.5], ddof=1))
    assert cv_report._variant_top1_by_fold({"variants": {"tta:flip": v}}) == {
        "tta:flip": {2: 0.75, 0: 0.5, 1: 0.75}}


def test_final_parameters_not_the_best(tmp_path):
    """The best-on-validation checkpoint (step 1) differs from the final one (step 2): the
    cross-validation must score step 2's parameters."""
    cfg = C.build_config("default", ["model=swin_test", "data.image_size=64"])
    shapes = ck.abstract_params(cfg.model, 64)
    rng = np.random.default_rng(0)
    tx = make_optimizer(cfg.optim, steps_per_epoch=2, total_steps=100)
    states = {}
    for step in (1, 2):
        params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)
        states[step] = TrainState(step=np.array(step, np.int32), params=params,
                                  opt_state=tx.init(params))
    ckpt = ck.Checkpointer(tmp_path / "checkpoints", keep_last=1, keep_best=1,
                           async_save=False)
    for step, acc in ((1, 1.0), (2, 0.0)):
        ckpt.save(step, states[step], iterator_state={}, meta={"config": C.to_dict(cfg)},
                  val_accuracy=acc)
    ckpt.close()
    assert ck.resolve_checkpoint(tmp_path, "best")[1] == 1
    step, got_cfg, params = cv.final_parameters(tmp_path)
    assert step == 2 and got_cfg == cfg
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(states[2].params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cv_runs_resumes_and_aggregates(tmp_path, capsys):
    from graspformer_jax.training.loop import enable_compilation_cache

    enable_compilation_cache()
    work = tmp_path / "cv"
    argv = ["--recipe", "default", "--src", str(cornell.EMBEDDED_CORNELL), "--folds", "2",
            "--workdir", str(work)] + as_set_args(CV_TINY)
    assert cli.main(argv) == 0
    summary = json.loads((work / cv.CV_JSON).read_text())
    assert summary["complete"] and summary["folds_done"] == 2
    records = [json.loads((work / f"fold{f}" / cv.FOLD_FILENAME).read_text()) for f in (0, 1)]
    for r in records:
        assert r["evaluated_step"] == 4 and r["which"] == "latest" and r["n_images"] == 10
        assert r["cpu_seconds"] > 0 and r["load_average"]["samples"] >= 2
    accs = [r["accuracy"] for r in records]
    assert summary["accuracy"]["mean"] == pytest.approx(np.mean(accs))
    assert summary["accuracy"]["std"] == pytest.approx(np.std(accs, ddof=1))
    assert (work / cv.CV_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Cross-validation of `default`" in (work / cv.CV_MD).read_text()
    here = environment.machine_label(environment.machine_record())
    assert summary["machines"] == {here: ["fold 0", "fold 1"]}  # no pretraining in `default`
    assert f"Trained on: {here} (fold 0, fold 1)." in (work / cv.CV_MD).read_text()

    capsys.readouterr()
    assert cli.main(argv) == 0  # finished folds are not redone
    out = capsys.readouterr().out
    assert "fold 0: finished earlier, skipped" in out and "fold 1: finished earlier" in out

    # Another evaluation of the same final checkpoints, added without retraining.
    assert cli.main(argv + ["--variant", "tta:flip", "--variant", "raw"]) == 0
    out = capsys.readouterr().out
    assert "fold 0: variants added: tta:flip, raw" in out and "fold 0: training" not in out
    variants = json.loads((work / cv.CV_JSON).read_text())["variants"]
    assert variants["tta:flip"]["tta"] == "flip" and variants["raw"]["params"] == "raw"
    raw = [json.loads((work / f"fold{f}" / cv.FOLD_FILENAME).read_text())["variants"]["raw"]
           for f in (0, 1)]
    assert [r["accuracy"] for r in raw] == accs  # no EMA here: raw is the headline
    assert variants["raw"]["accuracy"]["diff_mean"] == 0.0
    assert [f["accuracy"] for f in variants["raw"]["folds"]] == accs
    md = (work / cv.CV_MD).read_text()
    assert "| top-1 raw | top-1 tta:flip |" in md
    head0 = f"| {100 * accs[0]:.1f} | {100 * records[0]['top_k_accuracy']:.1f} | "
    assert f"{head0}{100 * raw[0]['accuracy']:.1f} | " in md  # fold 0's raw column
    assert cli.main(argv + ["--variant", "best"]) == 2  # not a variant: never best-on-val

    # Fold 1 killed after its last checkpoint, before its result: resumed, same score.
    (work / "fold1" / cv.FOLD_FILENAME).unlink()
    (work / "fold1" / "train" / "result.json").unlink()
    assert cli.main(argv + ["--fold", "1"]) == 0
    out = capsys.readouterr().out
    assert "fold 1: resuming" in out and "resume: step 4" in out
    again = json.loads((work / "fold1" / cv.FOLD_FILENAME).read_text())
    assert again["accuracy"] == records[1]["accuracy"] and again["resumed"]

    assert cli.main(["--workdir", str(work), "--collect"]) == 0
    assert cli.main(argv + ["--set", "loop.steps=11"]) == 2  # another plan, same workdir
    assert "another --workdir" in capsys.readouterr().err
