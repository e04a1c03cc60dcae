"""experiments.cv --ensemble: two finished tiny CVs of different training seeds scored fold by
fold as one ensemble (nothing trained), and the refusals of members that are not one recipe.
The ensemble's arithmetic (mean raw head outputs, decoded once) is in test_inference.py."""

import json

import pytest
from tiny import FOUR_STEPS, TINY_ONE_ROTATION, as_set_args

from experiments import cv as cli
from graspformer_jax.data.readers import cornell
from graspformer_jax.studies import cv
from graspformer_jax.studies import ensemble as cv_ensemble

CV_TINY = [*TINY_ONE_ROTATION, "loop.eval_every=0", FOUR_STEPS]
BASE = ["--recipe", "default", "--src", str(cornell.EMBEDDED_CORNELL), "--folds", "2",
        *as_set_args(CV_TINY)]


@pytest.fixture(scope="module")
def seed_cvs(tmp_path_factory):
    """A finished 2-fold CV for each of training seeds 0 and 1 (``<root>/seed<S>``)."""
    from graspformer_jax.training.loop import enable_compilation_cache

    enable_compilation_cache()
    root = tmp_path_factory.mktemp("cv_seeds")
    assert cli.main([*BASE, "--train-seeds", "0,1", "--workdir", str(root)]) == 0
    return root


def _records(work):
    return [json.loads((work / f"fold{f}" / cv.FOLD_FILENAME).read_text()) for f in (0, 1)]


def test_ensemble_scores_every_fold_with_both_members(seed_cvs, tmp_path, capsys):
    members = [seed_cvs / "seed0", seed_cvs / "seed1"]
    work = tmp_path / "ens"
    assert cli.main(["--ensemble", *map(str, members), "--workdir", str(work)]) == 0
    summary = json.loads((work / cv.CV_JSON).read_text())
    assert summary["complete"] and summary["ensemble"]["training_seeds"] == [0, 1]
    assert summary["overrides"] == list(CV_TINY)  # without loop.seed
    assert "**An ensemble**" in (work / cv.CV_MD).read_text()
    alone = [_records(m) for m in members]
    for f, record in enumerate(_records(work)):
        assert record["members"] == [str(m / f"fold{f}" / "train") for m in members]
        assert record["test_ids"] == alone[0][f]["test_ids"] and record["n_images"] == 10
        assert record["train_seconds"] == pytest.approx(
            alone[0][f]["train_seconds"] + alone[1][f]["train_seconds"])
        loads = [a[f]["load_average"]["mean"] for a in alone]
        assert record["load_average"]["mean"] == round((loads[0] + loads[1]) / 2, 2)
        [machine] = record["machines"]  # both members trained here
        assert machine == alone[0][f]["machines"][0] == alone[1][f]["machines"][0]
    capsys.readouterr()
    assert cli.main(["--ensemble", *map(str, members), "--workdir", str(work),
                     "--variant", "tta:flip"]) == 0  # done folds kept, the variant added
    assert "tta:flip" in json.loads((work / cv.CV_JSON).read_text())["variants"]
    assert cli.main(["--ensemble", *map(str, members[::-1]), "--workdir", str(work)]) == 2
    assert capsys.readouterr().err.startswith("error: ")  # other members, same workdir
    assert cli.main(["--workdir", str(work), "--collect"]) == 0
    assert json.loads((work / cv.CV_JSON).read_text())["ensemble"]["members"] == [
        str(m) for m in members]


def test_an_ensemble_of_a_run_with_itself_is_the_run(seed_cvs):
    """The CV's wiring: a fold's run as its own second member scores what it scores alone,
    image by image."""
    run = seed_cvs / "seed0"
    plan = cv.load_plan(run)
    train = run / "fold0" / "train"
    alone = cv.evaluate_fold(plan, 0, train, None)
    twice = cv.evaluate_fold(plan, 0, train, None, members=[train])
    assert twice["accuracy"] == alone["accuracy"]
    assert [p["correct"] for p in twice["per_image"]] == [p["correct"] for p in alone["per_image"]]
    for a, b in zip(alone["per_image"], twice["per_image"], strict=True):
        assert b["top1"]["x"] == pytest.approx(a["top1"]["x"], abs=0.05)
        assert b["top1"]["theta_deg"] == pytest.approx(a["top1"]["theta_deg"], abs=0.05)


def test_members_that_are_not_one_recipe_are_refused(seed_cvs, tmp_path, capsys):
    s0 = str(seed_cvs / "seed0")
    cases = [([s0], "2 or more finished cross-validations"),
             ([s0, s0], "training seeds repeat"),
             ([s0, str(tmp_path / "nothing")], "no cross-validation summary")]
    for dirs, message in cases:
        assert cli.main(["--ensemble", *dirs, "--workdir", str(tmp_path / "e")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    other = json.loads((seed_cvs / "seed1" / cv.CV_JSON).read_text())
    other["overrides"] = [*other["overrides"], "model.decoder_width=8"]
    (tmp_path / "s1").mkdir()
    (tmp_path / "s1" / cv.CV_JSON).write_text(json.dumps(other))
    with pytest.raises(cv.CVError, match="overrides other than loop.seed differ"):
        cv_ensemble.ensemble_record([seed_cvs / "seed0", tmp_path / "s1"])
