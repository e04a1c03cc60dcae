"""Inference bundles: predicting on a source image, and clear errors for bad bundles/inputs."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import serialization

from graspformer_jax import configs as config_lib
from graspformer_jax import inference
from graspformer_jax.data import transforms
from graspformer_jax.inference import predictor
from graspformer_jax.inference.export import export_bundle
from graspformer_jax.inference.live import open_predictor

SIZE = 64


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, random_params):
    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    out = tmp_path_factory.mktemp("inference") / "bundle"
    settings = inference.DecodeSettings(score_threshold=0.0, nms_iou=0.5, max_grasps=4)
    export_bundle(cfg, random_params(cfg.model, SIZE), out, top_k=20, settings=settings,
                            verify=False)
    return out


def test_predict_maps_back_to_the_source_image(bundle_dir):
    bundle = inference.load(bundle_dir)
    image = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    pred = bundle.predict_arrays([image])[0]
    assert pred.crop_box == (20, 0, 120)  # centred square of the shorter side
    assert pred.input_image.shape == (SIZE, SIZE, 3) and pred.heatmap.shape == (8, 8)
    assert 1 <= len(pred.grasps) <= 4
    np.testing.assert_allclose(pred.grasps, transforms.to_original(pred.input_grasps,
                                                                   (20, 0, 120), SIZE))
    # Scale 120/64 and shift 20 in x, by hand for the best grasp.
    x, y, w = pred.input_grasps[0, :3]
    np.testing.assert_allclose(pred.grasps[0, :3], [(x + 0.5) * 120 / 64 - 0.5 + 20,
                                                    (y + 0.5) * 120 / 64 - 0.5, w * 120 / 64])
    assert np.all(np.diff(pred.grasps[:, 6]) <= 0)
    records = bundle.predict(image)
    assert [r["score"] for r in records] == [round(float(s), 4) for s in pred.grasps[:, 6]]
    assert records[0]["theta_deg"] == pytest.approx(math.degrees(pred.grasps[0, 4]), abs=0.01)
    # A crop given at call time wins over the bundle's.
    assert bundle.predict_arrays([image], crop="0,0,120")[0].crop_box == (0, 0, 120)


def test_bad_inputs_are_clear_errors(bundle_dir):
    bundle = inference.load(bundle_dir)
    with pytest.raises(inference.InferenceError, match="uint8 RGB array"):
        bundle.predict(np.zeros((50, 50, 3), np.float32))
    with pytest.raises(inference.InferenceError, match=r"\(B, 64, 64, 3\)"):
        bundle.run_batch(np.zeros((1, 32, 32, 3), np.uint8))


def broken_copy(bundle_dir, tmp_path, name):
    dst = tmp_path / name
    shutil.copytree(bundle_dir, dst)
    return dst


def test_bad_bundles_are_clear_errors(bundle_dir, tmp_path):
    with pytest.raises(inference.InferenceError, match="no such bundle"):
        inference.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(inference.InferenceError, match="not an inference bundle"):
        inference.load(tmp_path / "empty")
    d = broken_copy(bundle_dir, tmp_path, "version")
    meta = json.loads((d / "bundle.json").read_text())
    (d / "bundle.json").write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(inference.InferenceError, match="version 99"):
        inference.load(d)
    d = broken_copy(bundle_dir, tmp_path, "corrupt")
    (d / predictor.EXPORTED_FILE).write_bytes(b"not a flatbuffer")
    with pytest.raises(inference.InferenceError, match="cannot deserialize"):
        inference.load(d)
    d = broken_copy(bundle_dir, tmp_path, "mismatch")
    params = serialization.msgpack_restore((d / predictor.PARAMS_FILE).read_bytes())
    params["head_s8"]["angle"]["bias"] = np.zeros(5, np.float32)  # 18 bins expected
    (d / predictor.PARAMS_FILE).write_bytes(serialization.msgpack_serialize(params))
    with pytest.raises(inference.InferenceError, match=r"shape \(5,\).*expects \(18,\)"):
        inference.load(d)
    d = broken_copy(bundle_dir, tmp_path, "size")
    (d / "bundle.json").write_text(json.dumps({**meta, "image_size": 96}))
    with pytest.raises(inference.InferenceError, match="image size 96"):
        inference.load(d)


def test_open_predictor_rejects_what_is_neither_bundle_nor_checkpoint(tmp_path):
    with pytest.raises(inference.InferenceError, match="no such checkpoint or bundle"):
        open_predictor(tmp_path / "nothing")
    with pytest.raises(inference.InferenceError, match="not a checkpoint directory"):
        open_predictor(tmp_path)


def test_fixed_batch_is_padded_and_trimmed():
    calls = []

    def run(params, images):  # a stand-in for a function exported with batch 2
        assert images.shape[0] == 2
        calls.append(images.shape[0])
        b = images.shape[0]
        mean = images.reshape(b, -1).mean(axis=1).astype(np.float32)
        grasps = np.tile(np.array([10, 10, 8, 4, 0], np.float32), (b, 1, 1))
        return {"grasps": grasps, "classes": np.zeros((b, 1), np.int32),
                "scores": mean[:, None] / 255, "heatmap": np.zeros((b, 1, 1), np.float32)}

    pred = inference.Predictor(run, None, image_size=32, batch=2)
    images = np.stack([np.full((32, 32, 3), v, np.uint8) for v in (51, 102, 153)])
    rows, heatmaps = pred.detect_batch(images)
    assert calls == [2, 2] and len(rows) == 3 and heatmaps.shape == (3, 1, 1)
    np.testing.assert_allclose([r[0, 6] for r in rows], [0.2, 0.4, 0.6], rtol=1e-6)


# What a robot that loads a bundle must not pull in: checkpointing, configs, the optimiser, the
# training and objective code, the network definition, TensorBoard.
HEAVY = ("orbax", "optax", "tensorboardX", "graspformer_jax.configs", "graspformer_jax.training",
         "graspformer_jax.objective", "graspformer_jax.models.detector",
         "graspformer_jax.models.swin", "graspformer_jax.models.decoder")


def test_light_predictor_loads_a_bundle_without_heavy_modules(bundle_dir, tmp_path):
    """bundle -> grasps in a fresh interpreter; then none of HEAVY is in sys.modules."""
    import cv2

    image = tmp_path / "img.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 256, (50, 70, 3), np.uint8))
    script = (
        "import sys\n"
        "from graspformer_jax.inference import predictor\n"
        f"b = predictor.load({str(bundle_dir)!r})\n"
        f"rec = b.predict({str(image)!r})\n"  # a path, read as RGB by the light reader
        "assert rec and 'theta_deg' in rec[0]\n"
        f"print(sorted(m for m in sys.modules if m.startswith({HEAVY!r})))\n")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=300, cwd=root,
                          env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(root)})
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_predict_reads_a_file_path_as_rgb(bundle_dir, tmp_path):
    """A path is read through the one reader (read_rgb): the same grasps as its RGB array."""
    import cv2

    from graspformer_jax.data.readers.sample import read_rgb

    path = tmp_path / "scene.png"
    rgb = np.random.default_rng(3).integers(0, 256, (90, 120, 3), np.uint8)
    cv2.imwrite(str(path), rgb[:, :, ::-1])  # cv2 writes BGR: the file holds `rgb`
    bundle = inference.load(bundle_dir)
    assert np.array_equal(read_rgb(path), rgb)
    assert bundle.predict(path) == bundle.predict(rgb)
    assert bundle.predict(str(path)) == bundle.predict(rgb)
    pred = bundle.predict_arrays([path])[0]
    assert np.array_equal(pred.input_image, bundle.predict_arrays([rgb])[0].input_image)
    with pytest.raises(inference.InferenceError, match="file path or an"):
        bundle.predict(rgb[:, :, 0])


CORNELL_BOX = (140, 60, 360)


def test_fixed_crop_on_a_foreign_image_falls_back_to_the_centre_and_says_so(bundle_dir,
                                                                             capsys):
    bundle = inference.load(bundle_dir, crop=CORNELL_BOX)
    bundle.train_data = {"source_sizes": {"640x480": 56}}
    cornell = np.zeros((480, 640, 3), np.uint8)
    pred = bundle.predict_arrays([cornell])[0]
    assert pred.crop_box == CORNELL_BOX and pred.crop_note is None
    jacquard = np.zeros((1024, 1024, 3), np.uint8)  # the box fits, the size is foreign
    first, second = bundle.predict_arrays([jacquard, jacquard])
    assert first.crop_box == second.crop_box == (0, 0, 1024)
    assert "chosen for the training images (640x480), this image is 1024x1024" in \
        first.crop_note
    err = capsys.readouterr().err
    assert err.count("note: the fixed crop [140, 60, 360]") == 1  # printed once
    # an unknown training size: only a box that does not fit the image is replaced
    bundle.train_data = {}
    assert bundle.predict_arrays([jacquard])[0].crop_box == CORNELL_BOX
    small = bundle.predict_arrays([np.zeros((300, 400, 3), np.uint8)])[0]
    assert small.crop_box == (50, 0, 300) and "does not fit a 400x300 image" in small.crop_note
    # a box given at call time is used as given when it fits
    bundle.train_data = {"source_sizes": {"640x480": 56}}
    assert bundle.predict_arrays([jacquard], crop="0,0,500")[0].crop_box == (0, 0, 500)


def test_fixed_crop_on_a_foreign_image_can_be_an_error(bundle_dir):
    bundle = inference.load(bundle_dir, crop=CORNELL_BOX, foreign_crop="error")
    with pytest.raises(inference.InferenceError, match="does not fit a 400x300 image"):
        bundle.predict(np.zeros((300, 400, 3), np.uint8))
    with pytest.raises(inference.InferenceError, match="foreign_crop must be one of"):
        inference.load(bundle_dir, foreign_crop="ignore")


def test_live_predictors_of_one_model_share_one_jitted_function(random_params):
    """Predictors of one model config and decoding settings (the folds of a CV, an eval after
    training) reuse one jitted function, so its traces and executables; others get their own."""
    from graspformer_jax.inference.live import from_params

    cfg = config_lib.resolve_model("swin_test")
    params = random_params(cfg, 64)
    a = from_params(cfg, params, 64)
    b = from_params(config_lib.resolve_model("swin_test"), random_params(cfg, 64, seed=1), 64)
    assert a._run is b._run and a.params is not b.params
    assert from_params(cfg, params, 64, top_k=50)._run is not a._run
    assert from_params(cfg, params, 64, refine=False)._run is not a._run
    wider = config_lib.apply_override(config_lib.build_config("default", ["model=swin_test"]),
                                      "model.decoder_width=8").model
    assert from_params(wider, random_params(wider, 64), 64)._run is not a._run


def test_an_ensemble_decodes_its_members_mean_raw_outputs(random_params):
    """ensemble_from_params: the members' raw head outputs, averaged in float64 here, then
    decoded, give the ensemble's candidates; two copies of one model are that model; members
    of another model are refused by name."""
    import jax

    from graspformer_jax.evaluation import decode
    from graspformer_jax.inference.live import ensemble_from_params, from_params
    from graspformer_jax.models.detector import GraspDetector

    cfg = config_lib.resolve_model("swin_test")
    a, b = random_params(cfg, SIZE, seed=3), random_params(cfg, SIZE, seed=4)
    images = np.random.default_rng(0).integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    model = GraspDetector(cfg)
    outs = [model.apply({"params": p}, images, train=False) for p in (a, b)]
    mean = jax.tree.map(lambda x, y: ((np.float64(x) + np.float64(y)) / 2).astype(np.float32),
                        *outs)
    want = decode.device_outputs(mean, float(cfg.anchor_scale), 20)
    got = ensemble_from_params(cfg, [a, b], SIZE, top_k=20).run_batch(images)
    for key in ("grasps", "scores"):
        np.testing.assert_allclose(got[key], np.asarray(want[key]), rtol=1e-4, atol=1e-4)
    alone = from_params(cfg, a, SIZE, top_k=20).run_batch(images)
    assert not np.allclose(got["scores"], alone["scores"])  # b changed the ranking's scores
    twice = ensemble_from_params(cfg, [a, a], SIZE, top_k=20).run_batch(images)
    np.testing.assert_allclose(twice["grasps"], alone["grasps"], rtol=1e-5, atol=1e-4)
    wider = config_lib.apply_override(config_lib.build_config("default", ["model=swin_test"]),
                                      "model.decoder_width=8").model
    with pytest.raises(inference.InferenceError, match="runs/b: its parameters do not fit"):
        ensemble_from_params(cfg, [a, random_params(wider, SIZE)], SIZE, names=["runs/a",
                                                                               "runs/b"])
    with pytest.raises(inference.InferenceError, match="2 or more members"):
        ensemble_from_params(cfg, [a], SIZE)
