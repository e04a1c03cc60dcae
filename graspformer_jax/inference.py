"""Run a grasp detector on images: from an exported bundle (no model or training code needed) or
from a training checkpoint.

    bundle = graspformer_jax.inference.load("bundle/")
    grasps = bundle.predict(image_rgb)          # list of dicts in the image's own pixels

A **bundle** (written by :func:`export_bundle`, CLI ``python -m experiments.export``) is a folder::

    bundle.json            format, image size, crop policy, decode settings, I/O description
    config.json            the training run's TrainConfig (for reference)
    inference.jaxexport    serialized ``jax.export`` of ``f(params, images) -> device outputs``
    params.msgpack         the parameters, one portable file (``flax.serialization``)
    params_orbax/          the same parameters as an orbax checkpoint

The exported function takes ``params`` and ``images`` (B, S, S, 3) uint8 RGB (B symbolic when the
export allowed it) and returns ``decode.device_outputs``: the top-K candidate grasps per image
(``grasps`` (B, K, 5), ``classes``, ``scores``) and the graspable-score ``heatmap``
(B, S/8, S/8). The host then applies the score threshold and rotated NMS
(``decode.select_grasps``) and maps the grasps back to the source image through the label-free
crop (``transforms.to_original``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from graspformer_jax import transforms
from graspformer_jax.evaluation import decode

BUNDLE_FORMAT = "graspformer-bundle"
BUNDLE_VERSION = 1
BUNDLE_JSON = "bundle.json"
EXPORTED_FILE = "inference.jaxexport"
PARAMS_FILE = "params.msgpack"
ORBAX_DIR = "params_orbax"
CONFIG_FILE = "config.json"


class InferenceError(RuntimeError):
    """A bundle or checkpoint that cannot be used, or an input that does not fit it."""


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
    """Host-side decoding: keep scores >= ``score_threshold``, rotated NMS at ``nms_iou``
    (per class when ``class_aware``), at most ``max_per_class`` of one class (None: no cap)
    and ``max_grasps`` per image (None: all)."""

    score_threshold: float = 0.0
    nms_iou: float = 0.5
    max_grasps: int | None = 10
    class_aware: bool = True
    max_per_class: int | None = None

    def select_kwargs(self) -> dict:
        """The keywords of ``decode.select_grasps`` / ``select_candidates``."""
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Prediction:
    """One image's result. ``grasps`` (K, 7) ``[x, y, w, h, theta (rad), class, score]`` in the
    source image's pixels; ``input_grasps`` the same in model-input pixels; ``heatmap``
    (S/8, S/8) graspable score; ``input_image`` the (S, S, 3) model input; ``crop_box``
    ``(x0, y0, side)`` in source pixels."""

    grasps: np.ndarray
    input_grasps: np.ndarray
    heatmap: np.ndarray
    input_image: np.ndarray
    crop_box: tuple

    def records(self, class_names=None) -> list[dict]:
        return decode.grasp_records(self.grasps, class_names)


def resolve_crop(spec, width: int, height: int) -> tuple[int, int, int]:
    """Label-free crop box for a ``width x height`` image: ``"centre"``, ``"pad"``, ``"full"``
    or ``(x0, y0, side)`` / ``"x0,y0,side"`` (see ``preparation.resolve_crop``)."""
    from graspformer_jax.preparation import resolve_crop as _resolve

    if isinstance(spec, str) and "," in spec:
        spec = tuple(int(v) for v in spec.split(","))
    return _resolve(spec, width, height)


class Predictor:
    """Detector + host decoding over one fixed input size.

    ``run`` is ``f(params, images (B, S, S, 3) uint8) -> device outputs`` (NumPy or jax
    arrays); ``batch`` is the fixed batch size ``run`` accepts, or None for any.
    """

    def __init__(self, run: Callable, params: Any, *, image_size: int, crop="centre",
                 settings: DecodeSettings = DecodeSettings(), batch: int | None = None,
                 n_classes: int = 1, class_names=None, description: str = ""):
        self._run = run
        self.n_classes = int(n_classes)
        self.params = params
        self.image_size = int(image_size)
        self.crop = crop
        self.settings = settings
        self.batch = batch
        self.class_names = class_names
        self.description = description

    def run_batch(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """Device outputs for (B, S, S, 3) uint8 images (padded to the fixed batch if any)."""
        images = np.asarray(images)
        s = self.image_size
        if images.ndim != 4 or images.shape[1:] != (s, s, 3):
            raise InferenceError(f"images must be (B, {s}, {s}, 3) for this model, got "
                                 f"{images.shape}")
        images = images.astype(np.uint8, copy=False)
        if self.batch is None:
            return {k: np.asarray(v) for k, v in self._run(self.params, images).items()}
        parts = []
        for i in range(0, len(images), self.batch):
            chunk = images[i: i + self.batch]
            pad = self.batch - len(chunk)
            if pad:
                chunk = np.concatenate([chunk, np.zeros((pad, s, s, 3), np.uint8)])
            out = {k: np.asarray(v) for k, v in self._run(self.params, chunk).items()}
            parts.append({k: v[: len(chunk) - pad] for k, v in out.items()})
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def detect_batch(self, images: np.ndarray, settings: DecodeSettings | None = None):
        """(B, S, S, 3) model inputs -> (list of (K, 7) rows in input pixels, heatmaps)."""
        st = settings or self.settings
        out = self.run_batch(images)
        rows = decode.select_candidates(out, **st.select_kwargs())
        return rows, out["heatmap"]

    def prepare(self, image_rgb: np.ndarray, crop=None) -> tuple[np.ndarray, tuple]:
        """Source image -> (model input (S, S, 3), crop box) with the label-free crop."""
        image = np.asarray(image_rgb)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InferenceError(f"expected an (H, W, 3) uint8 RGB image, got {image.shape} "
                                 f"{image.dtype}")
        h, w = image.shape[:2]
        box = resolve_crop(self.crop if crop is None else crop, w, h)
        return transforms.crop_and_resize(image, box, self.image_size), box

    def predict_arrays(self, images_rgb, crop=None,
                       settings: DecodeSettings | None = None) -> list[Prediction]:
        """Source images (each (H, W, 3) uint8 RGB, any size) -> one :class:`Prediction` each."""
        prepared = [self.prepare(im, crop) for im in images_rgb]
        if not prepared:
            return []
        inputs = np.stack([p[0] for p in prepared])
        rows, heatmaps = self.detect_batch(inputs, settings)
        return [Prediction(grasps=transforms.to_original(r, box, self.image_size),
                           input_grasps=r, heatmap=hm, input_image=inp, crop_box=box)
                for r, hm, (inp, box) in zip(rows, heatmaps, prepared, strict=True)]

    def predict(self, image_rgb: np.ndarray, crop=None) -> list[dict]:
        """Grasp records (source-image pixels, ``theta_deg``, class, score) for one image."""
        return self.predict_arrays([image_rgb], crop)[0].records(self.class_names)


# ----------------------------------------------------------------------------- bundles


def _read_bundle_json(directory: Path) -> dict:
    path = directory / BUNDLE_JSON
    if not directory.is_dir():
        raise InferenceError(f"{directory}: no such bundle directory")
    if not path.is_file():
        raise InferenceError(f"{directory}: not an inference bundle (no {BUNDLE_JSON}; write one "
                             "with python -m experiments.export)")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InferenceError(f"{path}: not valid JSON ({err})") from err
    if meta.get("format") != BUNDLE_FORMAT or meta.get("format_version") != BUNDLE_VERSION:
        raise InferenceError(f"{path}: format {meta.get('format')!r} version "
                             f"{meta.get('format_version')!r}, expected {BUNDLE_FORMAT!r} "
                             f"version {BUNDLE_VERSION}")
    return meta


def _check_params_fit(params, exported, where: str) -> None:
    import jax

    flat, tree = jax.tree_util.tree_flatten(params)
    expected_tree = exported.in_tree.children()[0].children()[0]
    if tree != expected_tree:
        raise InferenceError(f"{where}: the parameter tree does not fit the exported function")
    avals = exported.in_avals[: len(flat)]
    for i, (a, b) in enumerate(zip(flat, avals, strict=True)):
        if tuple(np.shape(a)) != tuple(b.shape):
            raise InferenceError(f"{where}: parameter {i} has shape {np.shape(a)}, the exported "
                                 f"function expects {tuple(b.shape)}")


def load(directory, *, crop=None, settings: DecodeSettings | None = None) -> Predictor:
    """Open an exported bundle as a :class:`Predictor` (needs only jax, flax.serialization,
    NumPy, OpenCV and shapely). ``crop`` / ``settings`` override the bundle's defaults."""
    from flax import serialization
    from jax import export

    directory = Path(directory)
    meta = _read_bundle_json(directory)
    exported_path = directory / meta.get("exported", EXPORTED_FILE)
    params_path = directory / meta.get("params", PARAMS_FILE)
    for p in (exported_path, params_path):
        if not p.is_file():
            raise InferenceError(f"{p}: missing from the bundle")
    try:
        exported = export.deserialize(bytearray(exported_path.read_bytes()))
    except Exception as err:  # flatbuffers / version errors come in several types
        raise InferenceError(f"{exported_path}: cannot deserialize the exported function "
                             f"({type(err).__name__}: {err})") from err
    try:
        params = serialization.msgpack_restore(params_path.read_bytes())
    except Exception as err:
        raise InferenceError(f"{params_path}: cannot read the parameters ({err})") from err
    _check_params_fit(params, exported, str(params_path))
    image_aval = exported.in_avals[-1]
    s = int(meta["image_size"])
    if tuple(image_aval.shape[1:]) != (s, s, 3):
        raise InferenceError(f"{directory}: bundle.json says image size {s}, the exported "
                             f"function takes {image_aval.shape}")
    batch = image_aval.shape[0]
    fixed = None if not isinstance(batch, int) else int(batch)
    d = meta.get("decode", {})
    default = DecodeSettings(**{k: d[k] for k in
                                ("score_threshold", "nms_iou", "max_grasps", "class_aware",
                                 "max_per_class")
                                if k in d})
    return Predictor(exported.call, params, image_size=s,
                     crop=meta.get("crop", "centre") if crop is None else crop,
                     settings=settings or default, batch=fixed,
                     n_classes=int(meta.get("n_classes", 1)), class_names=meta.get("class_names"),
                     description=f"bundle {directory}")


