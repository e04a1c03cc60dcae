"""Export a checkpoint's model as a self-contained inference bundle (``predictor.load`` opens
it): a serialized ``jax.export`` of ``f(params, images) -> device outputs``, the parameters
(msgpack and orbax), the training config and ``bundle.json`` (layout in ``predictor.py``)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from jax import export

from graspformer_jax.configs import save_config, to_dict
from graspformer_jax.evaluation import tta as tta_lib
from graspformer_jax.inference.live import (
    class_names_for,
    jitted_device_function,
    training_manifest,
)
from graspformer_jax.inference.predictor import (
    BUNDLE_FORMAT,
    BUNDLE_JSON,
    BUNDLE_VERSION,
    EXPORTED_FILE,
    ORBAX_DIR,
    PARAMS_FILE,
    DecodeSettings,
    InferenceError,
)
from graspformer_jax.training.rundir import CONFIG_FILE


def export_function(model_cfg, params, image_size: int, *, top_k: int = 100,
                    refine: bool = True, symbolic_batch: bool = True,
                    platforms=("cpu", "cuda")):
    """``jax.export`` of :func:`device_function` for (B, S, S, 3) uint8 images; B symbolic
    when possible (else 1), lowered for ``platforms`` when possible (else the default one).
    Returns ``(exported, info)``."""
    fn = jitted_device_function(model_cfg, top_k, refine)
    pspec = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), params)
    errors = []
    for sym in ((True, False) if symbolic_batch else (False,)):
        batch = export.symbolic_shape("b")[0] if sym else 1
        spec = jax.ShapeDtypeStruct((batch, image_size, image_size, 3), jnp.uint8)
        for plats in (tuple(platforms), None):
            try:
                kwargs = {} if plats is None else {"platforms": plats}
                exp = export.export(fn, **kwargs)(pspec, spec)
            except Exception as err:  # lowering failures come in several types
                errors.append(f"batch {'b' if sym else 1}, platforms {plats}: "
                              f"{type(err).__name__}: {str(err)[:200]}")
                continue
            return exp, {"symbolic_batch": sym, "platforms": list(exp.platforms),
                         "fallbacks": errors}
    raise InferenceError("jax.export failed: " + " | ".join(errors))


def _max_abs_diff(a: dict, b: dict) -> dict:
    return {k: float(np.max(np.abs(np.asarray(a[k], np.float64) - np.asarray(b[k], np.float64))))
            if np.size(a[k]) else 0.0 for k in a}


def _checked_tta(spec: str | None) -> str | None:
    """The canonical text of a test-time augmentation spec (None for none); InferenceError
    for a bad one, before anything is exported."""
    try:
        return tta_lib.canonical_spec(spec)
    except ValueError as err:
        raise InferenceError(str(err)) from err


def export_bundle(train_cfg, params, out_dir, *, top_k: int = 100, crop="centre",
                  settings: DecodeSettings = DecodeSettings(), refine: bool = True,
                  symbolic_batch: bool = True, source: str = "", step: int | None = None,
                  origin: dict | None = None, train_data: dict | None = None,
                  tta: str | None = None, verify: bool = True,
                  overwrite: bool = False) -> dict:
    """Write an inference bundle for ``train_cfg.model`` at ``train_cfg.data.image_size``.

    ``origin`` (``step``, ``which``, ``params``: ema / raw) and ``train_data`` (the training
    images' ``source_ids`` and ``source_sizes``) are recorded in ``bundle.json``, and so is
    ``tta`` (a test-time augmentation spec that ``inference.load`` applies; None: one pass)
    (``training.checkpoints.open_for_inference`` gives both); ``step`` alone is the older
    form of ``origin``.

    The folder is assembled under a temporary name beside ``out_dir`` and renamed at the end
    (an existing ``out_dir`` is replaced only with ``overwrite``). With ``verify`` the
    deserialized function is run on random images and compared with the live model (the
    differences go into ``bundle.json``). Returns the bundle.json contents.
    """
    out_dir = Path(out_dir).absolute()
    if out_dir.exists() and not overwrite:
        raise InferenceError(f"{out_dir}: exists; pass overwrite (--force) to replace it")
    model_cfg, size = train_cfg.model, int(train_cfg.data.image_size)
    tta = _checked_tta(tta)
    params = jax.device_get(params)
    t0 = time.perf_counter()
    exported, info = export_function(model_cfg, params, size, top_k=top_k, refine=refine,
                                     symbolic_batch=symbolic_batch)
    export_s = time.perf_counter() - t0
    verification = None
    if verify:
        restored = export.deserialize(exported.serialize())
        n = 2 if info["symbolic_batch"] else 1
        images = np.random.default_rng(0).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
        got = restored.call(params, images)
        want = jitted_device_function(model_cfg, top_k, refine)(params, images)
        verification = {"images": n, "max_abs_diff": _max_abs_diff(got, want)}
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    try:
        (tmp / EXPORTED_FILE).write_bytes(exported.serialize())
        (tmp / PARAMS_FILE).write_bytes(serialization.msgpack_serialize(params))
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(tmp / ORBAX_DIR, params)
        ckpt.wait_until_finished()
        ckpt.close()
        save_config(train_cfg, tmp / CONFIG_FILE)
        meta = {
            "format": BUNDLE_FORMAT, "format_version": BUNDLE_VERSION,
            "image_size": size, "crop": crop if isinstance(crop, str) else list(crop),
            "n_classes": int(model_cfg.n_classes), "n_angle_bins": int(model_cfg.n_angle_bins),
            "anchor_scale": float(model_cfg.anchor_scale), "top_k": int(top_k),
            "refine_angle": bool(refine), "decode": dataclasses.asdict(settings), "tta": tta,
            "exported": EXPORTED_FILE, "params": PARAMS_FILE, "params_orbax": ORBAX_DIR,
            "class_names": class_names_for(
                model_cfg, training_manifest(train_cfg, source or None)),
            "config": CONFIG_FILE, "inputs": "params (pytree), images (B, S, S, 3) uint8 RGB",
            "outputs": {"grasps": "(B, K, 5) x, y, w, h (input px), theta (rad, may be +pi/2)",
                        "classes": "(B, K) int32", "scores": "(B, K) float32, descending",
                        "heatmap": "(B, S/8, S/8) graspable score in [0, 1]"},
            **info, "export_seconds": round(export_s, 2), "verification": verification,
            "model": to_dict(model_cfg), "source": str(source),
            "step": step if origin is None else origin["step"], "origin": origin or {},
            "train_data": train_data or {}, "jax_version": jax.__version__,
        }
        (tmp / BUNDLE_JSON).write_text(json.dumps(meta, indent=2) + "\n")
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta
