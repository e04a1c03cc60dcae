"""Jitted programs shared by the runs of one process (graspformer_jax/training/programs.py):
the same program key gives the same jitted function (so jax's trace and executable caches
hit), anything that enters the traced program splits the key, seeds and data do not, and the
cache is bounded. Building a jitted function traces nothing, so these checks compile nothing."""

import pytest

from graspformer_jax import configs as C
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training import programs, sharding
from graspformer_jax.training.optim import optimizer_at

BASE = ["model=swin_test", "data.image_size=64", "loop.steps=10"]


@pytest.fixture(autouse=True)
def empty_cache():
    programs.clear()
    yield
    programs.clear()


def _step_of(overrides):
    cfg = C.build_config("default", BASE + overrides)
    mesh = sharding.make_mesh()
    key = programs.program_key(cfg, mesh)
    return programs.train_step(key, GraspDetector(cfg.model), optimizer_at(cfg.optim), cfg,
                               mesh, None)


def test_same_program_is_one_jitted_step_whatever_the_seed_and_data():
    first = _step_of([])
    assert _step_of([]) is first
    assert _step_of(["loop.seed=7", "data.shards=/elsewhere", "loop.log_every=1"]) is first


@pytest.mark.parametrize("change", [["objective.box_weight=0.5"], ["optim.weight_decay=0.1"],
                                    ["optim.clip_norm=5"], ["optim.name=sgd"],
                                    ["model.dtype=bfloat16"], ["loop.microbatches=2"],
                                    ["data.image_size=96"]])
def test_what_enters_the_program_splits_it(change):
    assert _step_of(change) is not _step_of([])


@pytest.mark.parametrize("change", [["optim.lr=0.01"], ["loop.steps=11"],
                                    ["optim.schedule=step", "optim.decay_every_epochs=2"],
                                    ["optim.warmup_steps=7", "optim.final_lr_ratio=0.1"]])
def test_the_schedule_and_the_length_do_not_split_it(change):
    """The learning rate is the step's input: its schedule and the run's length are not
    constants of the program."""
    assert _step_of(change) is _step_of([])


def test_cache_is_bounded_least_recently_used_first():
    first = _step_of([])
    others = [_step_of([f"optim.weight_decay={0.1 + i}"])
              for i in range(programs.MAX_PROGRAMS - 1)]
    assert _step_of([]) is first  # still held, and now the most recent
    _step_of(["optim.weight_decay=9"])  # evicts the least recently used (0.1), not the first
    assert _step_of([]) is first
    assert _step_of(["optim.weight_decay=1.1"]) is others[1]
    assert _step_of(["optim.weight_decay=0.1"]) is not others[0]  # rebuilt


def test_eval_step_is_shared_per_model_config():
    model = GraspDetector(C.resolve_model("swin_test"))
    again = GraspDetector(C.resolve_model("swin_test"))
    assert programs.eval_step(model) is programs.eval_step(again)
    other = GraspDetector(C.apply_override(C.build_config("default", ["model=swin_test"]),
                                           "model.decoder_width=8").model)
    assert programs.eval_step(other) is not programs.eval_step(model)
