"""The data_prep CLIs as a new user meets them: ``--data`` (``--src`` still accepted), and a
warning when a split comes out empty (every validation image's labels were garbage) instead of
a silent "val: 0 samples" and exit 0; a bad count or fraction is one error naming the flag."""

import json
import shutil

import pytest

from data_prep import cornell as cornell_cli
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

STEMS = ("pcd0103", "pcd0105", "pcd0110")  # three real Cornell images of the embedded sample
ARGS = ["--size", "32", "--rotations", "1", "--val-fraction", "0.34", "--quiet"]


def three_image_folder(root):
    """A Cornell folder of three copied images (``root/01/pcdNNNN*``)."""
    folder = root / "cornell3" / "01"
    folder.mkdir(parents=True)
    for stem in STEMS:
        for path in (EMBEDDED_CORNELL / "01").glob(f"{stem}*"):
            shutil.copy(path, folder / path.name)
    return folder.parent


def test_garbage_in_the_only_validation_image_warns_naming_the_split(tmp_path, capsys):
    src, out = three_image_folder(tmp_path), tmp_path / "shards"
    assert cornell_cli.main(["--data", str(src), "--out", str(out), *ARGS]) == 0
    assert "warning:" not in capsys.readouterr().err
    (val_id,) = json.loads((out / "val" / "manifest.json").read_text())["source_ids"]
    labels = src / "01" / f"{val_id.rsplit('/', 1)[-1]}cpos.txt"
    lines = labels.read_text().splitlines()
    labels.write_text("\n".join(["garbage here", *lines[1:]]) + "\n")

    # the old spelling --src is an alias of --data
    assert cornell_cli.main(["--src", str(src), "--out", str(out), *ARGS]) == 0
    captured = capsys.readouterr()
    assert "val: 0 samples" in captured.out  # the report, as before
    (warning,) = [line for line in captured.err.splitlines() if line.startswith("warning:")]
    assert str(out / "val") in warning and "0 samples" in warning
    assert "malformed_label 1" in warning and "--strict" in warning
    # the training split is untouched and not warned about
    assert json.loads((out / "train" / "manifest.json").read_text())["num_samples"] == 2

    # --strict turns the skip into one error line naming the file and line
    assert cornell_cli.main(["--data", str(src), "--out", str(tmp_path / "s"), "--strict",
                             *ARGS]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{labels}:1" in err


@pytest.mark.parametrize("flags,named", [
    (["--size", "0"], "--size"), (["--rotations", "0"], "--rotations"),
    (["--val-rotations", "-1"], "--val-rotations"), (["--shard-size", "0"], "--shard-size"),
    (["--workers", "0"], "--workers"), (["--folds", "1", "--fold", "0"], "--folds"),
    (["--fold", "5"], "--fold 5"), (["--val-fraction", "1.5"], "--val-fraction"),
    (["--val-fraction", "nan"], "--val-fraction")])
def test_a_bad_count_or_fraction_is_one_error_naming_the_flag(tmp_path, capsys, flags, named):
    """Each once raised a traceback (ValueError, cv2.error) or, --workers 0, ran anyway."""
    out = tmp_path / "shards"
    args = ["--data", str(EMBEDDED_CORNELL), "--out", str(out), "--quiet", *flags]
    try:
        code = cornell_cli.main(args)
    except SystemExit as stop:  # argparse's usage error
        code = stop.code
    assert code == 2
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if "error:" in ln]
    assert named in line and "Traceback" not in err
    assert not out.exists()
