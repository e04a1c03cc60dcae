"""Sweep bookkeeping: planning (grid product, points, names, the same seeds for every point),
the results tables (mean +- std, unweighted terms, no weighted total), and on a tiny config:
re-running skips finished replicates and resumes an interrupted one; --cv cross-validates."""

import csv
import json
import shutil

import numpy as np
import pytest
from tiny import FOUR_STEPS, TINY_ONE_ROTATION, TINY_QUIET, as_set_args

from experiments import sweep as cli
from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.studies import sweep as S
from graspformer_jax.training.loop import enable_compilation_cache


def test_grid_is_a_cartesian_product_with_the_same_seeds():
    grid = S.parse_grid(["objective.box_weight=0.05,0.1", "objective.conf_weight=1,2"])
    runs = S.plan_runs(grid, [])
    assert [r.overrides() for r in runs] == [
        ["objective.box_weight=0.05", "objective.conf_weight=1"],
        ["objective.box_weight=0.05", "objective.conf_weight=2"],
        ["objective.box_weight=0.1", "objective.conf_weight=1"],
        ["objective.box_weight=0.1", "objective.conf_weight=2"],
    ]
    assert runs[1].dirname() == "001-box_weight=0.05-conf_weight=2"
    spec = S.SweepSpec("default", ("loop.steps=3",), seed=10, n_seeds=3)
    assert spec.seeds() == [10, 11, 12]
    for seed in spec.seeds():
        cfgs = [S.run_config(spec, r, seed) for r in runs]
        assert {c.loop.seed for c in cfgs} == {seed}  # every point: the same seed
        a, b = cfgs[0], cfgs[3]
        assert C.config_diff(a, b) == ["objective.box_weight", "objective.conf_weight"]
    cfgs = [S.run_config(spec, r, 10) for r in runs]
    assert [(c.objective.box_weight, c.objective.conf_weight) for c in cfgs] == [
        (0.05, 1.0), (0.05, 2.0), (0.1, 1.0), (0.1, 2.0)]
    assert all(c.loop.steps == 3 for c in cfgs)
    assert S.replicate_dir(S.Path("o"), spec, runs[0], 11).parts[-2:] == (
        "000-box_weight=0.05-conf_weight=1", "seed11")


def test_points_pipes_and_errors():
    runs = S.plan_runs([], [S.parse_point("objective.angle_weight=0.5;loop.seed=7")])
    cfg = S.run_config(S.SweepSpec("default"), runs[0], seed=0)
    assert cfg.objective.angle_weight == 0.5 and cfg.loop.seed == 7  # a swept seed wins
    grid = S.parse_grid(["model.encoder.depths=1,1,1,1|2,2,2,2"])
    assert grid == [("model.encoder.depths", ["1,1,1,1", "2,2,2,2"])]
    with pytest.raises(C.ConfigError, match="not both"):
        S.plan_runs(grid, [S.parse_point("a=1")])
    with pytest.raises(C.ConfigError, match="nothing to sweep"):
        S.plan_runs([], [])
    with pytest.raises(C.ConfigError, match="given twice"):
        S.parse_grid(["loop.seed=1,2", "loop.seed=3"])
    bad = S.plan_runs(S.parse_grid(["objective.box_wieght=1,2"]), [])
    with pytest.raises(C.ConfigError, match="did you mean objective.box_weight"):
        S.run_config(S.SweepSpec("default"), bad[0], seed=0)
    assert cli.main(["--grid", "objective.box_wieght=1,2", "--dry-run"]) == 2
    assert cli.main(["--grid", "objective.box_weight=1,2", "--seeds", "0", "--dry-run"]) == 2


