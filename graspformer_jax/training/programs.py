"""The jitted programs of a run, shared by the runs of one process that need the same ones.

A cross-validation, the seeds of a sweep point or a test session train several runs in one
process. ``jax.jit`` keeps its traces and executables per function object, so a fresh closure
per run retraces the model (seconds) and reloads or recompiles its executable. These functions
return the same jitted function for the same program key: the configs that enter the traced
program (model, objective, the optimiser less its learning-rate schedule), the micro-batch
count, the image size and the device mesh. The learning rate is an input of the step
(``optim.learning_rate_table``), so the schedule and the run's length do not split the cache;
neither do data, seeds and logging settings. :func:`make_evaluator` is the validation of a
run over its eval program.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from graspformer_jax.configs import LoopConfig, OptimConfig, TrainConfig
from graspformer_jax.evaluation import validation as val_lib
from graspformer_jax.evaluation.decode import decode_grasps
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training import sharding
from graspformer_jax.training.step import make_eval_step, make_train_step

#: Programs kept per process (least recently used dropped first).
MAX_PROGRAMS = 8
_PROGRAMS: OrderedDict[tuple, Any] = OrderedDict()


def _shared(key: tuple, build: Callable[[], Any]) -> Any:
    """``build()`` once per ``key`` (an LRU of ``MAX_PROGRAMS`` entries)."""
    program = _PROGRAMS.pop(key, None) or build()
    _PROGRAMS[key] = program
    while len(_PROGRAMS) > MAX_PROGRAMS:
        _PROGRAMS.popitem(last=False)
    return program


def without_schedule(optim: OptimConfig) -> OptimConfig:
    """``optim`` with its learning-rate schedule (peak, shape, warm-up, decay) at the defaults:
    what of it enters the compiled step (the rate itself is the step's input)."""
    default = OptimConfig()
    return dataclasses.replace(
        optim, lr=default.lr, schedule=default.schedule, warmup_steps=default.warmup_steps,
        decay_every_epochs=default.decay_every_epochs, decay_factor=default.decay_factor,
        final_lr_ratio=default.final_lr_ratio)


def program_key(cfg: TrainConfig, mesh) -> tuple:
    """What a run's train and init programs depend on (hashable; frozen configs)."""
    return (cfg.model, cfg.objective, without_schedule(cfg.optim), cfg.loop.microbatches,
            cfg.data.image_size, mesh)


def train_step(key: tuple, model, optimizer: Callable, cfg: TrainConfig, mesh,
               shardings: Any) -> Callable:
    """``train_step(state, batch, rng, lr) -> (state, metrics)``, jitted with the mesh's
    shardings (``sharding.shard_train_step``); ``model`` and ``optimizer``
    (``optim.optimizer_at``) are those of ``key``."""
    return _shared(("train", *key), lambda: sharding.shard_train_step(
        make_train_step(model, optimizer, cfg.objective, microbatches=cfg.loop.microbatches,
                        mesh=mesh), mesh, shardings))


class InitProgram(NamedTuple):
    """A run's jitted state init (``jitted(rng) -> TrainState`` in the mesh layout), that
    layout (``sharding.state_shardings``) and the state's ``jax.ShapeDtypeStruct``s carrying
    it (a checkpoint's restore target)."""

    jitted: Callable
    shardings: Any
    abstract: Any


def init_state(key: tuple, init: Callable, rng, mesh) -> InitProgram:
    """The :class:`InitProgram` of ``init(rng) -> TrainState`` (that of ``key``)."""

    def build():
        abstract = jax.eval_shape(init, rng)
        shardings = sharding.state_shardings(abstract, mesh)
        return InitProgram(jax.jit(init, out_shardings=shardings), shardings,
                           sharding.on_mesh(abstract, shardings))

    return _shared(("init", *key), build)


def eval_step(model) -> Callable:
    """``eval_step(params, images) -> outputs`` (``step.make_eval_step``) of ``model``."""
    return _shared(("eval", model.config), lambda: make_eval_step(model))


def clear() -> None:
    """Forget every shared program (their executables are freed with the last reference)."""
    _PROGRAMS.clear()


def make_evaluator(model: GraspDetector, loop: LoopConfig, val_it) -> Callable[[Any], dict]:
    """evaluate(params) -> {"accuracy", "top_k_accuracy", "n_images"[, "mapg", "ap/<name>"]}
    over the whole val split (``evaluation.validation``: mAPg when the data has categories),
    decoded as ``loop.eval_*`` say. A split of several named sources
    (``data.sources.MixedShardSet``) is also scored per source, ``accuracy`` then being
    their mean (``Validation.metrics_by_part``)."""
    program = eval_step(model)
    validation = val_lib.Validation(val_it.shards.dir, model.config.n_classes, k=loop.eval_top_k)
    keep, decay = validation.decoding()
    names = getattr(val_it.shards, "names", None)

    def evaluate(params) -> dict:
        images, parts = [], []
        for position in range(val_it.steps_per_epoch):
            batch = val_it.batch_at(0, position)
            outputs = program(params, batch["image"])
            rows = decode_grasps(outputs, model.config, score_threshold=loop.eval_score_threshold,
                                 top_k=loop.eval_candidates, nms_iou=loop.eval_nms_iou,
                                 max_grasps=keep, rank_decay=decay)
            images.extend(val_lib.image_rows(batch, rows))
            if names:
                parts.extend(val_it.shards.part_of(batch["index"][batch["valid"]]))
        if names:
            return validation.metrics_by_part(images, parts, names)
        return validation.metrics(*(list(column) for column in zip(*images, strict=True)))

    evaluate.mapg_text = validation.mapg_text
    return evaluate
