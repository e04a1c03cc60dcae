"""Swin Transformer encoder (Liu et al. 2021) as pure Flax Linen modules, NHWC throughout.

The block follows the official Swin *detection* backbone: LayerNorm, pad the map right/bottom to
a window multiple, cyclic shift by ``-shift`` (odd blocks), window attention with the learned
relative position bias and the shifted-window mask, reverse shift, crop, residual; then
LayerNorm + MLP (exact erf GELU) + residual. Stochastic depth uses the ``"drop_path"`` rng.

When a stage's map is no larger than the window, the window shrinks and the shift goes, by one
of two rules (``SwinConfig.window_rule``): ``"timm"`` (the default) applies the classification
models' rule per axis as timm does: on each axis whose side is no larger than the window, the
window becomes that side and that axis is not shifted; ``"official"`` is the rule of the
official classification code: when the SMALLER side of the map is no larger than the window,
the window becomes that side on both axes and no axis is shifted. The two agree on square maps
(every size where the reference weights were trained) and differ on non-square ones, e.g. the
7 x 14 last stage of a 224 x 448 input. The default is timm's because timm is the reference
the importer's parity tests check against and the implementation users' fine-tuned weights
come from; the official rule is there to reproduce the official code at non-square sizes. The
relative position bias table always has the full ``((2w - 1)**2, heads)`` shape so that weights
trained at any size import; a shrunk window reads the centre part of it (the offsets it can see).

Parameter names mirror the official state dict (``patch_embed``, ``layers_{i}/blocks_{j}/...``,
``layers_{i}/downsample`` at the END of stage ``i``, output norms ``norm{i}``), which keeps the
importer (``import_weights.py``) a plain renaming.
"""

from __future__ import annotations

from functools import lru_cache

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.configs.model import SwinConfig
from graspformer_jax.models import initializers
from graspformer_jax.models.levels import level_name

LN_EPS = 1e-5  # PyTorch's LayerNorm default (Flax's is 1e-6)
WINDOW_RULES = ("timm", "official")  # see the module docstring and window_geometry
# The official init is timm's trunc_normal_(std=0.02), whose bounds are +-2 in absolute units
# (+-100 std): in effect a plain normal, drawn here with the fast-compiling initialiser.
TRUNC_NORMAL_002 = initializers.normal(0.02)


# ---------------------------------------------------------------------------------------------
# Trace-time NumPy constants
# ---------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def relative_position_index(window: tuple[int, int], table_window: int) -> np.ndarray:
    """(wh*ww, wh*ww) int32 index into the ((2*table_window - 1)**2, heads) bias table.

    For window coordinates (r, c) of tokens i and j:
    ``index = (r_i - r_j + t - 1) * (2t - 1) + (c_i - c_j + t - 1)``, ``t = table_window``
    (the official Swin index when the window is ``t x t``).
    """
    wh, ww = window
    rows, cols = np.meshgrid(np.arange(wh), np.arange(ww), indexing="ij")
    r, c = rows.reshape(-1), cols.reshape(-1)
    t = table_window
    idx = (r[:, None] - r[None, :] + t - 1) * (2 * t - 1) + (c[:, None] - c[None, :] + t - 1)
    return idx.astype(np.int32)


def _region_labels(length: int, window: int, shift: int) -> np.ndarray:
    """Labels of the 3 shifted regions along one axis of a padded map: [0, L-w), [L-w, L-s),
    [L-s, L)."""
    lab = np.zeros(length, np.int32)
    lab[length - window:] = 1
    if shift > 0:
        lab[length - shift:] = 2
    return lab


@lru_cache(maxsize=64)
def shifted_window_mask(padded: tuple[int, int], window: tuple[int, int],
                        shift: tuple[int, int]) -> np.ndarray | None:
    """(nW, N, N) float32 additive mask (0 or -100) for shifted windows, or None without shift.

    ``padded`` is the padded map (Hp, Wp); windows are numbered row-major, ``N = wh*ww``.
    Tokens from different regions of the 3x3 labelling of the (shifted) map get -100.
    """
    if shift == (0, 0):
        return None
    hp, wp = padded
    lab = (_region_labels(hp, window[0], shift[0])[:, None] * 3
           + _region_labels(wp, window[1], shift[1])[None, :])
    win = window_partition_np(lab, window)  # (nW, N)
    return np.where(win[:, :, None] != win[:, None, :], -100.0, 0.0).astype(np.float32)


