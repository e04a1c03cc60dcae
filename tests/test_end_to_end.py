"""End to end on the embedded data: default run -> eval -> predict -> export -> load -> predict.

Slow (a couple of CPU minutes): a 3-step default training run, then every CLI in process.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import eval as eval_cli
from experiments import export as export_cli
from experiments import predict as predict_cli
from experiments import train as train_cli
from graspformer_jax import inference
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.readers.sample import read_rgb

pytestmark = pytest.mark.slow

IMAGE = EMBEDDED_CORNELL / "01" / "pcd0105r.png"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    work = tmp_path_factory.mktemp("e2e") / "run"
    rc = train_cli.main(["--workdir", str(work), "--set", "loop.steps=3",
                         "--set", "data.rotations=1", "--set", "loop.tensorboard=false",
                         "--set", "optim.warmup_steps=1"])
    assert rc == 0
    return work


def test_eval_predict_export_reload(workdir, tmp_path, capsys):
    capsys.readouterr()
    # eval on the run's own validation shards
    out = tmp_path / "eval"
    assert eval_cli.main(["--checkpoint", str(workdir), "--data", str(workdir / "data"),
                          "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "top-1 accuracy" in printed and "images/s" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["n_images"] == 4 and 0.0 <= report["accuracy"] <= report["top_k_accuracy"]
    assert np.asarray(report["grid"]["accuracy"]).shape == (5, 4)
    assert report["images_per_s"] > 0 and report["which"] == "latest"
    assert report["origin"]["step"] == 3 and report["origin"]["params"] == "raw"
    assert report["train_overlap"]["checked"] and report["train_overlap"]["n_images"] == 0
    pictures = report["pictures"]["best"] + report["pictures"]["worst"]
    assert pictures and all(Path(p).is_file() for p in pictures)

    # predict with the checkpoint
    viz_dir = tmp_path / "viz"
    assert predict_cli.main(["--checkpoint", str(workdir), str(IMAGE), "--viz", str(viz_dir),
                             "--max-grasps", "3"]) == 0
    captured = capsys.readouterr()
    live = json.loads(captured.out)
    assert live[0]["crop_box"] == [140, 60, 360]  # the training data's label-free crop
    assert 1 <= len(live[0]["grasps"]) <= 3 and Path(live[0]["viz"]).is_file()
    assert set(live[0]["grasps"][0]) == {"x", "y", "w", "h", "theta_deg", "class", "score"}
    assert live[0]["checkpoint"]["step"] == 3 and live[0]["checkpoint"]["which"] == "latest"
    assert "model: step 3 (latest, raw parameters)" in captured.err

    # export, reload without the training code, predict again: the same grasps
    bundle_dir = tmp_path / "bundle"
    assert export_cli.main(["--checkpoint", str(workdir), "--out", str(bundle_dir)]) == 0
    exported = json.loads(capsys.readouterr().out)
    # 0.0 under XLA's defaults; the suite's elemental emitters (conftest) fuse the exported
    # and the live programs differently, which moves a few outputs by float rounding (2e-6)
    assert max(exported["max_abs_diff_vs_live"].values()) <= 1e-5
    assert exported["origin"]["which"] == "latest" and exported["step"] == 3
    bundle = inference.load(bundle_dir)
    assert bundle.origin == exported["origin"] and len(bundle.train_data["source_ids"]) == 16
    bundle.settings = inference.DecodeSettings(max_grasps=3)
    assert bundle.predict(read_rgb(IMAGE)) == live[0]["grasps"]


def test_tta_in_eval_predict_and_the_bundle(workdir, tmp_path, capsys):
    """``--tta`` reaches eval and predict on a checkpoint; ``export --tta`` records it and the
    loaded bundle applies it (``tta="none"``: one pass), and eval on that bundle reports it."""
    out = tmp_path / "eval"
    args = ["--checkpoint", str(workdir), "--data", str(workdir / "data"), "--out", str(out),
            "--quiet", "--pictures", "0", "--no-sensitivity"]
    assert eval_cli.main([*args, "--tta", "flip"]) == 0
    assert "test-time augmentation flip" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["tta"] == "flip" and report["origin"]["step"] == 3
    assert predict_cli.main(["--checkpoint", str(workdir), str(IMAGE), "--tta", "flip",
                             "--vote-iou", "0.5"]) == 0
    entry = json.loads(capsys.readouterr().out)[0]
    assert entry["tta"] == "flip" and entry["checkpoint"]["step"] == 3 and entry["grasps"]

    bundle_dir = tmp_path / "bundle_tta"
    assert export_cli.main(["--checkpoint", str(workdir), "--out", str(bundle_dir),
                            "--tta", "flip", "--rank-decay", "0.5", "--max-per-class", "2",
                            "--vote-iou", "0.5"]) == 0
    assert json.loads(capsys.readouterr().out)["tta"] == "flip"
    assert inference.load(bundle_dir).tta == "flip"
    single = inference.load(bundle_dir, tta="none")
    assert single.tta is None  # the stored decoding defaults come back with the bundle
    assert single.settings.rank_decay == 0.5 and single.settings.max_per_class == 2
    assert single.settings.vote_iou == 0.5
    assert eval_cli.main([*args[:1], str(bundle_dir), *args[2:]]) == 0
    assert json.loads((out / "report.json").read_text())["tta"] == "flip"
    assert export_cli.main(["--checkpoint", str(workdir), "--out", str(tmp_path / "x"),
                            "--tta", "spin"]) == 2
    assert "error: TTA spec: unknown view group 'spin'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_clear_errors(workdir, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert eval_cli.main(["--checkpoint", str(empty), "--data", str(workdir / "data")]) == 2
    assert "not a checkpoint directory" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    assert predict_cli.main(["--checkpoint", str(workdir), str(bad)]) == 2
    assert "cannot be decoded" in capsys.readouterr().err
    small = tmp_path / "shards64"
    prepare_cornell(EMBEDDED_CORNELL, small, size=64, rotations=1, progress=False)
    assert eval_cli.main(["--checkpoint", str(workdir), "--data", str(small)]) == 2
    assert "config mismatch" in capsys.readouterr().err


def test_eval_on_training_images_warns_and_excludes(workdir, tmp_path, capsys):
    """The raw folder the run was trained from: 16 of its 20 images trained the model."""
    out = tmp_path / "eval"
    args = ["--checkpoint", str(workdir), "--data", str(EMBEDDED_CORNELL), "--out", str(out),
            "--quiet", "--pictures", "0"]
    assert eval_cli.main(args) == 0
    captured = capsys.readouterr()
    assert "warning: 16 of 20 images in" in captured.err and "--exclude-train" in captured.err
    assert "16 of 20 images trained the model" in captured.out
    report = json.loads((out / "report.json").read_text())
    assert report["n_images"] == 20 and report["train_overlap"]["n_images"] == 16
    assert eval_cli.main([*args, "--exclude-train"]) == 0
    assert "excluded 16 of 20 images" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["n_images"] == 4 and report["train_overlap"]["excluded"] is True


def test_predict_on_a_foreign_image_size(workdir, tmp_path, capsys):
    """Cornell's fixed crop on a 1024x1024 image: the centre crop, said and recorded; an
    error with --foreign-crop error."""
    import cv2

    big = tmp_path / "big.png"
    cv2.imwrite(str(big), cv2.resize(cv2.imread(str(IMAGE)), (1024, 1024)))
    assert predict_cli.main(["--checkpoint", str(workdir), str(big)]) == 0
    captured = capsys.readouterr()
    entry = json.loads(captured.out)[0]
    assert entry["crop_box"] == [0, 0, 1024] and "1024x1024" in entry["crop_note"]
    assert "note: the fixed crop [140, 60, 360] was chosen for the training images" \
        in captured.err
    assert predict_cli.main(["--checkpoint", str(workdir), str(big), "--foreign-crop",
                             "error"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: the fixed crop [140, 60, 360]") and len(err) == 2
