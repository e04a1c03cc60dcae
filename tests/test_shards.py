"""Shard writer/reader: round trip, atomicity under SIGKILL, resume, checksum and shape errors."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import geometry
from graspformer_jax.data import shards, transforms
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers import cornell

REPO = Path(__file__).resolve().parent.parent
SMALL = dict(size=64, rotations=3, val_fraction=0.25, seed=0, shard_size=7, progress=False)


def _arrays(directory: Path) -> dict:
    s = shards.ShardSet(directory)
    return {f"{k}/{name}": np.array(a) for k, arrays in enumerate(s.arrays)
            for name, a in arrays.items()}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    report = prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    return out, report


def test_round_trip_matches_transform(clean):
    out, report = clean
    assert report["train_images"] == 15 and report["val_images"] == 5
    train = shards.ShardSet(out / "train")
    assert train.num_samples == 15 * 3 == report["splits"]["train"]["num_samples"]
    assert len(train.shards) == 7  # ceil(45 / 7)
    assert [s["count"] for s in train.shards] == [7] * 6 + [3]
    val = shards.ShardSet(out / "val")
    assert val.num_samples == 5
    assert set(val.arrays[0]["rotation"].tolist()) == {0.0}
    # sample 4 = second rotation (120 deg) of the second training image
    src = train.source_id(4)
    stem = cornell.EMBEDDED_CORNELL / "01" / src.split("/")[-1]
    sample = cornell.read_cornell_sample(stem)
    expected = transforms.transform_sample(sample, cornell.CORNELL_CROP, 64, 120.0)
    np.testing.assert_array_equal(train.field(4, "image"), expected.image)
    np.testing.assert_allclose(train.field(4, "grasps"), expected.grasps, atol=1e-4)
    assert train.field(4, "rotation") == 120.0
    assert train.field(4, "crop").tolist() == list(cornell.CORNELL_CROP)
    assert train.has_negatives and len(expected.negatives) > 0  # cneg.txt, moved the same way
    np.testing.assert_allclose(train.field(4, "negatives"), expected.negatives, atol=1e-4)
    np.testing.assert_allclose(  # and those are the reader's rectangles under the sample's map
        expected.negatives, geometry.transform_grasps(
            sample.negatives, transforms.sample_matrix(cornell.CORNELL_CROP, 64, 120.0)),
        atol=1e-9)
    batch = train.gather([4, 0, 44])
    assert "negatives" not in batch  # only on request
    assert batch["grasps"].shape == (3, train.max_grasps, 5)
    assert batch["count"][0] == len(expected.grasps)
    assert not batch["grasps"][0, batch["count"][0]:].any()


def test_rerun_is_up_to_date(clean, tmp_path):
    out, _ = clean
    before = (out / "train" / "manifest.json").read_text()
    again = prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    assert again["splits"]["train"]["up_to_date"] and again["splits"]["val"]["up_to_date"]
    assert (out / "train" / "manifest.json").read_text() == before


def test_changed_config_rebuilds(clean, tmp_path):
    out = tmp_path / "s"
    prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    report = prepare_cornell(cornell.EMBEDDED_CORNELL, out, **{**SMALL, "rotations": 2})
    assert not report["splits"]["train"]["up_to_date"]
    assert shards.ShardSet(out / "train").num_samples == 30
    assert not list((out / "train").glob("shard-00007*"))  # the old 7th shard is gone


KILLER = textwrap.dedent("""
    import os, signal, sys
    from graspformer_jax.data import shards
    from graspformer_jax.data.readers import cornell
    from graspformer_jax.data.prepare import prepare_cornell
    target, where = int(sys.argv[2]), sys.argv[3]
    calls = [0]
    def killing(real):
        def wrapper(*args, **kwargs):
            calls[0] += 1
            if calls[0] == target:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*args, **kwargs)
        return wrapper
    if where == "save":
        shards.atomic_save_npy = killing(shards.atomic_save_npy)
    else:
        os.replace = killing(os.replace)
    prepare_cornell(cornell.EMBEDDED_CORNELL, sys.argv[1], size=64, rotations=3,
                    val_fraction=0.25, seed=0, shard_size=7, progress=False)
