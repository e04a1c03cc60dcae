"""End to end on the embedded data, as a new user meets it: the README's quick start (``python -m
experiments.train`` with no argument, in a fresh directory) trains the default recipe, then eval,
predict, export, a reload without the training code and the README's trained-parameters snippet
all run on that run.

Slow (a few CPU minutes, most of them the quick start's 288 steps); CI runs it. The quick start
runs at LLVM level 1 instead of the suite's level 0 (``tiny.QUICK_START_LEVEL``): its steps run
about 3x slower at level 0, and level 1 compiles about 10 s faster than XLA's default level with
steps as fast (measured alternately on this 2-core machine from a cold cache, 2 epochs: 97-100 s
of CPU against 117-128 s).
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_readme import TRAINED, check_source_mapping, model_snippet, run_snippet
from tiny import LLVM_O0, QUICK_START_LEVEL

from experiments import eval as eval_cli
from experiments import export as export_cli
from experiments import predict as predict_cli
from graspformer_jax import configs as C
from graspformer_jax import inference
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.readers.sample import read_rgb

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
IMAGE = EMBEDDED_CORNELL / "01" / "pcd0105r.png"


def quick_start(cwd: Path) -> subprocess.CompletedProcess:
    """The README's quick start, ``python -m experiments.train`` with no argument, in ``cwd``."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f != LLVM_O0]
    env["XLA_FLAGS"] = " ".join([*flags, QUICK_START_LEVEL])
    return subprocess.run([sys.executable, "-m", "experiments.train"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def fresh_run(tmp_path_factory):
    """(the quick start's completed process, the fresh directory it ran in)"""
    cwd = tmp_path_factory.mktemp("fresh")
    return quick_start(cwd), cwd


@pytest.fixture(scope="module")
def workdir(fresh_run):
    run, cwd = fresh_run
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return cwd / "runs" / "default"


@pytest.fixture(scope="module")
def steps(workdir):
    """The quick start's number of steps (its final checkpoint's)."""
    return json.loads((workdir / "result.json").read_text())["steps"]


def test_no_argument_default_run_in_a_fresh_directory(fresh_run):
    run, cwd = fresh_run
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    out = run.stdout
    assert re.search(r"^step \d+/\d+ \(\d+%\) ep \d+ \| loss\(weighted\) [0-9.]+ \| "
                     r"terms\(unweighted\) box .* img/s", out, re.M)
    assert re.search(r"^val step \d+: accuracy [0-9.]+ ", out, re.M)
    done = re.search(r"^done: (\d+) steps .* val accuracy ([0-9.]+) \(top-1, 4 images; "
                     r"best .*\); checkpoint (\S+)$", out, re.M)
    assert done, out[-2000:]
    work = cwd / "runs" / "default"
    checkpoint = Path(done.group(3))
    assert checkpoint == work / "checkpoints" / done.group(1)
    assert (checkpoint / "params").is_dir() and (checkpoint / "meta").is_dir()
    assert (work / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert C.load_config(work / "config.json") == C.get_recipe("default")
    result = json.loads((work / "result.json").read_text())
    assert result["val_accuracy"] == pytest.approx(float(done.group(2)), abs=5e-4)
    assert any((work / "tensorboard").iterdir())
    assert (work / "data" / "train").is_dir()  # prepared on first use inside the workdir


def test_readme_snippet_with_a_training_runs_weights(workdir):
    """The README snippet's commented alternative, uncommented as a user would, on the quick
    start's run: the model and the input size come from the run (96 px, not the snippet's
    224), so the grasps land inside the 640x480 image."""
    code = model_snippet()
    assert code.count(TRAINED) == 1
    code = code.replace(TRAINED, TRAINED[2:].replace("runs/default", str(workdir)))
    namespace = run_snippet(code)  # the swin_cpu/224 line stays: the run's values replace it
    assert namespace["images"].shape == (1, 96, 96, 3)  # the run's 96 px, not 224
    grasps, in_source = namespace["grasps"], namespace["in_source"]
    assert len(grasps) >= 1 and np.all(np.isfinite(in_source))
    assert np.all((in_source[:, 0] >= 0) & (in_source[:, 0] < 640))
    assert np.all((in_source[:, 1] >= 0) & (in_source[:, 1] < 480))
    check_source_mapping(grasps, in_source, 96)


def test_eval_predict_export_reload(workdir, steps, tmp_path, capsys):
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
    assert report["origin"]["step"] == steps and report["origin"]["params"] == "raw"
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
    assert live[0]["checkpoint"]["step"] == steps and live[0]["checkpoint"]["which"] == "latest"
    assert f"model: step {steps} (latest, raw parameters)" in captured.err

    # export, reload without the training code, predict again: the same grasps
    bundle_dir = tmp_path / "bundle"
    assert export_cli.main(["--checkpoint", str(workdir), "--out", str(bundle_dir)]) == 0
    exported = json.loads(capsys.readouterr().out)
    # 0.0 under XLA's defaults; the suite's elemental emitters (conftest) fuse the exported
    # and the live programs differently, which moves a few outputs by float rounding (2e-6)
    assert max(exported["max_abs_diff_vs_live"].values()) <= 1e-5
    assert exported["origin"]["which"] == "latest" and exported["step"] == steps
    bundle = inference.load(bundle_dir)
    assert bundle.origin == exported["origin"] and len(bundle.train_data["source_ids"]) == 16
    bundle.settings = inference.DecodeSettings(max_grasps=3)
    assert bundle.predict(read_rgb(IMAGE)) == live[0]["grasps"]


def test_tta_in_eval_predict_and_the_bundle(workdir, steps, tmp_path, capsys):
    """``--tta`` reaches eval and predict on a checkpoint; ``export --tta`` records it and the
    loaded bundle applies it (``tta="none"``: one pass), and eval on that bundle reports it."""
    out = tmp_path / "eval"
    args = ["--checkpoint", str(workdir), "--data", str(workdir / "data"), "--out", str(out),
            "--quiet", "--pictures", "0", "--no-sensitivity"]
    assert eval_cli.main([*args, "--tta", "flip"]) == 0
    assert "test-time augmentation flip" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["tta"] == "flip" and report["origin"]["step"] == steps
    assert predict_cli.main(["--checkpoint", str(workdir), str(IMAGE), "--tta", "flip",
                             "--vote-iou", "0.5"]) == 0
    entry = json.loads(capsys.readouterr().out)[0]
    assert entry["tta"] == "flip" and entry["checkpoint"]["step"] == steps and entry["grasps"]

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
