"""Optimisers (optax) and learning-rate schedules of the training recipes."""

from __future__ import annotations

import dataclasses

import jax
import optax

OPTIMIZERS = ("sgd", "adamw")
SCHEDULES = ("step", "cosine", "constant")
# Parameter-path fragments that never get weight decay (besides every leaf with ndim < 2:
# biases, norm scales). Matched case-insensitively against "/"-joined paths.
NO_DECAY_PATTERNS = (
    "relative_position_bias_table",
    "relative_position",
    "norm",
    "pos_embed",
    "mask_token",
)


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule.

    name: "sgd" (momentum, PyTorch-style coupled weight decay) or "adamw" (decoupled decay).
    lr: peak learning rate. schedule: "step" (lr * decay_factor every decay_every_epochs),
    "cosine" (to lr * final_lr_ratio at total_steps) or "constant"; each after a linear warm-up
    of warmup_steps from 0. clip_norm: global gradient-norm clip, None = off. ema_decay: keep
    an exponential moving average of the parameters in the optimiser state (``training.ema``;
    validation, evaluation and export then use it), 0 = off.
    """

    name: str = "sgd"
    lr: float = 1e-3
    momentum: float = 0.99
    nesterov: bool = False
    weight_decay: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    schedule: str = "step"
    warmup_steps: int = 0
    decay_every_epochs: float = 10.0
    decay_factor: float = 0.1
    final_lr_ratio: float = 0.0
    clip_norm: float | None = None
    no_decay_patterns: tuple[str, ...] = NO_DECAY_PATTERNS
    ema_decay: float = 0.0

    def __post_init__(self):
        if self.name not in OPTIMIZERS:
            raise ValueError(f"OptimConfig.name: {self.name!r} is not one of {OPTIMIZERS}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"OptimConfig.schedule: {self.schedule!r} is not one of {SCHEDULES}")
        if self.lr <= 0:
            raise ValueError(f"OptimConfig.lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"OptimConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.clip_norm is not None and self.clip_norm <= 0:
            raise ValueError(f"OptimConfig.clip_norm must be > 0 or None, got {self.clip_norm}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"OptimConfig.ema_decay must be in [0, 1), got {self.ema_decay}")


# The paper's recipe: SGD, momentum 0.99, lr 1e-3 divided by 10 every 10 epochs (batch 64).
PAPER = OptimConfig(name="sgd", lr=1e-3, momentum=0.99, schedule="step", decay_every_epochs=10.0)
# The alternative: AdamW with a linear warm-up and cosine decay.
ADAMW_COSINE = OptimConfig(
    name="adamw", lr=1e-3, weight_decay=0.05, schedule="cosine", warmup_steps=100, clip_norm=1.0
)


def make_schedule(cfg: OptimConfig, *, steps_per_epoch: int, total_steps: int) -> optax.Schedule:
    """Learning rate as a function of the optimiser step count."""
    if steps_per_epoch <= 0 or total_steps <= 0:
        raise ValueError(
            f"make_schedule: steps_per_epoch ({steps_per_epoch}) and total_steps ({total_steps}) "
            "must be > 0"
        )
    warm = cfg.warmup_steps
    if cfg.schedule == "cosine":
        if warm >= total_steps:
            raise ValueError(f"make_schedule: warmup_steps {warm} >= total_steps {total_steps}")
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0,
            peak_value=cfg.lr,
            warmup_steps=warm,
            decay_steps=total_steps,
            end_value=cfg.lr * cfg.final_lr_ratio,
        )
    if cfg.schedule == "step":
        every = max(1, round(cfg.decay_every_epochs * steps_per_epoch))
        main = optax.exponential_decay(
            cfg.lr, transition_steps=every, decay_rate=cfg.decay_factor, staircase=True
        )
    else:
        main = optax.constant_schedule(cfg.lr)
    if warm == 0:
        return main
    ramp = optax.linear_schedule(0.0, cfg.lr, warm)
    # After the warm-up the main schedule counts from the start of training (epochs stay epochs).
    return lambda step: jax.numpy.where(step < warm, ramp(step), main(step))


def weight_decay_mask(params, patterns=NO_DECAY_PATTERNS):
    """Pytree of bools like ``params``: True where weight decay applies (matrices and kernels
    whose path matches none of ``patterns``)."""
    lowered = tuple(p.lower() for p in patterns)

    def decide(path, leaf):
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path).lower()
        return leaf.ndim >= 2 and not any(p in name for p in lowered)

    return jax.tree_util.tree_map_with_path(decide, params)


def make_optimizer(
    cfg: OptimConfig, params, *, steps_per_epoch: int, total_steps: int
) -> optax.GradientTransformation:
    """Build the optax transformation: [clip] -> [masked decay] -> SGD or AdamW with schedule
    [-> an EMA of the parameters when ``cfg.ema_decay > 0``].

    ``params`` (may be None) is only checked: the decay mask is computed from the parameter
    tree the transformation is initialised with, so the tx can be built before the model.
    """
    schedule = make_schedule(cfg, steps_per_epoch=steps_per_epoch, total_steps=total_steps)
    if params is not None:
        weight_decay_mask(params, cfg.no_decay_patterns)  # fails early on a strange tree

    def mask(tree):
        return weight_decay_mask(tree, cfg.no_decay_patterns)

    parts = []
    if cfg.clip_norm is not None:
        parts.append(optax.clip_by_global_norm(cfg.clip_norm))
    if cfg.name == "sgd":
        if cfg.weight_decay > 0:
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=mask))
        parts.append(optax.sgd(schedule, momentum=cfg.momentum or None, nesterov=cfg.nesterov))
    else:
        parts.append(
            optax.adamw(
                schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay,
                mask=mask,
            )
        )
    tx = optax.chain(*parts)
    if cfg.ema_decay > 0:
        from graspformer_jax.training.ema import with_ema

        tx = with_ema(tx, cfg.ema_decay)
    return tx
