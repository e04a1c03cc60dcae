"""The run's config: the training loop's settings and the whole :class:`TrainConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from graspformer_jax.configs.base import check_choices, require
from graspformer_jax.configs.data import DataConfig
from graspformer_jax.configs.model import DetectorConfig, detector_config
from graspformer_jax.configs.objective import ObjectiveConfig
from graspformer_jax.configs.optim import OptimConfig


@dataclass(frozen=True)
class LoopConfig:
    """Length, intervals (in optimiser steps; 0 = once per epoch), checkpoint retention and how
    a step is computed.

    ``steps`` (when set) wins over ``epochs``. ``eval_every`` / ``checkpoint_every`` 0 means
    at the end of every epoch; a final evaluation and checkpoint always happen. Validation
    decodes ``eval_candidates`` cells per image (score threshold, rotated NMS) and reports
    top-1 and top-``eval_top_k`` rectangle accuracy; top-1 is *the* accuracy.

    ``microbatches``: each step's batch is split into this many slices whose gradients are
    accumulated before the one update (the same update as the whole batch, with the peak
    activation memory of one slice; ``data.batch_size`` must divide by it). ``fsdp``: this many
    devices share one copy of the parameters and optimiser state (FSDP-style sharding over the
    mesh's ``"fsdp"`` axis; 1 = every device holds a replica); it must divide the device count.
    """

    epochs: int | None = 10
    steps: int | None = None
    log_every: int = 10
    eval_every: int = 0
    checkpoint_every: int = 0
    keep_last: int = 2
    keep_best: int = 1
    seed: int = 0
    microbatches: int = 1
    fsdp: int = 1
    tensorboard: bool = True
    async_checkpoints: bool = True
    eval_score_threshold: float = 0.0
    eval_nms_iou: float = 0.5
    eval_candidates: int = 100
    eval_top_k: int = 5

    def __post_init__(self):
        require(self.epochs is None or self.epochs >= 1,
                f"LoopConfig.epochs must be >= 1 or None, got {self.epochs}")
        require(self.steps is None or self.steps >= 1,
                f"LoopConfig.steps must be >= 1 or None, got {self.steps}")
        for name in ("log_every", "keep_last", "microbatches", "fsdp"):
            require(getattr(self, name) >= 1,
                    f"LoopConfig.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class PretrainConfig:
    """Pretraining of the encoder on other data, before the run, when ``source`` is set and
    ``init_from`` is not (``studies/pretrain.py``).

    The pretraining run is the run's own config with ``data.source``, ``data.extra_train`` and
    ``data.extra_rotations`` replaced by these fields (``steps``: its ``loop.steps``; None: the
    run's own length) and neither pretraining nor ``init_from`` of its own. It trains in
    ``<workdir>/pretrain`` (resumed when interrupted, reused when finished; a cross-validation
    pretrains once, in ``<cv workdir>/pretrain``, for all folds); the run then starts from its
    final encoder, as ``init_from=<workdir>/pretrain`` would.
    """

    source: str | None = None
    extra_train: tuple[str, ...] = ()
    extra_rotations: int | None = None
    steps: int | None = None
    val_fraction: float = 0.2  # of ``source``, held out to monitor the pretraining

    def __post_init__(self):
        require(0.0 <= self.val_fraction < 1.0,
                f"PretrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        require(self.steps is None or self.steps >= 1,
                f"PretrainConfig.steps must be >= 1 or None, got {self.steps}")
        require(self.source is not None or (not self.extra_train and self.steps is None),
                "PretrainConfig: extra_train / steps need pretrain.source")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (and nothing about where it is written).

    ``init_from``: imported Swin weights or a training workdir to start from (and the run's
    pretraining's workdir when ``pretrain.source`` is set); ``init_scope``: take its encoder
    only (the decoder and heads start fresh), or ``"all"`` its every parameter (a training
    workdir of the same model).
    """

    recipe: str = "custom"
    model: DetectorConfig = field(default_factory=lambda: detector_config("swin_test"))
    data: DataConfig = field(default_factory=DataConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    init_from: str | None = None
    init_scope: Literal["encoder", "all"] = "encoder"
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)

    def __post_init__(self):
        check_choices(self)
