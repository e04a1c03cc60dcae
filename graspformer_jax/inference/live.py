"""A :class:`~graspformer_jax.inference.predictor.Predictor` over the live model: from
parameters, or from a training checkpoint (workdir, ``checkpoints/`` or one step's folder).

``open_predictor(path)`` opens either an exported bundle (``predictor.load``) or a checkpoint
(the CLIs reach it through ``options.open_cli_model``). Unlike the bundle loader this needs the
model definition, the configs and the checkpoint code.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from graspformer_jax.categories import names_for
from graspformer_jax.data.readers.vmrd import VMRD_CLASSES
from graspformer_jax.data.shards import MANIFEST
from graspformer_jax.data.transforms import parse_crop
from graspformer_jax.evaluation import candidates
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference import shipped
from graspformer_jax.inference.predictor import (
    InferenceError,
    Predictor,
    is_bundle,
    load,
    with_tta_spec,
)
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training.checkpoints import (
    CheckpointError,
    check_params_match,
    open_for_inference,
)


def device_function(model_cfg, top_k: int = 100, refine: bool = True, *,
                    ensemble: bool = False) -> Callable:
    """``f(params, images) -> candidates.device_outputs(...)`` for the live model (not jitted).
    ``ensemble``: ``params`` holds M members' parameters (every leaf (M, ...),
    :func:`stack_params`), whose raw head outputs (logits and regressions, per cell and level)
    are averaged over the members and decoded once, as one model's are."""
    model = GraspDetector(model_cfg)
    anchor_scale = float(model_cfg.anchor_scale)

    def heads(params, images):
        return model.apply({"params": params}, images, train=False)

    def run(params, images):
        if ensemble:
            each = jax.vmap(heads, in_axes=(0, None))(params, images)
            outputs = jax.tree.map(lambda x: x.mean(axis=0), each)
        else:
            outputs = heads(params, images)
        return candidates.device_outputs(outputs, anchor_scale, int(top_k), bool(refine))

    return run


def jitted_device_function(model_cfg, top_k: int = 100, refine: bool = True, *,
                           ensemble: bool = False) -> Callable:
    """``jax.jit(device_function(...))``, one per (frozen) model config and decoding
    settings: the predictors of one model in a process (the folds of a cross-validation, an
    evaluation after training) share its traces and executables instead of re-tracing the
    model (seconds) for each."""
    return _jitted_device_function(model_cfg, int(top_k), bool(refine), bool(ensemble))


@functools.lru_cache(maxsize=8)
def _jitted_device_function(model_cfg, top_k: int, refine: bool, ensemble: bool) -> Callable:
    return jax.jit(device_function(model_cfg, top_k, refine, ensemble=ensemble))


def stack_params(members: Sequence[Any], names: Sequence[str] | None = None) -> Any:
    """One tree whose leaves are the ``members``' (same structure and shapes) stacked on a
    new leading axis. Raises InferenceError naming the member (``names``) that does not fit."""
    if len(members) < 2:
        raise InferenceError(f"an ensemble needs 2 or more members, got {len(members)}")
    names = list(names or (f"member {i}" for i in range(len(members))))
    for name, other in zip(names[1:], members[1:], strict=True):
        try:
            check_params_match(other, members[0], name)
        except CheckpointError as err:
            raise InferenceError(f"{name}: its parameters do not fit {names[0]}'s (another "
                                 f"model config); an ensemble's members must be one model "
                                 f"({err})") from err
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *members)


def ensemble_from_params(model_cfg, members: Sequence[Any], image_size: int, *,
                         top_k: int = 100, refine: bool = True, names=None,
                         settings: DecodeSettings = DecodeSettings(), description: str = "",
                         **predictor_kwargs) -> Predictor:
    """A :class:`Predictor` over the ensemble of ``members`` (parameter trees of one model
    config; :func:`device_function` with ``ensemble=True``, jitted)."""
    run = jitted_device_function(model_cfg, top_k, refine, ensemble=True)
    return Predictor(run, stack_params(members, names), image_size=image_size,
                     settings=settings, n_classes=model_cfg.n_classes,
                     class_names=class_names_for(model_cfg),
                     description=description or f"ensemble of {len(members)}",
                     **predictor_kwargs)


def from_params(model_cfg, params, image_size: int, *, top_k: int = 100, refine: bool = True,
                crop="centre", settings: DecodeSettings = DecodeSettings(),
                description: str = "", **predictor_kwargs) -> Predictor:
    """A :class:`Predictor` running the live model (jitted) with ``params``
    (``predictor_kwargs``: its ``origin``, ``train_data``, ``foreign_crop``)."""
    return Predictor(jitted_device_function(model_cfg, top_k, refine), params,
                     image_size=image_size, crop=crop, settings=settings,
                     n_classes=model_cfg.n_classes, class_names=class_names_for(model_cfg),
                     description=description or "live model", **predictor_kwargs)


