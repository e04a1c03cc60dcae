"""Evaluate a Predictor on a data set: sources (shards or raw folders), the loop, the report.

Sources (``open_source``):

* a **shard set** (``manifest.json``; or a folder holding ``<split>/manifest.json``): images are
  already cropped and resized; predictions and ground truth are compared in model-input pixels.
* a raw **Cornell** / **VMRD** / **Jacquard** / **crop** folder (the grasp_multiObject_multiGrasp
  layout, ``readers.multigrasp``): each image is cropped label-free (Cornell ``CORNELL_CROP``,
  VMRD ``"pad"``, Jacquard and crops ``"full"``, or ``crop=``) and resized; predictions
  are mapped back to the source image and compared there with *all* of its ground truth.
  VMRD reads ``ImageSets/Main/test.txt`` when present (``vmrd_set``), else every annotated
  image.

No test-time augmentation. A raw Cornell or Jacquard folder is evaluated whole (and a VMRD one
without ``test.txt``): point it at held-out images only.
``training_overlap`` counts the images that also trained the model (their source ids are in
the checkpoint or bundle) and ``without_ids`` drops them (``experiments.eval --exclude-train``).
Batches are padded to one shape (padded rows are not scored), so the steady-state speed
excludes compilation.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from graspformer_jax import geometry, viz
from graspformer_jax.data import transforms
from graspformer_jax.data.readers import cornell, jacquard, multigrasp, vmrd
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.data.shards import MANIFEST, ShardError, ShardSet
from graspformer_jax.errors import GraspformerError
from graspformer_jax.evaluation import category_report, decode, metrics
from graspformer_jax.evaluation.decode import DecodeSettings, grasp_records
from graspformer_jax.evaluation.pictures import detection_figure
from graspformer_jax.progress import Progress


class SourceError(GraspformerError, ValueError):
    """A data folder that is not a shard set nor a known raw layout, or does not fit the model."""


@dataclasses.dataclass
class EvalItem:
    """One image ready for the model: ``image`` (S, S, 3) input, ``crop_box`` in source pixels,
    ground truth ``grasps`` (N, 5) / ``classes`` / ``instances`` in the evaluation space
    (``"input"`` or ``"source"`` pixels)."""

    source_id: str
    image: np.ndarray
    crop_box: tuple
    rotation: float
    grasps: np.ndarray
    classes: np.ndarray
    instances: np.ndarray


class ShardSource:
    layout = "shards"
    space = "input"
    has_categories = False

    def __init__(self, directory):
        try:
            self.set = ShardSet(directory)
        except ShardError as err:
            raise SourceError(str(err)) from err
        self.directory = self.path = Path(directory)
        self.image_size = self.set.image_size
        self.ids = [self.set.source_id(i) for i in range(len(self.set))]
        self.has_categories = self.set.manifest.get("config", {}).get("dataset") == "vmrd"

    def __len__(self) -> int:
        return len(self.ids)

    def source_sample(self, i: int):
        """The source image's Sample of item ``i`` (through the manifest's ``source_root``),
        or None when the source folder is not at hand."""
        root = self.set.manifest.get("source_root")
        dataset = self.set.manifest.get("config", {}).get("dataset")
        if not root or not Path(root).is_dir():
            return None
        return reread_source(dataset, Path(root), self.ids[i])

    def item(self, i: int, size: int) -> EvalItem:
        f = self.set.field
        return EvalItem(self.ids[i], f(i, "image"), tuple(int(v) for v in f(i, "crop")),
                        float(f(i, "rotation")), f(i, "grasps").astype(np.float64),
                        f(i, "classes"), f(i, "instances"))


class RawSource:
    """A raw dataset folder read with the data engineer's readers."""

    space = "source"

    def __init__(self, layout: str, root, items: list, read, ids: list, crop,
                 has_categories: bool):
        self.layout, self.root, self.items, self._read = layout, Path(root), items, read
        self.path = self.root
        self.ids, self.crop, self.has_categories = ids, crop, has_categories
        self.image_size = None

    def __len__(self) -> int:
        return len(self.items)

    def source_sample(self, i: int):
        """The source image's Sample of item ``i``."""
        return self._read(self.items[i])

    def item(self, i: int, size: int) -> EvalItem:
        sample = self._read(self.items[i])
        h, w = sample.image.shape[:2]
        box = transforms.resolve_crop(self.crop, w, h)
        return EvalItem(sample.source_id, transforms.crop_and_resize(sample.image, box, size),
                        box, 0.0, sample.grasps, sample.classes, sample.instances)