def test_rows_and_tables(tmp_path):
    runs = S.plan_runs(S.parse_grid(["objective.box_weight=0.05,0.1,0.5"]), [])
    finished = [{"status": "finished", "accuracy": a, "top_k_accuracy": 1.0, "seconds": 3.0,
                 "box": 0.5, "angle": 2.0, "class": 0.0, "conf": b}
                for a, b in ((0.5, 0.25), (0.75, 0.75))]
    rows = [S.point_row(runs[0], finished, 2),
            S.point_row(runs[1], [{"status": "diverged", "message": "non-finite loss at step 3",
                                   "seconds": 1.0}], 2),
            S.point_row(runs[2], [{**finished[0], "accuracy": 0.0}], 2)]
    assert rows[0]["status"] == "finished" and rows[0]["n"] == 2
    assert rows[0]["accuracy_mean"] == pytest.approx(0.625)
    assert rows[0]["accuracy_std"] == pytest.approx(np.std([0.5, 0.75], ddof=1))
    assert rows[0]["conf"] == pytest.approx(0.5)
    assert rows[1]["status"] == "diverged" and rows[1]["accuracy_mean"] is None
    assert rows[2]["status"] == "partial" and rows[2]["accuracy_mean"] == 0.0
    S.write_tables(tmp_path, rows, ["objective.box_weight"], "t", "final validation top-1: x")
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["run"] for r in table] == [r.dirname() for r in runs]
    assert "loss" not in table[0] and "best_val_accuracy" not in table[0]
    assert table[1]["status"] == "diverged" and table[1]["accuracy_mean"] == ""
    md = (tmp_path / "results.md").read_text()
    assert "| top-1 % (mean ± std) |" in md and "box (unweighted)" in md
    assert f"| {runs[0].dirname()} | finished | 0.05 | 2 | 62.5 ± 17.7 | 100.0 ± 0.0 |" in md
    assert (tmp_path / "results.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_skips_finished_and_resumes_interrupted(tmp_path):
    enable_compilation_cache()  # as the CLI does: the runs share one compile
    shards = tmp_path / "shards"
    prepare_cornell(EMBEDDED_CORNELL, shards, size=64, rotations=1, val_fraction=0.2,
                    progress=False)
    out = tmp_path / "sweep"
    # The suite's tiny run: the swept keys (seed, augmentation) leave its compiled step as is.
    spec = S.SweepSpec("default", (*TINY_QUIET, FOUR_STEPS, f"data.shards={shards}"), seed=3,
                       n_seeds=2)
    runs = S.plan_runs(S.parse_grid(["data.augment.rotate=0,10"]), [])
    messages = []
    rows = S.sweep(spec, runs, out, log=messages.append)
    assert [r["status"] for r in rows] == ["finished", "finished"] and rows[0]["n"] == 2
    for run in runs:  # both points trained with seeds 3 and 4
        for seed in (3, 4):
            cfg = C.load_config(S.replicate_dir(out, spec, run, seed) / "config.json")
            assert cfg.loop.seed == seed
    first = [json.loads((S.replicate_dir(out, spec, runs[0], s) / "result.json").read_text())
             for s in (3, 4)]
    assert rows[0]["values"] == [r["val_accuracy"] for r in first]
    assert rows[0]["box"] == pytest.approx(np.mean([r["final_losses"]["box"] for r in first]))

    # Point 1, seed 4 "interrupted": its result is gone, its checkpoints are there.
    (S.replicate_dir(out, spec, runs[1], 4) / "result.json").unlink()
    messages.clear()
    again = S.sweep(spec, runs, out, log=messages.append)
    assert any(m.endswith(f"{runs[0].dirname()} finished earlier, skipped") for m in messages)
    assert any("resume: step 4 from" in m for m in messages)  # nothing left to train
    assert again[1]["values"] == rows[1]["values"]

    # Point 0, seed 3 killed before its first checkpoint: redone from scratch, same numbers.
    run0 = S.replicate_dir(out, spec, runs[0], 3)
    shutil.rmtree(run0 / "checkpoints")
    (run0 / "result.json").unlink()
    messages.clear()
    redone = S.sweep(spec, runs, out, log=messages.append)
    assert any("resume: no checkpoint in" in m for m in messages)
    assert redone[0]["values"] == rows[0]["values"] and redone[0]["box"] == rows[0]["box"]

    # The same directory with other values is refused, not silently mixed.
    other = S.SweepSpec("default", spec.overrides + ("loop.steps=11",), seed=3, n_seeds=2)
    with pytest.raises(C.ConfigError, match="another --workdir"):
        S.sweep(other, runs, out, log=messages.append)


def test_sweep_cross_validates_each_point(tmp_path):
    enable_compilation_cache()
    out = tmp_path / "sweep"
    argv = ["--recipe", "default", "--out", str(out), "--cv", "2", "--cv-src",
            str(EMBEDDED_CORNELL), "--grid", "data.augment.rotate=0,10"]
    assert cli.main(argv + as_set_args([*TINY_ONE_ROTATION, FOUR_STEPS])) == 0
    with open(out / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["n"] for r in table] == ["2", "2"]  # 2 folds x 1 seed per point
    folds = [json.loads((out / "runs" / table[0]["run"] / "cv-seed0" / f"fold{f}" /
                         "fold.json").read_text()) for f in (0, 1)]
    assert float(table[0]["accuracy_mean"]) == pytest.approx(
        np.mean([r["accuracy"] for r in folds]))
    assert all(r["evaluated_step"] == 4 for r in folds)
