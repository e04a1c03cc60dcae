"""Shard sets: fixed-size ``.npy`` files per field (memory-mapped on read) and a JSON manifest.

A shard set is one directory (e.g. ``out/train``)::

    manifest.json                  written last: the set is complete iff it exists
    shard-00000.json               one per shard, written after its .npy files: marks it complete
    shard-00000.image.npy          (n, S, S, 3) uint8
    shard-00000.grasps.npy         (n, G_k, 5) float32, zero padded (G_k = this shard's maximum)
    shard-00000.count.npy          (n,) int32 valid grasps per sample
    shard-00000.classes.npy        (n, G_k) int32
    shard-00000.instances.npy      (n, G_k) int32
    shard-00000.source.npy         (n,) int32 index into manifest ``source_ids``
    shard-00000.crop.npy           (n, 3) int32 crop box (x0, y0, side) in source pixels
    shard-00000.rotation.npy       (n,) float32 rotation in degrees
    [shard-00000.boxes.npy (n, M_k, 4) float32, box_count (n,), box_classes, box_instances]
    [shard-00000.negatives.npy (n, K_k, 5) float32 Cornell negative rectangles, neg_count (n,)]

Every file is written to a temporary name and moved into place with ``os.replace``; the shard's
JSON record (sizes, sha256) comes after its arrays and the manifest after all shards, so an
interrupted run never leaves a set (or a shard) that looks complete. A re-run with the same
configuration resumes after the last complete shard; a different configuration rebuilds.
The full format is in ``docs/data.md``.
"""

from __future__ import annotations

import concurrent.futures
import copy
import datetime
import fcntl
import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np

from graspformer_jax.categories import category_record
from graspformer_jax.errors import GraspformerError
from graspformer_jax.fileio import atomic_write_json

FORMAT = "graspformer-shards"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
LOCK = ".writer.lock"
BOX_FIELDS = ("boxes", "box_count", "box_classes", "box_instances")
NEGATIVE_FIELDS = ("negatives", "neg_count")


class ShardError(GraspformerError, RuntimeError):
    """A shard set that is incomplete, corrupt or disagrees with its manifest."""


