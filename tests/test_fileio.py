"""Atomic writes leave either the old file or the new one, never a partial or temporary file."""

import json
import os

import pytest

from graspformer_jax import fileio


def test_writes_and_replaces(tmp_path):
    p = tmp_path / "sub" / "a.json"
    fileio.atomic_write_json(p, {"x": 1})
    assert json.loads(p.read_text()) == {"x": 1}
    fileio.atomic_write_text(p, "second")
    assert p.read_text() == "second"
    assert oct(os.stat(p).st_mode & 0o777) == oct(0o644)
    assert sorted(os.listdir(p.parent)) == ["a.json"]


def test_failed_write_keeps_old_file_and_no_temp(tmp_path):
    p = tmp_path / "b.json"
    fileio.atomic_write_text(p, "old")
    with pytest.raises(TypeError):
        fileio.atomic_write_json(p, {"bad": object()})  # not JSON-serialisable: fails before
    with pytest.raises(TypeError):
        fileio.atomic_write_bytes(p, "not bytes")  # fails inside the write
    assert p.read_text() == "old"
    assert os.listdir(tmp_path) == ["b.json"]
