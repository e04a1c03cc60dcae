"""Model configs: the Swin encoder, the whole detector, and their named presets.

``detector_config("swin_cpu")`` is the small CPU model, ``"swin_t"`` Swin-T (the usual
detection backbone, C = 96, depths 2-2-6-2), ``"swin_test"`` the tiny model of the tests.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from graspformer_jax.configs.base import check_fields, ranged, require
from graspformer_jax.errors import ConfigError
from graspformer_jax.models.levels import STRIDES

Dtype = Literal["float32", "bfloat16", "float16"]


@dataclass(frozen=True)
class SwinConfig:
    """Swin encoder hyper-parameters.

    ``out_indices`` selects the returned stages (0..3 = strides 4, 8, 16, 32); each returned map
    gets its own LayerNorm ``norm{i}`` as in the detection backbone.
    """

    embed_dim: int = ranged(96, "[1, 4096]")
    depths: tuple[int, ...] = ranged((2, 2, 6, 2), "[1, 64]")
    num_heads: tuple[int, ...] = ranged((3, 6, 12, 24), "[1, 256]")
    window_size: int = ranged(7, "[1, 64]")
    mlp_ratio: float = ranged(4.0, "(0, 64]")
    patch_size: int = ranged(4, "[1, 32]")
    qkv_bias: bool = True
    drop_path_rate: float = ranged(0.2, "[0, 1)")
    out_indices: tuple[int, ...] = ranged((1, 2, 3), "[0, 3]")
    remat: bool = False  # recompute each block's activations in the backward pass (saves memory)
    # maps no larger than the window: timm's per-axis rule or the official one (models/swin.py)
    window_rule: Literal["timm", "official"] = "timm"

    def __post_init__(self):
        check_fields(self)
        require(len(self.depths) == len(self.num_heads),
                f"SwinConfig: depths {self.depths} and num_heads {self.num_heads} differ in "
                "length")
        for i, h in enumerate(self.num_heads):
            require((self.embed_dim * 2**i) % h == 0,
                    f"SwinConfig: stage {i} width {self.embed_dim * 2**i} is not divisible by "
                    f"{h} heads")
        require(bool(self.out_indices) and all(0 <= i < len(self.depths)
                                               for i in self.out_indices),
                f"SwinConfig: out_indices {self.out_indices} outside 0..{len(self.depths) - 1}")

    def stage_dim(self, i: int) -> int:
        """Channels of stage ``i`` (C * 2**i)."""
        return self.embed_dim * 2**i


SWIN_CONFIGS = {
    "swin_t": SwinConfig(96, (2, 2, 6, 2), (3, 6, 12, 24), drop_path_rate=0.2),
    "swin_s": SwinConfig(96, (2, 2, 18, 2), (3, 6, 12, 24), drop_path_rate=0.3),
    "swin_b": SwinConfig(128, (2, 2, 18, 2), (4, 8, 16, 32), drop_path_rate=0.5),
    "swin_cpu": SwinConfig(32, (2, 2, 2, 2), (1, 2, 4, 8), drop_path_rate=0.1),
    "swin_test": SwinConfig(16, (2, 2, 2, 2), (1, 2, 4, 8), drop_path_rate=0.1),
}


def swin_config(name: str, **overrides) -> SwinConfig:
    """Named encoder config (``swin_t``, ``swin_s``, ``swin_b``, ``swin_cpu``, ``swin_test``)."""
    if name not in SWIN_CONFIGS:
        raise ConfigError(f"unknown Swin config {name!r}; known: {sorted(SWIN_CONFIGS)}")
    return dataclasses.replace(SWIN_CONFIGS[name], **overrides)


@dataclass(frozen=True)
class DetectorConfig:
    """Whole-model config. ``anchor_scale``: anchor side = ``anchor_scale * stride`` pixels.

    ``dtype`` is the compute dtype of the training step (``training/precision.py``: bfloat16 or
    float16 forward and backward passes; parameters, gradients, optimiser state and the loss
    stay float32). Validation, evaluation, prediction and export compute in float32.
    """

    encoder: SwinConfig = field(default_factory=SwinConfig)
    decoder_width: int = ranged(128, "[1, 4096]")
    head_width: int = ranged(128, "[1, 4096]")
    head_depth: int = ranged(2, "[0, 16]")
    n_angle_bins: int = ranged(18, "[2, 360]")
    n_classes: int = ranged(1, "[1, 1000]")
    anchor_scale: float = ranged(4.0, "(0, 64]")
    out_strides: tuple[int, ...] = ranged(STRIDES, "[1, 1024]")
    confidence_prior: float = ranged(0.01, "(0, 1)")
    dtype: Dtype = "float32"

    def __post_init__(self):
        check_fields(self)
        require(tuple(self.out_strides) == STRIDES,
                f"DetectorConfig: out_strides must be {STRIDES}, got {self.out_strides}")
        require(tuple(sorted(self.encoder.out_indices)) == (1, 2, 3),
                "DetectorConfig: the encoder must return stages (1, 2, 3) (strides 8, 16, 32), "
                f"got out_indices {self.encoder.out_indices}")
        require(self.encoder.patch_size * 2 == STRIDES[0],
                f"DetectorConfig: encoder.patch_size must be {STRIDES[0] // 2} (stage 1 is "
                f"then stride {STRIDES[0]}), got {self.encoder.patch_size}")

    def anchor(self, stride: int) -> float:
        """Anchor side in pixels for a level of this stride."""
        return self.anchor_scale * stride


DETECTOR_CONFIGS = {
    "swin_t": dict(encoder="swin_t", decoder_width=128, head_width=128),
    "swin_s": dict(encoder="swin_s", decoder_width=128, head_width=128),
    "swin_b": dict(encoder="swin_b", decoder_width=160, head_width=160),
    "swin_cpu": dict(encoder="swin_cpu", decoder_width=64, head_width=64, head_depth=1),
    "swin_test": dict(encoder="swin_test", decoder_width=16, head_width=16, head_depth=1),
}


def detector_config(name: str, **overrides) -> DetectorConfig:
    """Named config (``swin_t``, ``swin_s``, ``swin_b``, ``swin_cpu``, ``swin_test``).

    ``overrides`` replace fields; ``encoder`` may be a SwinConfig or a Swin config name.
    """
    if name not in DETECTOR_CONFIGS:
        raise ConfigError(f"unknown model config {name!r}; known: {sorted(DETECTOR_CONFIGS)}")
    fields = {**DETECTOR_CONFIGS[name], **overrides}
    if isinstance(fields["encoder"], str):
        fields["encoder"] = swin_config(fields["encoder"])
    return DetectorConfig(**fields)


def resolve_model(model: str | DetectorConfig) -> DetectorConfig:
    """A ``DetectorConfig`` from itself or from a named config (``"swin_test"``, ...)."""
    return detector_config(model) if isinstance(model, str) else model