""")


@pytest.mark.parametrize("target,where", [(25, "save"), (13, "replace")])
def test_sigkill_mid_write_then_resume(clean, tmp_path, target, where):
    """Killed in the middle of shard 2 (10 files a shard), the set must not look complete, and
    a re-run must resume after the complete shards and give the clean run's content."""
    out = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(out), str(target), where],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not (out / "train" / "manifest.json").exists()
    with pytest.raises(shards.ShardError, match="no manifest.json"):
        shards.ShardSet(out / "train")
    if where == "replace":
        assert list((out / "train").glob(".*.tmp-*")), "the kill should leave a temporary file"
    report = prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    assert report["splits"]["train"]["resumed_shards"] == (2 if where == "save" else 1)
    assert not list((out / "train").glob(".*.tmp-*"))
    clean_out, clean_report = clean
    a, b = _arrays(out / "train"), _arrays(clean_out / "train")
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    for split in ("train", "val"):
        for key in ("samples_written", "grasps_written", "reader"):
            assert report["splits"][split][key] == clean_report["splits"][split][key], key
    m1 = json.loads((out / "train" / "manifest.json").read_text())
    m2 = json.loads((clean_out / "train" / "manifest.json").read_text())
    assert m1["shards"] == m2["shards"] and m1["source_ids"] == m2["source_ids"]


def test_checksum_and_shape_errors(clean, tmp_path):
    out = tmp_path / "c"
    prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    for case in ("sha", "shape", "missing"):
        shutil.copytree(out, tmp_path / case)
    train = tmp_path / "sha" / "train"
    victim = train / "shard-00001.image.npy"
    data = bytearray(victim.read_bytes())
    data[-10] ^= 0xFF
    victim.write_bytes(bytes(data))
    with pytest.raises(shards.ShardError, match=r"shard-00001\.image\.npy: sha256"):
        shards.ShardSet(train)
    shards.ShardSet(train, verify=False)  # opening without verification still works
    train = tmp_path / "shape" / "train"
    np.save(train / "shard-00002.count.npy", np.zeros(5, np.int32))
    with pytest.raises(shards.ShardError, match=r"shard-00002\.count\.npy: shape \[5\]"):
        shards.ShardSet(train, verify=False)
    train = tmp_path / "missing" / "train"
    os.remove(train / "shard-00003.grasps.npy")
    with pytest.raises(shards.ShardError, match=r"shard-00003\.grasps\.npy: listed .* missing"):
        shards.ShardSet(train, verify=False)
    # a re-run repairs a broken set: the bad shard fails its check and is rewritten
    for case in ("sha", "shape", "missing"):
        report = prepare_cornell(cornell.EMBEDDED_CORNELL, tmp_path / case, **SMALL)
        assert not report["splits"]["train"]["up_to_date"]
        a, b = _arrays(tmp_path / case / "train"), _arrays(out / "train")
        assert all(np.array_equal(a[k], b[k]) for k in b)


def test_manifest_records_format_and_checksums(clean):
    out, _ = clean
    m = json.loads((out / "train" / "manifest.json").read_text())
    assert m["format"] == shards.FORMAT and m["format_version"] == shards.FORMAT_VERSION
    assert m["split"] == "train" and m["config"]["size"] == 64
    assert m["config"]["crop"] == list(cornell.CORNELL_CROP)
    assert len(m["source_ids"]) == 15 and m["source_ids"][0].startswith("cornell/01/pcd")
    info = m["shards"][0]["files"]["image"]
    assert info["shape"] == [7, 64, 64, 3]
    assert info["sha256"] == shards._sha256(out / "train" / info["file"])


