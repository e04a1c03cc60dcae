"""Cornell reader: the embedded data, NaN rectangles, malformed files, object maps."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers import cornell
from graspformer_jax.data.readers.sample import DataError, ReadReport

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "cornell_sample"
EMBEDDED_IDS = ["0103", "0105", "0110", "0111", "0119", "0120", "0122", "0123", "0127", "0128",
                "0129", "0130", "0133", "0135", "0137", "0138", "0166", "0168", "0181", "0182"]


@pytest.fixture
def folder(tmp_path):
    """A copy of three embedded samples in Cornell layout."""
    root = tmp_path / "cornell"
    (root / "01").mkdir(parents=True)
    for i in ("0103", "0105", "0110"):
        for suffix in ("r.png", "cpos.txt", "cneg.txt"):
            shutil.copy(cornell.EMBEDDED_CORNELL / "01" / f"pcd{i}{suffix}", root / "01")
    return root


def test_embedded_data_is_packaged():
    stems = cornell.find_cornell_stems(cornell.EMBEDDED_CORNELL)
    assert [s.name[3:] for s in stems] == EMBEDDED_IDS
    objects = cornell.load_object_map(cornell.EMBEDDED_CORNELL_OBJECTS)
    assert len(objects) == 70 and all(i in objects for i in EMBEDDED_IDS)
    assert len({objects[i] for i in EMBEDDED_IDS}) == 10  # 10 objects, 2 images each
    if SHARED.is_dir():  # byte-for-byte copies of the shared sample
        for i in EMBEDDED_IDS[:3]:
            for suffix in ("r.png", "cpos.txt"):
                a = (cornell.EMBEDDED_CORNELL / "01" / f"pcd{i}{suffix}").read_bytes()
                assert a == (SHARED / "01" / f"pcd{i}{suffix}").read_bytes()


def test_read_sample_by_hand():
    stem = cornell.EMBEDDED_CORNELL / "01" / "pcd0103"
    lines = (stem.parent / "pcd0103cpos.txt").read_text().split()
    p = np.array(lines[:8], float).reshape(4, 2)
    s = cornell.read_cornell_sample(stem)
    assert s.source_id == "cornell/01/pcd0103" and s.image.shape == (480, 640, 3)
    assert len(s.grasps) == len(lines) // 8 and (s.classes == 0).all()
    expected_w = np.hypot(*(p[1] - p[0]))
    expected_h = np.hypot(*(p[2] - p[1]))
    expected_theta = np.arctan2(-(p[1, 1] - p[0, 1]), p[1, 0] - p[0, 0])
    expected_theta = (expected_theta + np.pi / 2) % np.pi - np.pi / 2
    np.testing.assert_allclose(s.grasps[0], [*p.mean(0), expected_w, expected_h, expected_theta])
    assert s.negatives is not None and len(s.negatives) > 0
    bgr = cv2.imread(str(stem.parent / "pcd0103r.png"))
    np.testing.assert_array_equal(s.image, bgr[:, :, ::-1])  # RGB


def test_nan_rectangles_skipped_and_counted(folder):
    path = folder / "01" / "pcd0105cpos.txt"
    lines = path.read_text().splitlines()
    n = len(lines) // 4
    lines[5] = "NaN NaN"
    path.write_text("\n".join(lines) + "\n")
    report = ReadReport()
    s = cornell.read_cornell_sample(folder / "01" / "pcd0105", report=report)
    assert len(s.grasps) == n - 1
    assert report.skipped_rectangles == {"nan_corner": 1}
    assert "pcd0105cpos.txt:5-8: rectangle 1 has a NaN corner" in report.messages[0]
    with pytest.raises(DataError, match=r"pcd0105cpos\.txt:5-8: rectangle 1 has a NaN"):
        cornell.read_cornell_sample(folder / "01" / "pcd0105", strict=True)


@pytest.mark.parametrize("text,match,strict_match", [
    ("1 2\n3 4\n5 6\n", r"3 point lines, not a multiple of 4", None),
    ("1 2\n3 x\n5 6\n7 8\n", r"pcd0103cpos\.txt:2: non-numeric", None),
    ("1 2 3\n", r"pcd0103cpos\.txt:1: expected 2 numbers", None),
    ("nan 1\n2 3\n4 5\n6 7\n", r"no valid positive grasp", r"cpos\.txt:1-4: .* NaN corner"),
    ("", r"no valid positive grasp", None),
])
def test_malformed_label_files(folder, text, match, strict_match):
    (folder / "01" / "pcd0103cpos.txt").write_text(text)
    with pytest.raises(DataError, match=match):
        cornell.read_cornell_sample(folder / "01" / "pcd0103")
    report = ReadReport()
    kept = list(cornell.iter_cornell(folder, report=report))
    assert [s.source_id for s in kept] == ["cornell/01/pcd0105", "cornell/01/pcd0110"]
    assert report.images_read == 3 and sum(report.skipped_images.values()) == 1
    assert "pcd0103cpos.txt" in report.messages[-1]
    with pytest.raises(DataError, match=strict_match or match):
        list(cornell.iter_cornell(folder, strict=True))


def test_missing_and_corrupt_image(folder):
    (folder / "01" / "pcd0103r.png").unlink()
    with pytest.raises(DataError, match=r"pcd0103r\.png: image file is missing"):
        cornell.read_cornell_sample(folder / "01" / "pcd0103")
    (folder / "01" / "pcd0105r.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(DataError, match=r"pcd0105r\.png: image cannot be decoded"):
        cornell.read_cornell_sample(folder / "01" / "pcd0105")
    report = ReadReport()
    assert len(list(cornell.iter_cornell(folder, report=report))) == 1
    assert report.skipped_images == {"missing_image": 1, "corrupt_image": 1}


def test_prepare_reports_skips(folder, tmp_path):
    (folder / "01" / "pcd0103r.png").write_bytes(b"junk")
    report = prepare_cornell(folder, tmp_path / "out", size=32, rotations=2, val_fraction=0,
                             progress=False)
    train = report["splits"]["train"]
    assert report["splits"]["val"] is None
    assert train["reader"]["skipped_images"] == {"corrupt_image": 1}
    assert train["num_samples"] == 4
    with pytest.raises(DataError, match="pcd0103r.png"):
        prepare_cornell(folder, tmp_path / "strict", size=32, rotations=2, val_fraction=0,
                        strict=True, progress=False)


def test_object_map_formats(tmp_path):
    path = tmp_path / "map.txt"
    path.write_text("# comment\npcd0100 7\n101, 7\n0102 8 extra columns\n\n")
    assert cornell.load_object_map(path) == {"0100": "7", "0101": "7", "0102": "8"}
    path.write_text("0100\n")
    with pytest.raises(DataError, match=r"map\.txt:1"):
        cornell.load_object_map(path)


def test_object_split_keeps_objects_apart(tmp_path):
    report = prepare_cornell(cornell.EMBEDDED_CORNELL, tmp_path, size=32, rotations=1,
                             split="object", val_fraction=0.2, progress=False)
    assert report["config"]["object_ids"].startswith("objects.txt sha256:")
    objects = cornell.load_object_map(cornell.EMBEDDED_CORNELL_OBJECTS)
    from graspformer_jax.data.shards import ShardSet
    ids = {name: {objects[s.split("pcd")[1]] for s in ShardSet(tmp_path / name).source_ids}
           for name in ("train", "val")}
    assert ids["val"] and not ids["train"] & ids["val"]
    assert report["val_images"] == 4  # 2 of the 10 two-image objects


def test_cli_writes_and_reports(tmp_path, capsys):
    from data_prep import cornell as cli

    code = cli.main(["--src", str(cornell.EMBEDDED_CORNELL), "--out", str(tmp_path / "o"),
                     "--size", "32", "--rotations", "2", "--crop", "140,60,360",
                     "--report-json", str(tmp_path / "r.json")])
    captured = capsys.readouterr()
    out = captured.out
    assert code == 0
    assert "cornell train: 16/16 (100%)" in captured.err and "img/s" in captured.err
    assert "ETA" in captured.err
    assert "train: 32 samples" in out and "val: 4 samples" in out and "images read 16" in out
    assert (tmp_path / "r.json").exists()
    assert cli.main(["--src", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1  # one line, no traceback
    assert "Cornell source folder does not exist" in err


@pytest.mark.filterwarnings("error")  # a NumPy overflow warning would fail the test
def test_cli_skips_absurd_coordinates_without_overflow(folder, tmp_path, capsys):
    """Corners at +-1e308 (finite, but their squares overflow): reported as skipped."""
    from data_prep import cornell as cli

    with open(folder / "01" / "pcd0103cpos.txt", "a") as f:
        f.write("1e308 1e308\n-1e308 1e308\n-1e308 -1e308\n1e308 -1e308\n")
    code = cli.main(["--src", str(folder), "--out", str(tmp_path / "o"), "--size", "32",
                     "--rotations", "1", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0
    assert "rectangles skipped: {'out_of_range': 1}" in out
    assert "pcd0103cpos.txt:17-20: rectangle 4 has a coordinate beyond +-1e+06 px, skipped" in out


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared Cornell sample not present")
def test_optional_depth():
    s = cornell.read_cornell_sample(SHARED / "01" / "pcd0100", with_depth=True)
    assert s.depth.shape == (480, 640) and s.depth.dtype == np.float32
    assert 0.02 < s.depth.min() < 0.05 and 2.0 < s.depth.max() < 2.1  # SOURCES.md: 0.03-2.04
    assert cornell.read_cornell_sample(SHARED / "01" / "pcd0100").depth is None
