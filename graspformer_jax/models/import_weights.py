"""Import official Swin Transformer weights (PyTorch state dicts) into the Flax encoder.

Supported layouts (detected from the keys, or forced with ``layout=``):

* ``official``: microsoft/Swin-Transformer classification releases and the detection backbone
  (``layers.{i}.downsample.*`` at the END of stage ``i``, i = 0..2);
* ``timm`` (>= 0.9): ``layers.{i}.downsample.*`` at the START of stage ``i``, i = 1..3.

Common to both: ``patch_embed.proj/norm``, ``layers.{i}.blocks.{j}.{norm1, attn.qkv,
attn.proj, attn.relative_position_bias_table, norm2, mlp.fc1, mlp.fc2}``. Wrappers ``model`` /
``state_dict`` / ``module`` and prefixes ``backbone.`` / ``module.`` / ``encoder.`` are removed.

Skipped: ``relative_position_index`` and ``attn_mask`` (constants rebuilt here), ``head.*``
(ImageNet classifier), the final ``norm.*`` (the classification models' last norm) and output
norms ``norm{i}`` of stages the config does not return.
The per-stage output norms ``norm{i}`` of the detection backbone exist only in detection
checkpoints: they are loaded when present and otherwise left at the model's fresh
initialisation (``merge_encoder_params`` keeps them).

Tensor layouts: Linear ``(out, in)`` -> Dense kernel ``(in, out)``; Conv2d ``(O, I, kh, kw)``
-> Conv kernel ``(kh, kw, I, O)``; LayerNorm ``weight`` -> ``scale``.

Files: ``.safetensors`` and ``.npz`` are read without torch; ``.pth`` / ``.pt`` / ``.bin`` /
``.ckpt`` need torch (optional extra ``graspformer-jax[torch]``).
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.configs import SwinConfig
from graspformer_jax.errors import GraspformerError
from graspformer_jax.fileio import atomic_write_bytes, atomic_write_json
from graspformer_jax.models.swin import SwinEncoder

ENCODER_FILE = "encoder_params.npz"
META_FILE = "encoder_meta.json"
SKIP_PATTERNS = (
    re.compile(r"(^|\.)relative_position_index$"),
    re.compile(r"(^|\.)attn_mask$"),
    re.compile(r"^head(\.|$)"),
    re.compile(r"^norm\.(weight|bias)$"),
    re.compile(r"^norm\d\.(weight|bias)$"),  # output norms of stages the config does not return
)
_WRAPPERS = ("model", "state_dict", "module", "model_state")
_PREFIXES = ("module.", "backbone.", "encoder.")


class WeightImportError(GraspformerError, ValueError):
    """A checkpoint does not fit the encoder config (missing key, shape mismatch, ...)."""


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a checkpoint file into ``{key: float32 ndarray}`` (wrappers and prefixes removed)."""
    path = Path(path)
    if not path.is_file():
        raise WeightImportError(f"{path}: no such checkpoint file")
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.numpy import load_file  # here: 0.5 s to import, only for this format

        raw = load_file(str(path))
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    elif suffix in (".pth", ".pt", ".bin", ".ckpt"):
        raw = _read_torch(path)
    else:
        raise WeightImportError(
            f"{path}: unknown checkpoint type {suffix!r} (use .pth/.pt/.bin, .safetensors, .npz)")
    return normalize_keys(raw, where=str(path))


def _read_torch(path: Path) -> dict:
    try:
        import torch
    except ImportError as err:
        raise WeightImportError(
            f"{path}: reading a PyTorch checkpoint needs torch (pip install "
            "'graspformer-jax[torch]'), or convert it to .safetensors / .npz first") from err
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    obj = _unwrap(obj, str(path))
    return {k: v.detach().float().numpy() for k, v in obj.items() if hasattr(v, "detach")}


def _unwrap(obj, where: str) -> dict:
    while isinstance(obj, dict):
        inner = next((obj[k] for k in _WRAPPERS if k in obj and isinstance(obj[k], dict)), None)
        if inner is None or any(k.startswith(("layers.", "patch_embed.")) for k in obj):
            return obj
        obj = inner
    raise WeightImportError(f"{where}: expected a state dict, got {type(obj).__name__}")