def reread_source(dataset: str | None, root: Path, source_id: str):
    """Read the source Sample of ``source_id`` (``vmrd/<id>``, ``cornell/<folder>/pcdNNNN``,
    ``jacquard/<object>/<view>``) under ``root``; None when the file is not found."""
    parts = source_id.split("/")
    try:
        if dataset == "vmrd" and len(parts) == 2:
            return vmrd.read_vmrd_sample(root, parts[1])
        if dataset == "cornell" and len(parts) == 3:
            stem = root / parts[1] / parts[2]
            stem = stem if stem.with_name(stem.name + "cpos.txt").is_file() else root / parts[2]
            return cornell.read_cornell_sample(stem)
        if dataset == "jacquard" and len(parts) == 3:
            return jacquard.read_jacquard_sample(root / parts[1] / f"{parts[2]}_{parts[1]}")
        if dataset == "multigrasp" and len(parts) == 2:
            return multigrasp.read_multigrasp_sample(root, parts[1])
    except DataError:
        return None
    return None


def _raw_source(path: Path, crop, vmrd_set: str = "test") -> RawSource | None:
    if (path / "Annotations").is_dir() and (path / "Grasps").is_dir():
        ids = None
        if vmrd_set != "all":
            try:
                ids = vmrd.read_image_set(path, vmrd_set)
            except DataError:
                ids = None  # no image set file: every annotated image
        ids = vmrd.find_vmrd_ids(path) if ids is None else ids
        return RawSource("vmrd", path, ids, lambda i: vmrd.read_vmrd_sample(path, i),
                         [f"vmrd/{i}" for i in ids], crop or "pad", True)
    if multigrasp.is_multigrasp_folder(path):
        crops = multigrasp.find_multigrasp_stems(path)
        return RawSource("multigrasp", path, crops,
                         lambda stem: multigrasp.read_multigrasp_sample(path, stem),
                         [multigrasp.source_id_of(s) for s in crops], crop or "full", False)
    stems = cornell.find_cornell_stems(path)
    if stems:
        _require_labels(path, "Cornell", "pcdNNNNr.png", "pcdNNNNcpos.txt",
                        [s.with_name(s.name + "cpos.txt") for s in stems])
        return RawSource("cornell", path, stems, cornell.read_cornell_sample,
                         [cornell.cornell_source_id(s) for s in stems],
                         crop or cornell.CORNELL_CROP, False)
    views = jacquard.find_jacquard_views(path)
    if views:
        _require_labels(path, "Jacquard", "*_RGB.png", "*_grasps.txt",
                        [jacquard.view_file(v, "grasps.txt") for v in views])
        return RawSource("jacquard", path, views, jacquard.read_jacquard_sample,
                         [jacquard.jacquard_source_id(v) for v in views], crop or "full", False)
    if (path / "JPEGImages").is_dir():
        raise SourceError(f"{path}: VMRD-style images (JPEGImages/) without Annotations/ and "
                          "Grasps/: no labels, nothing to score (predict needs none)")
    return None


def _require_labels(path: Path, layout: str, image_name: str, label_name: str,
                    label_files: list[Path]) -> None:
    """SourceError when not one of a raw folder's images has its label file."""
    if not any(f.is_file() for f in label_files):
        raise SourceError(f"{path}: {len(label_files)} {layout} images ({image_name}) but no "
                          f"label file ({label_name}): nothing to score (predict needs none)")


