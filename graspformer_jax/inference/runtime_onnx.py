"""The onnxruntime runtime of a bundle: ``model.onnx`` (the network and the top-K candidate
selection with the parameters inside, written by ``export --format onnx``), run without JAX.

It needs the optional extra ``onnx`` (onnxruntime). The process that predicts through it imports
neither jax nor flax: the pre- and post-processing around it are the predictor's and the host
decoding's, the same code as the XLA runtime's (``tests/test_onnx.py`` runs it where
``import jax`` fails).
"""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort

from graspformer_jax.inference.bundle import (
    ONNX_FILE,
    ONNX_INPUT,
    OUTPUT_NAMES,
    BundleFunction,
    InferenceError,
)

#: Execution providers in the order of preference, when this onnxruntime build has them.
PROVIDERS = ("CUDAExecutionProvider", "CPUExecutionProvider")


def onnx_path(directory: Path, meta: dict) -> Path:
    """The bundle's ONNX graph; InferenceError naming the bundle when it has none."""
    record = meta.get("onnx") or {}
    path = directory / (record.get("file") or ONNX_FILE)
    if not record or not path.is_file():
        raise InferenceError(f"{directory}: the bundle has no ONNX graph ({ONNX_FILE}); export "
                             "one with python -m experiments.export ... --format onnx")
    return path


def _session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only: not the optimiser's notes on every load
    # Idle worker threads sleep instead of spinning: on a CPU shared with other work (a robot's
    # other processes; here the 2-core machine under load) spinning doubled the batch-1
    # latency of the shipped cornell model (27-35 ms against 17.5 ms; benchmarks/README.md).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    available = ort.get_available_providers()
    providers = [p for p in PROVIDERS if p in available] or available
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=providers)
    except Exception as err:  # onnxruntime raises its own types for a bad or foreign file
        raise InferenceError(f"{path}: onnxruntime cannot load it ({type(err).__name__}: "
                             f"{err})") from err


def open_function(directory: Path, meta: dict) -> BundleFunction:
    """An onnxruntime session over the bundle's ``model.onnx`` as ``run(None, images)``."""
    path = onnx_path(directory, meta)
    session = _session(path)
    inputs = session.get_inputs()
    s = int(meta["image_size"])
    if len(inputs) != 1 or inputs[0].name != ONNX_INPUT or list(inputs[0].shape[1:]) != [s, s, 3]:
        raise InferenceError(f"{path}: expected one input {ONNX_INPUT!r} (B, {s}, {s}, 3), got "
                             f"{[(i.name, i.shape) for i in inputs]}")
    missing = sorted(set(OUTPUT_NAMES) - {o.name for o in session.get_outputs()})
    if missing:
        raise InferenceError(f"{path}: the graph lacks the outputs {missing}")
    names = list(OUTPUT_NAMES)

    def run(_params, images):
        return dict(zip(names, session.run(names, {ONNX_INPUT: images}), strict=True))

    batch = inputs[0].shape[0]
    return BundleFunction(run, None, batch if isinstance(batch, int) else None)
