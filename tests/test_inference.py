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

    from graspformer_jax.evaluation import candidates
    from graspformer_jax.inference.live import ensemble_from_params, from_params
    from graspformer_jax.models.detector import GraspDetector

    cfg = config_lib.resolve_model("swin_test")
    a, b = random_params(cfg, SIZE, seed=3), random_params(cfg, SIZE, seed=4)
    images = np.random.default_rng(0).integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    model = GraspDetector(cfg)
    # one forward program for both members (op by op it dispatches ~400 small compiles)
    forward = jax.jit(lambda p: model.apply({"params": p}, images, train=False))
    outs = [forward(p) for p in (a, b)]
    mean = jax.tree.map(lambda x, y: ((np.float64(x) + np.float64(y)) / 2).astype(np.float32),
                        *outs)
    want = candidates.device_outputs(mean, float(cfg.anchor_scale), 20)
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


# ----------------------------------------------------------------------------- first call

COMPILE_PROBE = """
import json, sys
import jax
counts = {}
def count(event, **kwargs):
    counts[event] = counts.get(event, 0) + 1
jax.monitoring.register_event_listener(count)
from graspformer_jax.inference import predictor
b = predictor.load(sys.argv[1], precompile=sys.argv[2] == "1")
loaded = counts.get("/jax/compilation_cache/compile_requests_use_cache", 0)
b.predict(sys.argv[3])
print(json.dumps({"at_load": loaded,
                  "hits": counts.get("/jax/compilation_cache/cache_hits", 0),
                  "misses": counts.get("/jax/compilation_cache/cache_misses", 0)}))
"""


def _probe(bundle_dir, image, cache, precompile=True) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", GRASPFORMER_JAX_CACHE=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run([sys.executable, "-c", COMPILE_PROBE, str(bundle_dir),
                           "1" if precompile else "0", str(image)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_load_compiles_and_a_second_process_reads_the_compiled_model_from_the_cache(
        bundle_dir, tmp_path):
    """load() compiles at load (precompile, the default) into the per-user cache
    ($GRASPFORMER_JAX_CACHE here); a second process finds the program there (cache hits, no
    miss, no new entry) instead of compiling it; precompile=False compiles nothing at load."""
    import cv2

    image = tmp_path / "img.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 256, (50, 70, 3), np.uint8))
    cache = tmp_path / "cache"
    first = _probe(bundle_dir, image, cache)
    assert first["at_load"] >= 1 and first["misses"] >= 1 and first["hits"] == 0
    entries = sorted(p.name for p in cache.iterdir())
    assert entries  # the compiled program was written
    second = _probe(bundle_dir, image, cache)
    assert second["at_load"] >= 1 and second["hits"] >= 1 and second["misses"] == 0
    assert sorted(p.name for p in cache.iterdir()) == entries
    lazy = _probe(bundle_dir, image, cache, precompile=False)
    assert lazy["at_load"] == 0 and lazy["hits"] >= 1


# ----------------------------------------------------------------------------- shipped names


def test_load_opens_a_shipped_model_by_name(bundle_dir, tmp_path, monkeypatch):
    from graspformer_jax.inference import shipped

    models = tmp_path / "models"
    shutil.copytree(bundle_dir, models / "demo")
    record = {"name": "demo", "recipe": "default", "image_size": SIZE,
              "training_data": {"description": "two images", "n_images": 2,
                                "source_ids": ["a", "b"]},
              "accuracy": {"text": "1/2 top-1", "source": "docs/x.md"}}
    (models / "demo" / shipped.RECORD_FILE).write_text(json.dumps(record))
    monkeypatch.setattr(shipped, "MODELS_DIR", models)
    assert shipped.available() == ["demo"]
    by_name = inference.load("demo", precompile=False)
    assert by_name.record == record and inference.load(bundle_dir).record == {}
    assert shipped.describe(record) == ("model: demo (default), trained on two images; "
                                        "accuracy 1/2 top-1 (docs/x.md)")
    with pytest.raises(inference.InferenceError, match="cornell: a shipped model whose "
                                                       "bundle is not installed.*demo"):
        inference.load("cornell")
    with pytest.raises(inference.InferenceError, match="nothing: no such bundle directory "
                                                       "or shipped model"):
        open_predictor("nothing")


