"""Data configs: where the shards come from, how they are batched, the online augmentation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from graspformer_jax.configs.base import check_fields, ranged, require


@dataclass(frozen=True)
class Augment:
    """Online augmentation (``data/augment.py``; per sample, deterministic given the seed, the
    epoch and the sample index).

    ``flip``: horizontal flip with probability 0.5 (``vflip`` vertical); ``shift``: uniform
    shift up to this fraction of the image side in x and y; ``scale``: uniform zoom range about
    the centre (empty: off); ``rotate``: uniform extra rotation in degrees (+-); ``brightness``,
    ``contrast``, ``saturation``: factors drawn from ``[1 - a, 1 + a]``. Grasps move with the
    image and those whose centre leaves it are dropped; if none would be left the geometric
    part is skipped for that sample.
    """

    flip: bool = True
    vflip: bool = False
    shift: float = ranged(0.1, "[0, 0.5]")
    scale: tuple[float, ...] = ranged((0.9, 1.1), "(0, 10]")
    rotate: float = ranged(0.0, "[0, 180]")
    brightness: float = ranged(0.2, "[0, 1]")
    contrast: float = ranged(0.2, "[0, 1]")
    saturation: float = ranged(0.2, "[0, 1]")

    def __post_init__(self):
        check_fields(self)

    @classmethod
    def from_any(cls, value) -> Augment | None:
        """``None``/``False`` -> None, ``True`` -> defaults, a dict -> fields, an Augment."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, dict):
            return cls(**value)
        if isinstance(value, cls):
            return value
        raise TypeError(f"augment must be None, bool, dict or Augment, got {type(value)}")


@dataclass(frozen=True)
class DataConfig:
    """Where the data comes from and how it is batched.

    ``shards`` is a directory holding ``train/`` and ``val/`` shard sets (``data_prep`` output).
    When it is None the raw Cornell folder ``source`` (None: the sample embedded in the package;
    a relative path is looked up from the working directory, then from the repository root) is
    prepared on first use into ``<workdir>/data`` with ``data.prepare.prepare_cornell``:
    ``image_size`` pixels, ``rotations`` rotated copies of each training image,
    ``val_rotations`` of each validation image, an image-wise (``split="image"``) or
    object-wise split holding out ``val_fraction`` (or k-fold ``fold`` of ``folds``) drawn
    with ``split_seed`` (VMRD-layout folders: ``"official"``, ImageSets' trainval / test, or
    ``"scene"``, a seeded split keeping a scene's views together); ``object_map`` is the
    object-id file of an object-wise split (None: the packaged map, which covers the shared 70
    samples). ``split="block"`` validates blocks of consecutive scene ids (Cornell image
    numbers, a crop folder's scenes: ``data.splits.block_split``; without ``fold``, block
    ``split_seed % K`` of ``K = round(1 / val_fraction)``), and ``test_fraction`` then sets
    the last scenes by id apart as ``test/``, which neither trains nor validates. ``crop`` is
    the label-free crop of ``source`` (None: its layout's default, e.g. Cornell's
    ``CORNELL_CROP``). ``more_sources`` are further raw folders of any layout, each prepared
    with its own default crop and split like ``source`` (the same ``split``, ``fold``,
    ``folds``, ``split_seed``, ``val_fraction``, ``test_fraction``) into
    ``<workdir>/data_more/``; their training parts are mixed with the main one and each
    validation part is scored on its own. ``repeats`` gives, per training source (``source``
    first, then ``more_sources``), how many times each of its samples is visited per epoch
    (empty: once each): the sampling weight of a small source beside a large one.
    ``augment`` is the iterator's online augmentation (None: off). ``extra_train``
    lists raw Jacquard folders added to the training split only (``data/sources.py``),
    with ``extra_rotations`` rotated copies (None: as ``rotations``) and the label-free crop
    ``extra_crop`` ``(x0, y0, side)``. ``batch_size`` is the global batch (over all devices
    and processes). ``rotation_mode``: ``"offline"`` writes the ``rotations`` copies into the
    shards (the disk times ``rotations``); ``"online"`` writes one and the iterator turns each
    sample into its ``rotations`` copies as it reads (``data/iterator.py``; the same pixels,
    1 / ``rotations`` of the disk: full Jacquard at 18 rotations needs about 110 GiB offline,
    8 GiB online, ``benchmarks/README.md``).
    """

    shards: str | None = None
    source: str | None = None
    image_size: int = ranged(224, "[32, 4096]")
    rotations: int = ranged(18, "[1, 360]")
    val_rotations: int = ranged(1, "[1, 360]")
    val_fraction: float = ranged(0.2, "[0, 1)")
    rotation_mode: Literal["offline", "online"] = "offline"
    split: Literal["image", "object", "official", "scene", "block"] = "image"
    split_seed: int = ranged(0, "[0, 2_147_483_647]")
    fold: int | None = ranged(None, "[0, 99]")
    folds: int = ranged(5, "[2, 100]")
    test_fraction: float = ranged(0.0, "[0, 1)")
    object_map: str | None = None
    crop: str | tuple[int, int, int] | None = None
    more_sources: tuple[str, ...] = ()
    repeats: tuple[int, ...] = ranged((), "[1, 1000]")
    extra_train: tuple[str, ...] = ()
    extra_rotations: int | None = ranged(None, "[1, 360]")
    extra_crop: tuple[int, int, int] = ranged((192, 192, 640), "[0, 100_000]")
    batch_size: int = ranged(8, "[1, 65_536]")
    eval_batch_size: int = ranged(8, "[1, 65_536]")
    augment: Augment | None = field(default_factory=Augment)
    prefetch: int = ranged(2, "[0, 64]")

    @property
    def stored_rotations(self) -> int:
        """Rotated copies of each training image written into the shards."""
        return self.rotations if self.rotation_mode == "offline" else 1

    @property
    def online_rotations(self) -> int:
        """Rotated copies the iterator makes of each stored training sample (1: none)."""
        return self.rotations if self.rotation_mode == "online" else 1

    def __post_init__(self):
        check_fields(self)
        require(self.rotation_mode == "offline" or self.extra_rotations in (None, self.rotations),
                "DataConfig: with rotation_mode='online' every training sample is turned "
                f"rotations={self.rotations} times; extra_rotations={self.extra_rotations} "
                "cannot differ (leave it unset)")
        require(self.image_size % 32 == 0,
                f"DataConfig.image_size must be a multiple of 32, got {self.image_size}")
        require(self.extra_crop[2] >= 1,
                f"DataConfig.extra_crop's side must be >= 1, got {self.extra_crop}")

    @property
    def source_repeats(self) -> tuple[int, ...]:
        """Visits per epoch of each training source's samples (``source``, then
        ``more_sources``). Checked here, not on creation, so that ``--set`` may give
        ``repeats`` and ``more_sources`` in either order."""
        n_sources = 1 + len(self.more_sources)
        require(not self.repeats or len(self.repeats) == n_sources,
                f"data.repeats gives {len(self.repeats)} values for {n_sources} training "
                "sources (data.source, then each of data.more_sources)")
        return self.repeats or (1,) * n_sources
