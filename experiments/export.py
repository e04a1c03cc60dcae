"""Export a checkpoint as a self-contained inference bundle.

    python -m experiments.export --checkpoint runs/default --out bundles/default
    python -m experiments.export --checkpoint runs/default --out bundles/default --format onnx
    python -m experiments.export --checkpoint runs/cornell --name cornell \
        --accuracy "60/70 top-1 (5-fold CV)" --accuracy-source docs/results/cv/cv.md
    python -m experiments.export --checkpoint cornell --name cornell --force   # again, as is

``--name NAME`` writes a shipped model into the package (``graspformer_jax/assets/models/NAME``,
opened by ``inference.load("NAME")`` and ``predict --model NAME``): the bundle with its ONNX
graph, without the orbax copy of the parameters, plus ``record.json`` with the recipe, the
training images' ids,
the commands and commit that reproduce it, the accuracy given with ``--accuracy`` and the
limits given with ``--limits`` (what the model saw, said where a user meets it). A shipped
model's files hold no path of this machine: the run folder is named as the training command
names it (``--workdir``, else ``runs/<folder name>``).

``--checkpoint`` may also name a bundle or a shipped model: it is exported again with the same
parameters and stored settings (its record's accuracy, limits, training command and commit
kept unless a flag gives them), e.g. to add ``model.onnx``. Exports the latest (final)
parameters of a workdir unless ``--which best``; prints and records in ``bundle.json`` which
step it holds (``origin``: step, best/latest, EMA or raw) and the training images
(``train_data``: source ids and sizes, for ``experiments.eval``'s overlap check and
``predict``'s crop check).
Writes ``OUT/bundle.json`` (image size, crop, decode defaults, I/O), ``config.json``,
``params.msgpack`` (one portable file), ``params_orbax/`` and ``inference.jaxexport``: a
serialized ``jax.export`` of ``f(params, images (B, S, S, 3) uint8) -> top-K candidate grasps and
the graspable-score heatmap`` (B symbolic where the export allows it, lowered for CPU and CUDA
where possible). ``--format onnx`` adds ``model.onnx``: the same function as an ONNX graph
(jax2onnx, the extra ``onnx-export``) that ``predict --runtime onnx`` and ``serve --runtime onnx``
run with onnxruntime, without JAX, and that TensorRT's ``trtexec`` reads. Each export is run
once against the live model and the largest difference is printed and stored. Load it with
``graspformer_jax.inference.load(OUT)`` (``runtime="onnx"``: the graph). ``--tta flip,rot90``
records a test-time augmentation that loading applies (``load(OUT, tta="none")``: one pass).
Exit status: 0 done, 2 bad arguments or checkpoint (one ``error:`` line), 3 the export does not
reproduce the model.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from graspformer_jax.cli import (
    add_vote_iou_argument,
    command,
    count_or_all_arg,
    crop_arg,
    decode_value,
    positive_count_arg,
    quiet_libraries,
    rank_decay_arg,
    unit_interval_arg,
)
from graspformer_jax.errors import EXIT_NOT_REPRODUCED, ConfigError
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference.export import (
    FORMATS,
    REPO_ROOT,
    export_bundle,
    held_out_entry,
    open_source,
    run_folder,
    shipped_record,
)
from graspformer_jax.inference.predictor import describe_origin
from graspformer_jax.inference.shipped import MODELS_DIR
from graspformer_jax.inference.tta import SPEC_HELP

#: The largest difference from the live model an export may show (either format).
MAX_EXPORT_DIFF = 1e-4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.export",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="training workdir, its checkpoints/ or a step folder; or a bundle or "
                        "a shipped model's name, exported again with its settings (required)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="bundle folder to write (default: with --name, the package's "
                        f"{MODELS_DIR.relative_to(REPO_ROOT)}/NAME; required without --name)")
    p.add_argument("--name", default=None, metavar="NAME",
                   help="write a shipped model: NAME (e.g. cornell, scenes) with its "
                        "record.json and ONNX graph, without the orbax copy of the parameters "
                        "(default: a plain bundle)")
    p.add_argument("--format", default=None, choices=FORMATS,
                   help="jax: the jax.export function; onnx: that and model.onnx, the same "
                        "function as an ONNX graph for onnxruntime or TensorRT (needs the "
                        "extra onnx-export) (default: onnx with --name, else jax)")
    p.add_argument("--accuracy", default="", metavar="TEXT",
                   help="with --name: the measured accuracy, as a reader should see it, e.g. "
                        "'84.9 %% top-1 (5-fold CV, 70 images)' (default: a source bundle's "
                        "record, else 'not measured')")
    p.add_argument("--accuracy-source", default="", metavar="PATH",
                   help="with --name: the report that measured --accuracy (default: a "
                        "source bundle's record, else none)")
    p.add_argument("--held-out", action="append", default=[], type=Path, metavar="REPORT",
                   help="an experiments.eval report.json of this model on images that neither "
                        "trained nor picked it, recorded with its command in record.json "
                        "(repeatable; default: none)")
    p.add_argument("--limits", default="", metavar="TEXT",
                   help="with --name: what a user must know of where the model works, e.g. "
                        "'its categories do not carry over to real photos'; printed in "
                        "predict's and serve's model line (default: a source bundle's record, "
                        "else 'saw only <its training data>; other cameras, objects, "
                        "backgrounds and clutter are untested')")
    p.add_argument("--training-data", default="", metavar="TEXT",
                   help="with --name: how to describe the training images (default: a "
                        "source bundle's record, else their count and folder, from the "
                        "checkpoint's records)")
    p.add_argument("--train-command", default="", metavar="TEXT",
                   help="with --name: the command that trained the checkpoint (default: a "
                        "source bundle's record, else rebuilt from its config and recipe)")
    p.add_argument("--train-commit", default="", metavar="REV",
                   help="with --name: the commit of the tree that trained the checkpoint "
                        "(default: a source bundle's record, else this tree's commit, the one "
                        "exporting)")
    p.add_argument("--which", default="latest", choices=("best", "latest"),
                   help="checkpoint step of a workdir (default: latest, the final parameters; "
                        "'best' was chosen on the validation split)")
    p.add_argument("--candidates", "--top-k", dest="candidates", type=positive_count_arg,
                   default=None, metavar="N",
                   help="candidate grasps per image the device function returns, before NMS "
                        "(default: a source bundle's, else 100; --top-k is the old spelling)")
    p.add_argument("--crop", type=crop_arg, default=None,
                   help="crop policy stored in the bundle (default: a source bundle's, else "
                        "the training data's, else centre)")
    p.add_argument("--max-grasps", type=count_or_all_arg, default=None, metavar="N",
                   help="grasps kept per image after NMS, stored as the bundle's default: N or "
                        f"'all' (default: a source bundle's, else {DecodeSettings.max_grasps})")
    p.add_argument("--max-per-class", type=count_or_all_arg, default=None, metavar="N",
                   help="grasps kept per predicted category, stored: N or 'all' (default: a "
                        "source bundle's, else all)")
    p.add_argument("--rank-decay", type=rank_decay_arg, default=None, metavar="DECAY",
                   help="each predicted category's r-th grasp scored x DECAY**r, stored: a "
                        "number in (0, 1] or 'none' (default: a source bundle's, else none)")
    p.add_argument("--score-threshold", type=unit_interval_arg, default=None, metavar="S",
                   help="drop grasps scoring below this, in [0, 1], stored (default: a source "
                        f"bundle's, else {DecodeSettings.score_threshold})")
    p.add_argument("--nms-iou", type=unit_interval_arg, default=None, metavar="IOU",
                   help="rotated NMS overlap in [0, 1], stored (default: a source bundle's, "
                        f"else {DecodeSettings.nms_iou})")
    add_vote_iou_argument(p, "; stored (a source bundle's unless given)")
    p.add_argument("--tta", default=None, metavar="SPEC",
                   help=f"{SPEC_HELP}; recorded in bundle.json and applied when the bundle is "
                        "loaded (default: a source bundle's, else none)")
    p.add_argument("--fixed-batch", action="store_true",
                   help="export for batch 1 only (default: any batch size)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing OUT (default: refuse)")
    return p


def record_for(args, src, argv, held_out=()) -> dict | None:
    """The shipped model's record (``--name``), or None for a plain bundle. Its export
    command is this one without ``--out`` and ``--force`` (a shipped model's home is the
    package) and with the run folder named as the training command names it. A source
    bundle's record gives what the flags leave out, and its export command is kept as
    ``previous_export``; ``held_out``: the ``--held-out`` reports (:func:`read_held_out`), else
    the source bundle's."""
    if not args.name:
        return None
    old = src.record or {}
    reproduce, accuracy = old.get("reproduce", {}), old.get("accuracy", {})
    kept = without_out(list(sys.argv[1:] if argv is None else argv))
    previous = {k: reproduce[k] for k in ("export", "export_commit") if k in reproduce} or None
    return shipped_record(
        args.name, src.cfg, src.train_data, src.class_names,
        accuracy=args.accuracy or accuracy.get("text") or "",
        accuracy_source=args.accuracy_source or accuracy.get("source") or "",
        training_description=args.training_data or old.get("training_data", {}).get(
            "description", ""),
        workdir=str(run_folder(src.origin, args.checkpoint)), origin=src.origin,
        train_command=args.train_command or reproduce.get("train", ""),
        train_commit=args.train_commit or reproduce.get("commit", ""),
        limits=args.limits or old.get("limits", ""), previous_export=previous,
        held_out=list(held_out) or accuracy.get("held_out"),
        export_command=shlex.join(["python", "-m", "experiments.export", *kept]))


