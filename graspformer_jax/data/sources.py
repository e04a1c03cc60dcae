"""Extra training data: raw Jacquard folders added to the training split of a run (never to its
validation split), e.g. ``data.extra_train=../shared/data/jacquard_sample,...``.

Each folder is prepared once into ``<workdir>/data_extra/<i>-<name>/train`` at the run's image
size, with ``data.extra_rotations`` rotated copies (default ``data.rotations``) and the
label-free crop ``data.extra_crop`` (default the central 640 px of a 1024 px Jacquard view, which
brings Jacquard's median opening, 58 px, to ~15 px at 160 px input: Cornell's scale). The
training iterator then reads the Cornell shards and these as one set (:class:`MixedShardSet`),
shuffled together.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.data.shards import ShardSet


class MixedShardSet:
    """Several shard sets read as one: global index ``i`` runs over the first set's samples,
    then the second's, ... ``gather`` pads every set to the largest ``max_grasps``. Offers what
    ``iterator.ShardIterator`` reads of a ShardSet."""

    def __init__(self, parts: Sequence[ShardSet | str | Path], *, verify: bool | str = True):
        self.parts = [p if isinstance(p, ShardSet) else ShardSet(p, verify=verify) for p in parts]
        if not self.parts:
            raise ValueError("MixedShardSet needs at least one shard set")
        sizes = {p.image_size for p in self.parts}
        if len(sizes) != 1:
            raise ValueError(f"shard sets of different image sizes {sorted(sizes)}: "
                             f"{', '.join(str(p.dir) for p in self.parts)}")
        self.dir = self.parts[0].dir
        self.offsets = np.cumsum([0] + [p.num_samples for p in self.parts])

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

    def _split(self, index) -> tuple[np.ndarray, np.ndarray]:
        index = np.asarray(index, np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.num_samples):
            raise IndexError(f"{self.dir}: sample index out of range [0, {self.num_samples})")
        part = np.searchsorted(self.offsets, index, side="right") - 1
        return part, index - self.offsets[part]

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


def resolve_extra(source: str) -> Path:
    from graspformer_jax.training.loop import resolve_source

    return resolve_source(source)


def prepare_extra(cfg, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """Prepare ``cfg.data.extra_train`` (raw Jacquard folders) once; returns their training
    shard-set directories (empty when there is none)."""
    from graspformer_jax.data.prepare import prepare_jacquard

    data = cfg.data
    dirs = []
    for i, source in enumerate(data.extra_train):
        root = resolve_extra(source)
        out = Path(workdir) / "data_extra" / f"{i}-{root.name}"
        report = prepare_jacquard(root, out, size=data.image_size,
                                  rotations=data.extra_rotations or data.rotations,
                                  val_fraction=0.0, crop=tuple(data.extra_crop), progress=False)
        train = report["splits"]["train"]
        log(f"extra training data: {root} -> {out / 'train'} ({train['num_samples']} samples, "
            f"{'up to date' if train.get('up_to_date') else 'written'})")
        dirs.append(out / "train")
    return dirs