def is_bundle(directory) -> bool:
    return (Path(directory) / BUNDLE_JSON).is_file()


# ----------------------------------------------------------------------------- live model


def device_function(model_cfg, top_k: int = 100, refine: bool = True) -> Callable:
    """``f(params, images) -> decode.device_outputs(...)`` for the live model (not jitted)."""
    from graspformer_jax.models.detector import GraspDetector

    model = GraspDetector(model_cfg)
    anchor_scale = float(model_cfg.anchor_scale)

    def run(params, images):
        outputs = model.apply({"params": params}, images, train=False)
        return decode.device_outputs(outputs, anchor_scale, int(top_k), bool(refine))

    return run


def from_params(model_cfg, params, image_size: int, *, top_k: int = 100, refine: bool = True,
                crop="centre", settings: DecodeSettings = DecodeSettings(),
                description: str = "") -> Predictor:
    """A :class:`Predictor` running the live model (jitted) with ``params``."""
    import jax

    return Predictor(jax.jit(device_function(model_cfg, top_k, refine)), params,
                     image_size=image_size, crop=crop, settings=settings,
                     n_classes=model_cfg.n_classes, class_names=class_names_for(model_cfg),
                     description=description or "live model")


def class_names_for(model_cfg, manifest: dict | None = None) -> list[str] | None:
    """Category names of a multi-class model: from the training data's shard ``manifest``
    (its ``categories`` record) when given, else VMRD's for a 31-class model, else None."""
    if int(model_cfg.n_classes) <= 1:
        return None
    from graspformer_jax.categories import names_for

    recorded = names_for(int(model_cfg.n_classes), (manifest or {}).get("categories"))
    if recorded is not None:
        return recorded
    from graspformer_jax.datasets.vmrd import VMRD_CLASSES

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
            path = root / split / "manifest.json"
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
    if crop is None:
        return None
    return crop if isinstance(crop, str) else tuple(int(v) for v in crop)