def normalize_keys(state: dict, where: str = "checkpoint") -> dict[str, np.ndarray]:
    """Unwrap ``model``/``state_dict`` and strip ``backbone.``/``module.``/``encoder.``."""
    state = _unwrap(state, where)
    if any(k.startswith("backbone.") for k in state):  # a detector checkpoint: keep its backbone
        state = {k: v for k, v in state.items() if k.startswith("backbone.")}
    out = {}
    for key, value in state.items():
        k = key
        changed = True
        while changed:
            changed = False
            for p in _PREFIXES:
                if k.startswith(p):
                    k, changed = k[len(p):], True
        out[k] = np.asarray(value, dtype=np.float32)
    return out


def detect_layout(state: dict[str, np.ndarray]) -> str:
    """``"official"`` (downsample at the end of stage i) or ``"timm"`` (at the start of i+1)."""
    stages = {int(m.group(1)) for k in state if (m := re.match(r"layers\.(\d+)\.downsample\.", k))}
    if not stages:
        return "official"  # single-stage model: both layouts agree
    return "official" if 0 in stages else "timm"


# ---------------------------------------------------------------------------------------------
# Mapping
# ---------------------------------------------------------------------------------------------


def encoder_param_shapes(config: SwinConfig) -> dict[str, tuple[int, ...]]:
    """``{"layers_0/blocks_0/attn/qkv/kernel": shape, ...}`` of the encoder (no compute)."""
    enc = SwinEncoder(config)
    shapes = jax.eval_shape(enc.init, jax.random.key(0), jnp.zeros((1, 64, 64, 3)))["params"]
    return {"/".join(str(getattr(p, "key", p)) for p in path): tuple(leaf.shape)
            for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]}


def source_key(param: str, layout: str) -> tuple[str, str]:
    """Flax param path -> (checkpoint key, transform) with transform in
    {"copy", "linear", "conv"}."""
    parts = param.split("/")
    leaf = parts[-1]
    if parts[-2] in ("norm", "norm1", "norm2") or re.fullmatch(r"norm\d", parts[0]):
        name = {"scale": "weight", "bias": "bias"}[leaf]
        module, transform = parts[:-1], "copy"
    elif leaf == "relative_position_bias_table":
        return ".".join(_torch_module(parts[:-1], layout) + [leaf]), "copy"
    else:
        name = {"kernel": "weight", "bias": "bias"}[leaf]
        module = parts[:-1]
        conv = module == ["patch_embed", "proj"]
        transform = ("conv" if conv else "linear") if leaf == "kernel" else "copy"
    return ".".join(_torch_module(module, layout) + [name]), transform


def _torch_module(parts: list[str], layout: str) -> list[str]:
    out = []
    for p in parts:
        m = re.fullmatch(r"(layers|blocks)_(\d+)", p)
        if m:
            out += [m.group(1), m.group(2)]
        else:
            out.append(p)
    if layout == "timm" and len(parts) > 1 and parts[1] == "downsample":
        stage = int(parts[0].split("_")[1])
        out[1] = str(stage + 1)
    return out


def _transform(value: np.ndarray, transform: str) -> np.ndarray:
    if transform == "linear":
        return value.T
    if transform == "conv":
        return value.transpose(2, 3, 1, 0)
    return value


def convert_state_dict(state: dict[str, np.ndarray], config: SwinConfig, layout: str = "auto",
                       where: str = "checkpoint"):
    """Map a normalised state dict onto the encoder's params.

    Returns ``(params, report)``: ``params`` a flat ``{path: ndarray}`` of every loaded encoder
    parameter; ``report`` a dict with ``layout``, ``loaded`` (checkpoint keys), ``skipped``
    (keys deliberately ignored) and ``fresh`` (encoder params not in the checkpoint: the output
    norms). Raises :class:`WeightImportError` on a missing key, a shape mismatch or checkpoint
    weights that the config has no place for (a different Swin size).
    """
    if layout == "auto":
        layout = detect_layout(state)
    if layout not in ("official", "timm"):
        raise WeightImportError(f"{where}: unknown layout {layout!r} (official, timm, auto)")
    shapes = encoder_param_shapes(config)
    params, loaded, fresh, missing, mismatched = {}, [], [], [], []
    for path, shape in shapes.items():
        key, transform = source_key(path, layout)
        if key not in state:
            if re.fullmatch(r"norm\d/(scale|bias)", path):
                fresh.append(path)  # detection-backbone output norm: not in classification ckpts
            else:
                missing.append(key)
            continue
        value = _transform(state[key], transform)
        if value.shape != shape:
            mismatched.append(f"{key}: checkpoint {state[key].shape} -> {value.shape}, "
                              f"model expects {shape}")
            continue
        params[path] = np.ascontiguousarray(value, dtype=np.float32)
        loaded.append(key)
    if missing:
        raise WeightImportError(
            f"{where}: {len(missing)} encoder weights missing for this config ({layout} layout), "
            f"e.g. {missing[:5]}")
    if mismatched:
        raise WeightImportError(
            f"{where}: {len(mismatched)} shape mismatches (wrong --config?): "
            + "; ".join(mismatched[:5]))
    used = set(loaded)
    skipped = sorted(k for k in state if k not in used and any(p.search(k) for p in SKIP_PATTERNS))
    unused = sorted(k for k in state if k not in used and k not in skipped)
    if unused:
        raise WeightImportError(
            f"{where}: {len(unused)} checkpoint weights have no place in this encoder config "
            f"({layout} layout; a larger model or another architecture?), e.g. {unused[:5]}")
    return params, {"layout": layout, "loaded": loaded, "skipped": skipped, "fresh": fresh}


