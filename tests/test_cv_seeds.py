"""Pooling cross-validations over training seeds (studies/seeds.py, experiments.cv
--train-seeds / --pool): the pooled statistics against values worked by hand, the refusals, and
the CLI wiring (one CV per seed in its own workdir, then the pooled report)."""

import json
import math

import pytest

from experiments import cv as cli
from graspformer_jax.data.readers import cornell
from graspformer_jax.studies import cv
from graspformer_jax.studies import seeds as cv_seeds


def _summary(seed_override, fold_acc, *, recipe="default", extra=(), complete=True):
    """A finished CV's summary as cv.summarise writes it (the keys pooling reads)."""
    overrides = [*extra] + ([f"loop.seed={seed_override}"] if seed_override is not None else [])
    folds = [{"fold": i, "accuracy": a, "top_k_accuracy": 1.0, "n_images": 4,
              "test_objects": [f"obj{i}"]} for i, a in enumerate(fold_acc)]
    mean = sum(fold_acc) / len(fold_acc)
    return {"recipe": recipe, "overrides": overrides, "src": "data", "split": "object",
            "n_folds": len(fold_acc), "seed": 0, "eval": {"k": 5}, "complete": complete,
            "folds_done": len(fold_acc) if complete else 0, "folds": folds,
            "accuracy": {"mean": mean, "std": 0.0}, "top_k_accuracy": {"mean": 1.0, "std": 0.0},
            "pooled": {"n_images": 4 * len(fold_acc)},
            "variants": {"tta:flip": {"accuracy": {"mean": 0.5},
                                      "folds": [{"fold": i, "accuracy": 0.5,
                                                 "top_k_accuracy": 0.5 + 0.25 * i}
                                                for i in range(len(fold_acc))]}}}


def test_parse_seeds_and_seed_overrides():
    assert cv_seeds.parse_seeds("0,1, 2") == [0, 1, 2]
    for bad in ("", "a,1", "1,1", "-1"):
        with pytest.raises(cv.CVError, match="--train-seeds"):
            cv_seeds.parse_seeds(bad)
    assert cv_seeds.seed_overrides(["loop.steps=5"], 3) == ["loop.steps=5", "loop.seed=3"]
    with pytest.raises(cv.CVError, match="both set the training seed"):
        cv_seeds.seed_overrides(["loop.seed = 2"], 3)


def test_pooled_statistics_match_hand_values():
    # Given in reverse seed order: pooled rows come out sorted by seed. Seed 0 is the
    # recipe's own (no override).
    pooled = cv_seeds.pool_summaries([_summary(1, [0.75, 0.25]), _summary(None, [0.5, 1.0])])
    assert pooled["seeds"] == [0, 1] and pooled["fold_runs"] == 4 and pooled["n_images"] == 16
    a = pooled["accuracy"]
    assert a["mean"] == pytest.approx(0.625)
    # deviations -0.125, 0.375, 0.125, -0.375: sum of squares 0.3125 over 3
    assert a["std"] == pytest.approx(math.sqrt(0.3125 / 3))
    assert a["seed_means"] == pytest.approx([0.75, 0.5])
    assert a["seed_std"] == pytest.approx(0.25 / math.sqrt(2))
    # fold 0: 0.5, 0.75 (std 0.1768); fold 1: 1.0, 0.25 (std 0.5303)
    assert a["fold_seed_std"] == pytest.approx((0.25 + 0.75) / math.sqrt(2) / 2)
    assert [f["accuracy"] for f in pooled["per_fold"]] == pytest.approx([0.625, 0.625])
    assert [s["folds"] for s in pooled["per_seed"]] == [[0.5, 1.0], [0.75, 0.25]]
    v = pooled["variants"]["tta:flip"]
    assert v["mean"] == pytest.approx(0.5)
    # top-5 per fold 0.5, 0.75 in both seeds: mean 0.625, deviations +-0.125 (x2) over 3
    assert v["top_k_accuracy"]["mean"] == pytest.approx(0.625)
    assert v["top_k_accuracy"]["std"] == pytest.approx(math.sqrt(4 * 0.125 ** 2 / 3))
    md = cv_seeds.format_markdown(pooled)
    assert "**top-1 62.5 ± 32.3 %**" in md
    assert "| 1 | 50.0 ± 0.0 | 100.0 ± 0.0 | 75.0 / 25.0 | not recorded |" in md
    assert "| tta:flip | 50.0 ± 0.0 | 62.5 ± 14.4 | 50.0 / 50.0 |" in md


