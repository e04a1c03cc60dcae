"""Library entry points that turn a dataset folder into train/val shard sets.

``prepare_cornell``, ``prepare_vmrd`` and ``prepare_jacquard`` read the sources, split them,
crop (label-free), resize and (for training) rotate, and write ``out/train/`` and ``out/val/``
shard sets (``shards.py``; the validation/test set is unrotated). Each returns a JSON-able
report. Re-running with the same arguments finds the complete sets and returns at once;
an interrupted run resumes after its last complete shard; other arguments rebuild.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import multiprocessing
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.categories import dataset_category_names
from graspformer_jax.data import shards, splits, transforms
from graspformer_jax.data.readers import cornell, jacquard, multigrasp, vmrd
from graspformer_jax.data.readers.sample import DataError, ReadReport, Sample
from graspformer_jax.progress import Progress


def _fingerprint(paths: Sequence[Path]) -> str:
    """Cheap content fingerprint of the sources: label bytes (sha256) and file sizes."""
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        h.update(p.name.encode())
        if p.is_file():
            h.update(hashlib.sha256(p.read_bytes()).digest() if p.suffix in (".txt", ".xml")
                     else str(p.stat().st_size).encode())
        else:
            h.update(b"missing")
    return h.hexdigest()


def _new_stats() -> dict:
    return {"reader": ReadReport().as_dict(), "grasps_dropped_outside": 0,
            "samples_dropped_no_grasp": 0, "samples_written": 0, "grasps_written": 0,
            "source_sizes": {}}


def write_split(out_dir, *, name: str, items: Sequence, source_ids: Sequence[str],
                read: Callable[[object, ReadReport], Sample], crop, size: int, rotations: int,
                config: dict, strict: bool = False, shard_size: int = 256,
                with_boxes: bool = False, progress: bool = True, rebuild: bool = False,
                source_root=None, with_negatives: bool = False, workers: int = 1) -> dict:
    """Write one shard set from ``items`` (source handles, in order) read by ``read``.

    Every source gives ``rotations`` samples (angles ``k * 360 / rotations``); a sample with no
    grasp left after the transform is dropped and counted. The manifest records the data set
    kind's category set (``categories.dataset_category_names``) and ``source_root`` (where
    pictures find the source images); ``with_negatives`` stores each sample's negative
    rectangles (Cornell ``cneg``). Returns the split's report.
    """
    start = time.perf_counter()
    crop = transforms.parse_crop(crop)
    config = {**config, "size": size, "rotations": rotations, "split_name": name,
              "crop": list(crop) if not isinstance(crop, str) else crop}
    writer = shards.ShardWriter(out_dir, config=config, source_ids=list(source_ids), split=name,
                                shard_size=shard_size, with_boxes=with_boxes, rebuild=rebuild,
                                category_names=dataset_category_names(config.get("dataset")),
                                source_root=source_root, with_negatives=with_negatives)
    if writer.complete:
        m = writer.manifest
        return {**m["report"], "dir": str(out_dir), "up_to_date": True,
                "num_samples": m["num_samples"], "shards": len(m["shards"]),
                "seconds": round(time.perf_counter() - start, 3)}
    try:
        stats = _write_sources(writer, items=items, read=read, crop=crop, size=size,
                               rotations=rotations, strict=strict, progress=progress,
                               desc=f"{config.get('dataset', 'data')} {name}", workers=workers)
        manifest = writer.finish(stats)
    finally:
        writer.release()  # no-op after finish; frees the directory lock on errors
    return {**stats, "dir": str(out_dir), "up_to_date": False,
            "resumed_shards": writer.resumed_shards, "num_samples": manifest["num_samples"],
            "shards": len(manifest["shards"]), "max_grasps": manifest["max_grasps"],
            "seconds": round(time.perf_counter() - start, 3)}


@dataclasses.dataclass
class SourceOutputs:
    """What one source gives: its reader report (this source only, ``ReadReport.as_dict``),
    its ``"WxH"`` size (None when skipped), the transformed samples kept, and the counts of
    grasps and samples the transform dropped. ``error``: a strict run's ``(message, reason)``
    DataError, raised by the writing process (exceptions do not always cross processes)."""

    report: dict
    size: str | None = None
    outputs: list = dataclasses.field(default_factory=list)
    dropped_outside: int = 0
    dropped_no_grasp: int = 0
    error: tuple[str, str] | None = None


def transform_source(item, *, read, crop, size: int, angles: Sequence[float],
                     strict: bool) -> SourceOutputs:
    """Read one source and make its rotated samples (a pure function of its arguments, run in
    the writing process or in a worker)."""
    report = ReadReport(images_read=1)
    result = SourceOutputs(report={})
    try:
        sample = read(item, report)
    except DataError as err:
        if strict:
            return SourceOutputs(report=report.as_dict(), error=(str(err), err.reason))
        report.skip_image(err.reason, str(err))
        sample = None
    if sample is not None:
        report.images_kept += 1
        report.grasps_kept += len(sample.grasps)
        report.negatives_kept += 0 if sample.negatives is None else len(sample.negatives)
        h, w = sample.image.shape[:2]
        result.size = transforms.size_key(w, h)
        box = transforms.resolve_crop(crop, w, h)
        resized = transforms.crop_and_resize(sample.image, box, size)
        for degrees in angles:
            t = transforms.transform_sample(sample, box, size, degrees, resized=resized)
            result.dropped_outside += t.dropped_grasps
            if len(t.grasps) == 0:
                result.dropped_no_grasp += 1
                if strict:
                    result.error = (f"{sample.source_id}: no grasp centre inside the crop "
                                    f"{box} at rotation {degrees} deg", "no_grasp_left")
                    break
                continue
            result.outputs.append(t)
    result.report = report.as_dict()
    return result


def _merge_report(total: dict, part: dict) -> dict:
    """``total`` (``ReadReport.as_dict``) with one source's ``part`` added, as if one report
    had read both in order (counts added, messages appended up to the cap)."""
    merged = ReadReport.from_dict(total)
    for key in ("images_read", "images_kept", "grasps_kept", "negatives_kept"):
        setattr(merged, key, getattr(merged, key) + part[key])
    merged.skipped_rectangles.update(part["skipped_rectangles"])
    merged.skipped_images.update(part["skipped_images"])
    room = max(0, merged.max_messages - len(merged.messages))
    merged.messages.extend(part["messages"][:room])
    return merged.as_dict()


def _quiet_worker() -> None:
    """Worker start-up: OpenCV on one thread (the workers are the parallelism)."""
    import cv2  # already imported by transforms; here only to set its thread count

    cv2.setNumThreads(1)


def source_outputs(items: Sequence, job: Callable, workers: int) -> Iterator[SourceOutputs]:
    """``job(item)`` for every item, in order: in this process (``workers`` <= 1) or in
    ``workers`` spawned processes with at most ``2 * workers`` sources in flight (bounded
    memory). Spawned, not forked: the caller may hold JAX's threads."""
    if workers <= 1 or len(items) < 2:
        yield from map(job, items)
        return
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context,
                                                initializer=_quiet_worker) as pool:
        pending: deque = deque()
        queued = iter(items)
        try:
            for item in queued:
                pending.append(pool.submit(job, item))
                if len(pending) >= 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


