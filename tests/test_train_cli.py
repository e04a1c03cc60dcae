"""``python -m experiments.train``: argument handling, its one-line errors as a subprocess, and a
run without validation. (The no-argument quick start in a fresh directory is in
``tests/test_end_to_end.py``.)"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from tiny import TINY_ONE_ROTATION, as_set_args

from experiments import train as T
from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL

REPO = Path(__file__).resolve().parents[1]


def _cli(args, cwd, timeout=900):
    """``python -m experiments.train ARGS`` in ``cwd``."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "experiments.train", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_print_config_applies_recipe_sets_and_flags(tmp_path, capsys):
    (tmp_path / "d" / "train").mkdir(parents=True)  # shards from data_prep
    shards = str(tmp_path / "d")
    assert T.main(["--recipe", "paper", "--set", "optim.lr=0.01", "--data", shards,
                   "--init-from", "/w", "--print-config"]) == 0
    text = capsys.readouterr().out
    body = json.loads(text[text.index("{"):])
    assert body["recipe"] == "paper" and body["optim"]["lr"] == 0.01
    assert body["data"]["shards"] == shards and body["init_from"] == "/w"
    assert body["model"]["encoder"]["embed_dim"] == 96  # swin_t


def test_bad_set_is_a_clear_error(capsys):
    assert T.main(["--set", "optim.lrr=1"]) == 2
    err = capsys.readouterr().err
    assert "unknown config key 'optim.lrr' (did you mean optim.lr?)" in err
    assert T.main(["--recipe", "nope"]) == 2
    assert "unknown recipe 'nope'" in capsys.readouterr().err


def test_list_keys(capsys):
    assert T.main(["--list-keys"]) == 0
    keys = capsys.readouterr().out.split()
    assert keys == C.valid_keys(C.TrainConfig)
    for key in ("model.dtype", "loop.microbatches", "loop.fsdp"):
        assert key in keys


def _error_line_over(shards, tmp_path) -> str:
    """Train the test model over ``shards``: it must exit 2 with one ``error:`` line on stderr
    and no traceback; returns that line."""
    run = _cli(["--data", str(shards), "--workdir", str(tmp_path / "w"),
                "--set", "model=swin_test", "--set", "data.image_size=64"], cwd=tmp_path,
               timeout=300)
    assert run.returncode == 2, run.stdout[-2000:] + run.stderr[-2000:]
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    return lines[0]


def test_corrupt_shard_is_one_error_line(tmp_path):
    """A shard whose bytes changed after data_prep: one ``error:`` line naming the file, exit 2,
    no traceback (the run stops before anything compiles)."""
    shards = tmp_path / "shards"
    prepare_cornell(EMBEDDED_CORNELL, shards, size=64, rotations=1, progress=False)
    image_file = shards / "train" / "shard-00000.image.npy"
    data = bytearray(image_file.read_bytes())
    data[-100:] = bytes(100)  # zero the tail: same size, other content
    image_file.write_bytes(bytes(data))
    line = _error_line_over(shards, tmp_path)
    assert line == (f"error: {image_file}: sha256 differs from the manifest (corrupt or "
                        "modified file); rebuild the shard set")


def test_expected_errors_share_one_base_and_exit_code():
    """Every expected error is a GraspformerError (exit 2), a diverged run exits 3; others are
    bugs and keep their traceback."""
    from graspformer_jax.cli import command
    from graspformer_jax.data.readers.sample import DataError
    from graspformer_jax.data.shards import ShardError
    from graspformer_jax.errors import GraspformerError
    from graspformer_jax.evaluation.report import SourceError
    from graspformer_jax.inference.predictor import InferenceError
    from graspformer_jax.models.import_weights import WeightImportError
    from graspformer_jax.training.checkpoints import CheckpointError
    from graspformer_jax.training.loop import TrainingDiverged

    for cls in (C.ConfigError, DataError, ShardError, CheckpointError, InferenceError,
                WeightImportError, SourceError):
        assert issubclass(cls, GraspformerError) and cls.exit_code == 2, cls
    assert TrainingDiverged.exit_code == 3

    def fails(error):
        @command
        def main(argv=None):
            raise error
        return main

    assert fails(ShardError("x: corrupt"))() == 2
    assert fails(TrainingDiverged("nan"))() == 3
    with pytest.raises(ZeroDivisionError):
        fails(ZeroDivisionError("a bug"))()