def test_each_seed_row_names_the_machines_its_cv_trained_on():
    """Runs on two kinds of machine are pooled (a seed is a seed), and the report says so."""
    a, b = _summary(None, [0.5, 1.0]), _summary(1, [0.75, 0.25])
    a["machines"] = {"CPU A": ["pretraining", "fold 0", "fold 1"]}
    b["machines"] = {"CPU A": ["fold 0"], "CPU B": ["pretraining", "fold 1"]}
    pooled = cv_seeds.pool_summaries([a, b])
    assert [s["machines"] for s in pooled["per_seed"]] == [["CPU A"], ["CPU A", "CPU B"]]
    md = cv_seeds.format_markdown(pooled)
    assert "| 0 | 75.0 ± 0.0 | 100.0 ± 0.0 | 50.0 / 100.0 | CPU A |" in md
    assert "| 1 | 50.0 ± 0.0 | 100.0 ± 0.0 | 75.0 / 25.0 | CPU A; CPU B |" in md


def test_variants_without_per_fold_values_pool_their_means_only():
    old = _summary(None, [0.5, 1.0])
    del old["variants"]["tta:flip"]["folds"]
    pooled = cv_seeds.pool_summaries([old, _summary(1, [0.75, 0.25])])
    v = pooled["variants"]["tta:flip"]
    assert v["std"] is None and v["seed_means"] == [0.5, 0.5] and v["mean"] == 0.5
    assert "top_k_accuracy" not in v
    assert "| tta:flip | 50.0 (per-fold values not kept in every summary) | not kept |" in (
        cv_seeds.format_markdown(pooled))


@pytest.mark.parametrize("other,match", [
    (_summary(1, [0.5, 0.5], extra=["loop.steps=7"]), "overrides other than loop.seed"),
    (_summary(0, [0.5, 0.5]), "training seeds repeat"),
    (_summary(1, [0.5, 0.5], recipe="cornell_sample_cpu"), "recipe differs"),
    (_summary(1, [0.5, 0.5, 0.5]), "n_folds differs"),
])
def test_pooling_refuses_what_differs_besides_the_seed(other, match):
    with pytest.raises(cv.CVError, match=match):
        cv_seeds.pool_summaries([_summary(None, [0.5, 1.0]), other])


def test_load_summary_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(cv.CVError, match="no cross-validation summary"):
        cv_seeds.load_summary(tmp_path)
    (tmp_path / cv.CV_JSON).write_text("{broken")
    with pytest.raises(cv.CVError, match=f"{tmp_path / cv.CV_JSON}: not valid JSON"):
        cv_seeds.load_summary(tmp_path)
    (tmp_path / cv.CV_JSON).write_text(json.dumps(_summary(1, [0.5], complete=False)))
    with pytest.raises(cv.CVError, match="not finished"):
        cv_seeds.load_summary(tmp_path)


def test_pool_cli_writes_the_report_and_refuses_with_one_error_line(tmp_path, capsys):
    dirs = []
    for seed, accs in ((None, [0.5, 1.0]), (1, [0.75, 0.25])):
        d = tmp_path / f"run{seed}"
        d.mkdir()
        (d / cv.CV_JSON).write_text(json.dumps(_summary(seed, accs)))
        dirs.append(str(d))
    out = tmp_path / "pooled"
    assert cli.main(["--pool", *dirs, "--workdir", str(out)]) == 0
    pooled = json.loads((out / cv_seeds.SEEDS_JSON).read_text())
    assert pooled["accuracy"]["mean"] == pytest.approx(0.625) and pooled["seeds"] == [0, 1]
    assert (out / cv_seeds.SEEDS_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "over training seeds 0, 1" in (out / cv_seeds.SEEDS_MD).read_text()
    capsys.readouterr()
    assert cli.main(["--pool", dirs[0], dirs[0], "--workdir", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot pool: training seeds repeat") and err.count("\n") == 1


def test_train_seeds_runs_one_cv_per_seed_in_its_own_workdir(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run_cv(plan, workdir, *, folds=None, variants=(), log=print):
        calls.append((workdir, list(plan.overrides), list(variants)))
        seed = int(plan.overrides[-1].split("=")[1])
        return _summary(seed, [0.25 * (seed + 1), 0.5])

    monkeypatch.setattr(cv, "run_cv", fake_run_cv)  # the training itself: test_cv.py
    base = ["--recipe", "default", "--src", str(cornell.EMBEDDED_CORNELL), "--folds", "2",
            "--set", "loop.steps=3", "--variant", "tta:flip"]
    work = tmp_path / "cv"
    assert cli.main([*base, "--train-seeds", "0,2", "--workdir", str(work)]) == 0
    assert calls == [(work / "seed0", ["loop.steps=3", "loop.seed=0"], ["tta:flip"]),
                     (work / "seed2", ["loop.steps=3", "loop.seed=2"], ["tta:flip"])]
    pooled = json.loads((work / cv_seeds.SEEDS_JSON).read_text())
    assert pooled["seeds"] == [0, 2]
    assert pooled["accuracy"]["seed_means"] == pytest.approx([0.375, 0.625])
    capsys.readouterr()
    for extra in (["--set", "loop.seed=4"], ["--jobs", "2"], ["--fold", "1"]):
        assert cli.main([*base, *extra, "--train-seeds", "0,1", "--workdir", str(work)]) == 2
        assert capsys.readouterr().err.startswith("error: ")
