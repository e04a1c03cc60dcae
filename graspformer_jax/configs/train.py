"""The run's config: the training loop's settings and the whole :class:`TrainConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from graspformer_jax.configs.base import check_fields, ranged, require
from graspformer_jax.configs.data import DataConfig
from graspformer_jax.configs.model import DetectorConfig, detector_config
from graspformer_jax.configs.objective import ObjectiveConfig
from graspformer_jax.configs.optim import OptimConfig

#: The range of a count of optimiser steps.
STEPS = "[1, 1_000_000_000]"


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

    epochs: int | None = ranged(10, "[1, 1_000_000]")
    steps: int | None = ranged(None, STEPS)
    log_every: int = ranged(10, STEPS)
    eval_every: int = ranged(0, "[0, 1_000_000_000]")
    checkpoint_every: int = ranged(0, "[0, 1_000_000_000]")
    keep_last: int = ranged(2, "[1, 1000]")
    keep_best: int = ranged(1, "[0, 1000]")
    seed: int = ranged(0, "[0, 2_147_483_647]")
    microbatches: int = ranged(1, "[1, 4096]")
    fsdp: int = ranged(1, "[1, 4096]")
    tensorboard: bool = True
    async_checkpoints: bool = True
    eval_score_threshold: float = ranged(0.0, "[0, 1]")
    eval_nms_iou: float = ranged(0.5, "[0, 1]")
    eval_candidates: int = ranged(100, "[1, 100_000]")
    eval_top_k: int = ranged(5, "[1, 1000]")

    def __post_init__(self):
        check_fields(self)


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
    extra_rotations: int | None = ranged(None, "[1, 360]")
    steps: int | None = ranged(None, STEPS)
    val_fraction: float = ranged(0.2, "[0, 1)")  # of ``source``, held out to monitor it

    def __post_init__(self):
        check_fields(self)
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
        check_fields(self)