# ----------------------------------------------------------------------------- one default


def test_one_decoding_default_honoured_by_every_entry_point(bundle_dir, tmp_path, capsys):
    """The bundle stores max_grasps=4: load().predict, predict (no flag) and eval use it; a
    flag overrides it; without a stored value the default is DecodeSettings' (the mAPg
    protocol's count)."""
    from experiments import eval as eval_cli
    from experiments import predict as predict_cli
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
    from graspformer_jax.evaluation.validation import MAPG_KEEP_PER_IMAGE

    assert inference.DecodeSettings().max_grasps == MAPG_KEEP_PER_IMAGE
    bundle = inference.load(bundle_dir)
    assert bundle.settings.max_grasps == 4
    image = EMBEDDED_CORNELL / "01" / "pcd0105r.png"
    n = len(bundle.predict(image))
    assert 1 <= n <= 4
    capsys.readouterr()
    assert predict_cli.main(["--checkpoint", str(bundle_dir), str(image)]) == 0
    assert len(json.loads(capsys.readouterr().out)[0]["grasps"]) == n
    assert predict_cli.main(["--checkpoint", str(bundle_dir), str(image),
                             "--max-grasps", "1"]) == 0
    assert len(json.loads(capsys.readouterr().out)[0]["grasps"]) == 1
    out = tmp_path / "eval"
    assert eval_cli.main(["--checkpoint", str(bundle_dir), "--data", str(EMBEDDED_CORNELL),
                          "--limit", "2", "--out", str(out), "--quiet", "--pictures", "0",
                          "--no-sensitivity"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["max_grasps"] == 4 and report["decode"]["max_grasps"] == 4


def test_eval_says_why_an_image_was_skipped_and_counts_only_evaluated_overlap(
        bundle_dir, tmp_path, capsys):
    """Two training images, one of them unreadable: eval names the skipped image and its
    reason, and warns about 1 of 1 evaluated training image, not 2 of 2."""
    from experiments import eval as eval_cli
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

    data = tmp_path / "cornell" / "01"
    data.mkdir(parents=True)
    for stem in ("pcd0105", "pcd0110"):
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            shutil.copy(EMBEDDED_CORNELL / "01" / f"{stem}{suffix}", data)
    (data / "pcd0110r.png").write_bytes(b"not a png")
    bundle = broken_copy(bundle_dir, tmp_path, "trained")
    meta = json.loads((bundle / "bundle.json").read_text())
    meta["train_data"] = {"source_ids": ["cornell/01/pcd0105", "cornell/01/pcd0110"]}
    (bundle / "bundle.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert eval_cli.main(["--checkpoint", str(bundle), "--data", str(data.parent), "--out",
                          str(tmp_path / "eval"), "--quiet", "--pictures", "0"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "skipped cornell/01/pcd0110: " in printed and "cannot be decoded" in printed
    assert "warning: 1 of 1 images trained the model" in printed
    assert "warning: 1 of 1 images in" in captured.err
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert report["train_overlap"]["ids"] == ["cornell/01/pcd0105"]


def test_eval_with_nothing_to_score_is_one_error_line_and_exit_2(bundle_dir, tmp_path, capsys):
    """Six Cornell images without label files, and two whose images are unreadable: one
    ``error:`` line naming the reason, exit 2, no report."""
    from experiments import eval as eval_cli
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

    unlabelled = tmp_path / "unlabelled"
    unlabelled.mkdir()
    for stem in ("pcd0103", "pcd0105", "pcd0110", "pcd0111", "pcd0119", "pcd0120"):
        shutil.copy(EMBEDDED_CORNELL / "01" / f"{stem}r.png", unlabelled)
    broken = tmp_path / "broken" / "01"
    broken.mkdir(parents=True)
    for stem in ("pcd0105", "pcd0110"):
        for suffix in ("cpos.txt", "cneg.txt"):
            shutil.copy(EMBEDDED_CORNELL / "01" / f"{stem}{suffix}", broken)
        (broken / f"{stem}r.png").write_bytes(b"not a png")
    for data, reason in ((unlabelled, "no label file"), (broken.parent, "nothing to score")):
        out = tmp_path / f"eval-{data.name}"
        capsys.readouterr()
        assert eval_cli.main(["--checkpoint", str(bundle_dir), "--data", str(data), "--out",
                              str(out), "--pictures", "0"]) == 2
        err = capsys.readouterr().err
        errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and reason in errors[0] and "Traceback" not in err
        assert not (out / "report.json").exists()


# ----------------------------------------------------------------------------- folders, frames


def test_predict_a_folder_and_stream_frames_of_a_video(bundle_dir, tmp_path, capsys):
    """predict DIR predicts every image in it; --frames streams a video written here by
    cv2.VideoWriter (and a folder), one JSON line per frame, then the frames per second."""
    import cv2

    from experiments import predict as predict_cli

    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (48, 64, 3), np.uint8) for _ in range(3)]
    folder = tmp_path / "images"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"f{i}.png"), f)
    (folder / "notes.txt").write_text("not an image")
    capsys.readouterr()
    assert predict_cli.main(["--checkpoint", str(bundle_dir), str(folder)]) == 0
    entries = json.loads(capsys.readouterr().out)
    assert [Path(e["image"]).name for e in entries] == ["f0.png", "f1.png", "f2.png"]
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    bundle = inference.load(bundle_dir)
    for source, labels in ((video, ["frame 0", "frame 1", "frame 2"]),
                           (folder, ["f0.png", "f1.png", "f2.png"])):
        assert predict_cli.main(["--checkpoint", str(bundle_dir), "--frames",
                                 str(source)]) == 0
        captured = capsys.readouterr()
        lines = [json.loads(line) for line in captured.out.splitlines()]
        assert [ln["frame"] for ln in lines] == labels
        assert all(ln["grasps"] and ln["ms"] > 0 for ln in lines)
        assert "frames: 3 in" in captured.err and "frames/s" in captured.err
    # the folder's frames are its images, read as RGB: the library's grasps on them
    assert lines[0]["grasps"] == bundle.predict(folder / "f0.png")
    assert predict_cli.main(["--checkpoint", str(bundle_dir), "--frames",
                             str(tmp_path / "none.avi")]) == 2
    assert "no such video file or image folder" in capsys.readouterr().err