def test_resume_without_arguments_uses_the_saved_config(tmp_path):
    cfg = C.build_config("default", ["loop.steps=5", "optim.lr=0.01"])
    C.save_config(cfg, tmp_path / "config.json")
    args = T.build_parser().parse_args(["--workdir", str(tmp_path), "--resume"])
    got, workdir = T.resolve_config(args)
    assert got == cfg and workdir == tmp_path
    args = T.build_parser().parse_args(["--workdir", str(tmp_path), "--resume", "--set",
                                        "loop.steps=6"])
    got = T.resolve_config(args)[0]  # the --set values go on top of the saved config
    assert got.loop.steps == 6 and got.optim.lr == 0.01  # (loop.train then needs --extend)


def test_extend_needs_resume(capsys):
    with pytest.raises(SystemExit) as exit_:
        T.main(["--extend", "--set", "loop.steps=10"])
    assert exit_.value.code == 2
    assert "--extend continues a run: pass it with --resume" in capsys.readouterr().err


def test_training_without_validation_is_said_and_keeps_final_parameters(tmp_path, capsys):
    """``data.val_fraction=0``: every image trains, no validation runs (said at start and in
    the summary), ``result.json`` has no accuracy, and the final checkpoint is written."""
    assert T.main(["--workdir", str(tmp_path / "w"), *as_set_args(TINY_ONE_ROTATION),
                   "--set", "data.val_fraction=0"]) == 0
    out = capsys.readouterr().out
    assert "validation: none (data.val_fraction=0)" in out
    assert "val step" not in out
    assert re.search(r"^done: 10 steps .*; no validation; checkpoint ", out, re.M)
    assert "20 train / 0 val samples" in out  # all 20 embedded images, one rotation
    result = json.loads((tmp_path / "w" / "result.json").read_text())
    assert result["val_accuracy"] is None and result["steps"] == 10
    assert (tmp_path / "w" / "checkpoints" / "10").is_dir()


def test_empty_validation_split_is_one_error_line(tmp_path):
    """Shards whose validation split lost every image (its labels were all skipped): one
    ``error:`` line that names the split and both ways out, before anything compiles."""
    shards = tmp_path / "shards"
    prepare_cornell(EMBEDDED_CORNELL, shards, size=64, rotations=1, val_fraction=0.0,
                    progress=False)
    line = _error_line_over(shards, tmp_path)
    assert line.startswith(f"error: {shards / 'val'}: the validation split is missing")
    assert "data.val_fraction=0" in line


def test_every_config_value_the_ranges_accept_trains(tmp_path, capsys):
    """The probes (0, -1, NaN, 1e12) that the config accepts in some numeric field, all set
    at once on the tiny run (one run per accepted value of a key): each run trains to the end
    (exit 0) and says nothing of a traceback. tests/test_config.py checks the refused ones."""
    from config_probes import accepted_probes

    accepted = accepted_probes()
    assert accepted, "no probe is accepted anywhere: the run below would test nothing"
    runs = max(len(v) for v in accepted.values())
    for r in range(runs):
        sets = [f"{key}={texts[min(r, len(texts) - 1)]}" for key, texts in accepted.items()]
        capsys.readouterr()
        code = T.main(["--workdir", str(tmp_path / f"w{r}"),
                       *as_set_args((*TINY_ONE_ROTATION, *sets, "loop.steps=2"))])
        captured = capsys.readouterr()
        assert code == 0, f"{sets}\n{captured.err[-3000:]}"
        assert "Traceback" not in captured.err and "done: 2 steps" in captured.out