def _sha256(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def atomic_save_npy(path, array: np.ndarray) -> dict:
    """``np.save`` through a temporary file and ``os.replace``; returns the file record. The
    checksum is of the bytes written (the file's header, read back, then the array's memory:
    ``write_array`` writes the raw C-order data after its header), not of a second read."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    array = np.ascontiguousarray(array)
    with open(tmp, "w+b") as f:
        np.lib.format.write_array(f, array, allow_pickle=False)
        size = f.tell()
        f.seek(0)
        digest = hashlib.sha256(f.read(size - array.nbytes))
        os.fsync(f.fileno())
    digest.update(array.reshape(-1).view(np.uint8))
    os.replace(tmp, path)
    return {"file": path.name, "shape": list(array.shape), "dtype": str(array.dtype),
            "bytes": size, "sha256": digest.hexdigest()}


def config_hash(config: dict, source_ids: list[str]) -> str:
    """A hash of what determines a set's content: the configuration and the source list."""
    blob = json.dumps({"config": config, "source_ids": source_ids}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _pad_stack(arrays: list[np.ndarray], width: int, tail: tuple, dtype) -> np.ndarray:
    out = np.zeros((len(arrays), width, *tail), dtype=dtype)
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


class ShardWriter:
    """Write transformed samples (``transforms.TransformedSample``) into a shard set.

    ``config`` (JSON-able: dataset, transform parameters, split...) and ``source_ids`` (the
    planned source list, in order) determine the content. After construction, ``complete`` says
    whether an identical complete set already exists, and ``cursor = (source_position, skip)``
    where a resumed run must continue: re-read source ``source_position`` and skip its first
    ``skip`` outputs. ``state`` is restored from the last complete shard (the caller's JSON-able
    statistics as they were before that source was read).
    """

    def __init__(self, directory, *, config: dict, source_ids: list[str], split: str,
                 shard_size: int = 256, with_boxes: bool = False, rebuild: bool = False,
                 category_names=None, source_root=None, with_negatives: bool = False):
        if shard_size < 1:
            raise ValueError(f"shard_size must be >= 1, got {shard_size}")
        self.dir = Path(directory)
        self.config = config
        self.source_ids = list(source_ids)
        self.split = split
        self.shard_size = shard_size
        self.with_boxes = with_boxes
        self.with_negatives = with_negatives
        self.category_names = None if category_names is None else list(category_names)
        self.source_root = None if source_root is None else str(Path(source_root).absolute())
        self.hash = config_hash(config, self.source_ids)
        self.shards: list[dict] = []
        self.buffer: list = []
        self.cursor = (0, 0)
        self.state: dict | None = None
        self.complete = False
        self.resumed_shards = 0
        self._pending_state = None
        # one background thread writes the shards in order (file writes, fsync and hashing
        # release the GIL), so the caller keeps transforming or receiving the next samples;
        # at most one shard is in flight
        self._writer: concurrent.futures.ThreadPoolExecutor | None = None
        self._writing: concurrent.futures.Future | None = None
        self.dir.mkdir(parents=True, exist_ok=True)
        # one writer per directory: a second process waits here, then finds the set complete
        self._lock_file = open(self.dir / LOCK, "a+")  # noqa: SIM115 (held until finish)
        fcntl.flock(self._lock_file, fcntl.LOCK_EX)
        try:
            self._open(rebuild)
        except BaseException:
            self.release()
            raise
        if self.complete:
            self.release()

    def release(self) -> None:
        """Release the directory lock (done by ``finish``; the OS does it if the process dies),
        after the shard being written, if any, is on disk or has failed."""
        if self._writer is not None:
            self._writer.shutdown(wait=True)
            self._writer = None
        if self._lock_file is not None:
            fcntl.flock(self._lock_file, fcntl.LOCK_UN)
            self._lock_file.close()
            self._lock_file = None

    def __del__(self):
        if getattr(self, "_lock_file", None) is not None:
            self.release()

    # -- opening: up to date, resume or rebuild -------------------------------------------------
    def _open(self, rebuild: bool) -> None:
        manifest_path = self.dir / MANIFEST
        if manifest_path.exists() and not rebuild:
            try:
                manifest = json.loads(manifest_path.read_text())
            except (OSError, json.JSONDecodeError):
                manifest = {}
            if manifest.get("config_hash") == self.hash and \
                    manifest.get("format_version") == FORMAT_VERSION:
                try:
                    ShardSet(self.dir, verify=True)
                    self.complete = True
                    self.manifest = manifest
                    return
                except ShardError:
                    pass
        if manifest_path.exists():
            manifest_path.unlink()  # first: the set no longer looks complete
        if rebuild:
            self._remove_shards(0)
            return
        k = 0
        while True:
            record = self._read_record(k)
            if record is None:
                break
            self.shards.append(record)
            k += 1
        self._remove_shards(k)
        if self.shards:
            self.cursor = tuple(self.shards[-1]["cursor"])
            self.state = copy.deepcopy(self.shards[-1].get("state"))
            self.resumed_shards = len(self.shards)

    def _read_record(self, k: int) -> dict | None:
        path = self.dir / f"shard-{k:05d}.json"
        if not path.exists():
            return None
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if record.get("config_hash") != self.hash:
            return None
        for info in record["files"].values():
            f = self.dir / info["file"]
            if not f.exists() or f.stat().st_size != info["bytes"] or _sha256(f) != info["sha256"]:
                return None
        return record

    def _remove_shards(self, first: int) -> None:
        """Remove shard files numbered ``first`` and up, and stray temporary files."""
        for f in self.dir.iterdir():
            name = f.name
            stray = name.startswith(".") and (".tmp-" in name or name.endswith(".tmp"))
            later = name.startswith("shard-") and name[6:11].isdigit() and int(name[6:11]) >= first
            if stray or later:
                f.unlink(missing_ok=True)

    # -- writing -------------------------------------------------------------------------------
    def begin_source(self, state: dict) -> None:
        """Call before reading each source with the caller's statistics at that point."""
        self._pending_state = copy.deepcopy(state)

    def add(self, sample, source_position: int, output_position: int) -> None:
        """Append one transformed sample produced as output ``output_position`` of source
        ``source_position``."""
        self.buffer.append((sample, source_position, output_position, self._pending_state))
        if len(self.buffer) >= self.shard_size:
            self._flush(self.buffer[: self.shard_size])
            self.buffer = self.buffer[self.shard_size:]

    def _flush(self, items: list) -> None:
        k = len(self.shards)
        samples = [it[0] for it in items]
        n = len(samples)
        g = max(1, max(len(s.grasps) for s in samples))
        arrays = {
            "image": np.stack([s.image for s in samples], dtype=np.uint8),
            "grasps": _pad_stack([s.grasps for s in samples], g, (5,), np.float32),
            "count": np.array([len(s.grasps) for s in samples], np.int32),
            "classes": _pad_stack([s.classes for s in samples], g, (), np.int32),
            "instances": _pad_stack([s.instances for s in samples], g, (), np.int32),
            "source": np.array([it[1] for it in items], np.int32),
            "crop": np.array([s.crop_box for s in samples], np.int32).reshape(n, 3),
            "rotation": np.array([s.rotation for s in samples], np.float32),
        }
        if self.with_boxes:
            boxes = [np.zeros((0, 4)) if s.boxes is None else s.boxes for s in samples]
            m = max(1, max(len(b) for b in boxes))
            arrays["boxes"] = _pad_stack(boxes, m, (4,), np.float32)
            arrays["box_count"] = np.array([len(b) for b in boxes], np.int32)
            arrays["box_classes"] = _pad_stack(
                [np.zeros(0) if s.box_classes is None else s.box_classes for s in samples],
                m, (), np.int32)
            arrays["box_instances"] = _pad_stack(
                [np.zeros(0) if s.box_instances is None else s.box_instances for s in samples],
                m, (), np.int32)
        if self.with_negatives:
            negatives = [np.zeros((0, 5)) if s.negatives is None else s.negatives
                         for s in samples]
            arrays["negatives"] = _pad_stack(negatives, max(1, max(len(a) for a in negatives)),
                                             (5,), np.float32)
            arrays["neg_count"] = np.array([len(a) for a in negatives], np.int32)
        last = items[-1]
        record = {
            "name": f"shard-{k:05d}", "count": n,
            "offset": sum(s["count"] for s in self.shards), "max_grasps": g,
            "files": None,  # filled in by the writer thread
            "config_hash": self.hash, "cursor": [last[1], last[2] + 1], "state": last[3],
            "category_ids": sorted({int(c) for s in samples for c in s.classes}),
        }
        self._wait_for_write()
        if self._writer is None:
            self._writer = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix="shard-writer")
        self._writing = self._writer.submit(self._write_shard, record, arrays)
        self.shards.append(record)

    def _write_shard(self, record: dict, arrays: dict) -> None:
        """Write one shard's arrays, then its JSON record (which marks it complete)."""
        name = record["name"]
        record["files"] = {field: atomic_save_npy(self.dir / f"{name}.{field}.npy", a)
                           for field, a in arrays.items()}
        atomic_write_json(self.dir / f"{name}.json", record)

    def _wait_for_write(self) -> None:
        """Block until the shard in flight is written; its error, if any, is raised here."""
        writing, self._writing = self._writing, None
        if writing is not None:
            writing.result()

    def _categories(self) -> dict:
        """``{"categories": ...}`` (names, count, largest and present ids) when names are set."""
        if self.category_names is None:
            return {}
        ids = [i for s in self.shards for i in s.get("category_ids", [])]
        return {"categories": category_record(self.category_names, ids)}

    def finish(self, report: dict | None = None) -> dict:
        """Write the remaining samples and, last, the manifest; returns the manifest."""
        if self.complete:
            return self.manifest
        if self.buffer:
            self._flush(self.buffer)
            self.buffer = []
        self._wait_for_write()
        fields = {}
        if self.shards:
            for field, info in self.shards[0]["files"].items():
                fields[field] = {"dtype": info["dtype"], "per_sample_shape": info["shape"][1:]}
        for variable in ("grasps", "classes", "instances", "boxes", "box_classes",
                         "box_instances", "negatives"):
            if variable in fields:
                fields[variable]["per_sample_shape"][0] = None  # padded per shard
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "split": self.split,
            "config": self.config,
            "config_hash": self.hash,
            "num_samples": sum(s["count"] for s in self.shards),
            "max_grasps": max([s["max_grasps"] for s in self.shards], default=1),
            "max_boxes": max([s["files"]["boxes"]["shape"][1] for s in self.shards
                              if "boxes" in s["files"]], default=0),
            "max_negatives": max([s["files"]["negatives"]["shape"][1] for s in self.shards
                                  if "negatives" in s["files"]], default=0),
            "image_size": self.config.get("size"),
            "fields": fields,
            "shards": [{k: s[k] for k in ("name", "count", "offset", "max_grasps", "files")}
                       for s in self.shards],
            "source_ids": self.source_ids,
            "report": report or {},
            **self._categories(),
            **({"source_root": self.source_root} if self.source_root else {}),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }
        atomic_write_json(self.dir / MANIFEST, manifest)
        self.complete = True
        self.manifest = manifest
        self.release()
        return manifest