def _write_sources(writer: shards.ShardWriter, *, items, read, crop, size: int,
                   rotations: int, strict: bool, progress: bool, desc: str,
                   workers: int = 1) -> dict:
    """Read, transform and add every source from the writer's resume cursor on (in
    ``workers`` processes when > 1); returns the statistics (reader report and transform
    counts)."""
    stats = writer.state if writer.state is not None else _new_stats()
    first, skip = writer.cursor
    job = functools.partial(transform_source, read=read, crop=crop, size=size,
                            angles=transforms.rotation_angles(rotations), strict=strict)
    bar = Progress(len(items), desc, unit="img", enabled=progress)
    bar.update(first)
    for position, result in enumerate(source_outputs(items[first:], job, workers), first):
        writer.begin_source(stats)
        stats["reader"] = _merge_report(stats["reader"], result.report)
        if result.error is not None:
            raise DataError(*result.error)
        if result.size is not None:
            sizes = stats.setdefault("source_sizes", {})  # {"WxH": source images}
            sizes[result.size] = sizes.get(result.size, 0) + 1
        stats["grasps_dropped_outside"] += result.dropped_outside
        stats["samples_dropped_no_grasp"] += result.dropped_no_grasp
        for j, t in enumerate(result.outputs):
            stats["samples_written"] += 1
            stats["grasps_written"] += len(t.grasps)
            if position == first and j < skip:
                continue  # already in a shard written before the interruption
            writer.add(t, position, j)
        bar.update(1)
    bar.close()
    return stats


