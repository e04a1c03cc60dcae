"""Validation over several sources scored apart: the per-source accuracies and their mean,
worked by hand; a training run's val records carry them."""

from __future__ import annotations

import numpy as np

from graspformer_jax.evaluation.validation import Validation, parts_text


def _image(correct: bool):
    """One image's (rows, grasps, classes, instances): a ground truth at the origin and a
    prediction on it (correct) or 90 deg off (wrong)."""
    truth = np.array([[10.0, 10.0, 20.0, 8.0, 0.0]])
    pred = np.array([[10.0, 10.0, 20.0, 8.0, 0.0 if correct else np.pi / 2, 0.0, 1.0]])
    return pred, truth, np.zeros(1, np.int32), np.zeros(1, np.int32)


def test_parts_are_scored_apart_and_averaged(tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    v = Validation(tmp_path, n_classes=1, k=1)
    images = [_image(True), _image(False), _image(True), _image(True), _image(True)]
    out = v.metrics_by_part(images, [0, 0, 1, 1, 1], ["raw", "crops", "unused"])
    assert out["raw/accuracy"] == 0.5 and out["crops/accuracy"] == 1.0
    assert out["raw/n_images"] == 2 and out["crops/n_images"] == 3
    assert out["parts"] == ["raw", "crops"]  # a part without images is left out
    assert out["accuracy"] == 0.75  # (0.5 + 1.0) / 2: each source weighs the same
    assert out["pooled_accuracy"] == 0.8 and out["n_images"] == 5
    assert parts_text(out) == " = mean of raw 0.500 (2 images), crops 1.000 (3)"
    assert parts_text({"accuracy": 1.0}) == ""
