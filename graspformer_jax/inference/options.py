"""The command-line options of the CLIs over a predictor (``experiments.predict``, ``eval``,
``serve``): which model (``--checkpoint`` / ``--model`` / ``--which``) and what runs it
(``--runtime``), the decoding flags, each of which defaults to the model's own setting (a
bundle stores its ``DecodeSettings``), and the predictor they open (:func:`open_cli_model`).
Importing this module imports no JAX: ``--runtime onnx`` never does."""

from __future__ import annotations

import argparse
from pathlib import Path

from graspformer_jax.cli import (
    add_vote_iou_argument,
    count_or_all_arg,
    decode_value,
    rank_decay_arg,
    unit_interval_arg,
)
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference import predictor as predictor_lib
from graspformer_jax.inference import shipped
from graspformer_jax.inference.bundle import ONNX_FILE, RUNTIMES, InferenceError, is_bundle
from graspformer_jax.inference.shipped import DEFAULT_MODEL, SHIPPED


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--checkpoint`` / ``--model`` / ``--which`` / ``--runtime``, as predict, eval and serve
    read them (:func:`open_cli_model`)."""
    p.add_argument("--checkpoint", default=None, metavar="DIR",
                   help="training workdir, its checkpoints/ or a step folder, or an export "
                        "bundle (default: the shipped model --model names)")
    p.add_argument("--model", default=None, metavar="NAME",
                   help=f"a shipped model: {', '.join(SHIPPED)} (default: {DEFAULT_MODEL} "
                        "when no --checkpoint is given)")
    p.add_argument("--which", default="latest", choices=("best", "latest"),
                   help="checkpoint step of a workdir (default: latest, the final parameters)")
    p.add_argument("--runtime", default="jax", choices=RUNTIMES,
                   help="what runs the network: jax (XLA; a bundle's jax.export, or a "
                        "checkpoint's live model) or onnx (onnxruntime on a bundle's "
                        f"{ONNX_FILE}, without importing JAX; the extra onnx) "
                        "(default: %(default)s)")


def add_keep_arguments(p: argparse.ArgumentParser, default_note: str = "") -> None:
    """``--max-grasps`` and ``--max-per-class`` (a positive integer or ``all``), each the
    model's by default; ``default_note`` ends --max-grasps' default text."""
    p.add_argument("--max-grasps", type=count_or_all_arg, default=None, metavar="N",
                   help="grasps kept per image after NMS: N or 'all' (default: the model's: "
                        f"a bundle's stored value, else {DecodeSettings.max_grasps}"
                        f"{default_note})")
    p.add_argument("--max-per-class", type=count_or_all_arg, default=None, metavar="N",
                   help="grasps kept per predicted category: N or 'all' (default: the model's; "
                        "all)")


def add_decode_arguments(p: argparse.ArgumentParser) -> None:
    """The decoding flags; each defaults to the model's own setting (None here)."""
    add_keep_arguments(p)
    p.add_argument("--rank-decay", type=rank_decay_arg, default=None, metavar="DECAY",
                   help="score each predicted category's r-th grasp x DECAY**r, so each "
                        "category's best grasp comes first: a number in (0, 1] or 'none' "
                        "(default: the model's; none)")
    add_filter_arguments(p)


def add_filter_arguments(p: argparse.ArgumentParser) -> None:
    """``--score-threshold``, ``--nms-iou`` and ``--vote-iou``, each the model's by default."""
    p.add_argument("--score-threshold", type=unit_interval_arg, default=None, metavar="S",
                   help="drop grasps scoring below this, in [0, 1] (default: the model's; 0)")
    p.add_argument("--nms-iou", type=unit_interval_arg, default=None, metavar="IOU",
                   help="rotated NMS: drop a grasp overlapping a better one by IoU > this, in "
                        "[0, 1]; 1 keeps all (default: the model's; 0.5)")
    add_vote_iou_argument(p, " unless the model stores one")


def decode_overrides(args) -> dict:
    """The ``DecodeSettings`` fields the command line sets (the rest stay the model's); the
    words ``all`` and ``none`` become None (no cap, no decay)."""
    given = {"max_grasps": args.max_grasps, "max_per_class": args.max_per_class,
             "rank_decay": args.rank_decay, "score_threshold": args.score_threshold,
             "nms_iou": args.nms_iou, "vote_iou": args.vote_iou}
    return {k: decode_value(v) for k, v in given.items() if v is not None}


def open_cli_model(checkpoint=None, model=None, *, runtime: str = "jax",
                   **kwargs) -> tuple[predictor_lib.Predictor, str]:
    """``(Predictor, what to call it)`` for the CLIs' ``--checkpoint PATH`` / ``--model NAME``
    (neither: the default shipped model, ``shipped.DEFAULT_MODEL``) on ``--runtime``; a
    ``--checkpoint`` that does not exist is said to be missing as a folder (an installed
    model's name still opens it); ``kwargs`` go to ``live.open_predictor`` (jax) or
    ``predictor.load`` (onnx: a bundle only; ``which`` and ``top_k`` are a checkpoint's, so
    they are not used)."""
    if checkpoint is not None and model is not None:
        raise InferenceError(f"--checkpoint {checkpoint} and --model {model}: give one of them")
    if checkpoint is not None and not Path(checkpoint).expanduser().exists() \
            and checkpoint not in shipped.available():
        raise InferenceError(f"{checkpoint}: no such checkpoint or bundle directory "
                             "(--model NAME opens a shipped model)")
    where = checkpoint if checkpoint is not None else (model or DEFAULT_MODEL)
    if runtime == "onnx":
        kwargs.pop("which", None)
        kwargs.pop("top_k", None)
        if not is_bundle(shipped.bundle_dir(where)) and Path(where).exists():
            raise InferenceError(f"{where}: not an exported bundle; --runtime onnx runs a "
                                 f"bundle's {ONNX_FILE}: export one with python -m "
                                 f"experiments.export --checkpoint {where} --out BUNDLE "
                                 "--format onnx")
        return predictor_lib.load(where, runtime="onnx", **kwargs), str(where)
    # here, not at the top: live imports jax and the model code, which --runtime onnx never needs
    from graspformer_jax.inference import live

    return live.open_predictor(where, **kwargs), str(where)


def model_line(predictor, where) -> str:
    """One line naming the model: a shipped model's name, training data and accuracy
    (``shipped.describe``), else the step it holds and where it came from; then the runtime
    when it is not jax."""
    if getattr(predictor, "record", None):
        line = shipped.describe(predictor.record, str(where))
    else:
        line = f"model: {predictor_lib.describe_origin(predictor.origin)} of {where}"
    runtime = getattr(predictor, "runtime", "jax")
    return line if runtime == "jax" else f"{line} [runtime: {runtime}]"