def _read_cornell(stem, report, *, strict: bool) -> Sample:
    return cornell.read_cornell_sample(stem, report=report, strict=strict)


def _read_vmrd(root, image_id, report, *, strict: bool, include_difficult: bool) -> Sample:
    return vmrd.read_vmrd_sample(root, image_id, report=report, strict=strict,
                                 include_difficult=include_difficult)


def _read_jacquard(view, report, *, strict: bool) -> Sample:
    return jacquard.read_jacquard_sample(view, report=report, strict=strict)


def choose_split(n: int, *, method: str, val_fraction: float, seed: int, fold: int | None,
                 folds: int, groups: Sequence | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Train/val indices for ``n`` items: ``method`` ``"image"``, ``"object"`` (``groups``:
    an object id per item) or ``"block"`` (``groups``: a sortable scene key per item; blocks
    of consecutive scenes, ``splits.block_split``); ``fold`` selects a ``folds``-fold split
    instead of ``val_fraction`` (a block split without a fold validates block ``seed % K`` of
    the ``K = round(1 / val_fraction)`` blocks)."""
    if method == "image":
        if fold is not None:
            return splits.kfold_split(n, folds, fold, seed)
        return splits.image_split(n, val_fraction, seed)
    if method not in ("object", "block"):
        raise ValueError(f"unknown split method {method!r} (use 'image', 'object' or 'block')")
    if groups is None:
        raise ValueError(f"a {method}-wise split needs {method} ids")
    if method == "object":
        if fold is not None:
            return splits.kfold_split(list(groups), folds, fold, seed)
        return splits.object_split(list(groups), val_fraction, seed)
    if fold is not None:
        return splits.block_split(list(groups), folds, fold)
    if val_fraction == 0:
        return np.arange(n, dtype=np.int64), np.zeros(0, np.int64)
    k = splits.blocks_for_fraction(val_fraction)
    return splits.block_split(list(groups), k, seed % k)


def split_with_test(n: int, *, method: str, test_fraction: float = 0.0,
                    groups: Sequence | None = None,
                    **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(train, val, test)`` indices: the test set is the last ``test_fraction`` of the
    scenes by key (``splits.test_block``; a block split only), set apart before
    :func:`choose_split` (``kwargs``) divides the rest."""
    if test_fraction == 0:
        train, val = choose_split(n, method=method, groups=groups, **kwargs)
        return train, val, np.zeros(0, np.int64)
    if method != "block" or groups is None:
        raise ValueError(f"a test set (test_fraction {test_fraction}) is set apart by scene "
                         f"id: it needs split 'block', not {method!r}")
    kept, test = splits.test_block(list(groups), test_fraction)
    train, val = choose_split(len(kept), method=method, groups=[groups[i] for i in kept],
                              **kwargs)
    return kept[train], kept[val], test


def _write_train_val(out, *, dataset: str, items, source_ids, read, train_idx, val_idx, crop,
                     size, rotations, val_rotations, config, strict, shard_size, with_boxes,
                     progress, rebuild, source_root=None, with_negatives=False,
                     workers: int = 1, test_idx=()) -> dict:
    """Write ``out/train`` (rotated), ``out/val`` and, when ``test_idx`` is not empty,
    ``out/test`` (both ``val_rotations``); returns the report."""
    out = Path(out)
    start = time.perf_counter()
    result = {"dataset": dataset, "out": str(out), "config": config,
              "train_images": len(train_idx), "val_images": len(val_idx), "splits": {}}
    parts = [("train", train_idx, rotations), ("val", val_idx, val_rotations)]
    if len(test_idx):
        result["test_images"] = len(test_idx)
        parts.append(("test", test_idx, val_rotations))
    for name, idx, rots in parts:
        if name == "val" and len(idx) == 0:
            result["splits"]["val"] = None
            continue
        result["splits"][name] = write_split(
            out / name, name=name, items=[items[i] for i in idx],
            source_ids=[source_ids[i] for i in idx], read=read, crop=crop, size=size,
            rotations=rots, config={**config, "dataset": dataset}, strict=strict,
            shard_size=shard_size, with_boxes=with_boxes, progress=progress, rebuild=rebuild,
            source_root=source_root, with_negatives=with_negatives, workers=workers)
    result["seconds"] = round(time.perf_counter() - start, 3)
    return result


def cornell_scene_keys(stems) -> list[int]:
    """A block split's scene key per Cornell stem: its image number (``pcd0123`` -> 123)."""
    return [int(s.name[3:]) for s in stems]


def _cornell_object_ids(stems, object_map) -> tuple[list, str]:
    numbers = [s.name[3:] for s in stems]
    for candidate in ([object_map] if object_map is not None else
                      [cornell.EMBEDDED_CORNELL_OBJECTS]):
        mapping = cornell.load_object_map(candidate)
        missing = [n for n in numbers if n not in mapping]
        if not missing:
            digest = hashlib.sha256(Path(candidate).read_bytes()).hexdigest()[:16]
            return [mapping[n] for n in numbers], f"{Path(candidate).name} sha256:{digest}"
        if object_map is not None:
            raise DataError(f"{candidate}: no object id for images {missing[:5]}"
                            f"{' ...' if len(missing) > 5 else ''}", "bad_map")
    raise DataError(f"{stems[0].parent}: split 'object' needs an object id for every image, and "
                    f"the packaged map {cornell.EMBEDDED_CORNELL_OBJECTS.name} lacks "
                    f"{len(missing)} of them (e.g. {missing[:3]}); pass an object map (a file of "
                    "'<image id> <object id>' lines) or use split 'image'. Object ids are not "
                    "guessed from image numbers: a wrong guess leaks poses of one object into "
                    "both sides", "bad_map")


def prepare_cornell(src, out, *, size: int = 224, rotations: int = 18,
                    val_fraction: float = 0.2, seed: int = 0, split: str = "image",
                    fold: int | None = None, folds: int = 5, crop=cornell.CORNELL_CROP,
                    object_map=None, strict: bool = False, shard_size: int = 256,
                    val_rotations: int = 1, with_depth: bool = False, progress: bool = True,
                    rebuild: bool = False, workers: int = 1, test_fraction: float = 0.0) -> dict:
    """Cornell folder(s) -> ``out/train`` (rotated ``rotations`` times) and ``out/val``
    (unrotated) shard sets, each sample with its ``cneg`` negative rectangles; returns the
    report.

    ``split`` ``"image"``, ``"object"`` or ``"block"``; object ids come from ``object_map`` (a
    file of ``<image id> <object id>`` lines), else the embedded hand-made map when it covers
    every image; otherwise ``split="object"`` raises ``DataError`` (no guessing from image
    ids). ``"block"``: runs of consecutive image numbers (``splits.block_split``), and
    ``test_fraction`` sets the last images by number apart in ``out/test``.
    ``fold`` (0..folds-1) picks a seeded k-fold split instead of ``val_fraction``.
    ``crop`` is the label-free crop box ``(x0, y0, side)`` or ``"centre"``/``"pad"``.
    ``workers`` > 1: that many preparation processes (the same bytes as one).
    """
    del with_depth  # shards hold RGB only (the paper's model); readers can return depth
    stems = cornell.find_cornell_stems(src)
    if not stems:
        raise DataError(f"{src}: no Cornell samples (pcdNNNNcpos.txt / pcdNNNNr.png) found",
                        "missing_source")
    source_ids = [cornell.cornell_source_id(s) for s in stems]
    (train_idx, val_idx, test_idx), group_source = _cornell_split(
        stems, split=split, object_map=object_map, test_fraction=test_fraction,
        val_fraction=val_fraction, seed=seed, fold=fold, folds=folds)
    files = [s.with_name(s.name + suffix) for s in stems for suffix in ("cpos.txt", "r.png")]
    files += [f for s in stems if (f := s.with_name(s.name + "cneg.txt")).is_file()]
    config = {"split": split, "val_fraction": val_fraction, "seed": seed, "fold": fold,
              "folds": folds, "strict": strict, "object_ids": group_source,
              "sources": _fingerprint(files), "negatives": True}
    if test_fraction:
        config["test_fraction"] = test_fraction

    read = functools.partial(_read_cornell, strict=strict)
    result = _write_train_val(out, dataset="cornell", items=stems, source_ids=source_ids,
                              read=read, train_idx=train_idx, val_idx=val_idx, crop=crop,
                              size=size, rotations=rotations, val_rotations=val_rotations,
                              config=config, strict=strict, shard_size=shard_size,
                              with_boxes=False, progress=progress, rebuild=rebuild,
                              source_root=src, with_negatives=True, workers=workers,
                              test_idx=test_idx)
    result["src"] = str(src)
    return result


def prepare_vmrd(src, out, *, size: int = 224, rotations: int = 18, split: str = "official",
                 val_fraction: float = 0.2, seed: int = 0, fold: int | None = None,
                 folds: int = 5, crop="pad", include_difficult: bool = True,
                 strict: bool = False, shard_size: int = 256, val_rotations: int = 1,
                 progress: bool = True, rebuild: bool = False, pool: str = "all",
                 scene_map=None, workers: int = 1) -> dict:
    """VMRD -> ``out/train`` and ``out/val`` shard sets with object boxes.

    ``split="official"``: train = ``ImageSets/Main/trainval.txt``, val = ``test.txt``;
    ``"image"``: a seeded image-wise split (or ``fold``) of the ``pool``; ``"scene"``: the
    same over scenes, every image (view) of one scene on one side, scenes from ``scene_map``
    (``<image id> <scene id>`` lines; without one each image is its own scene, as in
    jacquard_scenes). ``pool="trainval"`` splits only ``trainval.txt`` (``test.txt`` stays out
    of both parts); ``"all"`` every annotated image. The default crop ``"pad"`` letterboxes
    the whole image into a square (multi-object scenes fill the frame). ``workers``: as in
    :func:`prepare_cornell`.
    """
    root = Path(src)
    scenes = None
    if split == "official":
        train_ids = vmrd.read_image_set(root, "trainval")
        val_ids = vmrd.read_image_set(root, "test")
        ids = train_ids + val_ids
        train_idx = np.arange(len(train_ids))
        val_idx = np.arange(len(train_ids), len(ids))
    elif split in ("image", "scene"):
        if pool not in ("all", "trainval"):
            raise ValueError(f"unknown VMRD pool {pool!r} (use 'all' or 'trainval')")
        ids = vmrd.find_vmrd_ids(root) if pool == "all" else vmrd.read_image_set(root, "trainval")
        groups = None
        if split == "scene":
            groups, scenes = splits.scene_groups(ids, scene_map)
        train_idx, val_idx = choose_split(len(ids), method="object" if groups else "image",
                                          val_fraction=val_fraction, seed=seed, fold=fold,
                                          folds=folds, groups=groups)
    else:
        raise ValueError(f"unknown VMRD split {split!r} (use 'official', 'image' or 'scene')")
    files = [root / sub / f"{i}{ext}" for i in ids
             for sub, ext in (("Annotations", ".xml"), ("Grasps", ".txt"), ("JPEGImages", ".jpg"))]
    config = {"split": split, "val_fraction": val_fraction, "seed": seed, "fold": fold,
              "folds": folds, "strict": strict, "include_difficult": include_difficult,
              "sources": _fingerprint(files)}
    if split == "scene" or pool != "all":
        config.update(pool=pool, scenes=scenes)

    read = functools.partial(_read_vmrd, root, strict=strict,
                             include_difficult=include_difficult)
    result = _write_train_val(out, dataset="vmrd", items=ids,
                              source_ids=[f"vmrd/{i}" for i in ids], read=read,
                              train_idx=train_idx, val_idx=val_idx, crop=crop, size=size,
                              rotations=rotations, val_rotations=val_rotations, config=config,
                              strict=strict, shard_size=shard_size, with_boxes=True,
                              progress=progress, rebuild=rebuild, source_root=src,
                              workers=workers)
    result["src"] = str(src)
    return result


def prepare_jacquard(src, out, *, size: int = 224, rotations: int = 18,
                     val_fraction: float = 0.2, seed: int = 0, split: str = "image",
                     fold: int | None = None, folds: int = 5, crop="full",
                     strict: bool = False, shard_size: int = 256, val_rotations: int = 1,
                     progress: bool = True, rebuild: bool = False, workers: int = 1) -> dict:
    """Jacquard -> ``out/train`` and ``out/val`` shard sets. ``split="object"`` keeps all
    views of one object (its folder) on one side. Default crop: the whole 1024x1024 image.
    ``workers``: as in :func:`prepare_cornell`."""
    views = jacquard.find_jacquard_views(src)
    if not views:
        raise DataError(f"{src}: no Jacquard views (*_grasps.txt / *_RGB.png) found",
                        "missing_source")
    groups = [jacquard.object_of(v) for v in views] if split == "object" else None
    train_idx, val_idx = choose_split(len(views), method=split, val_fraction=val_fraction,
                                      seed=seed, fold=fold, folds=folds, groups=groups)
    files = [jacquard.view_file(v, s) for v in views for s in ("grasps.txt", "RGB.png")]
    config = {"split": split, "val_fraction": val_fraction, "seed": seed, "fold": fold,
              "folds": folds, "strict": strict, "sources": _fingerprint(files)}

    read = functools.partial(_read_jacquard, strict=strict)
    result = _write_train_val(out, dataset="jacquard", items=views,
                              source_ids=[jacquard.jacquard_source_id(v) for v in views],
                              read=read, train_idx=train_idx, val_idx=val_idx, crop=crop,
                              size=size, rotations=rotations, val_rotations=val_rotations,
                              config=config, strict=strict, shard_size=shard_size,
                              with_boxes=False, progress=progress, rebuild=rebuild,
                              source_root=src, workers=workers)
    result["src"] = str(src)
    return result


def _cornell_split(stems, *, split: str, object_map, **kwargs):
    """``((train, val, test), what the groups are)`` of Cornell ``stems`` (``kwargs``: those
    of :func:`split_with_test`)."""
    groups, group_source = (None, None)
    if split == "object":
        groups, group_source = _cornell_object_ids(stems, object_map)
    elif split == "block":
        groups, group_source = cornell_scene_keys(stems), "image numbers"
    return split_with_test(len(stems), method=split, groups=groups, **kwargs), group_source


def _multigrasp_split(stems, *, split: str, **kwargs):
    """``(train, val, test)`` of crop-folder ``stems``: blocks of scene ids, whole scenes at
    random (``scene``) or crops at random (``image``)."""
    if split not in ("block", "scene", "image"):
        raise ValueError(f"unknown crop-folder split {split!r} (use 'block', 'scene' or "
                         "'image')")
    scenes = [multigrasp.scene_of(s) for s in stems]
    method = {"block": "block", "scene": "object", "image": "image"}[split]
    groups = ([multigrasp.scene_key(c) for c in scenes] if split == "block"
              else scenes if split == "scene" else None)  # image: crops at random
    return split_with_test(len(stems), method=method, groups=groups, **kwargs)


def planned_split(src, *, split: str, val_fraction: float = 0.0, seed: int = 0,
                  fold: int | None = None, folds: int = 5, test_fraction: float = 0.0,
                  object_map=None):
    """``(layout, item names, train, val, test)``: how :func:`prepare_folder` splits the
    Cornell or crop folder ``src`` with these settings (item names: ``pcdNNNN`` stems, crop
    stems), without reading an image. ValueError for other layouts."""
    layout = folder_layout(src)
    if layout not in ("cornell", "multigrasp"):
        raise ValueError(f"{src}: a {layout} folder; splits are planned for Cornell and crop "
                         "folders")
    split = "scene" if layout == "multigrasp" and split in ("image", "object") else split
    if split not in LAYOUT_SPLITS[layout]:
        raise ValueError(f"{src}: a {layout} folder takes data.split in "
                         f"{LAYOUT_SPLITS[layout]}, got {split!r}")
    kwargs = dict(test_fraction=test_fraction, val_fraction=val_fraction, seed=seed, fold=fold,
                  folds=folds)
    if layout == "cornell":
        stems = cornell.find_cornell_stems(src)
        (train, val, test), _ = _cornell_split(stems, split=split, object_map=object_map,
                                               **kwargs)
        return layout, [s.name for s in stems], train, val, test
    stems = multigrasp.find_multigrasp_stems(src)
    return (layout, stems, *_multigrasp_split(stems, split=split, **kwargs))


def _read_multigrasp(root, stem, report, *, strict: bool) -> Sample:
    return multigrasp.read_multigrasp_sample(root, stem, report=report, strict=strict)


def prepare_multigrasp(src, out, *, size: int = 224, rotations: int = 18,
                       val_fraction: float = 0.2, seed: int = 0, split: str = "block",
                       fold: int | None = None, folds: int = 5, crop="full",
                       strict: bool = False, shard_size: int = 256, val_rotations: int = 1,
                       progress: bool = True, rebuild: bool = False, workers: int = 1,
                       test_fraction: float = 0.0) -> dict:
    """A folder of crops in the grasp_multiObject_multiGrasp layout (``readers.multigrasp``)
    -> ``out/train``, ``out/val`` (and ``out/test`` when ``test_fraction``) shard sets. Every
    crop of a scene stays on one side: ``split="block"`` (the default) validates blocks of
    consecutive scene ids, ``"scene"`` a seeded set of whole scenes, ``"image"`` crops at
    random (scenes may then straddle). Default crop: the whole image. ``workers``: as in
    :func:`prepare_cornell`."""
    root = Path(src)
    stems = multigrasp.find_multigrasp_stems(root)
    if not stems:
        raise DataError(f"{root}: no crops ({multigrasp.ANNOTATIONS_DIR}/*.txt) found",
                        "missing_source")
    train_idx, val_idx, test_idx = _multigrasp_split(
        stems, split=split, test_fraction=test_fraction, val_fraction=val_fraction, seed=seed,
        fold=fold, folds=folds)
    files = [root / multigrasp.ANNOTATIONS_DIR / f"{s}.txt" for s in stems]
    files += [multigrasp.image_path(root, s) for s in stems]
    config = {"split": split, "val_fraction": val_fraction, "seed": seed, "fold": fold,
              "folds": folds, "strict": strict, "sources": _fingerprint(files)}
    if test_fraction:
        config["test_fraction"] = test_fraction
    read = functools.partial(_read_multigrasp, root, strict=strict)
    result = _write_train_val(out, dataset="multigrasp", items=stems,
                              source_ids=[multigrasp.source_id_of(s) for s in stems],
                              read=read, train_idx=train_idx, val_idx=val_idx, crop=crop,
                              size=size, rotations=rotations, val_rotations=val_rotations,
                              config=config, strict=strict, shard_size=shard_size,
                              with_boxes=False, progress=progress, rebuild=rebuild,
                              source_root=src, workers=workers, test_idx=test_idx)
    result["src"] = str(src)
    return result


def format_report(report: dict) -> str:
    """A short human-readable closing report for the CLIs."""
    cfg = report.get("config", {})
    how = "official trainval/test split" if cfg.get("split") == "official" else (
        f"{cfg.get('split', '?')}-wise split, seed {cfg.get('seed')}" + (
        f", fold {cfg['fold']} of {cfg.get('folds')}" if cfg.get("fold") is not None else
        f", val fraction {cfg.get('val_fraction')}") + (
        f", object ids from {cfg['object_ids']}" if cfg.get("object_ids") else "") + (
        f", scenes: {cfg['scenes']}" if cfg.get("scenes") else "") + (
        f", the last {cfg['test_fraction']:g} of the scenes set apart as test"
        if cfg.get("test_fraction") else "") + (
        f", from {cfg['pool']}.txt only" if cfg.get("pool") == "trainval" else ""))
    test = f" / {report['test_images']} test" if report.get("test_images") else ""
    lines = [f"{report['dataset']}: {report.get('src', '')} -> {report['out']} "
             f"({report['train_images']} train / {report['val_images']} val{test} images, "
             f"{report['seconds']:.1f} s)", f"  {how}"]
    for name, s in report["splits"].items():
        if s is None:
            lines.append(f"  {name}: none")
            continue
        r = s["reader"]
        state = "up to date, nothing written" if s.get("up_to_date") else (
            f"written in {s['seconds']:.1f} s"
            + (f", resumed after {s['resumed_shards']} shards" if s.get("resumed_shards") else ""))
        lines.append(f"  {name}: {s['num_samples']} samples in {s['shards']} shards ({state})")
        lines.append(f"    images read {r['images_read']}, kept {r['images_kept']}; grasps kept "
                     f"{r['grasps_kept']} (negatives read {r['negatives_kept']})")
        if r["skipped_images"]:
            lines.append(f"    images skipped: {r['skipped_images']}")
        if r["skipped_rectangles"]:
            lines.append(f"    rectangles skipped: {r['skipped_rectangles']}")
        lines.append(f"    grasps dropped (centre left the image) "
                     f"{s['grasps_dropped_outside']}; samples dropped (no grasp left) "
                     f"{s['samples_dropped_no_grasp']}")
        for m in r["messages"][:20]:
            lines.append(f"    - {m}")
        if len(r["messages"]) > 20:
            lines.append(f"    ... {len(r['messages']) - 20} more messages in the manifest")
    return "\n".join(lines)


def folder_layout(src) -> str:
    """``"vmrd"`` (Annotations/ and Grasps/), ``"multigrasp"`` (Images/ and
    Annotations/*.txt), ``"jacquard"`` (``*_grasps.txt``) or ``"cornell"``
    (``pcdNNNNcpos.txt``): the layout of a raw dataset folder; DataError if none."""
    root = Path(src)
    if not root.is_dir():
        raise DataError(f"{root}: no such dataset folder (give --data shards or set "
                        "data.source to a Cornell, VMRD, Jacquard or crop folder)",
                        "missing_source")
    if (root / "Annotations").is_dir() and (root / "Grasps").is_dir():
        return "vmrd"
    if multigrasp.is_multigrasp_folder(root):
        return "multigrasp"
    if cornell.find_cornell_stems(root):
        return "cornell"
    if jacquard.find_jacquard_views(root):
        return "jacquard"
    raise DataError(f"{root}: not a Cornell (pcdNNNNcpos.txt), VMRD (Annotations/, Grasps/), "
                    "Jacquard (*_grasps.txt) or crop (Images/, Annotations/*.txt) folder",
                    "missing_source")


#: The ``split`` values each layout takes (:func:`prepare_folder`).
LAYOUT_SPLITS = {"vmrd": ("official", "image", "scene"), "cornell": ("image", "object", "block"),
                 "multigrasp": ("image", "object", "scene", "block"),
                 "jacquard": ("image", "object")}


def prepare_folder(src, out, *, split: str, test_fraction: float = 0.0, **kwargs) -> dict:
    """Prepare a raw folder of any known layout (:func:`folder_layout`) with its own
    ``prepare_*``; ``split`` (:data:`LAYOUT_SPLITS`), ``test_fraction`` (Cornell and crop
    folders, block splits) and the other keywords are passed on. A crop folder's ``image``
    and ``object`` splits are scene-wise (``scene``): its crops of one scene never straddle."""
    layout = folder_layout(src)
    prepare = {"vmrd": prepare_vmrd, "cornell": prepare_cornell,
               "jacquard": prepare_jacquard, "multigrasp": prepare_multigrasp}[layout]
    if split not in LAYOUT_SPLITS[layout]:
        raise ValueError(f"{src}: a {layout} folder takes data.split in "
                         f"{LAYOUT_SPLITS[layout]}, got {split!r}")
    if layout == "multigrasp" and split in ("image", "object"):
        split = "scene"
    if test_fraction:
        if layout not in ("cornell", "multigrasp"):
            raise ValueError(f"{src}: data.test_fraction sets scenes apart by id in Cornell "
                             f"and crop folders, not in a {layout} folder")
        kwargs["test_fraction"] = test_fraction
    return prepare(src, out, split=split, **_grouping_map(layout, src, kwargs))


def _grouping_map(layout: str, src, kwargs: dict) -> dict:
    """``object_map`` (``data.object_map``) as the layout's own keyword: Cornell's object map,
    VMRD's scene map; Jacquard groups views by their folder and takes none."""
    kwargs = dict(kwargs)
    grouping = kwargs.pop("object_map", None)
    if layout == "cornell":
        kwargs["object_map"] = grouping
    elif layout == "vmrd":
        kwargs.setdefault("scene_map", grouping)
    elif grouping is not None:
        why = ("groups views by their object folder" if layout == "jacquard"
               else "groups crops by the scene in their file names")
        raise ValueError(f"{src}: a {layout} folder {why}; data.object_map does not apply")
    return kwargs
