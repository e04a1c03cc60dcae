"""PyTorch reference: a Swin-T backbone forward and SGD train step at the same size and threads.

Runs in its own virtual environment (torch is not a dependency of the package)::

    python3 -m venv /tmp/torchbench && /tmp/torchbench/bin/pip install torch==2.13.0 numpy
    /tmp/torchbench/bin/python benchmarks/bench_torch.py --threads 2 --out /tmp/torch.json

The network is written here (timm needs torchvision, which does not install beside the CPU
torch wheel on this machine): the Swin-T detection backbone as in
``graspformer_jax.models.swin.SwinEncoder`` (patch embed, 2-2-6-2 blocks with window 7 and
shifted windows, relative position bias, patch merging, LayerNorm on the stride 8/16/32 maps),
channels-last, attention through ``F.scaled_dot_product_attention`` with the bias (and shift
mask) as an additive float mask. The train step's loss is the mean square of the three output
maps, the same toy loss as bench_model.py's JAX encoder step, so both do the same work.
Prints one JSON object (and writes it to ``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn


def window_partition(x: torch.Tensor, w: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * nW, w * w, C)."""
    b, h, wd, c = x.shape
    x = x.view(b, h // w, w, wd // w, w, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, w * w, c)


def window_reverse(x: torch.Tensor, w: int, h: int, wd: int) -> torch.Tensor:
    """(B * nW, w * w, C) -> (B, H, W, C)."""
    c = x.shape[-1]
    x = x.view(-1, h // w, wd // w, w, w, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, h, wd, c)


def relative_index(w: int) -> torch.Tensor:
    rows, cols = torch.meshgrid(torch.arange(w), torch.arange(w), indexing="ij")
    r, c = rows.flatten(), cols.flatten()
    return (r[:, None] - r[None, :] + w - 1) * (2 * w - 1) + (c[:, None] - c[None, :] + w - 1)


def shift_mask(h: int, wd: int, w: int, s: int) -> torch.Tensor:
    """(nW, N, N) additive mask: -100 between tokens of different shifted regions."""
    labels = torch.zeros(h, wd)
    count = 0
    for rs in (slice(0, -w), slice(-w, -s), slice(-s, None)):
        for cs in (slice(0, -w), slice(-w, -s), slice(-s, None)):
            labels[rs, cs] = count
            count += 1
    win = window_partition(labels[None, :, :, None], w)[..., 0]
    return (win[:, :, None] != win[:, None, :]).float() * -100.0


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, window: int, shift: int, size: int):
        super().__init__()
        self.heads, self.window = heads, min(window, size)
        self.shift = 0 if size <= window else shift
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.fc1, self.fc2 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)
        w = self.window
        self.table = nn.Parameter(torch.randn((2 * w - 1) ** 2, heads) * 0.02)
        self.register_buffer("index", relative_index(w), persistent=False)
        mask = shift_mask(size, size, w, self.shift) if self.shift else None
        self.register_buffer("mask", mask, persistent=False)

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        bw, n, c = x.shape
        q, k, v = self.qkv(x).view(bw, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        bias = self.table[self.index.flatten()].view(n, n, self.heads).permute(2, 0, 1)
        if self.mask is not None:
            nw = self.mask.shape[0]
            bias = (bias[None] + self.mask[:, None]).repeat(bw // nw, 1, 1, 1)
        else:
            bias = bias[None]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.proj(out.transpose(1, 2).reshape(bw, n, c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, wd, c = x.shape
        y = self.norm1(x)
        if self.shift:
            y = torch.roll(y, (-self.shift, -self.shift), (1, 2))
        y = window_reverse(self.attention(window_partition(y, self.window)), self.window, h, wd)
        if self.shift:
            y = torch.roll(y, (self.shift, self.shift), (1, 2))
        x = x + y
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class Merge(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.norm, self.reduction = nn.LayerNorm(4 * dim), nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], -1)
        return self.reduction(self.norm(x))


class SwinBackbone(nn.Module):
    """Swin-T detection backbone, (B, 3, S, S) -> LayerNormed maps at strides 8, 16, 32."""

    def __init__(self, size=224, dim=96, depths=(2, 2, 6, 2), heads=(3, 6, 12, 24), window=7):
        super().__init__()
        self.embed = nn.Conv2d(3, dim, 4, 4)
        self.embed_norm = nn.LayerNorm(dim)
        self.stages, self.merges, self.norms = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        side = size // 4
        for i, (d, h) in enumerate(zip(depths, heads, strict=True)):
            c = dim * 2**i
            self.stages.append(nn.Sequential(*[
                Block(c, h, window, 0 if j % 2 == 0 else window // 2, side) for j in range(d)]))
            self.merges.append(Merge(c) if i < len(depths) - 1 else nn.Identity())
            self.norms.append(nn.LayerNorm(c) if i > 0 else nn.Identity())
            side //= 2

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.embed_norm(self.embed(images).permute(0, 2, 3, 1))
        outs = []
        for i, (stage, merge, norm) in enumerate(zip(self.stages, self.merges, self.norms,
                                                     strict=True)):
            x = stage(x)
            if i > 0:
                outs.append(norm(x))
            x = merge(x)
        return outs


def timed(fn, warmup: int, repeats: int) -> dict:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times),
            "times_s": [round(t, 5) for t in times]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = SwinBackbone(args.size)
    result = {"torch": torch.__version__, "threads": torch.get_num_threads(),
              "params": sum(p.numel() for p in model.parameters()), "size": args.size,
              "load_average": [round(x, 2) for x in os.getloadavg()], "rows": []}
    model.eval()
    for batch in (1, 8):
        images = torch.randn(batch, 3, args.size, args.size)
        with torch.inference_mode():
            t = timed(lambda images=images: model(images), args.warmup, args.repeats)
        result["rows"].append({"what": "backbone forward", "batch": batch, **t,
                               "images_per_s": batch / t["median_s"]})
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
    images = torch.randn(8, 3, args.size, args.size)

    def train_step():
        opt.zero_grad(set_to_none=True)
        loss = sum(o.square().mean() for o in model(images))
        loss.backward()
        opt.step()

    t = timed(train_step, args.warmup, args.repeats)
    result["rows"].append({"what": "backbone train step", "batch": 8, **t,
                           "images_per_s": 8 / t["median_s"]})
    text = json.dumps(result, indent=1)
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.out)
    print(text)


if __name__ == "__main__":
    main()
