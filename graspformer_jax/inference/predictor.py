"""What a robot loads: an exported bundle -> grasps in the source image's pixels.

    from graspformer_jax.inference import predictor
    bundle = predictor.load("bundle/")                   # XLA, through jax.export
    bundle = predictor.load("bundle/", runtime="onnx")   # onnxruntime on model.onnx, no JAX
    grasps = bundle.predict("scene.png")        # a file path: read as RGB (read_rgb)
    grasps = bundle.predict(image_rgb)          # or an (H, W, 3) uint8 array in RGB order

**Colour order: RGB.** Arrays must be RGB, as the model was trained on. ``cv2.imread`` gives
BGR: pass the file path instead (read by ``data.readers.sample.read_rgb``, the one image
reader of the CLIs and this API), or convert with ``cv2.cvtColor(im, cv2.COLOR_BGR2RGB)``. A
BGR array runs without an error and gives worse grasps.

A **bundle** (written by ``inference.export.export_bundle``, CLI ``python -m experiments.export``;
its format: ``inference.bundle``) is a folder::

    bundle.json            format, image size, crop policy, decode settings, I/O description,
                           the checkpoint it holds (``origin``: step, best/latest, EMA or raw)
                           and the training images (``train_data``: source ids and sizes);
                           ``onnx``: the ONNX graph's record, when there is one
    config.json            the training run's TrainConfig (for reference)
    inference.jaxexport    serialized ``jax.export`` of ``f(params, images) -> device outputs``
    params.msgpack         the parameters, one portable file (``flax.serialization``)
    params_orbax/          the same parameters as an orbax checkpoint (not in shipped models)
    model.onnx             (``export --format onnx``) the same function as an ONNX graph with
                           the parameters inside: input ``images``, outputs by name

The exported function takes ``params`` and ``images`` (B, S, S, 3) uint8 RGB (B symbolic when the
export allowed it) and returns ``candidates.device_outputs``: the top-K candidate grasps per image
(``grasps`` (B, K, 5), ``classes``, ``scores``) and the graspable-score ``heatmap``
(B, S/8, S/8); ``model.onnx`` returns the same four. The host then applies the score threshold
and rotated NMS (``decode.select_grasps``) and maps the grasps back to the source image through
the label-free crop (``transforms.to_original``): one implementation for both runtimes.

This module needs only NumPy, OpenCV and the host decoding; the runtime brings its own
(``runtime_jax``: jax and flax.serialization; ``runtime_onnx``: onnxruntime): no orbax, no
configs, no model definition, no training code. A :class:`Predictor` over a training
checkpoint's live model is built by ``inference.live``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from graspformer_jax.data import transforms
from graspformer_jax.data.readers.sample import read_rgb
from graspformer_jax.evaluation import decode
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference import shipped
from graspformer_jax.inference import tta as tta_lib
from graspformer_jax.inference.bundle import (  # noqa: F401  (re-exported: the bundle's names)
    BUNDLE_FORMAT,
    BUNDLE_JSON,
    BUNDLE_VERSION,
    EXPORTED_FILE,
    ONNX_FILE,
    ORBAX_DIR,
    PARAMS_FILE,
    RUNTIMES,
    BundleFunction,
    InferenceError,
    is_bundle,
    read_bundle_json,
    stored_settings,
)

#: What ``Predictor.prepare`` does with a fixed crop box that does not suit an image (see
#: :func:`foreign_crop_reason`): ``"centre"`` falls back to the centre crop and says so on
#: stderr (and in ``Prediction.crop_note``); ``"error"`` raises InferenceError.
FOREIGN_CROP_POLICIES = ("centre", "error")


def foreign_crop_reason(crop, width: int, height: int, train_sizes=None) -> str | None:
    """Why the fixed crop box ``crop`` does not suit a ``width x height`` image: the box
    reaches outside the image, or the image's size is not one of ``train_sizes`` (the
    training images' ``"WxH"`` sizes; None: unknown) for which the box was chosen. None when
    it suits, or when ``crop`` is a named, size-relative policy (centre, pad, full)."""
    spec = transforms.parse_crop(crop)
    if isinstance(spec, str):
        return None
    x0, y0, side = spec
    if x0 < 0 or y0 < 0 or x0 + side > width or y0 + side > height:
        return (f"the fixed crop {list(spec)} does not fit a {width}x{height} image")
    if train_sizes and transforms.size_key(width, height) not in train_sizes:
        return (f"the fixed crop {list(spec)} was chosen for the training images "
                f"({', '.join(sorted(train_sizes))}), this image is {width}x{height}")
    return None


def describe_origin(origin: dict) -> str:
    """``"step 300 (latest, EMA parameters)"`` for an ``origin`` record (empty: unknown)."""
    if not origin:
        return "unknown step (not recorded)"
    kind = "EMA" if origin.get("params") == "ema" else "raw"
    return f"step {origin['step']} ({origin['which']}, {kind} parameters)"


def as_rgb_image(image) -> np.ndarray:
    """An (H, W, 3) uint8 RGB array from a file path (``read_rgb``) or an RGB array."""
    if isinstance(image, (str, Path)):
        return read_rgb(image)
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InferenceError(f"expected an image file path or an (H, W, 3) uint8 RGB array, "
                             f"got {image.shape} {image.dtype}")
    return image


@dataclasses.dataclass
class Prediction:
    """One image's result. ``grasps`` (K, 7) ``[x, y, w, h, theta (rad), class, score]`` in the
    source image's pixels; ``input_grasps`` the same in model-input pixels; ``heatmap``
    (S/8, S/8) graspable score; ``input_image`` the (S, S, 3) model input; ``crop_box``
    ``(x0, y0, side)`` in source pixels; ``crop_note`` set when a fixed crop did not suit
    the image and the centre crop was used instead."""

    grasps: np.ndarray
    input_grasps: np.ndarray
    heatmap: np.ndarray
    input_image: np.ndarray
    crop_box: tuple
    crop_note: str | None = None  # why the centre crop replaced the fixed one, if it did

    def records(self, class_names=None) -> list[dict]:
        return decode.grasp_records(self.grasps, class_names)


class Predictor:
    """Detector + host decoding over one fixed input size.

    ``run`` is ``f(params, images (B, S, S, 3) uint8 RGB) -> device outputs`` (NumPy or jax
    arrays); ``batch`` is the fixed batch size ``run`` accepts, or None for any. ``origin``
    says which parameters these are (``step``, ``which``: best / latest / a step folder,
    ``params``: ema / raw); ``train_data`` the training images (``source_ids``,
    ``source_sizes`` ``{"WxH": count}``; empty when unknown). ``foreign_crop`` (one of
    ``FOREIGN_CROP_POLICIES``) is what a fixed crop that does not suit an image gives.
    ``tta``: the test-time augmentation spec applied (None: one pass; ``inference.tta``).
    ``runtime``: what runs the network, one of ``RUNTIMES`` (``load`` sets it).
    """

    tta: str | None = None
    runtime: str = "jax"

    def __init__(self, run: Callable, params: Any, *, image_size: int, crop="centre",
                 settings: DecodeSettings = DecodeSettings(), batch: int | None = None,
                 n_classes: int = 1, class_names=None, description: str = "",
                 origin: dict | None = None, train_data: dict | None = None,
                 foreign_crop: str = "centre"):
        if foreign_crop not in FOREIGN_CROP_POLICIES:
            raise InferenceError(f"foreign_crop must be one of {FOREIGN_CROP_POLICIES}, got "
                                 f"{foreign_crop!r}")
        self._run = run
        self.n_classes = int(n_classes)
        self.params = params
        self.image_size = int(image_size)
        self.crop = crop
        self.settings = settings
        self.batch = batch
        self.class_names = class_names
        self.description = description
        self.origin = dict(origin or {})
        self.train_data = dict(train_data or {})
        self.foreign_crop = foreign_crop
        self.record: dict = {}  # a shipped model's record.json (inference.shipped); {}: none
        self._noted: set = set()  # crop fallbacks already printed (once each)

    def warm_up(self, batch_sizes=(1,)) -> float:
        """Compile (or load from the persistent cache) the device function for each batch
        size by running it on black images; returns the seconds it took."""
        t0 = time.perf_counter()
        s = self.image_size
        for b in batch_sizes:
            self.run_batch(np.zeros((int(b), s, s, 3), np.uint8))
        return time.perf_counter() - t0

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

    def prepare(self, image_rgb, crop=None) -> tuple[np.ndarray, tuple, str | None]:
        """Source image (path or (H, W, 3) uint8 RGB) -> (model input (S, S, 3), crop box,
        crop note). The crop is ``crop`` (None: this predictor's); a fixed box that does not
        suit the image (:func:`foreign_crop_reason`; the training sizes count only for the
        predictor's own crop) gives the centre crop, printed once on stderr, or an
        InferenceError (``foreign_crop="error"``)."""
        image = as_rgb_image(image_rgb)
        h, w = image.shape[:2]
        spec = self.crop if crop is None else crop
        sizes = self.train_data.get("source_sizes") if crop is None else None
        note = foreign_crop_reason(spec, w, h, sizes)
        if note is not None:
            if self.foreign_crop == "error":
                raise InferenceError(f"{note}; pass crop='centre' (--crop centre) or a box that "
                                     "suits the image")
            note += "; used the centre crop instead"
            if note not in self._noted:
                self._noted.add(note)
                print(f"note: {note}", file=sys.stderr)
            spec = "centre"
        box = transforms.resolve_crop(spec, w, h)
        return transforms.crop_and_resize(image, box, self.image_size), box, note

    def predict_arrays(self, images_rgb, crop=None, settings: DecodeSettings | None = None,
                       detect: Callable | None = None) -> list[Prediction]:
        """Source images (file paths, read as RGB, or (H, W, 3) uint8 **RGB** arrays, any
        size) -> one :class:`Prediction` each. ``detect``: what runs on the model inputs
        instead of :meth:`detect_batch` (a TTA wrapper's, ``inference.tta``)."""
        prepared = [self.prepare(im, crop) for im in images_rgb]
        if not prepared:
            return []
        inputs = np.stack([p[0] for p in prepared])
        rows, heatmaps = (detect or self.detect_batch)(inputs, settings)
        return [Prediction(grasps=transforms.to_original(r, box, self.image_size),
                           input_grasps=r, heatmap=hm, input_image=inp, crop_box=box,
                           crop_note=note)
                for r, hm, (inp, box, note) in zip(rows, heatmaps, prepared, strict=True)]

    def predict(self, image_rgb, crop=None) -> list[dict]:
        """Grasp records (source-image pixels, ``theta_deg``, class, score) for one image: a
        file path (read as RGB) or an (H, W, 3) uint8 **RGB** array (not cv2.imread's BGR)."""
        return self.predict_arrays([image_rgb], crop)[0].records(self.class_names)


# ----------------------------------------------------------------------------- bundles


def open_function(directory: Path, meta: dict, runtime: str, cache: bool | str) -> BundleFunction:
    """The bundle's device function on ``runtime`` (one of ``RUNTIMES``)."""
    if runtime == "jax":
        # here, not at the top: jax is the XLA runtime's, and the onnx one must not import it
        from graspformer_jax.inference import runtime_jax

        return runtime_jax.open_function(directory, meta, cache)
    if runtime == "onnx":
        try:
            # onnxruntime, the optional extra 'onnx': only this runtime imports it
            from graspformer_jax.inference import runtime_onnx
        except ImportError as err:
            raise InferenceError(f"runtime 'onnx' needs onnxruntime ({err}); install it with "
                                 "pip install -e '.[onnx]'") from err
        return runtime_onnx.open_function(directory, meta)
    raise InferenceError(f"runtime must be one of {list(RUNTIMES)}, got {runtime!r}")


def load(directory, *, crop=None, settings: DecodeSettings | None = None,
         foreign_crop: str = "centre", tta: str | None = None, precompile: bool = True,
         cache: bool | str = True, runtime: str = "jax") -> Predictor:
    """Open an exported bundle, or a shipped model by name (``"cornell"``, ``"scenes"``:
    ``inference.shipped``), as a :class:`Predictor`. ``runtime``: ``"jax"`` (XLA through the
    bundle's ``jax.export``) or ``"onnx"`` (onnxruntime on its ``model.onnx``; JAX is never
    imported). ``crop`` / ``settings`` override the bundle's defaults; ``foreign_crop`` is the
    Predictor's policy for a fixed crop that does not suit an image. ``tta``: a test-time
    augmentation spec (``inference.tta``), ``"none"`` for one pass, or None for the bundle's
    own (``bundle.json`` ``"tta"``, recorded by ``export --tta``).

    ``precompile`` (default): compile the model for one image now (``Predictor.warm_up``), so
    the first ``predict`` is as fast as the rest. ``cache`` (jax runtime): JAX's persistent
    compilation cache (``compile_cache``): True uses the folder already set, else the
    per-user one; a path uses that folder; False leaves jax's settings alone. With the cache,
    a second process loads the compiled program instead of compiling it again."""
    asked = directory
    directory = shipped.bundle_dir(directory)
    meta = read_bundle_json(directory, asked=asked)
    function = open_function(directory, meta, runtime, cache)
    single = Predictor(function.run, function.params, image_size=int(meta["image_size"]),
                       crop=meta.get("crop", "centre") if crop is None else crop,
                       settings=settings or stored_settings(meta), batch=function.batch,
                       n_classes=int(meta.get("n_classes", 1)),
                       class_names=meta.get("class_names"),
                       description=f"bundle {directory} ({runtime})", origin=meta.get("origin"),
                       train_data=meta.get("train_data"), foreign_crop=foreign_crop)
    single.runtime = runtime
    if precompile:
        single.warm_up()
    predictor = with_tta_spec(single, meta.get("tta") if tta is None else tta)
    predictor.record = shipped.read_record(directory)
    return predictor


def with_tta_spec(predictor: Predictor, spec: str | None):
    """``inference.tta.with_tta`` (None, ``""`` or ``"none"``: ``predictor`` itself); a bad
    spec is an InferenceError."""
    if not spec:
        return predictor
    try:
        return tta_lib.with_tta(predictor, spec)
    except ValueError as err:
        raise InferenceError(str(err)) from err
