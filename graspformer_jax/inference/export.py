"""Export a checkpoint's model (or re-export a bundle's) as a self-contained inference bundle
(``predictor.load`` opens it): a serialized ``jax.export`` of ``f(params, images) -> device
outputs``, with ``formats`` containing ``"onnx"`` also that function as an ONNX graph
(``model.onnx``, ``export_onnx``), the parameters (msgpack, and orbax unless left out), the
training config and ``bundle.json`` (layout in ``predictor.py``); a shipped model also gets its
``record.json`` (:func:`shipped_record`, layout in ``inference/shipped.py``). What is exported
comes from an :class:`ExportSource`: a training checkpoint (:func:`checkpoint_source`) or an
existing bundle (:func:`bundle_source`: the same parameters and settings, e.g. to add the ONNX
graph to a shipped model)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import serialization
from jax import export

from graspformer_jax.configs import (
    ConfigError,
    apply_overrides,
    build_config,
    config_diff,
    config_from_json,
    load_config,
    save_config,
    to_dict,
)
from graspformer_jax.evaluation.decode import DecodeSettings
from graspformer_jax.inference import shipped
from graspformer_jax.inference import tta as tta_lib
from graspformer_jax.inference.bundle import (
    BUNDLE_FORMAT,
    BUNDLE_JSON,
    BUNDLE_VERSION,
    EXPORTED_FILE,
    ONNX_FILE,
    ORBAX_DIR,
    PARAMS_FILE,
    InferenceError,
    bundle_file,
    read_bundle_json,
    stored_settings,
)
from graspformer_jax.inference.live import (
    class_names_for,
    jitted_device_function,
    training_crop,
    training_manifest,
)
from graspformer_jax.inference.shipped import RECORD_FILE
from graspformer_jax.training.checkpoints import CheckpointError, open_for_inference
from graspformer_jax.training.rundir import CONFIG_FILE

REPO_ROOT = Path(__file__).resolve().parents[2]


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


def _verify(exported, info, model_cfg, params, size, top_k, refine) -> dict:
    """The deserialized function against the live model on random images."""
    restored = export.deserialize(exported.serialize())
    n = 2 if info["symbolic_batch"] else 1
    images = np.random.default_rng(0).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    got = restored.call(params, images)
    want = jitted_device_function(model_cfg, top_k, refine)(params, images)
    return {"images": n, "max_abs_diff": _max_abs_diff(got, want)}


#: What a bundle can hold besides its parameters: ``jax`` (``inference.jaxexport``, always) and
#: ``onnx`` (also ``model.onnx``, for onnxruntime and TensorRT; the extra ``onnx-export``).
FORMATS = ("jax", "onnx")


def _write_files(folder: Path, exported, params, train_cfg, orbax: bool, record,
                 onnx_bytes: bytes | None) -> None:
    """The bundle's files but bundle.json: the function(s), the parameters, the config, the
    record."""
    (folder / EXPORTED_FILE).write_bytes(exported.serialize())
    if onnx_bytes is not None:
        (folder / ONNX_FILE).write_bytes(onnx_bytes)
    (folder / PARAMS_FILE).write_bytes(serialization.msgpack_serialize(params))
    if orbax:
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(folder / ORBAX_DIR, params)
        ckpt.wait_until_finished()
        ckpt.close()
    if record is not None:
        (folder / RECORD_FILE).write_text(json.dumps(record, indent=1) + "\n")
    save_config(train_cfg, folder / CONFIG_FILE)


def _replace_folder(out_dir: Path, write) -> None:
    """Assemble a folder under a temporary name beside ``out_dir`` with ``write(tmp)``, then
    rename it to ``out_dir`` (an existing one replaced); nothing is left behind on failure."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    try:
        write(tmp)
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


