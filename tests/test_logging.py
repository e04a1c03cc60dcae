"""Run logs: the progress line labels the weighted total and the unweighted terms, a missing
tensorboardX turns event files off with one line (the JSON lines go on), and curves.png leaves
out the panels of terms that are weighted or constant 0 and says so."""

import json
import sys

import cv2

from graspformer_jax.training.curves import drop_idle_terms, plot_run, run_history
from graspformer_jax.training.logging import MetricLogger, ProgressLine, read_jsonl
from graspformer_jax.viz import plot_curves

MEANS = {"loss": 1.234, "box": 0.812, "angle": 2.101, "class": 0.0, "conf": 0.12, "size": 0.31,
         "grad_norm": 5.0}


def test_progress_line_labels_weighted_total_and_unweighted_terms():
    line = ProgressLine(600, start_step=100).line(120, 2, MEANS, images=160)
    assert line.startswith("step 120/600 (20%) ep 2 | loss(weighted) 1.2340 | terms(unweighted) "
                           "box 0.8120 angle 2.1010 class 0.0000 conf 0.1200 size 0.3100 | ")
    assert "img/s (incl. compile) | " in line and "grad_norm" not in line


def test_missing_tensorboardx_turns_event_files_off(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    lines = []
    with MetricLogger(tmp_path / "run", tensorboard=True, log=lines.append) as logger:
        logger.write("train", 1, {"loss": 1.0}, tensorboard={"loss": 1.0})
    assert len(lines) == 1 and "tensorboardX is not installed" in lines[0]
    assert [r["loss"] for r in read_jsonl(tmp_path / "run" / "metrics.jsonl")] == [1.0]
    assert not (tmp_path / "run" / "tensorboard").exists()
    monkeypatch.undo()  # with tensorboardX: event files, nothing said
    with MetricLogger(tmp_path / "tb", tensorboard=True, log=lines.append) as logger:
        logger.write("train", 1, {"loss": 1.0}, tensorboard={"loss": 1.0})
    assert len(lines) == 1 and any((tmp_path / "tb" / "tensorboard").iterdir())


def _metrics(path):
    """A single-class run: the class term is 0 at every step; size is computed but weighted 0."""
    with open(path, "w") as f:
        for step in range(1, 6):
            f.write(json.dumps({"kind": "train", "step": step, "time": 0.0, **MEANS,
                                "loss": 2.0 / step}) + "\n")
        f.write(json.dumps({"kind": "val", "step": 5, "time": 0.0, "accuracy": 0.0}) + "\n")
    return path


def test_curves_leave_out_terms_weighted_or_constant_zero(tmp_path):
    history = run_history(_metrics(tmp_path / "metrics.jsonl"))
    assert set(history) == {"train/loss", "train/box", "train/angle", "train/class",
                            "train/conf", "train/size", "val/accuracy"}
    shown, dropped = drop_idle_terms(history, {"box": 0.5, "size": 0.0})
    assert dropped == ["class (constant 0)", "size (weight 0)"]
    assert set(shown) == {"train/loss", "train/box", "train/angle", "train/conf",
                          "val/accuracy"}  # a zero accuracy is a result: kept
    assert drop_idle_terms(history, {"size": 0.3})[1] == ["class (constant 0)"]

    # All 7 panels need 3 rows of 3, the 5 shown 2: the picture is a row shorter.
    every = cv2.imread(str(plot_curves(history, tmp_path / "all.png")))
    fewer = cv2.imread(str(plot_run(tmp_path / "metrics.jsonl", tmp_path / "fewer.png",
                                    title="run", weights={"size": 0.0})))
    assert every is not None and fewer is not None
    assert fewer.shape[1] == every.shape[1] and fewer.shape[0] < every.shape[0] * 0.8
