"""A bundle's ONNX graph (``model.onnx``): the live model's device function (the network, the
top-K candidate cells and the heatmap: ``live.device_function``) converted by jax2onnx, the
optional extra ``onnx-export`` used only here, and checked with onnxruntime against the live
model.

The graph takes ``images`` (B, S, S, 3) uint8 RGB, B symbolic where the converter allows it,
and returns ``classes``, ``grasps``, ``scores`` and ``heatmap`` (``bundle.OUTPUT_NAMES``), as
the ``jax.export`` function does; the parameters are constants inside it. Opset
``ONNX_OPSET``: what TensorRT 8.6 (JetPack 5 and 6) and onnxruntime 1.14 and later read.
"""

from __future__ import annotations

import logging
import time

import jax
import jax.numpy as jnp
import numpy as np

from graspformer_jax.inference.bundle import ONNX_INPUT, OUTPUT_NAMES, InferenceError
from graspformer_jax.inference.live import jitted_device_function

ONNX_OPSET = 17
#: The IR version of that opset's ONNX release (1.12): older readers (TensorRT 8.x) refuse
#: the newer one jax2onnx writes, and the graph uses nothing of the later versions.
ONNX_IR_VERSION = 8
#: Two candidates whose scores differ by less than this may come in either order from the two
#: runtimes (float rounding differs); the check compares each row with its closest such tie.
SCORE_TIE = 1e-5


def convert(model_cfg, params, image_size: int, *, top_k: int, refine: bool,
            symbolic_batch: bool = True):
    """jax2onnx's ``onnx.ModelProto`` of ``device_function(model_cfg, top_k, refine)`` with
    ``params`` inside, for (B, S, S, 3) uint8 images (B symbolic, else 1)."""
    try:  # jax2onnx: the optional extra 'onnx-export'
        from jax2onnx import to_onnx
    except ImportError as err:
        raise InferenceError(f"--format onnx needs jax2onnx ({err}); install it with "
                             "pip install -e '.[onnx-export]'") from err
    run = jitted_device_function(model_cfg, int(top_k), bool(refine))
    host = jax.device_get(params)
    batch = "B" if symbolic_batch else 1
    spec = jax.ShapeDtypeStruct((batch, image_size, image_size, 3), jnp.uint8)
    # Its plugin discovery warns about optional libraries, its serialiser about shape values
    # it leaves untyped: notes for its developers, not for whoever exports.
    loggers = [logging.getLogger(name) for name in ("jax2onnx", "onnx_ir")]
    levels = [log.level for log in loggers]
    for log in loggers:
        log.setLevel(logging.ERROR)
    try:
        # prefer_native: LayerNorm as the one LayerNormalization op (opset 17) rather than its
        # mean/variance arithmetic: the shipped cornell model's batch-1 call 14.4 ms against
        # 16.2 ms through onnxruntime, the same outputs to 1e-6 (benchmarks/README.md)
        return to_onnx(lambda images: run(host, images), inputs=[spec], opset=ONNX_OPSET,
                       model_name="graspformer", input_names=[ONNX_INPUT],
                       output_names=list(OUTPUT_NAMES), normalization_mode="prefer_native")
    except Exception as err:  # the converter's failures come in many types
        hint = "; try --fixed-batch" if symbolic_batch else ""
        raise InferenceError(f"jax2onnx could not convert the model (batch {batch}): "
                             f"{type(err).__name__}: {str(err)[:300]}{hint}") from err
    finally:
        for log, level in zip(loggers, levels, strict=True):
            log.setLevel(level)


def checked(model) -> None:
    """``onnx.checker`` over the graph: InferenceError when it is not valid ONNX."""
    import onnx  # the optional extra 'onnx-export' (jax2onnx depends on it)

    try:
        onnx.checker.check_model(model)
    except onnx.checker.ValidationError as err:
        raise InferenceError(f"the converted graph is not valid ONNX: {err}") from err


def tie_aware_max_abs_diff(got: dict, want: dict, tie: float = SCORE_TIE) -> dict:
    """Largest absolute difference per output between two runtimes' device outputs: scores
    and heatmap elementwise (sorted scores do not depend on the order of ties); grasps and
    classes row by row, each row of ``got`` against the rows of ``want`` whose score is within
    ``tie`` of its own (itself included), the closest one."""
    out = {k: float(np.max(np.abs(np.float64(got[k]) - np.float64(want[k]))))
           for k in ("scores", "heatmap")}
    gs, ws = np.float64(got["scores"]), np.float64(want["scores"])
    close = np.abs(gs[:, :, None] - ws[:, None, :]) <= tie  # (B, K, K)
    close |= np.eye(gs.shape[1], dtype=bool)[None]
    for key in ("grasps", "classes"):
        g = np.float64(got[key]).reshape(*gs.shape, -1)
        w = np.float64(want[key]).reshape(*ws.shape, -1)
        rows = np.max(np.abs(g[:, :, None, :] - w[:, None, :, :]), axis=-1)  # (B, K, K)
        out[key] = float(np.max(np.min(np.where(close, rows, np.inf), axis=-1)))
    return out


def export_onnx(model_cfg, params, image_size: int, *, top_k: int, refine: bool,
                symbolic_batch: bool = True, verify: bool = True) -> tuple[bytes, dict]:
    """``(model.onnx bytes, its bundle.json record)``: the conversion, and with ``verify`` the
    graph run by onnxruntime on random images (2 when B is symbolic) against the live model
    (``verification``: the images and :func:`tie_aware_max_abs_diff`). The live outputs are
    computed before the conversion, which patches jax functions while it traces."""
    n = 2 if symbolic_batch else 1
    images = np.random.default_rng(0).integers(0, 256, (n, image_size, image_size, 3),
                                               dtype=np.uint8)
    want = None
    if verify:
        want = jax.device_get(jitted_device_function(model_cfg, int(top_k), bool(refine))(
            params, images))
    t0 = time.perf_counter()
    model = convert(model_cfg, params, image_size, top_k=top_k, refine=refine,
                    symbolic_batch=symbolic_batch)
    model.ir_version = ONNX_IR_VERSION
    checked(model)
    data = model.SerializeToString()
    record = {"opset": ONNX_OPSET, "symbolic_batch": bool(symbolic_batch),
              "inputs": {ONNX_INPUT: "(B, S, S, 3) uint8 RGB"}, "outputs": list(OUTPUT_NAMES),
              "export_seconds": round(time.perf_counter() - t0, 2),
              "converter": f"jax2onnx {_version('jax2onnx')}", "verification": None}
    if verify:
        got = run_graph(data, images)
        record["verification"] = {"images": n, "runtime": f"onnxruntime {_version('onnxruntime')}",
                                  "max_abs_diff": tie_aware_max_abs_diff(got, want)}
    return data, record


def run_graph(data: bytes, images: np.ndarray) -> dict:
    """The serialized graph's outputs for ``images``, by onnxruntime on the CPU."""
    try:  # onnxruntime: the optional extra 'onnx' (and 'onnx-export')
        import onnxruntime as ort
    except ImportError as err:
        raise InferenceError(f"checking the ONNX graph needs onnxruntime ({err}); install it "
                             "with pip install -e '.[onnx-export]'") from err
    options = ort.SessionOptions()
    options.log_severity_level = 3  # errors only
    session = ort.InferenceSession(data, sess_options=options,
                                   providers=["CPUExecutionProvider"])
    names = list(OUTPUT_NAMES)
    return dict(zip(names, session.run(names, {ONNX_INPUT: images}), strict=True))


def _version(package: str) -> str:
    from importlib import metadata  # the standard library's; only these records need it

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "unknown"
