"""Sweep bookkeeping: planning (grid product, points, names, seeds), the results tables, and on a
tiny config: re-running skips finished runs and resumes an interrupted one."""

import csv
import json
import shutil

import pytest

from experiments import sweep as S
from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.training.loop import enable_compilation_cache

# Same shapes, model and objective as tests/test_loop.py (compiles are shared through the
# persistent cache); the swept keys (seed, augmentation) do not change the compiled step.
TINY = [
    "model=swin_test", "data.image_size=64", "data.batch_size=4", "data.eval_batch_size=4",
    "loop.steps=10", "loop.log_every=2", "loop.eval_every=4", "loop.checkpoint_every=4",
    "loop.keep_last=3", "loop.eval_candidates=20", "optim.warmup_steps=2",
    "loop.tensorboard=false",
]


def test_grid_is_a_cartesian_product_with_own_seeds():
    grid = S.parse_grid(["objective.box_weight=0.05,0.1", "objective.conf_weight=1,2"])
    runs = S.plan_runs(grid, [])
    assert [r.overrides() for r in runs] == [
        ["objective.box_weight=0.05", "objective.conf_weight=1"],
        ["objective.box_weight=0.05", "objective.conf_weight=2"],
        ["objective.box_weight=0.1", "objective.conf_weight=1"],
        ["objective.box_weight=0.1", "objective.conf_weight=2"],
    ]
    assert runs[1].dirname() == "001-box_weight=0.05-conf_weight=2"
    cfgs = [S.run_config("default", ["loop.steps=3"], r, seed=10) for r in runs]
    assert [c.loop.seed for c in cfgs] == [10, 11, 12, 13]
    assert [(c.objective.box_weight, c.objective.conf_weight) for c in cfgs] == [
        (0.05, 1.0), (0.05, 2.0), (0.1, 1.0), (0.1, 2.0)]
    assert all(c.loop.steps == 3 for c in cfgs)


def test_points_pipes_and_errors():
    runs = S.plan_runs([], [S.parse_point("objective.angle_weight=0.5;loop.seed=7")])
    cfg = S.run_config("default", [], runs[0], seed=0)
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
        S.run_config("default", [], bad[0], seed=0)
    assert S.main(["--grid", "objective.box_wieght=1,2", "--dry-run"]) == 2


def test_tables_from_rows(tmp_path):
    rows = [
        {"run": "000-a", "status": "finished", "objective.box_weight": "0.05", "seed": 0,
         "final_val_accuracy": 0.5, "best_val_accuracy": 0.75, "best_step": 4, "loss": 1.25,
         "box": 0.5, "angle": 2.0, "class": 0.0, "conf": 0.5, "steps": 10, "seconds": 3.0},
        {"run": "001-b", "status": "diverged", "objective.box_weight": "0.1", "seed": 1,
         "message": "non-finite loss at step 3"},
    ]
    S.write_tables(tmp_path, rows, ["objective.box_weight"], "t")
    with open(tmp_path / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["run"] for r in table] == ["000-a", "001-b"]
    assert table[0]["final_val_accuracy"] == "0.5" and table[0]["best_val_accuracy"] == "0.75"
    assert table[1]["status"] == "diverged" and table[1]["final_val_accuracy"] == ""
    md = (tmp_path / "results.md").read_text()
    assert "| run | status | objective.box_weight | seed | final_val_accuracy |" in md
    assert "| 000-a | finished | 0.05 | 0 | 0.5 | 0.75 | 4 | 1.25 |" in md
    assert (tmp_path / "results.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_skips_finished_and_resumes_interrupted(tmp_path):
    enable_compilation_cache()  # as the CLI does: the runs share one compile
    shards = tmp_path / "shards"
    prepare_cornell(EMBEDDED_CORNELL, shards, size=64, rotations=1, val_fraction=0.2,
                    progress=False)
    out = tmp_path / "sweep"
    base = TINY + [f"data.shards={shards}"]
    runs = S.plan_runs(S.parse_grid(["data.augment.rotate=0,10"]), [])
    messages = []
    rows = S.sweep("default", base, runs, out, seed=3, log=messages.append)
    assert [r["status"] for r in rows] == ["finished", "finished"]
    assert [r["seed"] for r in rows] == [3, 4]
    first = json.loads((out / "runs" / runs[0].dirname() / "result.json").read_text())
    assert rows[0]["final_val_accuracy"] == first["val_accuracy"]
    assert rows[0]["loss"] == first["final_losses"]["loss"]

    # Run 1 "interrupted": its result is gone, its checkpoints are there.
    (out / "runs" / runs[1].dirname() / "result.json").unlink()
    messages.clear()
    again = S.sweep("default", base, runs, out, seed=3, log=messages.append)
    assert f"[1/2] {runs[0].dirname()}: finished earlier, skipped" in messages
    assert any(m.startswith(f"[2/2] {runs[1].dirname()}: resuming") for m in messages)
    assert any("resume: step 10 from" in m for m in messages)  # nothing left to train
    assert [r["status"] for r in again] == ["finished", "finished"]
    assert again[1]["final_val_accuracy"] == rows[1]["final_val_accuracy"]
    with open(out / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == 2

    # Run 0 killed before its first checkpoint: it is redone from scratch, same numbers.
    run0 = out / "runs" / runs[0].dirname()
    shutil.rmtree(run0 / "checkpoints")
    (run0 / "result.json").unlink()
    messages.clear()
    redone = S.sweep("default", base, runs, out, seed=3, log=messages.append)
    assert any("resume: no checkpoint in" in m and "starting from scratch" in m
               for m in messages)
    assert redone[0]["final_val_accuracy"] == rows[0]["final_val_accuracy"]
    assert redone[0]["loss"] == rows[0]["loss"]

    # The same directory with other values is refused, not silently mixed.
    with pytest.raises(C.ConfigError, match="another --out"):
        S.sweep("default", base + ["loop.steps=11"], runs, out, seed=3, log=messages.append)
