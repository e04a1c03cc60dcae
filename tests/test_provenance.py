"""What a run records about its data and what inference tools say they used: the trainer takes
the image size from the shards (and config.json records it), every checkpoint holds the
training images' source ids and sizes, and ``open_for_inference`` says which step (latest by
default, or best; EMA or raw) it loaded. Tiny model (swin_test) on 64 px shards."""

import json

import pytest

from graspformer_jax import configs as C
from graspformer_jax.data import sources
from graspformer_jax.data.prepare import prepare_cornell
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.shards import ShardSet
from graspformer_jax.inference.live import open_predictor
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training import loop

TINY = ["model=swin_test", "data.batch_size=4", "data.eval_batch_size=4", "loop.steps=2",
        "loop.tensorboard=false", "optim.warmup_steps=1"]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards64")
    prepare_cornell(EMBEDDED_CORNELL, out, size=64, rotations=1, progress=False)
    return out


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, shards):
    """A set-up run over 64 px shards with a config that says 160 px, one checkpoint saved."""
    work = tmp_path_factory.mktemp("run") / "w"
    cfg = C.build_config("default", [*TINY, "data.image_size=160", f"data.shards={shards}"])
    lines = []
    run = loop.setup(cfg, work, log=lines.append)
    try:
        loop.save_checkpoint(run, None)
    finally:
        run.close()
    return work, cfg, lines, run.cfg


def test_trainer_takes_the_image_size_of_the_shards_and_says_so(workdir):
    work, cfg, lines, fitted = workdir
    assert fitted.data.image_size == 64
    said = [t for t in lines if "64 px" in t]
    assert said == [f"data: the shards in {cfg.data.shards} hold 64 px images: training at "
                    "64 px (data.image_size was 160; config.json records 64)"]
    assert C.load_config(work / "config.json").data.image_size == 64
    # resuming with the same (160 px) arguments is not a config mismatch
    run = loop.setup(cfg, work, resume=True, log=lambda t: None)
    run.close()
    assert run.step == 0 and run.cfg.data.image_size == 64


def test_train_and_val_shards_of_different_sizes_are_refused(shards, tmp_path):
    mixed = tmp_path / "mixed"
    prepare_cornell(EMBEDDED_CORNELL, tmp_path / "s96", size=96, rotations=1, progress=False)
    mixed.mkdir()
    (mixed / "train").symlink_to(shards / "train")
    (mixed / "val").symlink_to(tmp_path / "s96" / "val")
    cfg = C.build_config("default", [*TINY, f"data.shards={mixed}"])
    with pytest.raises(C.ConfigError, match="train images are 64 px, val images 96 px"):
        sources.fit_image_size(cfg.data, mixed, print)


def test_checkpoint_records_the_training_images_and_its_origin(workdir, shards):
    work = workdir[0]
    found = ck.open_for_inference(work)
    train = ShardSet(shards / "train", verify=False)
    assert found.train_data["source_ids"] == sorted(set(train.all_source_ids()))
    assert found.train_data["source_sizes"] == {"640x480": 16}
    assert found.origin == {"step": 0, "which": "latest", "params": "raw",
                            "checkpoint": str(work / "checkpoints" / "0")}
    assert ck.open_for_inference(work / "checkpoints" / "0").origin["which"] == "step folder"
    assert ck.open_for_inference(work, which="best").origin["which"] == "best"
    manifest = json.loads((shards / "train" / "manifest.json").read_text())
    assert manifest["report"]["source_sizes"] == {"640x480": 16}


def test_open_predictor_defaults_to_the_latest_step(workdir):
    pred = open_predictor(workdir[0])
    assert pred.origin["which"] == "latest" and pred.origin["step"] == 0
    assert pred.train_data["source_sizes"] == {"640x480": 16}