def _onnx_part(formats, model_cfg, params, size, top_k, refine, symbolic_batch, verify):
    """``(model.onnx bytes, its record)`` when ``formats`` asks for it, else ``(None, None)``."""
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or "jax" not in formats:
        raise InferenceError(f"formats must be 'jax' and optionally 'onnx', got {list(formats)}")
    if "onnx" not in formats:
        return None, None
    # here, not at the top: the converter (jax2onnx, an optional extra) is needed only for onnx
    from graspformer_jax.inference import export_onnx

    data, record = export_onnx.export_onnx(model_cfg, params, size, top_k=top_k, refine=refine,
                                           symbolic_batch=symbolic_batch, verify=verify)
    return data, {"file": ONNX_FILE, **record}


def export_bundle(train_cfg, params, out_dir, *, top_k: int = 100, crop="centre",
                  settings: DecodeSettings = DecodeSettings(), refine: bool = True,
                  symbolic_batch: bool = True, source: str = "", step: int | None = None,
                  origin: dict | None = None, train_data: dict | None = None,
                  tta: str | None = None, verify: bool = True,
                  overwrite: bool = False, orbax: bool = True,
                  record: dict | None = None, formats=("jax",),
                  class_names: list[str] | None = None) -> dict:
    """Write an inference bundle for ``train_cfg.model`` at ``train_cfg.data.image_size``.

    ``origin`` (``step``, ``which``, ``params``: ema / raw) and ``train_data`` (the training
    images' ``source_ids`` and ``source_sizes``) are recorded in ``bundle.json``, and so is
    ``tta`` (a test-time augmentation spec that ``inference.load`` applies; None: one pass)
    (``training.checkpoints.open_for_inference`` gives both); ``step`` alone is the older
    form of ``origin``. ``orbax=False`` leaves out the orbax copy of the parameters (a
    shipped model: half the size); ``record`` (:func:`shipped_record`) is written as
    ``record.json``. ``formats``: :data:`FORMATS`, ``("jax", "onnx")`` adds ``model.onnx``.
    ``class_names``: the categories' names (None: from the training data's manifest).

    The folder is assembled under a temporary name beside ``out_dir`` and renamed at the end
    (an existing ``out_dir`` is replaced only with ``overwrite``). With ``verify`` the
    deserialized function (and the ONNX graph, through onnxruntime) is run on random images
    and compared with the live model (the differences go into ``bundle.json``). A shipped
    model's files (with ``record``) hold no path of this machine: its run folder is written
    as the record's ``reproduce.run``, any other absolute path relative to the working
    directory (:func:`portable`). Returns the
    bundle.json contents.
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
    verification = _verify(exported, info, model_cfg, params, size, top_k, refine) \
        if verify else None
    onnx_bytes, onnx_record = _onnx_part(formats, model_cfg, params, size, top_k, refine,
                                         info["symbolic_batch"], verify)
    if class_names is None:
        class_names = class_names_for(model_cfg, training_manifest(train_cfg, source or None))
    if record is not None:  # a shipped model: no path of this machine in its files
        folder = run_folder(origin or {}, source)
        run = record["reproduce"]["run"]
        train_cfg = config_from_json(portable(to_dict(train_cfg), folder, run))
        source, origin = portable(str(source), folder, run), portable(origin, folder, run)
    meta = {
        "format": BUNDLE_FORMAT, "format_version": BUNDLE_VERSION,
        "image_size": size, "crop": crop if isinstance(crop, str) else list(crop),
        "n_classes": int(model_cfg.n_classes), "n_angle_bins": int(model_cfg.n_angle_bins),
        "anchor_scale": float(model_cfg.anchor_scale), "top_k": int(top_k),
        "refine_angle": bool(refine), "decode": dataclasses.asdict(settings), "tta": tta,
        "exported": EXPORTED_FILE, "params": PARAMS_FILE,
        "params_orbax": ORBAX_DIR if orbax else None, "class_names": class_names,
        "config": CONFIG_FILE, "inputs": "params (pytree), images (B, S, S, 3) uint8 RGB",
        "outputs": {"grasps": "(B, K, 5) x, y, w, h (input px), theta (rad, may be +pi/2)",
                    "classes": "(B, K) int32", "scores": "(B, K) float32, descending",
                    "heatmap": "(B, S/8, S/8) graspable score in [0, 1]"},
        **info, "export_seconds": round(export_s, 2), "verification": verification,
        "formats": ["jax", "onnx"] if onnx_bytes is not None else ["jax"], "onnx": onnx_record,
        "model": to_dict(model_cfg), "source": str(source),
        "step": step if origin is None else origin["step"], "origin": origin or {},
        "train_data": train_data or {}, "jax_version": jax.__version__,
    }

    def write(folder: Path) -> None:
        _write_files(folder, exported, params, train_cfg, orbax, record, onnx_bytes)
        (folder / BUNDLE_JSON).write_text(json.dumps(meta, indent=2) + "\n")

    _replace_folder(out_dir, write)
    return meta


# ----------------------------------------------------------------------------- sources


@dataclasses.dataclass
class ExportSource:
    """What an export reads: the run's ``cfg`` and ``params``, their ``origin`` and the training
    images (``train_data``), and the defaults the export's flags override: ``crop``,
    ``settings``, ``top_k``, ``refine``, ``tta``; ``class_names`` (None: from the training
    data's manifest), ``record`` (a shipped model's record.json, or None)."""

    cfg: object
    params: object
    origin: dict
    train_data: dict
    crop: object = "centre"
    settings: DecodeSettings = DecodeSettings()
    top_k: int = 100
    refine: bool = True
    tta: str | None = None
    class_names: list[str] | None = None
    record: dict | None = None


def checkpoint_source(path, which: str = "latest") -> ExportSource:
    """A training workdir, its ``checkpoints/`` or a step folder (``which`` step of a
    workdir): its parameters (EMA when kept) and the crop its data was prepared with."""
    found = open_for_inference(path, which=which)
    cfg = found.cfg
    return ExportSource(cfg, found.params, found.origin, found.train_data,
                        crop=training_crop(cfg, path) or "centre",
                        class_names=class_names_for(cfg.model, training_manifest(cfg, path)))


def bundle_source(path) -> ExportSource:
    """An exported bundle (or a shipped model by name) as it stands: its config, parameters,
    origin, training images, crop, decoding, candidates, angle refinement, TTA, category
    names and record, so that exporting it again (say ``--format onnx``) changes only what
    the flags say."""
    directory = shipped.bundle_dir(path)
    meta = read_bundle_json(directory, asked=path)
    config_path = bundle_file(directory, meta, "config", CONFIG_FILE)
    try:
        cfg = load_config(config_path)
    except ConfigError as err:
        raise InferenceError(f"{config_path}: {err}") from err
    params_path = bundle_file(directory, meta, "params", PARAMS_FILE)
    params = serialization.msgpack_restore(params_path.read_bytes())
    crop = meta.get("crop", "centre")
    return ExportSource(cfg, params, dict(meta.get("origin") or {}),
                        dict(meta.get("train_data") or {}),
                        crop=crop if isinstance(crop, str) else tuple(crop),
                        settings=stored_settings(meta), top_k=int(meta.get("top_k", 100)),
                        refine=bool(meta.get("refine_angle", True)), tta=meta.get("tta"),
                        class_names=meta.get("class_names"),
                        record=shipped.read_record(directory) or None)


def open_source(path, which: str = "latest") -> ExportSource:
    """:func:`bundle_source` for a bundle or a shipped model's name, else
    :func:`checkpoint_source` (CheckpointError becomes InferenceError)."""
    if (shipped.bundle_dir(path) / BUNDLE_JSON).is_file():
        return bundle_source(path)
    try:
        return checkpoint_source(path, which)
    except CheckpointError as err:
        raise InferenceError(str(err)) from err


# ----------------------------------------------------------------------------- shipped models

#: An absolute path in a text: a ``/`` that starts a word (a whole value, or a word of a
#: command line).
_ABSOLUTE = re.compile(r"(?:^|(?<=[\s'\"=(,:]))/[A-Za-z0-9_.~-]+(?:/[^\s'\"]*)?")


def run_folder(origin: dict, checkpoint) -> Path:
    """The training run's folder (absolute) of a checkpoint: the workdir above its
    ``checkpoints/<step>`` (``origin["checkpoint"]``), else ``checkpoint`` itself."""
    step_dir = (origin or {}).get("checkpoint")
    return (Path(step_dir).parents[1] if step_dir else Path(checkpoint)).absolute()


def run_name(folder, train_command: str = "") -> str:
    """How a shipped model's record names its training run: the ``--workdir`` of the command
    that trains it again, else the run folder relative to the working directory when inside
    it, else ``runs/<folder name>``."""
    words = shlex.split(train_command) if train_command else []
    if "--workdir" in words[:-1]:
        return words[words.index("--workdir") + 1]
    folder = Path(folder)
    if not folder.is_absolute():
        return str(folder)
    try:
        return str(folder.relative_to(Path.cwd()))
    except ValueError:
        return f"runs/{folder.name}"


def held_out_entry(report: dict, where: str = "report") -> dict:
    """What a shipped model's record keeps of one ``experiments.eval`` report on held-out
    images: the data, image count, top-1 / top-k accuracy, the command that gave them and
    the test-time augmentation it ran (None: one pass). ConfigError naming ``where`` when
    ``report`` is not such a report."""
    keys = ("data", "command", "n_images", "accuracy", "top_k_accuracy", "k")
    missing = [k for k in keys if k not in report]
    if missing:
        raise ConfigError(f"{where}: not an experiments.eval report.json (no "
                          f"{', '.join(missing)})")
    overlap = report.get("train_overlap") or {}
    if overlap.get("n_images") and not overlap.get("excluded"):
        raise ConfigError(f"{where}: {overlap['n_images']} of its images trained the model; "
                          "a held-out figure needs eval --exclude-train or other images")
    return {**{k: report[k] for k in keys}, "tta": report.get("tta")}


def portable(value, folder, name: str):
    """``value`` (a JSON value: nested dicts, lists, strings) with every path of this
    machine taken out: the run ``folder`` (absolute) written as ``name``, any other absolute
    path relative to the working directory."""
    if isinstance(value, dict):
        return {k: portable(v, folder, name) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable(v, folder, name) for v in value]
    if not isinstance(value, str):
        return value
    here = re.escape(str(Path(folder).absolute()))
    text = re.sub(rf"{here}(?=$|[/\s'\"])", lambda _: name, value)
    return _ABSOLUTE.sub(lambda m: os.path.relpath(m.group(0)), text)


def default_limits(description: str) -> str:
    """What a shipped model's record says of its limits when the export is not told:
    what it saw, and that the rest is untested."""
    return (f"saw only {description}; other cameras, objects, backgrounds and clutter are "
            "untested")



def _set_text(value) -> str:
    """A config value as ``--set`` reads it back."""
    if isinstance(value, str):
        return value
    return json.dumps(value)


def training_command(train_cfg, workdir) -> str:
    """``python -m experiments.train --recipe R --workdir W --set k=v ...``: the recipe and
    every key where ``train_cfg`` differs from it (a config the recipe cannot name, or that
    the ``--set`` values do not rebuild, says to pass the bundle's ``config.json``)."""
    recipe = train_cfg.recipe
    try:
        base = build_config(recipe)
    except ConfigError:
        recipe, base = "default", build_config("default")
    flat = {}

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                flat[prefix + k] = v

    walk(to_dict(train_cfg))
    keys = [k for k in config_diff(train_cfg, base) if k != "recipe"]
    sets = [f"{k}={_set_text(flat[k])}" for k in keys if k in flat]
    try:
        rebuilt = apply_overrides(base, sets)
        exact = not [k for k in config_diff(rebuilt, train_cfg) if k != "recipe"]
    except ConfigError:
        exact = False
    words = ["python -m experiments.train", f"--recipe {recipe}", f"--workdir {workdir}",
             *(f"--set {s}" for s in sets)]
    text = " ".join(words)
    return text if exact else f"{text}  (approximate: see the bundle's config.json)"


def repo_commit(root: Path = REPO_ROOT) -> str | None:
    """The git commit of the source tree (``+dirty`` when it has uncommitted changes), or
    None outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def describe_training_data(train_cfg, train_data: dict) -> str:
    """``"70 images of ../shared/data/cornell_sample (pretrained on ...)"``; a run over
    several sources names each (``"955 images of A and B"``)."""
    ids = list(train_data.get("source_ids") or ())
    data = train_cfg.data
    sources = [data.shards or data.source or "the embedded Cornell sample"]
    if not data.shards:
        sources += [str(s) for s in data.more_sources]
    text = f"{len(ids)} images of {' and '.join(sources)}"
    if train_cfg.data.extra_train:
        text += f" + {', '.join(map(str, train_cfg.data.extra_train))}"
    pre = train_cfg.pretrain
    if pre.source:
        text += f" (encoder pretrained on {', '.join([pre.source, *pre.extra_train])})"
    elif train_cfg.init_from:
        text += f" (started from {train_cfg.init_from})"
    return text


def shipped_record(name: str, train_cfg, train_data: dict, categories, *, accuracy: str = "",
                   accuracy_source: str = "", training_description: str = "",
                   workdir: str = "", origin: dict | None = None,
                   export_command: str = "", train_command: str = "",
                   train_commit: str = "", limits: str = "",
                   previous_export: dict | None = None,
                   held_out: list[dict] | None = None) -> dict:
    """The ``record.json`` of a shipped model (layout in ``inference/shipped.py``):
    ``reproduce.commit`` is the tree that trained it (``train_commit``, default the exporting
    tree's), ``reproduce.export_commit`` the exporting tree's; ``limits`` what a user must
    know of where it works (default :func:`default_limits`), printed in predict's and serve's
    model line. The run ``workdir`` is named as the training command names it
    (``reproduce.run``, :func:`run_name`), and no path of this machine is kept
    (:func:`portable`). ``previous_export`` (the ``export`` and ``export_commit`` of the
    bundle this one was exported again from) is kept as ``reproduce.previous_export``;
    ``held_out`` (:func:`held_out_entry` of each evaluation on images that neither trained
    nor picked the model) as ``accuracy.held_out``."""
    ids = list(train_data.get("source_ids") or ())
    folder = Path(workdir or ".").absolute()
    run = run_name(workdir or ".", train_command)
    description = training_description or describe_training_data(train_cfg, train_data)
    record = {
        "name": name, "recipe": train_cfg.recipe,
        "training_data": {"description": description,
                          "n_images": len(ids), "source_ids": ids,
                          "source_sizes": dict(train_data.get("source_sizes") or {})},
        "limits": limits or default_limits(description),
        "reproduce": {"run": run, "train": train_command or training_command(train_cfg, run),
                      "export": export_command, "commit": train_commit or repo_commit(),
                      "export_commit": repo_commit(),
                      "checkpoint": dict(origin or {}),
                      **({"previous_export": previous_export} if previous_export else {})},
        "accuracy": {"text": accuracy or "not measured", "source": accuracy_source or None,
                     **({"held_out": list(held_out)} if held_out else {})},
        "categories": list(categories) if categories else None,
        "image_size": int(train_cfg.data.image_size),
    }
    return portable(record, folder, run)