def from_checkpoint(checkpoint_dir, *, which: str = "best", top_k: int = 100, crop=None,
                    settings: DecodeSettings = DecodeSettings()) -> tuple[Predictor, Any]:
    """``(Predictor, TrainConfig)`` from a training workdir, its ``checkpoints/`` or a step
    folder (``training.checkpoints.load_for_inference``). ``crop`` None: the training data's
    crop (:func:`training_crop`), else ``"centre"``."""
    from graspformer_jax.training.checkpoints import CheckpointError, load_for_inference

    try:
        cfg, params = load_for_inference(checkpoint_dir, which=which)
    except CheckpointError as err:
        raise InferenceError(str(err)) from err
    if crop is None:
        crop = training_crop(cfg, checkpoint_dir) or "centre"
    pred = from_params(cfg.model, params, cfg.data.image_size, top_k=top_k, crop=crop,
                       settings=settings, description=f"checkpoint {checkpoint_dir}")
    pred.class_names = class_names_for(cfg.model, training_manifest(cfg, checkpoint_dir))
    return pred, cfg


def open_predictor(path, *, crop=None, settings: DecodeSettings | None = None,
                   which: str = "best", top_k: int = 100) -> Predictor:
    """A bundle directory (has ``bundle.json``) or a training checkpoint, as a Predictor."""
    if is_bundle(path):
        return load(path, crop=crop, settings=settings)
    if not Path(path).exists():
        raise InferenceError(f"{path}: no such checkpoint or bundle directory")
    pred, _ = from_checkpoint(path, which=which, top_k=top_k, crop=crop,
                              settings=settings or DecodeSettings())
    return pred