def open_source(path, *, split: str = "val", crop=None, vmrd_set: str = "test"):
    """A ShardSource or RawSource for ``path`` (see the module docstring); SourceError if it is
    neither. ``split`` picks ``path/<split>`` when ``path`` holds shard sets; ``vmrd_set`` the
    VMRD image set (``test``, ``trainval`` or ``all``)."""
    path = Path(path)
    if not path.is_dir():
        raise SourceError(f"{path}: no such data directory")
    if (path / MANIFEST).is_file():
        return ShardSource(path)
    if (path / split / MANIFEST).is_file():
        return ShardSource(path / split)
    if (path / split).is_dir():
        raise SourceError(f"{path / split}: no manifest.json (an interrupted data_prep run?)")
    source = _raw_source(path, crop, vmrd_set)
    if source is None:
        raise SourceError(f"{path}: not a shard set (manifest.json, or {split}/manifest.json) "
                          "nor a Cornell (pcdNNNNcpos.txt), VMRD (Annotations/, Grasps/), "
                          "Jacquard (*_grasps.txt) or crop (Images/, Annotations/*.txt) folder")
    return source


class SubsetSource:
    """The items of ``source`` at ``indices`` (``without_ids``), with the same interface."""

    def __init__(self, source, indices: list[int]):
        self.base, self.indices = source, [int(i) for i in indices]
        self.ids = [source.ids[i] for i in self.indices]
        for name in ("layout", "space", "has_categories", "image_size", "path"):
            setattr(self, name, getattr(source, name))
        if hasattr(source, "crop"):
            self.crop = source.crop

    def __len__(self) -> int:
        return len(self.indices)

    def source_sample(self, i: int):
        return self.base.source_sample(self.indices[i])

    def item(self, i: int, size: int) -> EvalItem:
        return self.base.item(self.indices[i], size)


def training_overlap(source, train_ids) -> dict:
    """How many of ``source``'s images trained the model (``train_ids``: the training source
    ids; empty or None: unknown): ``{"checked", "n_images", "n_eval_images", "n_items", "ids"}``
    (images counted once however many rotated copies the source holds)."""
    eval_ids = set(source.ids)
    train = set(train_ids or ())
    shared = sorted(eval_ids & train)
    return {"checked": bool(train), "n_images": len(shared), "n_eval_images": len(eval_ids),
            "n_items": sum(sid in train for sid in source.ids), "ids": shared}


def without_ids(source, ids) -> SubsetSource:
    """``source`` without the items whose source id is in ``ids``; SourceError if none is
    left."""
    drop = set(ids)
    keep = [i for i, sid in enumerate(source.ids) if sid not in drop]
    if not keep:
        raise SourceError(f"{source.path}: every image in it trained the model; nothing is "
                          "left to evaluate on")
    return SubsetSource(source, keep)


def _to_eval_space(rows: np.ndarray, item: EvalItem, space: str, size: int) -> np.ndarray:
    if space == "input":
        return rows
    return transforms.to_original(rows, item.crop_box, size, item.rotation)


def _gt_in_input(item: EvalItem, space: str, size: int) -> np.ndarray:
    if space == "input" or len(item.grasps) == 0:
        return item.grasps
    m = transforms.sample_matrix(item.crop_box, size, item.rotation)
    return geometry.transform_grasps(item.grasps, m)


@dataclasses.dataclass
class _Predictions:
    """What one pass of a predictor over a source collected (see :func:`_predict_all`)."""

    items: list = dataclasses.field(default_factory=list)  # (source id, rows in input px)
    preds: list = dataclasses.field(default_factory=list)  # rows in the evaluation space
    gts: list = dataclasses.field(default_factory=list)
    classes: list = dataclasses.field(default_factory=list)
    instances: list = dataclasses.field(default_factory=list)
    heatmaps: list = dataclasses.field(default_factory=list)
    skipped: list = dataclasses.field(default_factory=list)
    timings: list = dataclasses.field(default_factory=list)  # (images, seconds) per batch
    read_s: float = 0.0
    last_inputs: np.ndarray | None = None
    candidates: list = dataclasses.field(default_factory=list)  # device top-K per image
    frames: list = dataclasses.field(default_factory=list)  # each image's EvalItem


def _predict_all(predictor, source, n: int, batch_size: int, settings,
                 progress: bool) -> _Predictions:
    """Predict the first ``n`` images of ``source`` in batches (unreadable images skipped)."""
    size, out = predictor.image_size, _Predictions()
    shape = min(batch_size, n)  # every batch runs at this size (the last one padded)
    bar = Progress(n, f"eval {source.layout}", unit="img", enabled=progress)
    for start in range(0, n, batch_size):
        t0 = time.perf_counter()
        batch = []
        for i in range(start, min(n, start + batch_size)):
            try:
                batch.append(source.item(i, size))
            except DataError as err:
                out.skipped.append({"id": source.ids[i], "reason": str(err)})
        out.read_s += time.perf_counter() - t0
        if not batch:
            bar.update(min(n, start + batch_size) - start)  # the images read (and skipped)
            continue
        out.last_inputs = np.stack([it.image for it in batch])
        t1 = time.perf_counter()
        rows, hms = _detect(predictor, out, shape, settings)
        out.timings.append((len(batch), time.perf_counter() - t1))
        for it, r, hm in zip(batch, rows, hms, strict=True):
            out.frames.append(it)
            out.preds.append(_to_eval_space(r, it, source.space, size))
            out.gts.append(it.grasps)
            out.classes.append(it.classes)
            out.instances.append(it.instances)
            out.heatmaps.append(hm)
            out.items.append((it.source_id, r))
        bar.update(len(batch))
    bar.close()
    return out


def pad_batch(images: np.ndarray, rows: int) -> np.ndarray:
    """(B, S, S, 3) images padded with black images to ``rows`` >= B (one compiled shape)."""
    missing = rows - len(images)
    if missing <= 0:
        return images
    return np.concatenate([images, np.zeros((missing, *images.shape[1:]), images.dtype)])


def _detect(predictor, out: _Predictions, shape: int, settings):
    """Decoded rows and heatmaps of ``out.last_inputs``, run padded to ``shape`` images (the
    padded rows are dropped, never scored); a predictor whose ``run_batch`` gives what it
    predicts (not a TTA wrapper: ``device_candidates``) also leaves its device top-K
    candidates in ``out.candidates`` (for the sensitivity table)."""
    n = len(out.last_inputs)
    padded = pad_batch(out.last_inputs, shape)
    if not (hasattr(predictor, "run_batch") and getattr(predictor, "device_candidates", True)):
        rows, heatmaps = predictor.detect_batch(padded, settings)
        return list(rows)[:n], np.asarray(heatmaps)[:n]
    raw = {k: np.asarray(v)[:n] for k, v in predictor.run_batch(padded).items()}
    out.candidates += [{key: raw[key][j] for key in ("grasps", "classes", "scores")}
                       for j in range(n)]
    return decode.select_candidates(raw, **settings.select_kwargs()), raw["heatmap"]


