"""The optimiser's config (``training/optim.py`` builds the optax transformation from it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from graspformer_jax.configs.base import check_fields, ranged

#: Parameter-path fragments that never get weight decay (besides every leaf with ndim < 2:
#: biases, norm scales). Matched case-insensitively against "/"-joined paths.
NO_DECAY_PATTERNS = (
    "relative_position_bias_table",
    "relative_position",
    "norm",
    "pos_embed",
    "mask_token",
)


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule.

    name: "sgd" (momentum, PyTorch-style coupled weight decay) or "adamw" (decoupled decay).
    lr: peak learning rate. schedule: "step" (lr * decay_factor every decay_every_epochs),
    "cosine" (to lr * final_lr_ratio at total_steps) or "constant"; each after a linear warm-up
    of warmup_steps from 0. clip_norm: global gradient-norm clip, None = off. ema_decay: keep
    an exponential moving average of the parameters in the optimiser state (``training.ema``;
    validation, evaluation and export then use it), 0 = off.
    """

    name: Literal["sgd", "adamw"] = "sgd"
    lr: float = ranged(1e-3, "(0, 10]")
    momentum: float = ranged(0.99, "[0, 1)")
    nesterov: bool = False
    weight_decay: float = ranged(0.0, "[0, 10]")
    b1: float = ranged(0.9, "[0, 1)")
    b2: float = ranged(0.999, "[0, 1)")
    eps: float = ranged(1e-8, "(0, 1]")
    schedule: Literal["step", "cosine", "constant"] = "step"
    warmup_steps: int = ranged(0, "[0, 1_000_000_000]")
    decay_every_epochs: float = ranged(10.0, "(0, 1_000_000]")
    decay_factor: float = ranged(0.1, "(0, 1]")
    final_lr_ratio: float = ranged(0.0, "[0, 1]")
    clip_norm: float | None = ranged(None, "(0, 1_000_000]")
    no_decay_patterns: tuple[str, ...] = NO_DECAY_PATTERNS
    ema_decay: float = ranged(0.0, "[0, 1)")

    def __post_init__(self):
        check_fields(self)
