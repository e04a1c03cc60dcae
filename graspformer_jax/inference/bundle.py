"""The bundle folder's format, shared by its writer (``inference.export``), its two runtimes
(``runtime_jax``: the ``jax.export`` function through XLA; ``runtime_onnx``: ``model.onnx``
through onnxruntime, no JAX) and the predictor that runs either (``predictor.load``).

Files (``predictor.py`` describes each)::

    bundle.json  config.json  params.msgpack  inference.jaxexport  [params_orbax/]  [model.onnx]

Both runtime functions take (B, S, S, 3) uint8 RGB images and return the same device outputs,
``{"grasps" (B, K, 5), "classes" (B, K), "scores" (B, K), "heatmap" (B, S/8, S/8)}``
(``evaluation.candidates.device_outputs``). This module needs only the standard library,
NumPy and the host decoding.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from graspformer_jax.errors import GraspformerError
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference import shipped

BUNDLE_FORMAT = "graspformer-bundle"
BUNDLE_VERSION = 1
BUNDLE_JSON = "bundle.json"
EXPORTED_FILE = "inference.jaxexport"
PARAMS_FILE = "params.msgpack"
ORBAX_DIR = "params_orbax"
ONNX_FILE = "model.onnx"
#: What runs a bundle's network: XLA through ``jax.export`` (the parameters and the compiled
#: program on the device), or onnxruntime on ``model.onnx`` (no JAX in the process).
RUNTIMES = ("jax", "onnx")
#: The device outputs, in the order the ONNX graph returns them (the dict's sorted keys).
OUTPUT_NAMES = ("classes", "grasps", "heatmap", "scores")
ONNX_INPUT = "images"


class InferenceError(GraspformerError, RuntimeError):
    """A bundle or checkpoint that cannot be used, or an input that does not fit it."""


@dataclasses.dataclass(frozen=True)
class BundleFunction:
    """A runtime's view of a bundle: ``run(params, images (B, S, S, 3) uint8) -> device
    outputs`` (NumPy or device arrays), the ``params`` it takes (None: inside the graph) and
    the fixed ``batch`` it accepts (None: any)."""

    run: Callable
    params: Any
    batch: int | None


def read_bundle_json(directory: Path, asked=None) -> dict:
    """``bundle.json`` of ``directory`` (``asked``: what the user named, for the message);
    InferenceError when the folder, the file or its format is missing or wrong."""
    path = directory / BUNDLE_JSON
    if not directory.is_dir():
        raise InferenceError(f"{asked or directory}: "
                             f"{shipped.missing_text(asked or directory)}")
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


def stored_settings(meta: dict) -> DecodeSettings:
    """The decoding defaults a bundle stores (``bundle.json`` ``"decode"``; missing fields:
    ``DecodeSettings``' own)."""
    stored = meta.get("decode", {})
    names = [f.name for f in dataclasses.fields(DecodeSettings)]
    return DecodeSettings(**{k: stored[k] for k in names if k in stored})


def bundle_file(directory: Path, meta: dict, key: str, default: str) -> Path:
    """The bundle's file named by ``bundle.json[key]`` (else ``default``); InferenceError when
    it is missing."""
    path = directory / (meta.get(key) or default)
    if not path.is_file():
        raise InferenceError(f"{path}: missing from the bundle")
    return path


def is_bundle(directory) -> bool:
    return (Path(directory) / BUNDLE_JSON).is_file()