def window_partition_np(x: np.ndarray, window: tuple[int, int]) -> np.ndarray:
    """(H, W) -> (nW, wh*ww), row-major windows."""
    h, w = x.shape
    wh, ww = window
    return x.reshape(h // wh, wh, w // ww, ww).transpose(0, 2, 1, 3).reshape(-1, wh * ww)


def window_geometry(h: int, w: int, window: int, shift: int, rule: str = "timm"):
    """Effective (window, shift) per axis for an (h, w) map, and the padded size (Hp, Wp).

    ``rule="timm"``: per axis, a side no larger than the window becomes the window on that axis,
    unshifted. ``rule="official"``: if ``min(h, w) <= window``, the window is ``min(h, w)`` on
    both axes and nothing shifts. Sides that are not window multiples are padded up.
    """
    if rule == "official":
        side = min(h, w)
        win, sh = ((side, side), (0, 0)) if side <= window else ((window, window), (shift, shift))
    elif rule == "timm":
        win = (min(window, h), min(window, w))
        sh = (0 if h <= window else shift, 0 if w <= window else shift)
    else:
        raise ValueError(f"window_geometry: unknown rule {rule!r}; known: {WINDOW_RULES}")
    padded = (-(-h // win[0]) * win[0], -(-w // win[1]) * win[1])
    return win, sh, padded


# ---------------------------------------------------------------------------------------------
# Modules
# ---------------------------------------------------------------------------------------------


def _layer_norm(name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LN_EPS, name=name)


def _dense(features: int, name: str, use_bias: bool = True) -> nn.Dense:
    return nn.Dense(features, use_bias=use_bias, name=name,
                    kernel_init=TRUNC_NORMAL_002,
                    bias_init=nn.initializers.zeros)


def window_partition(x: jax.Array, window: tuple[int, int]) -> jax.Array:
    """(B, H, W, C) -> (B*nW, wh*ww, C), windows row-major per image."""
    b, h, w, c = x.shape
    wh, ww = window
    x = x.reshape(b, h // wh, wh, w // ww, ww, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, wh * ww, c)


def window_reverse(windows: jax.Array, window: tuple[int, int], h: int, w: int) -> jax.Array:
    """(B*nW, wh*ww, C) -> (B, H, W, C), inverse of :func:`window_partition`."""
    wh, ww = window
    c = windows.shape[-1]
    x = windows.reshape(-1, h // wh, w // ww, wh, ww, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, h, w, c)


class DropPath(nn.Module):
    """Stochastic depth: zero a residual branch per sample with probability ``rate``."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        if not train or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        shape = (x.shape[0],) + (1,) * (x.ndim - 1)
        mask = jax.random.bernoulli(self.make_rng("drop_path"), keep, shape)
        return x * mask.astype(x.dtype) / keep


class WindowAttention(nn.Module):
    """Multi-head self-attention inside windows with a relative position bias.

    Input (B*nW, N, C) with N = wh*ww; ``mask`` (nW, N, N) or None. Output (B*nW, N, C).
    """

    dim: int
    num_heads: int
    window_size: int  # table window (the configured w)
    qkv_bias: bool = True

    @nn.compact
    def __call__(self, x: jax.Array, window: tuple[int, int], mask: np.ndarray | None) -> jax.Array:
        bw, n, c = x.shape
        hd = c // self.num_heads
        t = self.window_size
        table = self.param("relative_position_bias_table", TRUNC_NORMAL_002,
                           ((2 * t - 1) ** 2, self.num_heads))
        qkv = _dense(3 * c, "qkv", self.qkv_bias)(x)
        qkv = qkv.reshape(bw, n, 3, self.num_heads, hd).transpose(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (BW, heads, N, hd)
        attn = jnp.einsum("bhnd,bhmd->bhnm", q * (hd**-0.5), k)
        index = relative_position_index(tuple(window), t)
        bias = table[index.reshape(-1)].reshape(n, n, self.num_heads).transpose(2, 0, 1)
        attn = attn + bias[None].astype(attn.dtype)
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.reshape(bw // nw, nw, self.num_heads, n, n)
            attn = attn + jnp.asarray(mask, attn.dtype)[None, :, None]
            attn = attn.reshape(bw, self.num_heads, n, n)
        attn = jax.nn.softmax(attn, axis=-1)
        out = jnp.einsum("bhnm,bhmd->bhnd", attn, v).transpose(0, 2, 1, 3).reshape(bw, n, c)
        return _dense(c, "proj")(out)


class SwinBlock(nn.Module):
    """One Swin block on a (B, H, W, C) map; ``shift`` is the configured shift (0 or w//2)."""

    dim: int
    num_heads: int
    window_size: int
    shift: int
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    drop_path: float = 0.0
    window_rule: str = "timm"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        b, h, w, c = x.shape
        win, sh, (hp, wp) = window_geometry(h, w, self.window_size, self.shift, self.window_rule)
        y = _layer_norm("norm1")(x)
        y = jnp.pad(y, ((0, 0), (0, hp - h), (0, wp - w), (0, 0)))
        if sh != (0, 0):
            y = jnp.roll(y, (-sh[0], -sh[1]), axis=(1, 2))
        mask = shifted_window_mask((hp, wp), win, sh)
        attn = WindowAttention(self.dim, self.num_heads, self.window_size, self.qkv_bias,
                               name="attn")
        y = window_reverse(attn(window_partition(y, win), win, mask), win, hp, wp)
        if sh != (0, 0):
            y = jnp.roll(y, sh, axis=(1, 2))
        y = y[:, :h, :w, :]
        drop = DropPath(self.drop_path)
        x = x + drop(y, train)
        y = _layer_norm("norm2")(x)
        y = Mlp(int(c * self.mlp_ratio), name="mlp")(y)
        return x + drop(y, train)


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2 (channels-last)."""

    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        x = jax.nn.gelu(_dense(self.hidden, "fc1")(x), approximate=False)
        return _dense(c, "fc2")(x)


class PatchMerging(nn.Module):
    """(B, H, W, C) -> (B, ceil(H/2), ceil(W/2), 2C): 2x2 neighbours concatenated in the
    official order x0=(0::2, 0::2), x1=(1::2, 0::2), x2=(0::2, 1::2), x3=(1::2, 1::2)
    (rows, cols), LayerNorm(4C), Linear 4C -> 2C without bias. Odd sides are zero-padded."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        x = jnp.pad(x, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
        x = jnp.concatenate([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2],
                             x[:, 1::2, 1::2]], axis=-1)
        x = _layer_norm("norm")(x)
        return _dense(2 * c, "reduction", use_bias=False)(x)


class PatchEmbed(nn.Module):
    """(B, H, W, 3) -> (B, H/p, W/p, C): p x p stride-p conv, then LayerNorm."""

    embed_dim: int
    patch_size: int = 4

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.patch_size
        x = nn.Conv(self.embed_dim, (p, p), strides=(p, p), padding="VALID", name="proj",
                    kernel_init=initializers.lecun_normal())(x)
        return _layer_norm("norm")(x)


class SwinStage(nn.Module):
    """Blocks of one stage (W-MSA on even, SW-MSA on odd blocks) and, if ``downsample``, the
    patch merging that ends it. Returns (stage output before merging, merged map or None)."""

    dim: int
    depth: int
    num_heads: int
    window_size: int
    mlp_ratio: float
    qkv_bias: bool
    drop_paths: tuple[float, ...]
    downsample: bool
    remat: bool = False
    window_rule: str = "timm"

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False):
        # nn.remat keeps the parameter names; ``train`` (argument 2, counting self) is static.
        block = nn.remat(SwinBlock, static_argnums=(2,)) if self.remat else SwinBlock
        for j in range(self.depth):
            shift = 0 if j % 2 == 0 else self.window_size // 2
            x = block(self.dim, self.num_heads, self.window_size, shift, self.mlp_ratio,
                      self.qkv_bias, self.drop_paths[j], self.window_rule,
                      name=f"blocks_{j}")(x, train)
        merged = PatchMerging(name="downsample")(x) if self.downsample else None
        return x, merged


class SwinEncoder(nn.Module):
    """Swin Transformer backbone.

    Input (B, H, W, 3) float, already normalised, H and W multiples of ``patch_size * 2**3``
    for exact strides. Returns ``{level_name(stride): (B, H/stride, W/stride, C*2**i)}`` (e.g.
    ``"s8"``) for the stages in ``config.out_indices``, each through its own LayerNorm ``norm{i}``.
    """

    config: SwinConfig

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False) -> dict[str, jax.Array]:
        cfg = self.config
        x = PatchEmbed(cfg.embed_dim, cfg.patch_size, name="patch_embed")(images)
        rates = np.linspace(0.0, cfg.drop_path_rate, sum(cfg.depths)).tolist()
        last = max(cfg.out_indices)
        outputs = {}
        start = 0
        for i in range(last + 1):
            d = cfg.depths[i]
            stage = SwinStage(cfg.stage_dim(i), d, cfg.num_heads[i], cfg.window_size,
                              cfg.mlp_ratio, cfg.qkv_bias, tuple(rates[start:start + d]),
                              downsample=i < last, remat=cfg.remat,
                              window_rule=cfg.window_rule, name=f"layers_{i}")
            start += d
            out, x = stage(x, train)
            if i in cfg.out_indices:
                stride = cfg.patch_size * 2**i
                outputs[level_name(stride)] = _layer_norm(f"norm{i}")(out)
        return outputs
