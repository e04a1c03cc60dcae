"""The optimiser's config (``training/optim.py`` builds the optax transformation from it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from graspformer_jax.configs.base import check_choices, require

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
    lr: float = 1e-3
    momentum: float = 0.99
    nesterov: bool = False
    weight_decay: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    schedule: Literal["step", "cosine", "constant"] = "step"
    warmup_steps: int = 0
    decay_every_epochs: float = 10.0
    decay_factor: float = 0.1
    final_lr_ratio: float = 0.0
    clip_norm: float | None = None
    no_decay_patterns: tuple[str, ...] = NO_DECAY_PATTERNS
    ema_decay: float = 0.0

    def __post_init__(self):
        check_choices(self)
        require(self.lr > 0, f"OptimConfig.lr must be > 0, got {self.lr}")
        require(self.warmup_steps >= 0,
                f"OptimConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        require(self.clip_norm is None or self.clip_norm > 0,
                f"OptimConfig.clip_norm must be > 0 or None, got {self.clip_norm}")
        require(0.0 <= self.ema_decay < 1.0,
                f"OptimConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
