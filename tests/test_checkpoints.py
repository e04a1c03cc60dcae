"""Checkpoints: bit-exact round trip (params, optimiser state, iterator state, meta), retention of
the last N plus the best, and load_for_inference's directory handling and errors."""

import jax
import numpy as np
import pytest

from graspformer_jax import configs as C
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training import checkpoints as ck
from graspformer_jax.training.optim import make_optimizer
from graspformer_jax.training.state import TrainState, init_params

IMAGE = 64


@pytest.fixture(scope="module")
def cfg():
    return C.build_config("default", ["model=swin_test", f"data.image_size={IMAGE}"])


@pytest.fixture(scope="module")
def fresh_state(cfg):
    """A TrainState of the real model's shapes, filled host-side (no init compile)."""
    shapes = ck.abstract_params(cfg.model, IMAGE)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(s.dtype), shapes)
    tx = make_optimizer(cfg.optim, steps_per_epoch=2, total_steps=1000)
    return TrainState(step=np.zeros((), np.int32), params=params, opt_state=tx.init(params))


def _perturbed(state, seed):
    """A state whose every leaf (params and momentum) differs from the fresh one (host-side)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(
        lambda leaf: np.asarray(leaf) + rng.normal(size=leaf.shape).astype(leaf.dtype)
        if leaf.dtype.kind == "f" else np.asarray(leaf) + 7,
        state,
    )


def _assert_trees_equal(a, b):
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _save(directory, state, step, acc, cfg, **kw):
    ckpt = ck.Checkpointer(directory, **kw)
    ckpt.save(step, state, iterator_state={"epoch": 3, "position": np.int64(17),
                                           "order": [4, 1, 2]},
              meta={"config": C.to_dict(cfg), "epoch": 3}, val_accuracy=acc)
    ckpt.wait()
    return ckpt


def test_round_trip_is_bit_exact(tmp_path, cfg, fresh_state):
    saved = _perturbed(fresh_state, 1)
    ckpt = _save(tmp_path / "checkpoints", saved, 5, 0.25, cfg)
    ckpt.close()
    reader = ck.Checkpointer(tmp_path / "checkpoints")
    state, it_state, meta = reader.restore(5, fresh_state)
    reader.close()
    _assert_trees_equal(state, saved)
    assert isinstance(state, type(fresh_state))
    assert it_state == {"epoch": 3, "position": 17, "order": [4, 1, 2]}
    assert meta["step"] == 5 and meta["epoch"] == 3 and meta["val_accuracy"] == 0.25
    assert C.config_from_json(meta["config"]) == cfg


def test_retention_keeps_last_n_and_best(tmp_path, cfg, fresh_state):
    ckpt = ck.Checkpointer(tmp_path / "c", keep_last=2, keep_best=1, async_save=False)
    accuracies = {1: 0.1, 2: 0.8, 3: None, 4: 0.3, 5: 0.2, 6: None}
    for step, acc in accuracies.items():
        ckpt.save(step, fresh_state, iterator_state={}, meta={}, val_accuracy=acc)
    ckpt.wait()
    assert ckpt.all_steps() == [2, 5, 6]  # best (0.8 at step 2) + the last two
    assert ckpt.best_step() == 2
    assert ckpt.latest_step() == 6
    assert sorted(p.name for p in (tmp_path / "c").iterdir() if p.name.isdigit()) == ["2", "5", "6"]
    ckpt.close()


def test_load_for_inference_from_workdir_checkpoints_and_step_dir(tmp_path, cfg, fresh_state):
    work = tmp_path / "work"
    ckpt = ck.Checkpointer(work / "checkpoints", keep_last=3, async_save=False)
    states = {s: _perturbed(fresh_state, s) for s in (1, 2, 3)}
    for step, acc in [(1, 0.5), (2, 0.9), (3, 0.4)]:
        ckpt.save(step, states[step], iterator_state={}, meta={"config": C.to_dict(cfg)},
                  val_accuracy=acc)
    ckpt.close()

    got_cfg, params = ck.load_for_inference(work)  # the latest by default
    assert got_cfg == cfg
    _assert_trees_equal(params, states[3].params)
    _, params = ck.load_for_inference(work, which="best")  # by validation accuracy
    _assert_trees_equal(params, states[2].params)
    _, params = ck.load_for_inference(work / "checkpoints" / "1")
    _assert_trees_equal(params, states[1].params)
    _, params = ck.load_for_inference(work / "checkpoints", expected_model="swin_test")
    _assert_trees_equal(params, states[3].params)


def test_load_for_inference_errors(tmp_path, cfg, fresh_state):
    with pytest.raises(ck.CheckpointError, match="no such directory"):
        ck.load_for_inference(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ck.CheckpointError, match="not a checkpoint directory"):
        ck.load_for_inference(tmp_path / "empty")

    work = tmp_path / "work"
    _save(work / "checkpoints", fresh_state, 1, 0.5, cfg).close()
    with pytest.raises(ck.CheckpointError, match=r"model config mismatch .*model\.encoder"):
        ck.load_for_inference(work, expected_model="swin_cpu")

    # A config whose model does not fit the stored parameters (a wider decoder).
    wider = C.apply_override(cfg, "model.decoder_width=24")
    other = tmp_path / "other"
    ckpt = ck.Checkpointer(other / "checkpoints", async_save=False)
    ckpt.save(1, fresh_state, iterator_state={}, meta={"config": C.to_dict(wider)})
    ckpt.close()
    with pytest.raises(ck.CheckpointError, match="parameters do not fit the model config"):
        ck.load_for_inference(other)


def test_abstract_params_are_traced_once_and_handed_out_as_copies(cfg):
    """The cached tree is the model's (the shapes of a real init) and callers get copies."""
    first = ck.abstract_params(cfg.model, IMAGE)
    first["decoder"] = None  # a caller editing its tree
    second = ck.abstract_params(cfg.model, IMAGE)
    assert second["decoder"] is not None and second is not first
    real = jax.eval_shape(lambda: init_params(GraspDetector(cfg.model), jax.random.key(1), IMAGE))
    assert jax.tree.structure(second) == jax.tree.structure(real)
    assert all(a.shape == b.shape and a.dtype == b.dtype
               for a, b in zip(jax.tree.leaves(second), jax.tree.leaves(real), strict=True))
    assert ck.abstract_params(cfg.model, IMAGE + 32)["head_s8"] is not None  # another size
    assert ck._abstract_params.cache_info().hits >= 1