def class_names_for(model_cfg, manifest: dict | None = None) -> list[str] | None:
    """Category names of a multi-class model: from the training data's shard ``manifest``
    (its ``categories`` record) when given, else VMRD's for a 31-class model, else None."""
    if int(model_cfg.n_classes) <= 1:
        return None
    recorded = names_for(int(model_cfg.n_classes), (manifest or {}).get("categories"))
    if recorded is not None:
        return recorded
    return list(VMRD_CLASSES) if int(model_cfg.n_classes) == len(VMRD_CLASSES) else None


def training_manifest(train_cfg, checkpoint_dir=None) -> dict | None:
    """The shard manifest of the training data (``data.shards`` or ``<workdir>/data``; the
    val split first), or None when it cannot be found."""
    roots = []
    if train_cfg.data.shards:
        roots.append(Path(train_cfg.data.shards).expanduser())
    if checkpoint_dir is not None:
        p = Path(checkpoint_dir).absolute()
        for parent in (p, *p.parents[:3]):
            roots.append(parent / "data")
    for root in roots:
        for split in ("val", "train"):
            path = root / split / MANIFEST
            if path.is_file():
                try:
                    return json.loads(path.read_text())
                except json.JSONDecodeError:
                    continue
    return None


def training_crop(train_cfg, checkpoint_dir=None):
    """The label-free crop spec the training data was prepared with (read from the shard
    manifest of ``data.shards`` or of ``<workdir>/data``), or None when it cannot be found."""
    crop = (training_manifest(train_cfg, checkpoint_dir) or {}).get("config", {}).get("crop")
    return None if crop is None else parse_crop(crop)


def from_checkpoint(checkpoint_dir, *, which: str = "latest", top_k: int = 100, crop=None,
                    settings: DecodeSettings = DecodeSettings(),
                    foreign_crop: str = "centre") -> tuple[Predictor, Any]:
    """``(Predictor, TrainConfig)`` from a training workdir, its ``checkpoints/`` or a step
    folder (``training.checkpoints.open_for_inference``). ``which``: ``"latest"`` (the final
    parameters, default) or ``"best"`` (chosen on the validation split: report it only on
    other data); the Predictor's ``origin`` says which step and EMA or raw. ``crop`` None:
    the training data's crop (:func:`training_crop`), else ``"centre"``."""
    try:
        found = open_for_inference(checkpoint_dir, which=which)
    except CheckpointError as err:
        raise InferenceError(str(err)) from err
    cfg = found.cfg
    if crop is None:
        crop = training_crop(cfg, checkpoint_dir) or "centre"
    pred = from_params(cfg.model, found.params, cfg.data.image_size, top_k=top_k, crop=crop,
                       settings=settings, description=f"checkpoint {checkpoint_dir}",
                       origin=found.origin, train_data=found.train_data,
                       foreign_crop=foreign_crop)
    pred.class_names = class_names_for(cfg.model, training_manifest(cfg, checkpoint_dir))
    return pred, cfg


def open_predictor(path, *, crop=None, settings: DecodeSettings | None = None,
                   which: str = "latest", top_k: int = 100,
                   foreign_crop: str = "centre", tta: str | None = None,
                   precompile: bool = True) -> Predictor:
    """A bundle directory (has ``bundle.json``), a shipped model's name (``"cornell"``:
    ``inference.shipped``) or a training checkpoint (``which`` step: latest by default), as a
    Predictor; its ``origin`` records the step it holds. ``tta``: a test-time augmentation
    spec, ``"none"``, or None (a bundle's own; one pass for a checkpoint). A bundle is
    compiled at load unless ``precompile`` is False (``predictor.load``)."""
    directory = shipped.bundle_dir(path)
    if is_bundle(directory):
        return load(directory, crop=crop, settings=settings, foreign_crop=foreign_crop,
                    tta=tta, precompile=precompile)
    if not Path(path).exists():
        hint = shipped.missing_text(path) if shipped.is_model_name(str(path)) else \
            "no such checkpoint or bundle directory"
        raise InferenceError(f"{path}: {hint}")
    pred, _ = from_checkpoint(path, which=which, top_k=top_k, crop=crop,
                              settings=settings or DecodeSettings(), foreign_crop=foreign_crop)
    return with_tta_spec(pred, tta)