# ----------------------------------------------------------------------------- export


def export_function(model_cfg, params, image_size: int, *, top_k: int = 100,
                    refine: bool = True, symbolic_batch: bool = True,
                    platforms=("cpu", "cuda")):
    """``jax.export`` of :func:`device_function` for (B, S, S, 3) uint8 images; B symbolic
    when possible (else 1), lowered for ``platforms`` when possible (else the default one).
    Returns ``(exported, info)``."""
    import jax
    import jax.numpy as jnp
    from jax import export

    fn = jax.jit(device_function(model_cfg, top_k, refine))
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


def export_bundle(train_cfg, params, out_dir, *, top_k: int = 100, crop="centre",
                  settings: DecodeSettings = DecodeSettings(), refine: bool = True,
                  symbolic_batch: bool = True, source: str = "", step: int | None = None,
                  verify: bool = True, overwrite: bool = False) -> dict:
    """Write an inference bundle for ``train_cfg.model`` at ``train_cfg.data.image_size``.

    The folder is assembled under a temporary name beside ``out_dir`` and renamed at the end
    (an existing ``out_dir`` is replaced only with ``overwrite``). With ``verify`` the
    deserialized function is run on random images and compared with the live model (the
    differences go into ``bundle.json``). Returns the bundle.json contents.
    """
    import jax
    import orbax.checkpoint as ocp
    from flax import serialization

    from graspformer_jax import config as config_lib

    out_dir = Path(out_dir).absolute()
    if out_dir.exists() and not overwrite:
        raise InferenceError(f"{out_dir}: exists; pass overwrite (--force) to replace it")
    model_cfg, size = train_cfg.model, int(train_cfg.data.image_size)
    params = jax.device_get(params)
    t0 = time.perf_counter()
    exported, info = export_function(model_cfg, params, size, top_k=top_k, refine=refine,
                                     symbolic_batch=symbolic_batch)
    export_s = time.perf_counter() - t0
    verification = None
    if verify:
        from jax import export

        restored = export.deserialize(exported.serialize())
        n = 2 if info["symbolic_batch"] else 1
        images = np.random.default_rng(0).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
        got = restored.call(params, images)
        want = jax.jit(device_function(model_cfg, top_k, refine))(params, images)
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
        config_lib.save_config(train_cfg, tmp / CONFIG_FILE)
        meta = {
            "format": BUNDLE_FORMAT, "format_version": BUNDLE_VERSION,
            "image_size": size, "crop": crop if isinstance(crop, str) else list(crop),
            "n_classes": int(model_cfg.n_classes), "n_angle_bins": int(model_cfg.n_angle_bins),
            "anchor_scale": float(model_cfg.anchor_scale), "top_k": int(top_k),
            "refine_angle": bool(refine), "decode": dataclasses.asdict(settings),
            "exported": EXPORTED_FILE, "params": PARAMS_FILE, "params_orbax": ORBAX_DIR,
            "class_names": class_names_for(
                model_cfg, training_manifest(train_cfg, source or None)),
            "config": CONFIG_FILE, "inputs": "params (pytree), images (B, S, S, 3) uint8 RGB",
            "outputs": {"grasps": "(B, K, 5) x, y, w, h (input px), theta (rad, may be +pi/2)",
                        "classes": "(B, K) int32", "scores": "(B, K) float32, descending",
                        "heatmap": "(B, S/8, S/8) graspable score in [0, 1]"},
            **info, "export_seconds": round(export_s, 2), "verification": verification,
            "model": config_lib.to_dict(model_cfg), "source": str(source), "step": step,
            "jax_version": jax.__version__,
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