def evaluate(predictor, source, *, batch_size: int = 8, k: int = 5, settings=None,
             limit: int | None = None, progress: bool = True, n_pictures: int = 3,
             pictures_dir=None, class_names=None, sensitivity: bool = True) -> dict:
    """Run ``predictor`` over ``source`` and compute the metrics.

    Returns the JSON-able report: ``accuracy`` (top-1 rectangle metric), ``top_k_accuracy``,
    ``grid``, ``mapg`` (when the data has categories and the model predicts them) with
    ``per_category`` rows and (``sensitivity``) mAPg against the decoding settings,
    ``failures``, ``per_image``, throughput (``images_per_s`` = model + host decoding per
    image, after the first batch that compiles; every batch padded to one shape), skipped
    images, and the written ``pictures``.
    """
    size = predictor.image_size
    if source.image_size is not None and source.image_size != size:
        raise SourceError(f"{source.path}: images of "
                          f"{source.image_size} px, the model takes {size} px (config mismatch)")
    n = len(source) if limit is None else min(limit, len(source))
    st = _settings(settings or predictor.settings)
    found = _predict_all(predictor, source, n, batch_size, st, progress)
    if not found.preds:
        raise SourceError(nothing_to_score(source, n, found.skipped))
    items, preds, gts, timings = found.items, found.preds, found.gts, found.timings
    model_total = sum(t for _, t in timings)
    if len(timings) == 1:  # one batch: time it again, warm, so that compilation is excluded
        t1 = time.perf_counter()
        predictor.detect_batch(found.last_inputs, settings)
        timings.append((len(found.last_inputs), time.perf_counter() - t1))
    ids = [sid for sid, _ in items]
    acc = metrics.rectangle_accuracy(preds, gts, k=k, ids=ids)
    grid = metrics.accuracy_grid(preds, gts)
    n_classes = getattr(predictor, "n_classes", 1)
    mapg = None
    if source.has_categories and n_classes > 1:
        mapg = metrics.mapg(preds, gts, found.classes, found.instances)
    per_category, sens = None, None
    if mapg is not None:
        per_category = category_report.category_rows(mapg, class_names)
        if sensitivity and found.candidates:
            sens = category_report.decoding_sensitivity(
                found.candidates, gts, found.classes, found.instances,
                lambda i, r: _to_eval_space(r, found.frames[i], source.space, size),
                score_threshold=st.score_threshold, nms_iou=st.nms_iou,
                class_aware=st.class_aware)
    steady = timings[1:]
    model_s = sum(t for _, t in steady)
    report = {
        "data": str(source.path),
        "layout": source.layout, "space": source.space, "image_size": size,
        "n_images": len(preds), "skipped": found.skipped,
        "accuracy": acc["accuracy"], "top_k_accuracy": acc["top_k_accuracy"], "k": k,
        "grid": grid, "mapg": mapg, "per_category": per_category, "sensitivity": sens,
        "decode": st.select_kwargs(),
        "mapg_note": None if mapg is not None else (
            "no categories in this data" if not source.has_categories else
            "the model predicts one class: mAPg needs a model with n_classes > 1"),
        "failures": acc["failures"],
        "per_image": [{"id": sid, "correct": c, "correct_top_k": ck,
                       "n_predictions": int(len(p)), "n_ground_truth": int(len(g)),
                       "top1": _record(p[0]) if len(p) else None}
                      for sid, c, ck, p, g in zip(ids, acc["correct"], acc["correct_top_k"],
                                                  preds, gts, strict=True)],
        "images_per_s": (sum(b for b, _ in steady) / model_s) if model_s > 0 else None,
        "seconds": {"first_batch": round(timings[0][1], 3) if timings else None,
                    "model_and_decode": round(model_total, 3),
                    "reading": round(found.read_s, 3)},
    }
    if pictures_dir is not None and preds:
        report["pictures"] = write_pictures(source, pictures_dir, acc, items, found.heatmaps,
                                            size, n_pictures, class_names)
    return report


def nothing_to_score(source, n: int, skipped: list[dict]) -> str:
    """Why an evaluation scored no image: each of the ``n`` images skipped (with the first
    one's reason), or none to read."""
    if not skipped:
        return f"{source.path}: nothing to score: no image to evaluate"
    return (f"{source.path}: nothing to score: all {n} images were skipped (e.g. "
            f"{skipped[0]['id']}: {skipped[0]['reason']})")