# ---------------------------------------------------------------------------------------------
# Storage and merging
# ---------------------------------------------------------------------------------------------


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    """``{"a/b/c": x}`` -> ``{"a": {"b": {"c": x}}}``."""
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Inverse of :func:`unflatten` for nested mappings."""
    out = {}
    for k, v in tree.items():
        path = f"{prefix}{k}"
        if hasattr(v, "items"):
            out.update(flatten(v, path + "/"))
        else:
            out[path] = v
    return out


def save_encoder_params(params_flat: dict[str, np.ndarray], out_dir: str | os.PathLike,
                        meta: dict) -> Path:
    """Write ``out_dir/encoder_params.npz`` (flat '/'-joined keys) and ``encoder_meta.json``
    atomically (temp file + os.replace). Returns the .npz path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / ENCODER_FILE
    buf = io.BytesIO()
    np.savez(buf, **params_flat)
    atomic_write_bytes(target, buf.getvalue())
    atomic_write_json(out / META_FILE, meta)
    return target


def load_encoder_params(path: str | os.PathLike) -> dict:
    """Read an imported encoder (a directory written by ``experiments.import_swin`` or its
    ``encoder_params.npz``) as a nested dict of float32 arrays, the ``params["encoder"]`` tree
    of :class:`GraspDetector` (possibly without the fresh output norms)."""
    p = Path(path)
    if p.is_dir():
        p = p / ENCODER_FILE
    if not p.is_file():
        raise WeightImportError(f"{p}: no imported encoder here (run python -m "
                                "experiments.import_swin --src CKPT --config NAME --out DIR)")
    with np.load(p, allow_pickle=False) as z:
        return unflatten({k: z[k] for k in z.files})


def merge_encoder_params(params, encoder_params, key: str = "encoder"):
    """Return a copy of detector ``params`` with ``params[key]`` leaves replaced by those of
    ``encoder_params``. Leaves absent from ``encoder_params`` (the fresh output norms) keep
    their values. Raises :class:`WeightImportError` on an unknown path or a shape mismatch."""
    if key not in params:
        raise WeightImportError(f"merge_encoder_params: params have no {key!r} subtree")
    target = flatten(params[key])
    new = flatten(encoder_params)
    unknown = sorted(set(new) - set(target))
    if unknown:
        raise WeightImportError(
            f"merge_encoder_params: {len(unknown)} imported weights are not in the model, "
            f"e.g. {unknown[:5]} (imported with another --config?)")
    bad = [f"{k}: imported {np.shape(v)}, model {np.shape(target[k])}" for k, v in new.items()
           if np.shape(v) != np.shape(target[k])]
    if bad:
        raise WeightImportError(f"merge_encoder_params: shape mismatch: {bad[:5]}")
    merged = {k: jnp.asarray(new[k], dtype=target[k].dtype) if k in new else target[k]
              for k in target}
    out = dict(params)
    out[key] = unflatten(merged)
    return out


def import_checkpoint(src: str | os.PathLike, config: SwinConfig, out_dir=None,
                      layout: str = "auto", config_name: str | None = None):
    """Read ``src``, convert it for ``config`` and (if ``out_dir``) save it. Returns
    ``(nested encoder params, report)``."""
    state = read_state_dict(src)
    flat, report = convert_state_dict(state, config, layout, where=str(src))
    if out_dir is not None:
        meta = {"source": str(src), "config": config_name, "layout": report["layout"],
                "loaded": len(report["loaded"]), "skipped": report["skipped"],
                "fresh": report["fresh"]}
        save_encoder_params(flat, out_dir, meta)
    return unflatten(flat), report
