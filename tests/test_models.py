"""The shipped models (graspformer_jax/assets/models/<name>): each loads by name, predicts
finite grasps inside a real image, and matches its record; its ONNX graph gives the same grasps
through onnxruntime. A missing bundle fails here, loudly: the package promises these models."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import inference
from graspformer_jax.data.readers.sample import read_rgb
from graspformer_jax.inference import shipped

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT.parent / "shared" / "data" / "jacquard_scenes" / "JPEGImages"
# One real image per model, of the kind it was trained on.
IMAGES = {"cornell": ROOT / "graspformer_jax" / "assets" / "cornell_mini" / "01" /
          "pcd0105r.png",
          # a test scene (not one it trained on) for the multi-object model
          "scenes": SCENES / "10299.jpg"}
# The weights twice: params.msgpack (the XLA runtime) and inside model.onnx, about 11 MB each.
MAX_MEGABYTES = 25


@pytest.mark.parametrize("name", shipped.SHIPPED)
def test_a_shipped_model_loads_predicts_and_matches_its_record(name):
    directory = shipped.MODELS_DIR / name
    assert (directory / shipped.RECORD_FILE).is_file(), (
        f"shipped model {name!r} is missing from {directory}: export it with "
        f"python -m experiments.export --checkpoint RUN --name {name} (see its record)")
    record = shipped.read_record(directory)
    bundle = json.loads((directory / "bundle.json").read_text())
    config = json.loads((directory / bundle["config"]).read_text())
    size_mb = sum(p.stat().st_size for p in directory.rglob("*") if p.is_file()) / 1e6
    assert size_mb < MAX_MEGABYTES, f"{name}: {size_mb:.1f} MB"

    predictor = inference.load(name)
    assert predictor.record == record and record["name"] == name
    assert record["image_size"] == predictor.image_size == bundle["image_size"]
    assert record["recipe"] == config["recipe"]
    assert record["categories"] == predictor.class_names
    data = record["training_data"]
    assert data["n_images"] == len(data["source_ids"]) > 0
    assert sorted(data["source_ids"]) == sorted(bundle["train_data"]["source_ids"])
    assert record["accuracy"]["text"] and record["accuracy"]["source"]
    assert record["reproduce"]["train"].startswith("python -m experiments.train")

    image = IMAGES[name]
    assert image.is_file(), f"{image}: the test image is missing"
    rgb = read_rgb(image)
    h, w = rgb.shape[:2]
    grasps = predictor.predict(rgb)
    assert grasps, f"{name}: no grasp on {image.name}"
    for g in grasps:
        assert all(math.isfinite(g[k]) for k in ("x", "y", "w", "h", "theta_deg", "score"))
        assert 0 <= g["x"] < w and 0 <= g["y"] < h and g["w"] > 0 and g["h"] > 0
        assert -90 <= g["theta_deg"] < 90 and 0 <= g["score"] <= 1
        if record["categories"]:
            assert g["class_name"] in record["categories"]


@pytest.mark.parametrize("name", shipped.SHIPPED)
def test_a_shipped_model_carries_its_onnx_graph_with_the_same_grasps(name):
    """The graph was checked against the live model at export (recorded), and onnxruntime's
    grasps on the model's real image are the XLA runtime's: same count, order and classes,
    boxes within 1e-3 px (float rounding, in the image's pixels)."""
    pytest.importorskip("onnxruntime")  # the extra 'onnx' (in 'dev')
    bundle = json.loads((shipped.MODELS_DIR / name / "bundle.json").read_text())
    assert bundle["formats"] == ["jax", "onnx"] and bundle["onnx"]["symbolic_batch"]
    assert max(bundle["onnx"]["verification"]["max_abs_diff"].values()) <= 1e-4
    rgb = read_rgb(IMAGES[name])
    xla = inference.load(name).predict_arrays([rgb])[0].grasps
    onnx = inference.load(name, runtime="onnx").predict_arrays([rgb])[0].grasps
    assert len(xla) == len(onnx) > 0
    np.testing.assert_array_equal(onnx[:, 5], xla[:, 5])
    np.testing.assert_allclose(onnx, xla, rtol=0, atol=1e-3)
