"""Where a run's data comes from: a dataset folder or prepared shards, and extra training data.

* :func:`resolve_source`: a configured ``data.source`` -> the raw folder (the embedded Cornell
  sample when None; a relative path from the working directory, then the repository root).
* :func:`prepare_source`: a :class:`~graspformer_jax.configs.DataConfig` -> the directory of its
  ``train/`` (and ``val/``) shard sets: ``data.shards`` as given, or ``data.source`` prepared
  (Cornell, VMRD or Jacquard, by the folder's layout) on first use; :func:`validation_dir`
  (its validation set, or none when the run trains on every image) and
  :func:`fit_image_size` (the image size the shards hold).
* Extra training data: raw Jacquard folders added to the training split of a run (never to its
  validation split), e.g. ``data.extra_train=../shared/data/jacquard_sample,...``. Each folder
  is prepared once into ``<workdir>/data_extra/<i>-<name>/train`` at the run's image size, with
  ``data.extra_rotations`` rotated copies (default ``data.rotations``) and the label-free crop
  ``data.extra_crop`` (default the central 640 px of a 1024 px Jacquard view, which brings
  Jacquard's median opening, 58 px, to ~15 px at 160 px input: Cornell's scale)
  (:func:`prepare_extra`). The training iterator then reads the run's shards and these as one
  set (:class:`MixedShardSet`), shuffled together.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.configs import ConfigError, DataConfig
from graspformer_jax.data.prepare import format_report, prepare_folder, prepare_jacquard
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.data.shards import MANIFEST, ShardError, ShardSet

#: The repository checkout holding this package (relative sources are also tried from here).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: Where a run's extra training sets are prepared, inside its workdir.
EXTRA_DIR = "data_extra"
#: Where a run's further sources (``data.more_sources``) are prepared, inside its workdir.
MORE_DIR = "data_more"


def resolve_source(source: str | None) -> Path:
    """The raw dataset folder: the embedded Cornell sample when None; a relative path is tried
    from the working directory, then from the repository root."""
    if source is None:
        return EMBEDDED_CORNELL
    path = Path(source).expanduser()
    if path.exists() or path.is_absolute():
        return path
    candidate = (REPO_ROOT / path).resolve()
    return candidate if candidate.exists() else path


def prepare_source(data: DataConfig, out: Path, log: Callable[[str], None]) -> Path:
    """The directory holding the ``train/`` (and, unless the run has no validation, ``val/``)
    shard sets of ``data``: ``data.shards`` (checked), or ``data.source`` prepared into
    ``out`` on first use (said in one line when it was up to date)."""
    if data.shards is not None:
        root = Path(data.shards).expanduser()
        if not (root / "train").is_dir():
            raise ShardError(f"{root}: expected the shard set {root / 'train'} (from data_prep); "
                             "it is missing")
        return root
    src = resolve_source(data.source)
    crop = {} if data.crop is None else {"crop": data.crop}
    _prepare_logged(src, out, data, log, object_map=data.object_map, **crop)
    return out


def _prepare_logged(src: Path, out: Path, data: DataConfig, log: Callable[[str], None],
                    **kwargs) -> dict:
    """``prepare_folder`` of ``src`` into ``out`` with ``data``'s split and sizes (Cornell,
    VMRD, Jacquard or crops, by the folder's layout); the report, or one line when it was up
    to date."""
    t0 = time.perf_counter()
    try:
        report = prepare_folder(
            src, out, size=data.image_size, rotations=data.stored_rotations,
            val_fraction=data.val_fraction, seed=data.split_seed, split=data.split,
            fold=data.fold, folds=data.folds, val_rotations=data.val_rotations,
            test_fraction=data.test_fraction, progress=False, **kwargs)
    except ValueError as err:
        if isinstance(err, DataError):
            raise
        raise ConfigError(str(err)) from err
    if not all((s or {}).get("up_to_date") for s in report["splits"].values()):
        log(format_report(report))
    else:
        test = f" / {report['test_images']} test" if report.get("test_images") else ""
        log(f"data: {out} up to date ({report['train_images']} train / "
            f"{report['val_images']} val{test} images, {time.perf_counter() - t0:.1f} s)")
    return report


def source_name(source: str | None) -> str:
    """A source's name in logs and reports: its folder's name (``cornell_crops``)."""
    return resolve_source(source).name


def prepare_more(data: DataConfig, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """``data.more_sources`` prepared once each, with their own layout's default crop and
    ``data``'s split, into ``<workdir>/data_more/<i>-<name>``; returns those directories
    (each with ``train/``, ``val/`` when validated, ``test/`` when set apart)."""
    dirs = []
    for i, source in enumerate(data.more_sources):
        root = resolve_source(source)
        out = Path(workdir) / MORE_DIR / f"{i}-{root.name}"
        _prepare_logged(root, out, data, log)
        dirs.append(out)
    return dirs


def validation_dir(data: DataConfig, data_dir: Path, log: Callable[[str], None]) -> Path | None:
    """``data_dir/val`` when it holds samples; None (said) for a run without validation
    (``data.val_fraction=0``). DataError when validation was asked for and there is none."""
    val = data_dir / "val"
    n = ShardSet(val, verify=False).num_samples if (val / MANIFEST).is_file() else 0
    if n:
        return val
    if data.val_fraction == 0 and data.fold is None:
        log("validation: none (data.val_fraction=0): training on every image; the run's result "
            "is its final parameters")
        return None
    why = "has 0 samples" if val.is_dir() else "is missing"
    raise DataError(f"{val}: the validation split {why} (every validation image may have been "
                    "skipped: see the data preparation report); fix the labels, or train without "
                    "validation with --set data.val_fraction=0", "no_validation_images")


def fit_image_size(data: DataConfig, data_dir: Path,
                   log: Callable[[str], None]) -> DataConfig:
    """``data`` with ``image_size`` taken from the shard sets in ``data_dir`` (their
    manifests record it), said in one line when it differs from the config's; ConfigError
    when the train and val sets disagree."""
    sizes = {split: ShardSet(data_dir / split, verify=False).image_size
             for split in ("train", "val") if (data_dir / split / MANIFEST).is_file()}
    if sizes.get("val", sizes["train"]) != sizes["train"]:
        raise ConfigError(f"{data_dir}: train images are {sizes['train']} px, val images "
                          f"{sizes['val']} px; prepare both at one --size")
    size = sizes["train"]
    if size != data.image_size:
        log(f"data: the shards in {data_dir} hold {size} px images: training at {size} px "
            f"(data.image_size was {data.image_size}; config.json records {size})")
        data = dataclasses.replace(data, image_size=size)
    return data


class MixedShardSet:
    """Several shard sets read as one: global index ``i`` runs over the first set's samples
    (``repeats[0]`` times over), then the second's, ... ``gather`` pads every set to the
    largest ``max_grasps``. ``names`` label the parts (``part_of`` maps indices to them).
    Offers what ``iterator.ShardIterator`` reads of a ShardSet."""

    def __init__(self, parts: Sequence[ShardSet | str | Path], *, verify: bool | str = True,
                 repeats: Sequence[int] | None = None, names: Sequence[str] | None = None):
        self.parts = [p if isinstance(p, ShardSet) else ShardSet(p, verify=verify) for p in parts]
        if not self.parts:
            raise ValueError("MixedShardSet needs at least one shard set")
        sizes = {p.image_size for p in self.parts}
        if len(sizes) != 1:
            raise ValueError(f"shard sets of different image sizes {sorted(sizes)}: "
                             f"{', '.join(str(p.dir) for p in self.parts)}")
        self.repeats = [1] * len(self.parts) if repeats is None else [int(r) for r in repeats]
        if len(self.repeats) != len(self.parts) or min(self.repeats) < 1:
            raise ValueError(f"repeats {self.repeats} do not fit {len(self.parts)} shard sets")
        self.names = ([p.dir.parent.name for p in self.parts] if names is None
                      else list(names))
        self.dir = self.parts[0].dir
        self.sizes = np.array([p.num_samples for p in self.parts], np.int64)  # (P,)
        self.offsets = np.cumsum([0, *(self.sizes * self.repeats)])  # (P + 1,)

    @property
    def num_samples(self) -> int:
        return int(self.offsets[-1])

    def __len__(self) -> int:
        return self.num_samples

    @property
    def max_grasps(self) -> int:
        return max(p.max_grasps for p in self.parts)

    @property
    def max_boxes(self) -> int:
        return max(p.max_boxes for p in self.parts)

    @property
    def image_size(self) -> int:
        return self.parts[0].image_size

    @property
    def has_boxes(self) -> bool:
        return all(p.has_boxes for p in self.parts)

    @property
    def max_negatives(self) -> int:
        return max(p.max_negatives for p in self.parts)

    @property
    def has_negatives(self) -> bool:
        """True when any part holds negatives (the others read as none: Jacquard has none)."""
        return any(p.has_negatives for p in self.parts)

    def all_source_ids(self) -> list[str]:
        return [sid for p in self.parts for sid in p.all_source_ids()]

    def part_of(self, index) -> np.ndarray:
        """The part number of each global sample index (an array)."""
        index = np.asarray(index, np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.num_samples):
            raise IndexError(f"{self.dir}: sample index out of range [0, {self.num_samples})")
        return np.searchsorted(self.offsets, index, side="right") - 1

    def _split(self, index) -> tuple[np.ndarray, np.ndarray]:
        index = np.asarray(index, np.int64)
        part = self.part_of(index)
        return part, (index - self.offsets[part]) % self.sizes[part]

    def gather(self, index, *, max_grasps: int | None = None, with_boxes: bool = False,
               max_negatives: int | None = None) -> dict:
        """As ``ShardSet.gather``, over all parts."""
        g = self.max_grasps if max_grasps is None else max_grasps
        part, local = self._split(index)
        out = None
        for k in np.unique(part):
            rows = np.nonzero(part == k)[0]
            got = self.parts[k].gather(local[rows], max_grasps=g, with_boxes=with_boxes,
                                       max_negatives=max_negatives)
            if out is None:
                out = {name: np.zeros((len(part),) + a.shape[1:], a.dtype)
                       for name, a in got.items()}
            for name, a in got.items():
                out[name][rows] = a
        return out


def prepare_extra(data: DataConfig, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """Prepare ``data.extra_train`` (raw Jacquard folders) once under
    ``<workdir>/data_extra``; returns their training shard-set directories (empty when there
    is none)."""
    dirs = []
    for i, source in enumerate(data.extra_train):
        root = resolve_source(source)
        out = Path(workdir) / EXTRA_DIR / f"{i}-{root.name}"
        report = prepare_jacquard(root, out, size=data.image_size,
                                  rotations=(data.extra_rotations or data.rotations
                                             if data.rotation_mode == "offline" else 1),
                                  val_fraction=0.0, crop=tuple(data.extra_crop), progress=False)
        train = report["splits"]["train"]
        log(f"extra training data: {root} -> {out / 'train'} ({train['num_samples']} samples, "
            f"{'up to date' if train.get('up_to_date') else 'written'})")
        dirs.append(out / "train")
    return dirs
