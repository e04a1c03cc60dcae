"""``python -m experiments.predict`` on folders as the datasets lay them out (Cornell,
Jacquard, VMRD: their RGB images only, the depth and mask files left out and counted), on a
plain folder with a file that cannot be decoded (a warning, the rest predicted, exit 2),
``--frames`` with ``--viz``, and what it draws (the top 5 by default, the JSON keeping every
grasp asked for). Real files written here; a small exported bundle of the test model."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from experiments import predict as predict_cli
from graspformer_jax import configs as config_lib
from graspformer_jax import inference
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.inference.export import export_bundle

SIZE = 64
CORNELL = EMBEDDED_CORNELL / "01"


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory, random_params):
    cfg = config_lib.TrainConfig(data=config_lib.DataConfig(image_size=SIZE))
    out = tmp_path_factory.mktemp("predict") / "bundle"
    settings = inference.DecodeSettings(score_threshold=0.0, nms_iou=0.5, max_grasps=12)
    export_bundle(cfg, random_params(cfg.model, SIZE), out, top_k=40, settings=settings,
                  verify=False)
    return out


def run(bundle_dir, capsys, *args) -> tuple[int, str, str]:
    """``predict --checkpoint BUNDLE ARGS`` in process: (exit status, stdout, stderr)."""
    capsys.readouterr()
    code = predict_cli.main(["--checkpoint", str(bundle_dir), *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def names(stdout: str) -> list[str]:
    return [Path(e["image"]).name for e in json.loads(stdout)]


def depth_tiff(path: Path) -> None:
    """A float32 one-channel TIFF, as Cornell's ``pcdNNNNd.tiff`` and Jacquard's depth are."""
    assert cv2.imwrite(str(path), np.linspace(1.0, 2.0, 48 * 64, dtype=np.float32).reshape(48, 64))


def cornell_folder(root: Path, stems=("pcd0105", "pcd0110")) -> Path:
    folder = root / "01"
    folder.mkdir(parents=True)
    for stem in stems:
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            shutil.copy(CORNELL / f"{stem}{suffix}", folder)
        depth_tiff(folder / f"{stem}d.tiff")
    return folder


def test_a_cornell_folder_predicts_its_rgb_images_and_leaves_out_the_depth(
        bundle_dir, tmp_path, capsys):
    folder = cornell_folder(tmp_path / "cornell")
    viz = tmp_path / "viz"
    code, out, err = run(bundle_dir, capsys, folder, "--viz", viz)
    assert code == 0, err
    assert names(out) == ["pcd0105r.png", "pcd0110r.png"]
    assert "Cornell" in err and "2 RGB images" in err and "left out 2 depth images" in err
    assert sorted(p.name for p in viz.iterdir()) == ["pcd0105r_grasps.png",
                                                     "pcd0110r_grasps.png"]
    # the dataset's root (Cornell's numbered folders below it) reads the same
    code, out, err = run(bundle_dir, capsys, folder.parent)
    assert code == 0 and names(out) == ["pcd0105r.png", "pcd0110r.png"]
    # and --frames on the folder streams the same two images
    code, out, err = run(bundle_dir, capsys, "--frames", folder)
    assert code == 0, err
    assert [json.loads(line)["frame"] for line in out.splitlines()] == ["pcd0105r.png",
                                                                         "pcd0110r.png"]


def test_a_jacquard_object_folder_predicts_its_rgb_view_only(bundle_dir, tmp_path, capsys):
    obj = tmp_path / "jacquard" / "1a9fa4"
    obj.mkdir(parents=True)
    view = "0_1a9fa4"
    shutil.copy(CORNELL / "pcd0105r.png", obj / f"{view}_RGB.png")
    depth_tiff(obj / f"{view}_perfect_depth.tiff")
    mask = np.zeros((48, 64), np.uint8)
    mask[10:30, 20:40] = 255
    assert cv2.imwrite(str(obj / f"{view}_mask.png"), mask)  # decodable: must still be left out
    (obj / f"{view}_grasps.txt").write_text("30;20;0;10;5\n")
    code, out, err = run(bundle_dir, capsys, obj)
    assert code == 0, err
    assert names(out) == [f"{view}_RGB.png"]
    assert "Jacquard" in err and "left out" in err and "1 depth image" in err \
        and "1 mask image" in err


def test_a_vmrd_folder_predicts_its_jpeg_images(bundle_dir, tmp_path, capsys):
    images = tmp_path / "vmrd" / "JPEGImages"
    images.mkdir(parents=True)
    rgb = cv2.imread(str(CORNELL / "pcd0105r.png"))
    for name in ("01076", "01121"):
        assert cv2.imwrite(str(images / f"{name}.jpg"), rgb)
    code, out, err = run(bundle_dir, capsys, images.parent)
    assert code == 0, err
    assert names(out) == ["01076.jpg", "01121.jpg"] and "VMRD" in err


def plain_folder_with_a_bad_file(root: Path) -> Path:
    folder = root / "photos"
    folder.mkdir()
    rng = np.random.default_rng(3)
    for i in range(2):
        assert cv2.imwrite(str(folder / f"f{i}.png"), rng.integers(0, 256, (48, 64, 3), np.uint8))
    (folder / "broken.png").write_bytes(b"not a png at all")
    return folder


def test_an_undecodable_file_is_a_warning_the_rest_are_predicted_and_the_exit_says_so(
        bundle_dir, tmp_path, capsys):
    folder = plain_folder_with_a_bad_file(tmp_path)
    code, out, err = run(bundle_dir, capsys, folder)
    assert code == 2
    assert names(out) == ["f0.png", "f1.png"]  # the others are still predicted
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "broken.png" in warnings[0] and "cannot be decoded" in warnings[0]
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "1 of 3" in errors[0]
    assert "Traceback" not in err
    code, out, err = run(bundle_dir, capsys, "--frames", folder)
    assert code == 2
    assert [json.loads(line)["frame"] for line in out.splitlines()] == ["f0.png", "f1.png"]
    assert "broken.png" in err and len([ln for ln in err.splitlines()
                                        if ln.startswith("error:")]) == 1


def test_frames_with_viz_write_the_frames_pictures(bundle_dir, tmp_path, capsys):
    rng = np.random.default_rng(4)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 48))
    assert writer.isOpened()
    for _ in range(3):
        writer.write(rng.integers(0, 256, (48, 64, 3), np.uint8))
    writer.release()
    viz = tmp_path / "viz"
    code, out, err = run(bundle_dir, capsys, "--frames", video, "--viz", viz)
    assert code == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    written = sorted(p.name for p in viz.iterdir())
    assert len(written) == 3 and [Path(ln["viz"]).name for ln in lines] == written
    assert cv2.imread(str(viz / written[0])) is not None


def test_an_image_beside_frames_is_an_error(bundle_dir, tmp_path, capsys):
    folder = cornell_folder(tmp_path)
    code, out, err = run(bundle_dir, capsys, "--frames", folder, CORNELL / "pcd0119r.png")
    assert code == 2 and out == ""
    assert err.strip().splitlines()[-1].startswith("error:") and "--frames" in err


def test_viz_draws_the_top_five_and_the_json_keeps_every_grasp(bundle_dir, tmp_path, capsys):
    viz = tmp_path / "viz"
    code, out, err = run(bundle_dir, capsys, CORNELL / "pcd0105r.png", "--viz", viz)
    assert code == 0, err
    entry = json.loads(out)[0]
    assert len(entry["grasps"]) == 12  # the bundle's max_grasps: every grasp asked for
    assert entry["viz_grasps"] == 5  # drawn: the top 5
    code, out, _ = run(bundle_dir, capsys, CORNELL / "pcd0105r.png", "--viz", viz,
                       "--viz-grasps", "2", "--max-grasps", "all")
    entry = json.loads(out)[0]
    assert code == 0 and entry["viz_grasps"] == 2 and len(entry["grasps"]) > 12


def test_a_missing_checkpoint_folder_says_so_without_writing_into_the_package(
        tmp_path, capsys):
    capsys.readouterr()
    assert predict_cli.main(["--checkpoint", str(tmp_path / "nodir"),
                             str(CORNELL / "pcd0105r.png")]) == 2
    err = capsys.readouterr().err
    assert "no such checkpoint or bundle directory" in err and "--name" not in err
    assert predict_cli.main(["--checkpoint", "nodir", str(CORNELL / "pcd0105r.png")]) == 2
    err = capsys.readouterr().err
    assert "no such checkpoint or bundle directory" in err and "--name" not in err
