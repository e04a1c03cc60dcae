"""Pixel-level grasp head and the box parameterisation shared by the loss and the decoder.

Per cell of a level with stride ``s`` (pixels of the input image per cell) the head predicts

* ``confidence`` (B, h, w): logit that the cell holds a grasp centre;
* ``box`` (B, h, w, 4): raw ``(tx, ty, tw, th)``; :func:`decode_box` maps it to pixels:
  ``x = (col + sigmoid(tx)) * s``, ``y = (row + sigmoid(ty)) * s`` (the centre, inside the cell),
  ``w = anchor * exp(clip(tw, -6, 6))``, ``h = anchor * exp(clip(th, -6, 6))`` with
  ``anchor = anchor_scale * s`` pixels; ``w`` is the gripper opening, ``h`` the jaw size
  (the grasp convention of ``geometry.py``);
* ``angle`` (B, h, w, n_angle_bins): logits over equal bins of [-90 deg, 90 deg)
  (``geometry.angle_to_bin`` / ``bin_to_angle``);
* ``category`` (B, h, w, n_classes): class logits.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from graspformer_jax.models import initializers

BOX_LOG_CLIP = 6.0


@struct.dataclass
class GraspHeadOutput:
    """Raw head outputs of one level of h x w cells (see the module docstring)."""

    confidence: jax.Array  # (B, h, w) logits
    box: jax.Array  # (B, h, w, 4) raw (tx, ty, tw, th)
    angle: jax.Array  # (B, h, w, n_angle_bins) logits
    category: jax.Array  # (B, h, w, n_classes) logits


def decode_box(raw: jax.Array, stride: float, anchor: float) -> jax.Array:
    """Raw (B, h, w, 4) ``(tx, ty, tw, th)`` -> (B, h, w, 4) ``(x, y, w, h)`` in input pixels.

    ``x = (col + sigmoid(tx)) * stride``, ``y = (row + sigmoid(ty)) * stride``,
    ``w = anchor * exp(clip(tw, -6, 6))``, ``h = anchor * exp(clip(th, -6, 6))``;
    ``anchor`` is in pixels (``anchor_scale * stride``). Pure jnp, differentiable.
    """
    h, w = raw.shape[-3], raw.shape[-2]
    rows = jnp.arange(h, dtype=raw.dtype)[:, None]
    cols = jnp.arange(w, dtype=raw.dtype)[None, :]
    x = (cols + jax.nn.sigmoid(raw[..., 0])) * stride
    y = (rows + jax.nn.sigmoid(raw[..., 1])) * stride
    size = anchor * jnp.exp(jnp.clip(raw[..., 2:4], -BOX_LOG_CLIP, BOX_LOG_CLIP))
    return jnp.concatenate([x[..., None], y[..., None], size], axis=-1)


def prior_logit(prior: float) -> float:
    """Bias that makes ``sigmoid(bias) == prior`` (focal-loss style initialisation)."""
    return math.log(prior / (1.0 - prior))


def group_norm(width: int, name: str) -> nn.GroupNorm:
    """GroupNorm with the largest group count in (32, 16, 8, 4, 2, 1) that leaves >= 4 channels
    per group (no BatchNorm anywhere: the train state is params only)."""
    groups = next(g for g in (32, 16, 8, 4, 2, 1) if width % g == 0 and width // g >= 4 or g == 1)
    return nn.GroupNorm(num_groups=groups, epsilon=1e-5, name=name)


class ConvNormAct(nn.Module):
    """k x k conv (stride ``strides``, SAME padding) -> GroupNorm -> GELU; NHWC."""

    features: int
    kernel: int = 3
    strides: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        pad = self.kernel // 2
        x = nn.Conv(self.features, (self.kernel, self.kernel), strides=(self.strides,) * 2,
                    padding=((pad, pad), (pad, pad)), use_bias=False, name="conv",
                    kernel_init=initializers.he_normal())(x)
        x = group_norm(self.features, "norm")(x)
        return jax.nn.gelu(x, approximate=False)


class GraspHead(nn.Module):
    """One level's head: ``depth`` x (3x3 conv, GroupNorm, GELU) of ``width`` channels, then four
    1x1 convs. Input (B, h, w, D); output :class:`GraspHeadOutput`.

    The confidence bias starts at ``prior_logit(confidence_prior)`` so that the initial
    confidence is ~``confidence_prior`` everywhere and the loss starts small and stable; the box
    kernel starts small so that boxes start near the cell centre with anchor size.
    """

    width: int
    n_angle_bins: int
    n_classes: int
    depth: int = 2
    confidence_prior: float = 0.01

    @nn.compact
    def __call__(self, x: jax.Array) -> GraspHeadOutput:
        for i in range(self.depth):
            x = ConvNormAct(self.width, name=f"tower_{i}")(x)

        def out(features, name, bias_init=nn.initializers.zeros, std=0.01):
            return nn.Conv(features, (1, 1), name=name, bias_init=bias_init,
                           kernel_init=initializers.normal(std))(x)

        conf_bias = nn.initializers.constant(prior_logit(self.confidence_prior))
        return GraspHeadOutput(
            confidence=out(1, "confidence", conf_bias)[..., 0],
            box=out(4, "box", std=0.001),
            angle=out(self.n_angle_bins, "angle"),
            category=out(self.n_classes, "category"),
        )