def test_eval_reads_a_folder_of_crops(bundle_dir, tmp_path):
    """A user's folder in the grasp_multiObject_multiGrasp layout: eval scores every crop
    whole (crop "full"), in the crops' own pixels."""
    from test_readers_multigrasp import crop_folder

    from experiments import eval as eval_cli

    crops = crop_folder(tmp_path / "crops", scenes=(201, 202), crops=2)
    out = tmp_path / "eval"
    assert eval_cli.main(["--checkpoint", str(bundle_dir), "--data", str(crops), "--out",
                          str(out), "--quiet", "--pictures", "1", "--no-sensitivity"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["n_images"] == 4 and report["settings"]["crop"] == "full"
    assert {r["id"] for r in report["per_image"]} == {
        f"multigrasp/pcd020{n}r_preprocessed_{k}" for n in (1, 2) for k in (1, 2)}


def test_eval_crops_cornell_frames_with_the_models_own_box(tmp_path, random_params):
    """A model trained on another label-free box than Cornell's default is scored on raw
    Cornell frames through its own box (unless --crop says otherwise)."""
    from experiments import eval as eval_cli
    from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    box = (159, 79, 321)
    bundle = tmp_path / "bundle"
    export_bundle(cfg, random_params(cfg.model, SIZE), bundle, top_k=20, crop=box,
                  verify=False, formats=("jax",))
    args = ["--checkpoint", str(bundle), "--data", str(EMBEDDED_CORNELL), "--limit", "1",
            "--quiet", "--pictures", "0", "--no-sensitivity"]
    for extra, want in (([], list(box)), (["--crop", "140,60,360"], [140, 60, 360])):
        out = tmp_path / f"eval{len(extra)}"
        assert eval_cli.main([*args, "--out", str(out), *extra]) == 0
        report = json.loads((out / "report.json").read_text())
        assert list(report["settings"]["crop"]) == want
