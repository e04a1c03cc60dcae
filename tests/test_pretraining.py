"""Pretraining before a run (``pretrain.*``, studies/pretrain.py): the pretraining run is
the run's own config on the other data; one command trains it and starts the run from its
final encoder; a finished pretraining is reused and one of other settings refused; a
cross-validation's folds share one pretraining made from the recipe, never from a fold."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest
from tiny import TINY_ONE_ROTATION

from graspformer_jax import configs as C
from graspformer_jax.data.readers import cornell
from graspformer_jax.studies import cv
from graspformer_jax.studies import pretrain as pretraining
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training import loop

JACQUARD = (Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
            / "jacquard_sample").resolve()

def test_pretraining_config_is_the_run_on_the_other_data():
    cfg = C.build_config("cornell_jacquard_cpu", ["data.split=object", "data.fold=2",
                                                  "data.shards=prepared/cornell"])
    pre = pretraining.pretraining_config(cfg)
    assert pre.data.source == "../shared/data/jacquard_sample"
    assert pre.data.extra_train == ("../shared/data/jacquard_more",)
    assert pre.data.extra_rotations == 18
    # Its own image-wise monitoring split: none of the run's fold or shard settings.
    assert (pre.data.split, pre.data.fold, pre.data.object_map, pre.data.shards) == (
        "image", None, None, None)
    assert (pre.init_from, pre.pretrain) == (None, C.PretrainConfig())
    assert (pre.model, pre.objective, pre.optim, pre.loop) == (
        cfg.model, cfg.objective, cfg.optim, cfg.loop)
    assert (pre.data.image_size, pre.data.rotations, pre.data.augment, pre.data.batch_size) == (
        cfg.data.image_size, cfg.data.rotations, cfg.data.augment, cfg.data.batch_size)
    assert pretraining.pretraining_config(C.apply_override(cfg, "pretrain.steps=500")
                                          ).loop.steps == 500
    assert pretraining.pretraining_config(C.apply_override(cfg, "init_from=weights")) is None
    assert pretraining.pretraining_config(C.get_recipe("cornell_sample_cpu")) is None
    run, planned_pre = pretraining.planned(cfg, "runs/x")
    assert run.init_from == str(Path("runs/x") / "pretrain") and planned_pre == pre
    assert pretraining.planned(C.get_recipe("default"), "runs/x") == (
        C.get_recipe("default"), None)
    with pytest.raises(C.ConfigError, match="need pretrain.source"):
        C.apply_override(C.get_recipe("default"), "pretrain.steps=3")
    # init_scope=all changes where the run starts, not its pretraining.
    whole = C.apply_override(cfg, "init_scope=all")
    assert pretraining.pretraining_config(whole) == pre
    assert pretraining.planned(whole, "runs/x")[0].init_scope == "all"
    with pytest.raises(C.ConfigError, match="init_scope=all: nothing to start from"):
        pretraining.planned(C.apply_override(C.get_recipe("default"), "init_scope=all"), "r")


def test_one_command_pretrains_then_starts_from_its_final_encoder(tmp_path):
    cfg = C.build_config("default", [*TINY_ONE_ROTATION, f"pretrain.source={JACQUARD}"])
    work, lines = tmp_path / "run", []
    run = loop.setup(pretraining.before_run(cfg, work, lines.append), work, log=lines.append)
    run.close()
    pre_dir = work / "pretrain"
    assert json.loads((pre_dir / "result.json").read_text())["steps"] == 10
    assert any(t.startswith("pretrain done: 10 steps") for t in lines)
    pre_saved = C.load_config(pre_dir / "config.json")
    assert pre_saved.data.source == str(JACQUARD) and pre_saved.pretrain == C.PretrainConfig()
    saved = C.load_config(work / "config.json")
    assert saved.init_from == str(pre_dir) and saved.data.source is None  # its own data
    # The run starts from the pretraining's final encoder, array for array.
    _, pre_params = ck.load_for_inference(pre_dir, which="latest")
    start = jax.device_get(run.state.params)
    for got, want in zip(jax.tree.leaves(start["encoder"]),
                         jax.tree.leaves(pre_params["encoder"]), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert any(t.startswith("init: ") and f"from {pre_dir} (the raw parameters of step 10)" in t
               for t in lines)

    said = []
    pre = pretraining.pretraining_config(cfg)
    assert pretraining.ensure_pretrained(pre, pre_dir, said.append) == pre_dir
    assert said == [f"pretrain: reusing the finished pretraining in {pre_dir}"]
    other = pretraining.pretraining_config(C.apply_override(cfg, "pretrain.steps=3"))
    with pytest.raises(C.ConfigError, match=r"finished pretraining of other settings "
                                            r"\(loop\.steps\); remove it"):
        pretraining.ensure_pretrained(other, pre_dir, said.append)


def test_cv_folds_share_the_recipes_pretraining(tmp_path, monkeypatch):
    plan = cv.make_plan("default", [*TINY_ONE_ROTATION, f"pretrain.source={JACQUARD}"],
                        src=str(cornell.EMBEDDED_CORNELL), n_folds=2)
    ensured, trained = [], []

    class Stop(Exception):
        pass

    def fake_train(cfg, workdir, **_):
        trained.append(cfg)
        raise Stop

    monkeypatch.setattr(pretraining, "ensure_pretrained",
                        lambda pre, directory, log: ensured.append((pre, directory)) or directory)
    monkeypatch.setattr(loop, "train", fake_train)
    for fold in (0, 1):
        with pytest.raises(Stop):
            cv.run_fold(plan, fold, tmp_path, log=lambda t: None)
    pre = pretraining.pretraining_config(C.build_config("default", plan.overrides))
    assert ensured == [(pre, tmp_path / "pretrain")] * 2
    assert pre.data.source == str(JACQUARD) and pre.data.fold is None
    assert [(c.data.fold, c.init_from) for c in trained] == [
        (0, str(tmp_path / "pretrain")), (1, str(tmp_path / "pretrain"))]
    assert not (tmp_path / "pretrain" / cv.LOCK_FILENAME).exists()  # released
