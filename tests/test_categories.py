"""Categories are data: the manifest records them, the trainer fits n_classes to them (too few is
an error naming the shard set and the largest id, more is allowed), and the NaN guard's advice
names the likely cause. VMRD fixture (3 hand-labelled images) at 64 px."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graspformer_jax import categories as cat
from graspformer_jax import configs as C
from graspformer_jax.data.prepare import prepare_vmrd
from graspformer_jax.data.readers.vmrd import VMRD_CLASSES
from graspformer_jax.training.divergence import likely_cause

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "fixtures" / "vmrd"


@pytest.fixture(scope="module")
def vmrd_shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("vmrd_shards")
    prepare_vmrd(FIXTURE, out, size=64, rotations=1, progress=False)
    return out


def test_manifest_records_the_category_set(vmrd_shards):
    train = json.loads((vmrd_shards / "train" / "manifest.json").read_text())
    val = json.loads((vmrd_shards / "val" / "manifest.json").read_text())
    assert train["categories"]["count"] == 31 and train["categories"]["names"] == list(VMRD_CLASSES)
    # trainval: box (0), notebook (2), screwdriver (3), remote controller (12), cup (17);
    # test: box, banana (1), badminton (19)
    assert train["categories"]["present"] == [0, 2, 3, 12, 17]
    assert val["categories"]["present"] == [0, 1, 19] and val["categories"]["max_id"] == 19
    assert Path(train["source_root"]) == FIXTURE.absolute()


def test_old_manifest_without_categories_is_read_from_the_shards(vmrd_shards, tmp_path):
    import shutil

    copy = tmp_path / "val"
    shutil.copytree(vmrd_shards / "val", copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    del manifest["categories"]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    rec = cat.manifest_categories(copy)
    assert rec["count"] == 31 and rec["max_id"] == 19 and rec["present"] == [0, 1, 19]


def _cfg(vmrd_shards, *overrides):
    return C.build_config("default", ["model=swin_test", f"data.shards={vmrd_shards}",
                                      *overrides])


def test_unset_n_classes_takes_the_manifest_count(vmrd_shards):
    said = []
    fitted = cat.fit_model_to_data(_cfg(vmrd_shards), vmrd_shards, said.append)
    assert fitted.model.n_classes == 31
    assert "model.n_classes=31 from the shard manifest" in said[0]
    # the resume check sees an unset n_classes as the saved one
    assert cat.resume_view(fitted, _cfg(vmrd_shards)).model.n_classes == 31


def test_too_few_classes_is_an_error_naming_the_set_and_the_largest_id(vmrd_shards):
    with pytest.raises(cat.CategoryError) as err:
        cat.fit_model_to_data(_cfg(vmrd_shards, "model.n_classes=12"), vmrd_shards, print)
    text = str(err.value)
    assert str(vmrd_shards / "val") in text
    assert "category ids up to 19 ('badminton')" in text and "model.n_classes=12" in text
    # 19 is the largest id: 20 classes hold it
    ok = cat.fit_model_to_data(_cfg(vmrd_shards, "model.n_classes=20"), vmrd_shards, print)
    assert ok.model.n_classes == 20


def test_more_classes_than_the_data_is_allowed(vmrd_shards):
    said = []
    cfg = cat.fit_model_to_data(_cfg(vmrd_shards, "model.n_classes=40"), vmrd_shards, said.append)
    assert cfg.model.n_classes == 40
    assert "the extra outputs are never a target" in said[-1]


def test_train_cli_refuses_the_mismatch_at_start_up(vmrd_shards, tmp_path):
    cmd = [sys.executable, "-m", "experiments.train", "--workdir", str(tmp_path / "w"),
           "--data", str(vmrd_shards), "--set", "model=swin_test", "--set", "data.image_size=64",
           "--set", "model.n_classes=5", "--set", "loop.steps=2"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    run = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stdout + run.stderr
    errors = [line for line in run.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "category ids up to 19" in errors[0]
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "w" / "checkpoints").exists()


def _batch(grasps, classes):
    grasps = np.asarray(grasps, np.float32)[None]
    return {"grasps": grasps, "count": np.array([grasps.shape[1]]),
            "classes": np.asarray(classes)[None], "valid": np.array([True]),
            "image": np.zeros((1, 64, 64, 3), np.uint8)}


def test_nan_advice_names_the_likely_cause():
    from graspformer_jax.training.optim import OptimConfig

    good = [[10, 10, 8, 4, 0.0]]
    broken = likely_cause(["loss", "box"], _batch([[10, 10, np.inf, 4, 0.0]], [0]), 1)
    assert "non-finite grasp values" in broken and "data" in broken
    huge = likely_cause(["box"], _batch([[10, 10, 1e6, 4, 0.0]], [0]), 1)
    assert "longer than 4 image sides" in huge
    ids = likely_cause(["class", "loss"], _batch(good, [30]), 1)
    assert "category ids 30..30" in ids and "model.n_classes=1" in ids
    assert "class term" in likely_cause(["class", "loss"], _batch(good, [0]), 31)
    lr = likely_cause(["loss", "box"], _batch(good, [0]), 1, OptimConfig(lr=0.5, clip_norm=None))
    assert "lower optim.lr (now 0.5)" in lr and "Lower" not in ids