def read_held_out(path: Path) -> dict:
    """One ``--held-out`` report as the record keeps it; ConfigError naming the file when it
    cannot be read or is not an eval report."""
    try:
        report = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: cannot read an eval report ({err})") from err
    return held_out_entry(report, str(path))


def without_out(words: list[str]) -> list[str]:
    """Command-line words without ``--out DIR`` (or ``--out=DIR``) and ``--force``."""
    kept, skip = [], False
    for word in words:
        if skip or word == "--force" or word.startswith("--out="):
            skip = False
        elif word == "--out":
            skip = True
        else:
            kept.append(word)
    return kept


def export_options(args, src) -> dict:
    """``export_bundle``'s settings: each flag given, else the source's (``all`` / ``none``
    switch a stored cap or decay off)."""
    def given(flag, default):
        return default if flag is None else decode_value(flag)

    st = src.settings
    settings = DecodeSettings(
        score_threshold=given(args.score_threshold, st.score_threshold),
        nms_iou=given(args.nms_iou, st.nms_iou), max_grasps=given(args.max_grasps, st.max_grasps),
        class_aware=st.class_aware, max_per_class=given(args.max_per_class, st.max_per_class),
        rank_decay=given(args.rank_decay, st.rank_decay),
        vote_iou=given(args.vote_iou, st.vote_iou))
    fmt = args.format or ("onnx" if args.name else "jax")
    return {"top_k": given(args.candidates, src.top_k), "crop": args.crop or src.crop,
            "settings": settings, "refine": src.refine, "tta": given(args.tta, src.tta),
            "formats": ("jax", "onnx") if fmt == "onnx" else ("jax",),
            "class_names": src.class_names}


