"""Fully convolutional multi-scale fusion decoder (PAN-style: lateral, top-down, bottom-up).

Inputs, for an image of H x W pixels and stage widths C3, C4, C5:

* ``s8``  (B, H/8,  W/8,  C3), ``s16`` (B, H/16, W/16, C4), ``s32`` (B, H/32, W/32, C5).

Steps (D = ``width``; every conv is conv -> GroupNorm -> GELU):

1. lateral 1x1 convs: ``l8, l16, l32`` all with D channels;
2. top-down: ``t32 = l32``; ``t16 = conv3x3(l16 + up2(t32))``; ``t8 = conv3x3(l8 + up2(t16))``
   (``up2`` = nearest-neighbour 2x up-sampling);
3. bottom-up: ``o8 = t8``; ``o16 = conv3x3(t16 + down2(o8))``; ``o32 = conv3x3(t32 + down2(o16))``
   (``down2`` = 3x3 stride-2 conv).

So every output level has seen the other two: ``o8`` the coarser ones through the top-down path,
``o32`` the finer ones through the bottom-up path, ``o16`` both. Output
``{"s8": (B, H/8, W/8, D), "s16": (B, H/16, W/16, D), "s32": (B, H/32, W/32, D)}``.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from graspformer_jax.models.head import ConvNormAct
from graspformer_jax.models.levels import LEVELS


def upsample2(x: jax.Array) -> jax.Array:
    """Nearest-neighbour 2x up-sampling, (B, h, w, C) -> (B, 2h, 2w, C)."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


class FusionDecoder(nn.Module):
    """Lateral + top-down + bottom-up fusion of three levels (see the module docstring)."""

    width: int

    @nn.compact
    def __call__(self, features: dict[str, jax.Array]) -> dict[str, jax.Array]:
        missing = [k for k in LEVELS if k not in features]
        if missing:
            raise ValueError(f"FusionDecoder needs levels {LEVELS}, missing {missing}")
        d = self.width
        lat = {k: ConvNormAct(d, kernel=1, name=f"lateral_{k}")(features[k]) for k in LEVELS}
        t32 = lat["s32"]
        t16 = ConvNormAct(d, name="top_down_s16")(lat["s16"] + upsample2(t32))
        t8 = ConvNormAct(d, name="top_down_s8")(lat["s8"] + upsample2(t16))
        o8 = t8
        o16 = ConvNormAct(d, name="bottom_up_s16")(
            t16 + ConvNormAct(d, strides=2, name="down_s8")(o8))
        o32 = ConvNormAct(d, name="bottom_up_s32")(
            t32 + ConvNormAct(d, strides=2, name="down_s16")(o16))
        return {"s8": o8, "s16": o16, "s32": o32}
