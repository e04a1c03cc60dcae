"""What a run reads: its shard sets (prepared from ``data.source`` by process 0 while the
others wait, or ``data.shards``; extra training sets mixed in), the config fitted to them
(image size, ``n_classes``) and the train / validation iterators.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
from jax.experimental import multihost_utils

from graspformer_jax import categories
from graspformer_jax import configs as config_lib
from graspformer_jax.configs import DataConfig, TrainConfig
from graspformer_jax.data import sources
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.training.rundir import RunDir


def lead_first(barrier: str, lead: Callable[[], Any], others: Callable[[], Any]) -> Any:
    """``lead()`` on process 0 while the others wait at ``barrier``, then ``others()`` on them."""
    result = lead() if jax.process_index() == 0 else None
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(barrier)
    return result if jax.process_index() == 0 else others()


def shared_data(data: DataConfig, workdir: Path, log: Callable[[str], None]) -> Path:
    """``sources.prepare_source`` into ``<workdir>/data`` on process 0 while the others wait,
    then its directory for all."""
    prepare = lambda: sources.prepare_source(data, RunDir(workdir).data, log)  # noqa: E731
    return lead_first("graspformer_prepare_data", prepare,
                      lambda: prepare() if data.shards else RunDir(workdir).data)


def shared_extra(data: DataConfig, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """``data.extra_train``'s training shard sets (``sources.prepare_extra``): prepared by
    process 0 while the others wait, then only checked by them."""
    prepare = lambda: sources.prepare_extra(data, workdir, log)  # noqa: E731
    return lead_first("graspformer_prepare_extra", prepare, prepare)


def shared_more(data: DataConfig, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """``data.more_sources``' directories (``sources.prepare_more``), prepared as
    :func:`shared_extra` prepares its sets."""
    prepare = lambda: sources.prepare_more(data, workdir, log)  # noqa: E731
    return lead_first("graspformer_prepare_more", prepare, prepare)


def training_source(data: DataConfig, data_dir: Path, more: list[Path] = (),
                    extra: list[Path] = ()):
    """What the training iterator reads: ``data_dir/train`` alone, or mixed with the more
    sources' training parts (visited ``data.source_repeats`` times an epoch) and the extra
    sets (once)."""
    if not more and not extra and data.source_repeats == (1,):
        return data_dir / "train"
    parts = [data_dir / "train", *(m / "train" for m in more), *extra]
    return sources.MixedShardSet(parts, repeats=[*data.source_repeats, *[1] * len(extra)])


def validation_source(data: DataConfig, val_dir: Path | None, more: list[Path] = ()):
    """What the validation iterator reads: ``val_dir`` alone, or with the more sources'
    validation parts as one set whose parts are scored apart (named by their sources);
    None without validation."""
    if val_dir is None:
        return None
    parts = [(sources.source_name(data.source), val_dir)]
    parts += [(sources.source_name(src), m / "val")
              for src, m in zip(data.more_sources, more, strict=True)
              if (m / "val" / sources.MANIFEST).is_file()]
    if len(parts) == 1:
        return val_dir
    return sources.MixedShardSet([d for _, d in parts], names=[n for n, _ in parts])


def make_iterators(data: DataConfig, seed: int, negatives: bool, data_dir: Path,
                   process_index: int = 0, process_count: int = 1, extra: list[Path] = (),
                   val_dir: Path | None = None, more: list[Path] = ()):
    """Train iterator (this process's share: ``batch_size / process_count`` rows, shuffled by
    ``seed``; the ``more`` sources' and ``extra`` training shard sets mixed in;
    ``negatives``: read the negative grasps) and the whole validation split ``val_dir`` with
    the ``more`` sources' (every process evaluates all of it; None without validation)."""
    train_source = training_source(data, data_dir, more, extra)
    val_source = validation_source(data, val_dir, more)
    train_it = ShardIterator(
        train_source, data.batch_size // process_count, shuffle=True,
        seed=seed, drop_remainder=True, process_index=process_index,
        process_count=process_count, prefetch=data.prefetch, augment=data.augment,
        include_negatives=negatives, rotations=data.online_rotations)
    val_it = None if val_source is None else ShardIterator(
        val_source, data.eval_batch_size, shuffle=False, drop_remainder=False, prefetch=0,
        augment=None, include_negatives=negatives)
    return train_it, val_it


def run_data(cfg: TrainConfig, files: RunDir, extend: bool, say) -> tuple[TrainConfig, Any, Any]:
    """``(cfg fitted to its shards, train iterator, val iterator or None)``: the data prepared
    (process 0 first), the image size and ``n_classes`` taken from the shards, the fitted
    config saved (unless ``extend``: only once the extension is checked)."""
    data_dir = shared_data(cfg.data, files.root, say)
    cfg = dataclasses.replace(cfg, data=sources.fit_image_size(cfg.data, data_dir, say))
    cfg = categories.fit_model_to_data(cfg, data_dir, say)  # n_classes from the manifest
    if jax.process_index() == 0 and not extend:
        config_lib.save_config(cfg, files.config)
    extra = shared_extra(cfg.data, files.root, say)
    more = shared_more(cfg.data, files.root, say)
    train_it, val_it = make_iterators(
        cfg.data, cfg.loop.seed, cfg.objective.uses_negatives, data_dir, jax.process_index(),
        jax.process_count(), extra, sources.validation_dir(cfg.data, data_dir, say), more)
    return cfg, train_it, val_it