def _settings(settings):
    """The decoding settings (``decode.DecodeSettings``), the defaults when None."""
    if settings is None:
        return DecodeSettings(max_grasps=None)
    return settings


def _record(row) -> dict:
    return grasp_records(np.asarray(row)[None])[0]


def pick_best_and_worst(correct, top_scores, n: int) -> tuple[list[int], list[int]]:
    """Indices of the ``n`` most confident correct images and the ``n`` most confident failures
    (images without a prediction count as score -1)."""
    order = np.argsort(-np.asarray(top_scores, np.float64), kind="stable")
    best = [int(i) for i in order if correct[i]][:n]
    worst = [int(i) for i in order if not correct[i]][:n]
    return best, worst


def write_pictures(source, out_dir, acc: dict, items, heatmaps, size: int, n: int,
                   class_names=None) -> dict:
    """PNG figures (``pictures.detection_figure``: detections, heatmap with colour bar,
    zoomed inset, legend) of the ``n`` most confident correct and failed images, at the source
    image's resolution (model-input pixels when the source images are not at hand, said in
    the title). Returns ``{"best": [...], "worst": [...]}``."""
    out_dir = Path(out_dir)
    scores = [r[0, 6] if len(r) else -1.0 for _, r in items]
    best, worst = pick_best_and_worst(acc["correct"], scores, n)
    index = {sid: i for i, sid in enumerate(source.ids)}
    failures = {f["index"]: f for f in acc["failures"]}
    written = {"best": [], "worst": []}
    for kind, picks in (("best", best), ("worst", worst)):
        for rank, i in enumerate(picks):
            sid, rows = items[i]
            figure = _figure_of(source, index[sid], rows, heatmaps[i], size, class_names,
                                failures.get(i))
            name = f"{kind}_{rank}_{sid.replace('/', '_')}.png"
            viz.save_png(out_dir / name, figure)
            written[kind].append(str(out_dir / name))
    return written


def _status_notes(rows, gt, failure) -> list[str]:
    """One line on the top-1 grasp: why it failed, or the ground truth it matched."""
    if failure is not None:
        text = f"top-1 FAILED: {failure['reason']}"
        if "best_iou" in failure:
            text += (f" (most overlapping ground truth: IoU {failure['best_iou']:.2f}, angle "
                     f"{failure['angle_diff_deg_at_best_iou']:.0f} deg off; needs IoU > 0.25 "
                     "and < 30 deg on the same rectangle)")
        return [text]
    ious, angles = metrics._match_tables(rows[:1, :5], gt)
    ok = metrics._passes(ious, angles, geometry.RECTANGLE_ANGLE_DEG,
                          geometry.RECTANGLE_JACCARD)[0]
    j = int(np.argmax(np.where(ok, ious[0], -1.0)))
    return [f"top-1 correct: IoU {ious[0, j]:.2f} and {angles[0, j]:.0f} deg from a "
            f"ground-truth grasp (needs > 0.25 and < 30 deg)"]