def test_unfinished_save_is_ignored(tmp_path, cfg, fresh_state):
    """A step directory orbax never finalised (a process killed mid-save) is not a checkpoint."""
    _save(tmp_path / "c", fresh_state, 1, None, cfg).close()
    (tmp_path / "c" / "2.orbax-checkpoint-tmp-123").mkdir()
    ckpt = ck.Checkpointer(tmp_path / "c")
    assert ckpt.all_steps() == [1]
    ckpt.close()
    assert not (tmp_path / "c" / "2.orbax-checkpoint-tmp-123").exists()  # cleaned up


def test_jsonable_converts_numpy():
    assert ck.jsonable({"a": np.int64(3), "b": np.arange(2), "c": (1, 2.5)}) == {
        "a": 3, "b": [0, 1], "c": [1, 2.5]}


def test_best_on_ties_is_the_later_step(tmp_path, fresh_state):
    ckpt = ck.Checkpointer(tmp_path / "c", keep_last=1, keep_best=1, async_save=False)
    for step, acc in [(1, 0.5), (2, 0.5), (3, None)]:
        ckpt.save(step, fresh_state, iterator_state={}, meta={}, val_accuracy=acc)
    assert ckpt.all_steps() == [2, 3] and ckpt.best_step() == 2
    ckpt.close()


def test_reading_a_checkpoint_is_quiet_but_real_warnings_pass(tmp_path, cfg, fresh_state,
                                                              caplog):
    """Library use (load_for_inference, hence inference.live.from_checkpoint) drops orbax's
    "Given directory is read only" chatter and nothing else logged through absl."""
    import logging

    _save(tmp_path / "checkpoints", fresh_state, 1, 0.5, cfg).close()
    # The absl logger's own level: a CLI main run in-process earlier sets it to ERROR.
    with caplog.at_level(logging.WARNING, logger="absl"):
        ck.load_for_inference(tmp_path)
        logging.getLogger("absl").warning("Given directory is missing: a real problem")
        logging.getLogger("absl").error("a real error")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["Given directory is missing: a real problem", "a real error"]