def test_lazy_verification_and_source_ids(clean, tmp_path):
    out, _ = clean
    shutil.copytree(out, tmp_path / "lazy")
    train = tmp_path / "lazy" / "train"
    victim = train / "shard-00004.grasps.npy"
    data = bytearray(victim.read_bytes())
    data[-1] ^= 0x01
    victim.write_bytes(bytes(data))
    s = shards.ShardSet(train, verify="lazy")  # opens without hashing
    s.gather([0, 1, 10])  # shards 0 and 1 are intact
    with pytest.raises(shards.ShardError, match=r"shard-00004\.grasps\.npy: sha256"):
        s.gather([29])  # shard 4 holds samples 28..34
    ids = shards.ShardSet(out / "train").all_source_ids()
    assert len(ids) == 45 and ids[4] == shards.ShardSet(out / "train").source_id(4)
    assert ids[:3] == [ids[0]] * 3  # the 3 rotations of one image are consecutive


def test_second_writer_waits_for_the_first(clean, tmp_path):
    import threading

    from graspformer_jax.data.readers.cornell import read_cornell_sample

    stem = cornell.EMBEDDED_CORNELL / "01" / "pcd0103"
    t = transforms.transform_sample(read_cornell_sample(stem), cornell.CORNELL_CROP, 32)
    kwargs = dict(config={"size": 32}, source_ids=["cornell/01/pcd0103"], split="train")
    first = shards.ShardWriter(tmp_path, **kwargs)
    first.add(t, 0, 0)
    seen = {}
    waiter = threading.Thread(
        target=lambda: seen.setdefault("complete", shards.ShardWriter(tmp_path, **kwargs).complete))
    waiter.start()
    waiter.join(timeout=0.5)
    assert waiter.is_alive()  # blocked on the directory lock while the first one writes
    first.finish()
    waiter.join(timeout=10)
    assert seen == {"complete": True}


def test_stored_parameters_map_back_to_source_pixels(clean):
    out, _ = clean
    train = shards.ShardSet(out / "train")
    for i in (0, 4, 44):
        stem = cornell.EMBEDDED_CORNELL / "01" / train.source_id(i).split("/")[-1]
        original = cornell.read_cornell_sample(stem).grasps
        back = transforms.to_original(train.field(i, "grasps"), train.field(i, "crop"), 64,
                                      float(train.field(i, "rotation")))
        assert back.shape == original.shape  # no grasp was dropped on these samples
        np.testing.assert_allclose(back[:, :4], original[:, :4], atol=2e-3)
        assert np.all(geometry.angle_difference(back[:, 4], original[:, 4]) < 1e-4)


def test_a_failed_shard_write_is_raised_and_leaves_the_set_incomplete(clean, tmp_path,
                                                                      monkeypatch):
    """The shards are written by a background thread: a write that fails there (a full disk)
    is raised to the caller, the set gets no manifest, and a re-run resumes after the shards
    that were complete and gives the clean run's content."""
    real, calls = shards.atomic_save_npy, [0]

    def failing(path, array):
        calls[0] += 1
        if calls[0] == 25:  # in the third shard (10 files a shard)
            raise OSError(28, "No space left on device", str(path))
        return real(path, array)

    monkeypatch.setattr(shards, "atomic_save_npy", failing)
    out = tmp_path / "full"
    with pytest.raises(OSError, match="No space left on device"):
        prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    assert not (out / "train" / "manifest.json").exists()
    assert sorted(p.name for p in (out / "train").glob("shard-*.json")) == [
        "shard-00000.json", "shard-00001.json"]
    monkeypatch.setattr(shards, "atomic_save_npy", real)
    report = prepare_cornell(cornell.EMBEDDED_CORNELL, out, **SMALL)
    assert report["splits"]["train"]["resumed_shards"] == 2
    a, b = _arrays(out / "train"), _arrays(clean[0] / "train")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_recorded_checksums_are_those_of_the_files(clean):
    """The sha256 in each shard record (hashed from the bytes written, not read back) is the
    file's."""
    out, _ = clean
    for record in json.loads((out / "train" / "manifest.json").read_text())["shards"]:
        for info in record["files"].values():
            path = out / "train" / info["file"]
            assert info["bytes"] == path.stat().st_size
            assert info["sha256"] == shards._sha256(path), info["file"]
