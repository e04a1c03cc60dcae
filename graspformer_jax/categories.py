"""Object categories as data: the set a shard set was prepared with, and the model that fits it.

A shard manifest records ``categories``: ``{"count", "names", "max_id", "present"}`` (the
dataset's category set, the largest id and the sorted ids that occur in the set's grasps).
``manifest_categories`` reads it back (and reconstructs it for sets written before it was
recorded); ``fit_model_to_data`` gives the trainer a model whose ``n_classes`` holds the data's
ids: the manifest's count when the config leaves ``model.n_classes`` at its default (1), an
error naming the shard set and the largest id when the model has too few classes, and a note
when it has more (allowed: the extra outputs are simply never a target).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from graspformer_jax.data.readers.vmrd import VMRD_CLASSES
from graspformer_jax.errors import ConfigError

#: The name of the single category of one-class data sets (Cornell, Jacquard).
SINGLE_CATEGORY = ("object",)
#: ``DetectorConfig.n_classes`` when it is not set: the trainer takes the data's count.
UNSET_N_CLASSES = 1


class CategoryError(ConfigError):
    """A model whose category outputs cannot hold the data's category ids."""


def dataset_category_names(dataset: str | None) -> tuple[str, ...]:
    """The category set of a data set kind: VMRD's 31 names, one ``"object"`` otherwise."""
    if dataset == "vmrd":
        return tuple(VMRD_CLASSES)
    return SINGLE_CATEGORY


def category_record(names: Sequence[str], ids: Sequence[int]) -> dict:
    """The manifest's ``categories`` entry for a set of ``names`` whose grasps carry ``ids``."""
    present = sorted({int(i) for i in ids})
    return {"count": len(names), "names": list(names),
            "max_id": present[-1] if present else -1, "present": present}


def _ids_in_shards(shard_dir: Path, manifest: dict) -> list[int]:
    """Every category id in a shard set's valid grasps (for manifests without ``categories``)."""
    ids: set[int] = set()
    for shard in manifest.get("shards", []):
        files = shard["files"]
        classes = np.load(shard_dir / files["classes"]["file"], mmap_mode="r")
        count = np.load(shard_dir / files["count"]["file"], mmap_mode="r")
        valid = np.arange(classes.shape[1])[None, :] < np.asarray(count)[:, None]
        ids.update(int(v) for v in np.unique(np.asarray(classes)[valid]))
    return sorted(ids)


def manifest_categories(shard_dir) -> dict:
    """``{"count", "names", "max_id", "present"}`` of the shard set in ``shard_dir``: from its
    manifest, or (older sets) the data set kind's names and the ids found in its grasps."""
    shard_dir = Path(shard_dir)
    path = shard_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise CategoryError(f"{path}: cannot read the shard manifest ({err})") from err
    if "categories" in manifest:
        return manifest["categories"]
    names = dataset_category_names(manifest.get("config", {}).get("dataset"))
    return category_record(names, _ids_in_shards(shard_dir, manifest))


@dataclasses.dataclass(frozen=True)
class DataCategories:
    """The category set of a training run's data (train and val shard sets together)."""

    names: tuple[str, ...]
    max_id: int
    max_id_set: str  # the shard set that holds the largest id
    present: tuple[int, ...]

    @property
    def count(self) -> int:
        return len(self.names)

    @property
    def needed(self) -> int:
        """The fewest model classes that hold every id of the data."""
        return max(self.max_id + 1, 1)

    @property
    def has_categories(self) -> bool:
        """Whether the data has more than one category (mAPg applies)."""
        return self.count > 1 or self.max_id > 0


def data_categories(data_dir, splits: Sequence[str] = ("train", "val")) -> DataCategories:
    """The category set of ``data_dir/<split>`` shard sets (the splits that exist)."""
    data_dir = Path(data_dir)
    records = [(data_dir / s, manifest_categories(data_dir / s)) for s in splits
               if (data_dir / s / "manifest.json").is_file()]
    if not records:
        raise CategoryError(f"{data_dir}: no shard set ({', '.join(splits)}) with a manifest")
    names = max((tuple(r["names"]) for _, r in records), key=len)
    where, top = max(records, key=lambda x: x[1]["max_id"])
    present = sorted({i for _, r in records for i in r["present"]})
    return DataCategories(names, int(top["max_id"]), str(where), tuple(present))


def check_n_classes(n_classes: int, cats: DataCategories) -> None:
    """Raise CategoryError when a model of ``n_classes`` cannot hold the data's ids."""
    if n_classes < cats.needed:
        name = cats.names[cats.max_id] if 0 <= cats.max_id < len(cats.names) else "?"
        raise CategoryError(
            f"{cats.max_id_set}: the grasps carry category ids up to {cats.max_id} "
            f"({name!r}), which a model with model.n_classes={n_classes} cannot hold (needs "
            f">= {cats.needed}); leave model.n_classes unset to take the data's "
            f"{cats.count} categories, or --set model.n_classes={max(cats.count, cats.needed)}")


def fit_model_to_data(cfg, data_dir, say: Callable[[str], None] = print):
    """``cfg`` (a TrainConfig) with ``model.n_classes`` fitted to the shard sets in
    ``data_dir``: the manifest's count when it is unset (1) and the data has categories; an
    unchanged config when it holds the data's ids (more classes than the data is allowed);
    CategoryError when it cannot."""
    cats = data_categories(data_dir)
    n = int(cfg.model.n_classes)
    if n == UNSET_N_CLASSES and cats.has_categories:
        n = max(cats.count, cats.needed)
        shown = ", ".join(cats.names[:6]) + (", ..." if cats.count > 6 else "")
        say(f"categories: model.n_classes={n} from the shard manifest ({cats.count} "
            f"categories: {shown}; {len(cats.present)} occur in the data)")
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_classes=n))
    check_n_classes(n, cats)
    if n > max(cats.count, cats.needed):
        say(f"categories: the model has {n} classes, the data's set {cats.count}; the extra "
            "outputs are never a target")
    return cfg


def resume_view(saved_cfg, cfg):
    """``cfg`` as it will be after :func:`fit_model_to_data` on the data ``saved_cfg`` was
    fitted to: an unset ``model.n_classes`` takes the saved value (for the resume check)."""
    if int(cfg.model.n_classes) != UNSET_N_CLASSES:
        return cfg
    return dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, n_classes=saved_cfg.model.n_classes))


def names_for(n_classes: int, categories: dict | None) -> list[str] | None:
    """Category names for a model of ``n_classes`` from a manifest ``categories`` record
    (None when there is one class or no record); ids past the record's names get ``class_<i>``."""
    if n_classes <= 1 or not categories:
        return None
    names = list(categories.get("names", []))
    return [names[i] if i < len(names) else f"class_{i}" for i in range(n_classes)]
