"""GraspDetector = Swin encoder + fusion decoder + per-level grasp heads, one typed config.

Example::

    model = GraspDetector(detector_config("swin_cpu"))
    variables = model.init(jax.random.key(0), jnp.zeros((1, 224, 224, 3), jnp.uint8))
    outputs = model.apply(variables, images)  # images (B, H, W, 3) uint8 RGB, H, W % 32 == 0
    outputs["s8"].confidence  # (B, H/8, W/8) logits
"""

from __future__ import annotations

from dataclasses import dataclass, field

import flax.linen as nn
import jax
import jax.numpy as jnp

from graspformer_jax.models.decoder import LEVELS, FusionDecoder
from graspformer_jax.models.head import GraspHead, GraspHeadOutput
from graspformer_jax.models.swin import SwinConfig, SwinEncoder, swin_config

IMAGENET_MEAN = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IMAGENET_STD = (0.229 * 255, 0.224 * 255, 0.225 * 255)
STRIDE_OF_LEVEL = {"s8": 8, "s16": 16, "s32": 32}


@dataclass(frozen=True)
class DetectorConfig:
    """Whole-model config. ``anchor_scale``: anchor side = ``anchor_scale * stride`` pixels."""

    encoder: SwinConfig = field(default_factory=SwinConfig)
    decoder_width: int = 128
    head_width: int = 128
    head_depth: int = 2
    n_angle_bins: int = 18
    n_classes: int = 1
    anchor_scale: float = 4.0
    out_strides: tuple[int, ...] = (8, 16, 32)
    confidence_prior: float = 0.01

    def __post_init__(self):
        if tuple(self.out_strides) != (8, 16, 32):
            raise ValueError(
                f"DetectorConfig: out_strides must be (8, 16, 32), got {self.out_strides}")
        if tuple(sorted(self.encoder.out_indices)) != (1, 2, 3):
            raise ValueError("DetectorConfig: the encoder must return stages (1, 2, 3) (strides "
                             f"8, 16, 32), got out_indices {self.encoder.out_indices}")

    def anchor(self, stride: int) -> float:
        """Anchor side in pixels for a level of this stride."""
        return self.anchor_scale * stride


_DETECTOR_CONFIGS = {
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
    if name not in _DETECTOR_CONFIGS:
        raise ValueError(f"unknown detector config {name!r}; known: {sorted(_DETECTOR_CONFIGS)}")
    fields = {**_DETECTOR_CONFIGS[name], **overrides}
    if isinstance(fields["encoder"], str):
        fields["encoder"] = swin_config(fields["encoder"])
    return DetectorConfig(**fields)


def normalize_images(images: jax.Array) -> jax.Array:
    """(B, H, W, 3) RGB in 0..255 -> ImageNet-normalised floats: float32 for integer input,
    the input's dtype for floating input (so a bfloat16 compute policy stays bfloat16)."""
    floating = jnp.issubdtype(images.dtype, jnp.floating)
    x = images if floating else images.astype(jnp.float32)
    mean = jnp.asarray(IMAGENET_MEAN, x.dtype)
    inv_std = jnp.asarray([1.0 / s for s in IMAGENET_STD], x.dtype)
    return (x - mean) * inv_std


class GraspDetector(nn.Module):
    """Raw pixels (B, H, W, 3), H and W multiples of 32 -> ``{"s8", "s16", "s32"}`` of
    :class:`GraspHeadOutput` with h, w = H/stride, W/stride."""

    config: DetectorConfig

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False) -> dict[str, GraspHeadOutput]:
        cfg = self.config
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"GraspDetector: images must be (B, H, W, 3), got {images.shape}")
        h, w = images.shape[1:3]
        if h % 32 or w % 32:
            raise ValueError(f"GraspDetector: H and W must be multiples of 32, got {h}x{w}")
        features = SwinEncoder(cfg.encoder, name="encoder")(normalize_images(images), train)
        fused = FusionDecoder(cfg.decoder_width, name="decoder")(features)
        return {
            level: GraspHead(cfg.head_width, cfg.n_angle_bins, cfg.n_classes, cfg.head_depth,
                             cfg.confidence_prior, name=f"head_{level}")(fused[level])
            for level in LEVELS
        }


def count_params(tree) -> int:
    """Number of scalars in a parameter pytree."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(tree))