@command
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.out is None and args.name is None:
        raise ConfigError("--out DIR is required (or --name NAME for a shipped model)")
    out = Path(args.out) if args.out else MODELS_DIR / args.name
    held_out = [read_held_out(path) for path in args.held_out]  # bad files: before any work
    quiet_libraries()
    src = open_source(args.checkpoint, which=args.which)
    print(f"exporting {describe_origin(src.origin)} of {args.checkpoint}", file=sys.stderr)
    meta = export_bundle(src.cfg, src.params, out, symbolic_batch=not args.fixed_batch,
                         source=str(args.checkpoint), origin=src.origin,
                         train_data=src.train_data, overwrite=args.force, orbax=not args.name,
                         record=record_for(args, src, argv, held_out),
                         **export_options(args, src))
    diffs = {"jax": meta["verification"]["max_abs_diff"]}
    if meta["onnx"]:
        diffs["onnx"] = meta["onnx"]["verification"]["max_abs_diff"]
    print(json.dumps({"out": str(out), "step": meta["step"], "origin": meta["origin"],
                      "image_size": meta["image_size"], "tta": meta["tta"],
                      "crop": meta["crop"], "formats": meta["formats"],
                      "symbolic_batch": meta["symbolic_batch"], "platforms": meta["platforms"],
                      "megabytes": bundle_megabytes(out), "max_abs_diff_vs_live": diffs["jax"],
                      **({"onnx_max_abs_diff_vs_live": diffs["onnx"]} if "onnx" in diffs
                         else {})}, indent=1))
    bad = [fmt for fmt, diff in diffs.items() if max(diff.values()) > MAX_EXPORT_DIFF]
    if bad:
        print(f"error: the exported {' and '.join(bad)} function does not reproduce the live "
              f"model (a difference above {MAX_EXPORT_DIFF})", file=sys.stderr)
        return EXIT_NOT_REPRODUCED
    return 0


def bundle_megabytes(directory: Path) -> float:
    """The bundle's size on disk, MB (10**6 bytes)."""
    return round(sum(p.stat().st_size for p in directory.rglob("*") if p.is_file()) / 1e6, 2)


if __name__ == "__main__":
    sys.exit(main())
