"""GraspDetector = Swin encoder + fusion decoder + per-level grasp heads, one typed config.

Example::

    model = GraspDetector(detector_config("swin_cpu"))  # from graspformer_jax.configs
    variables = model.init(jax.random.key(0), jnp.zeros((1, 224, 224, 3), jnp.uint8))
    outputs = model.apply(variables, images)  # images (B, H, W, 3) uint8 RGB, H, W % 32 == 0
    outputs["s8"].confidence  # (B, H/8, W/8) logits
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from graspformer_jax.configs.model import DetectorConfig
from graspformer_jax.models.decoder import FusionDecoder
from graspformer_jax.models.head import GraspHead, GraspHeadOutput
from graspformer_jax.models.levels import LEVELS
from graspformer_jax.models.swin import SwinEncoder

IMAGENET_MEAN = (0.485 * 255, 0.456 * 255, 0.406 * 255)
IMAGENET_STD = (0.229 * 255, 0.224 * 255, 0.225 * 255)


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
