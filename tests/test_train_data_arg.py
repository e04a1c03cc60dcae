"""``experiments.train --data DIR``: shards from data_prep, or a raw dataset folder (prepared
into the workdir on first use), or one ``error:`` line that says to run data_prep."""

import json
import shutil
from pathlib import Path

from experiments import train
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

VMRD = Path(__file__).parent / "fixtures" / "vmrd"  # a small VMRD-layout folder


def printed_data(capsys, argv) -> dict:
    assert train.main([*argv, "--print-config"]) == 0
    return json.loads(capsys.readouterr().out)["data"]


def test_a_raw_cornell_folder_becomes_the_data_source(tmp_path, capsys):
    raw = tmp_path / "my_cornell"
    shutil.copytree(EMBEDDED_CORNELL / "01", raw / "01")
    data = printed_data(capsys, ["--data", str(raw)])
    assert data["source"] == str(raw) and data["shards"] is None
    assert data["split"] == "image"  # Cornell keeps the recipe's split


def test_shards_from_data_prep_are_taken_as_shards(tmp_path, capsys):
    (tmp_path / "shards" / "train").mkdir(parents=True)
    (tmp_path / "shards" / "val").mkdir()
    data = printed_data(capsys, ["--data", str(tmp_path / "shards")])
    assert data["shards"] == str(tmp_path / "shards") and data["source"] is None


def test_a_vmrd_folder_takes_its_official_split_unless_told(capsys):
    data = printed_data(capsys, ["--data", str(VMRD)])
    assert data["source"] == str(VMRD) and data["split"] == "official"
    assert printed_data(capsys, ["--data", str(VMRD), "--set", "data.split=scene"])[
        "split"] == "scene"


def test_a_folder_of_neither_kind_is_one_error_line_naming_data_prep(tmp_path, capsys):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "cat.png").write_bytes(b"")
    assert train.main(["--data", str(tmp_path / "photos"), "--print-config"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert str(tmp_path / "photos") in err[0] and "python -m data_prep.cornell" in err[0]


def test_a_missing_folder_is_one_error_line_saying_there_is_no_such_folder(tmp_path, capsys):
    """Not "a shard set is missing": the folder itself is not there (said before anything
    else runs, --print-config included)."""
    capsys.readouterr()
    assert train.main(["--data", str(tmp_path / "nodir"), "--print-config"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path / 'nodir'}: no such folder (--data takes shards from "
                   "data_prep or a raw Cornell, VMRD or Jacquard folder)"]