def _figure_of(source, i: int, rows, heatmap, size: int, class_names, failure) -> np.ndarray:
    """The detection figure of source item ``i`` with its input-pixel ``rows``."""
    item = source.item(i, size)
    sample = source.source_sample(i)
    title = f"{item.source_id}: top-1 {'failed' if failure is not None else 'correct'}"
    if sample is not None:
        image, gt = sample.image, sample.grasps
        shown = transforms.to_original(rows, item.crop_box, size, item.rotation)
        crop_box = item.crop_box if item.rotation == 0 else None
        boxes, box_classes = sample.boxes, sample.box_classes
        eval_gt = gt if source.space == "source" else _gt_in_input(item, source.space, size)
    else:  # model-input pixels, enlarged by a whole factor to >= 480 px
        eval_gt = _gt_in_input(item, source.space, size)
        f = max(1, -(-480 // size))
        m = np.array([[f, 0, (f - 1) / 2], [0, f, (f - 1) / 2]], float)
        image = np.repeat(np.repeat(item.image, f, axis=0), f, axis=1)
        gt = geometry.transform_grasps(eval_gt, m) if len(eval_gt) else eval_gt
        shown = np.array(rows, np.float64, copy=True)
        if len(shown):
            shown[:, :5] = geometry.transform_grasps(shown[:, :5], m)
        crop_box = boxes = box_classes = None
        title += f" (model input x{f}: source images not found)"
    notes = _status_notes(np.asarray(rows if source.space == "input" else shown), eval_gt,
                          failure) if len(rows) else ["no prediction"]
    return detection_figure(image, shown, heatmap=heatmap if crop_box is not None or
                            sample is None else None, crop_box=crop_box, ground_truth=gt,
                            gt_boxes=boxes, gt_box_classes=box_classes,
                            class_names=class_names, title=title, notes=notes)


def format_summary(report: dict) -> str:
    """A few human-readable lines for the console."""
    g = report["grid"]
    lines = [
        f"images: {report['n_images']} ({report['layout']}, compared in {report['space']} "
        f"pixels){'; skipped ' + str(len(report['skipped'])) if report['skipped'] else ''}",
        f"rectangle metric (angle < 30 deg, Jaccard > 0.25): top-1 accuracy "
        f"{100 * report['accuracy']:.1f} %, "
        f"top-{report['k']} {100 * report['top_k_accuracy']:.1f} %",
        "grid (top-1, %): Jaccard " + " ".join(f"{j:>5.2f}" for j in g["jaccards"]),
    ]
    for a, row in zip(g["angles_deg"], g["accuracy"], strict=True):
        lines.append(f"  angle < {a:>4.0f} deg      " + " ".join(f"{100 * v:5.1f}" for v in row))
    if report["mapg"] is not None:
        d = report.get("decode") or {}
        lines.append(f"mAPg (grasp-level, {len(report['mapg']['categories'])} categories; "
                     f"{_decode_text(d)}): {100 * report['mapg']['mapg']:.1f} %")
        if report.get("per_category"):
            lines.append(category_report.format_category_table(report["per_category"],
                                                               report["mapg"]["mapg"]))
        if report.get("sensitivity"):
            lines.append(category_report.format_sensitivity(report["sensitivity"]))
    elif report.get("mapg_note"):
        lines.append(f"mAPg: not computed ({report['mapg_note']})")
    reasons = {}
    for f in report["failures"]:
        reasons[f["reason"]] = reasons.get(f["reason"], 0) + 1
    if reasons:
        lines.append("failures: " + ", ".join(f"{v} {k}" for k, v in sorted(reasons.items())))
    overlap = report.get("train_overlap") or {}
    if overlap.get("n_images") and not overlap.get("excluded"):
        lines.append(f"warning: {overlap['n_images']} of {overlap['n_eval_images']} images "
                     "trained the model: this is not a held-out accuracy (--exclude-train)")
    ips = report["images_per_s"]
    lines.append(f"speed: {ips:.1f} images/s (model + decoding, after the first batch; first "
                 f"batch {report['seconds']['first_batch']} s)" if ips else "speed: n/a")
    return "\n".join(lines)


def _decode_text(d: dict) -> str:
    """``"per-category NMS 0.5, box voting IoU > 0.5, rank decay 0.25, <= 1 per category,
    20 kept per image"``."""
    nms = "per-category" if d.get("class_aware", True) else "class-agnostic"
    cap = d.get("max_per_class")
    keep = d.get("max_grasps")
    decay = d.get("rank_decay")
    vote = d.get("vote_iou")
    return (f"{nms} NMS {d.get('nms_iou', 0.5):g}"
            + ("" if vote is None else f", box voting IoU > {vote:g}")
            + ("" if decay is None else f", rank decay {decay:g}")
            + ("" if cap is None else f", <= {cap} per category")
            + (", all kept" if keep is None else f", {keep} kept per image"))