def source_record(shard_sets) -> dict:
    """What a model trained on ``shard_sets`` (ShardSets) records about its images:
    ``source_ids`` (sorted, each source image once) and ``source_sizes`` ``{"WxH": source
    images}`` (from the manifests' reports; empty for sets written before they were counted)."""
    ids = sorted({sid for s in shard_sets for sid in s.all_source_ids()})
    sizes: dict[str, int] = {}
    for s in shard_sets:
        for key, count in s.manifest.get("report", {}).get("source_sizes", {}).items():
            sizes[key] = sizes.get(key, 0) + int(count)
    return {"source_ids": ids, "source_sizes": sizes}


class ShardSet:
    """A complete shard set opened for reading, its arrays memory-mapped.

    ``verify=True`` (default) checks every file's sha256 against the manifest on opening;
    ``verify="lazy"`` checks each shard the first time ``gather`` reads it (fast opening of
    large sets); ``False`` skips it. Shapes, dtypes and counts are always checked. Raises
    ``ShardError`` naming the file and the problem.
    """

    def __init__(self, directory, *, verify: bool | str = True):
        if verify not in (True, False, "lazy"):
            raise ValueError(f"verify must be True, False or 'lazy', got {verify!r}")
        self.dir = Path(directory)
        manifest_path = self.dir / MANIFEST
        if not manifest_path.exists():
            raise ShardError(f"{self.dir}: no {MANIFEST}; not a shard set, or an interrupted "
                             "write (re-run the data_prep command to resume)")
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as err:
            raise ShardError(f"{manifest_path}: not valid JSON ({err})") from err
        if self.manifest.get("format") != FORMAT or \
                self.manifest.get("format_version") != FORMAT_VERSION:
            raise ShardError(f"{manifest_path}: format {self.manifest.get('format')!r} version "
                             f"{self.manifest.get('format_version')!r}, expected {FORMAT!r} "
                             f"version {FORMAT_VERSION}")
        self.shards = self.manifest["shards"]
        self.arrays: list[dict[str, np.ndarray]] = []
        for shard in self.shards:
            arrays = {}
            for field, info in shard["files"].items():
                path = self.dir / info["file"]
                if not path.exists():
                    raise ShardError(f"{path}: listed in the manifest but missing")
                if verify is True:
                    self._check_sha(path, info)
                try:
                    a = np.load(path, mmap_mode="r", allow_pickle=False)
                except (ValueError, OSError) as err:
                    raise ShardError(f"{path}: cannot be read as .npy ({err})") from err
                if list(a.shape) != info["shape"] or str(a.dtype) != info["dtype"]:
                    raise ShardError(f"{path}: shape {list(a.shape)} {a.dtype} differs from the "
                                     f"manifest's {info['shape']} {info['dtype']}")
                if a.shape[0] != shard["count"]:
                    raise ShardError(f"{path}: {a.shape[0]} samples, manifest says "
                                     f"{shard['count']}")
                arrays[field] = a
            self.arrays.append(arrays)
        self._unverified = set(range(len(self.shards))) if verify == "lazy" else set()
        self._lock = threading.Lock()
        self.offsets = np.array([s["offset"] for s in self.shards] + [self.num_samples], np.int64)

    @staticmethod
    def _check_sha(path: Path, info: dict) -> None:
        if _sha256(path) != info["sha256"]:
            raise ShardError(f"{path}: sha256 differs from the manifest (corrupt or modified "
                             "file); rebuild the shard set")

    def _verify_shard(self, k: int) -> None:
        with self._lock:
            if k in self._unverified:
                for info in self.shards[k]["files"].values():
                    self._check_sha(self.dir / info["file"], info)
                self._unverified.discard(k)

    @property
    def num_samples(self) -> int:
        return int(self.manifest["num_samples"])

    def __len__(self) -> int:
        return self.num_samples

    @property
    def max_grasps(self) -> int:
        return int(self.manifest["max_grasps"])

    @property
    def max_boxes(self) -> int:
        return int(self.manifest.get("max_boxes", 0))

    @property
    def image_size(self) -> int:
        return int(self.arrays[0]["image"].shape[1]) if self.arrays else \
            int(self.manifest["image_size"])

    @property
    def has_boxes(self) -> bool:
        return bool(self.arrays) and "boxes" in self.arrays[0]

    @property
    def max_negatives(self) -> int:
        return int(self.manifest.get("max_negatives", 0))

    @property
    def has_negatives(self) -> bool:
        return bool(self.arrays) and "negatives" in self.arrays[0]

    @property
    def source_ids(self) -> list[str]:
        return self.manifest["source_ids"]

    def locate(self, index) -> tuple[np.ndarray, np.ndarray]:
        """Global sample indices -> (shard numbers, positions within the shard)."""
        index = np.asarray(index, np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.num_samples):
            raise IndexError(f"{self.dir}: sample index out of range [0, {self.num_samples})")
        shard = np.searchsorted(self.offsets, index, side="right") - 1
        return shard, index - self.offsets[shard]

    def all_source_ids(self) -> list[str]:
        """The source id of every sample, in global index order."""
        ids = self.source_ids
        return [ids[int(i)] for a in self.arrays for i in a["source"]]

    def source_id(self, index: int) -> str:
        """The source id (e.g. ``cornell/01/pcd0100``) of global sample ``index``."""
        shard, pos = self.locate([index])
        return self.source_ids[int(self.arrays[shard[0]]["source"][pos[0]])]

    def field(self, index: int, name: str) -> np.ndarray:
        """One per-sample field of global sample ``index`` (grasp-like fields trimmed)."""
        shard, pos = self.locate([index])
        a = self.arrays[shard[0]][name][pos[0]]
        if name in ("grasps", "classes", "instances"):
            return np.array(a[: self.arrays[shard[0]]["count"][pos[0]]])
        if name in ("boxes", "box_classes", "box_instances"):
            return np.array(a[: self.arrays[shard[0]]["box_count"][pos[0]]])
        if name == "negatives":
            return np.array(a[: self.arrays[shard[0]]["neg_count"][pos[0]]])
        return np.array(a)

    def gather(self, index, *, max_grasps: int | None = None, with_boxes: bool = False,
               max_negatives: int | None = None) -> dict:
        """Read samples at global ``index`` (B,) into fixed-shape arrays padded to
        ``max_grasps`` (default the manifest's): image, grasps, count, classes, instances,
        crop, rotation (and boxes fields). ``max_negatives`` (K) adds ``negatives`` (B, K, 5)
        and ``neg_count`` (B,), zero for a set written without negatives."""
        index = np.asarray(index, np.int64)
        b = len(index)
        g = self.max_grasps if max_grasps is None else max_grasps
        s = self.image_size
        out = {
            "image": np.zeros((b, s, s, 3), np.uint8),
            "grasps": np.zeros((b, g, 5), np.float32),
            "count": np.zeros((b,), np.int32),
            "classes": np.zeros((b, g), np.int32),
            "instances": np.zeros((b, g), np.int32),
            "crop": np.zeros((b, 3), np.int32),
            "rotation": np.zeros((b,), np.float32),
        }
        if with_boxes:
            m = max(1, self.max_boxes)
            out.update(boxes=np.zeros((b, m, 4), np.float32), box_count=np.zeros((b,), np.int32),
                       box_classes=np.zeros((b, m), np.int32),
                       box_instances=np.zeros((b, m), np.int32))
        if max_negatives is not None:
            out.update(negatives=np.zeros((b, max(1, max_negatives), 5), np.float32),
                       neg_count=np.zeros((b,), np.int32))
        shard, pos = self.locate(index)
        for k in np.unique(shard):
            if self._unverified:
                self._verify_shard(int(k))
            rows = np.nonzero(shard == k)[0]
            order = np.argsort(pos[rows], kind="stable")
            rows, local = rows[order], pos[rows][order]
            a = self.arrays[k]
            out["image"][rows] = a["image"][local]
            gk = a["grasps"].shape[1]
            if gk > g:
                raise ValueError(f"{self.dir}: shard {k} holds {gk} grasps per sample, more "
                                 f"than max_grasps={g}")
            out["grasps"][rows, :gk] = a["grasps"][local]
            out["classes"][rows, :gk] = a["classes"][local]
            out["instances"][rows, :gk] = a["instances"][local]
            for name in ("count", "crop", "rotation"):
                out[name][rows] = a[name][local]
            if with_boxes and "boxes" in a:
                mk = a["boxes"].shape[1]
                out["boxes"][rows, :mk] = a["boxes"][local]
                out["box_classes"][rows, :mk] = a["box_classes"][local]
                out["box_instances"][rows, :mk] = a["box_instances"][local]
                out["box_count"][rows] = a["box_count"][local]
            if max_negatives is not None and "negatives" in a:
                _copy_negatives(out, a, rows, local, self.dir, int(k))
        return out


def _copy_negatives(out: dict, arrays: dict, rows, local, directory, shard: int) -> None:
    """Copy one shard's negatives (and counts) at ``local`` into ``out``'s ``rows``."""
    kk = arrays["negatives"].shape[1]
    if kk > out["negatives"].shape[1]:
        raise ValueError(f"{directory}: shard {shard} holds {kk} negatives per sample, more "
                         f"than max_negatives={out['negatives'].shape[1]}")
    out["negatives"][rows, :kk] = arrays["negatives"][local]
    out["neg_count"][rows] = arrays["neg_count"][local]
