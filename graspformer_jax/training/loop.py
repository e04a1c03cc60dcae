"""The training loop: data, state, jitted steps, validation, checkpoints, logs, resume.

``train(cfg, workdir, resume=...)`` runs a whole :class:`~graspformer_jax.config.TrainConfig`
and returns a :class:`TrainResult`. Everything that shapes the batch stream and the updates comes
from the config and, on resume, from the checkpoint: the parameters and optimiser state, the
iterator's ``(epoch, position)`` (its shuffling and augmentation are pure functions of
``(seed, epoch, sample)``), and the per-step key ``fold_in(step_key, step)``. Hence a run killed
with SIGKILL and resumed logs the same losses, bit for bit, as one that never stopped.

Devices: with more than one device (several local devices, or several processes started by
``training.sharding.initialize_distributed`` from ``GRASPFORMER_*`` variables) the step is
data parallel over all of them (``sharding.DataParallel``: replicated state, the batch split
over devices, each process reading its own ``batch_size / process_count`` rows); with one
device it is the plain jitted step. Only process 0 prints and writes logs, the config and
``result.json``; every process saves and restores the (orbax) checkpoints.

Validation: top-1 rectangle metric (angle < 30 deg, Jaccard > 0.25) on the held-out split, via
``evaluation.decode.decode_grasps`` and ``evaluation.metrics.rectangle_accuracy``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from graspformer_jax import config as config_lib
from graspformer_jax.config import TrainConfig
from graspformer_jax.training import checkpoints as ckpt_lib
from graspformer_jax.training.ema import ema_params
from graspformer_jax.training.logging import (
    MetricLogger,
    ProgressLine,
    format_seconds,
    read_jsonl,
)

RESULT_FILENAME = "result.json"
CACHE_ENV = "GRASPFORMER_JAX_CACHE"
# Test hooks: after step N is logged the process sleeps (a test then kills it with SIGKILL);
# the batch of step N gets infinite grasp sizes (to exercise the NaN guard without a new compile).
HANG_ENV = "GRASPFORMER_TEST_HANG_AFTER_STEP"
NAN_ENV = "GRASPFORMER_TEST_NAN_AT_STEP"
REPO_ROOT = Path(__file__).resolve().parents[2]


class TrainingDiverged(RuntimeError):
    """A non-finite loss term; the run stopped and kept its last good checkpoint."""


@dataclasses.dataclass
class TrainResult:
    """What a finished run reports (also written to ``<workdir>/result.json``)."""

    workdir: str
    steps: int
    epochs: float
    val_accuracy: float | None
    best_val_accuracy: float | None
    best_step: int | None
    checkpoint: str
    best_checkpoint: str | None
    final_losses: dict
    seconds: float
    curves: str | None


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache (``$GRASPFORMER_JAX_CACHE``, else
    ``$XDG_CACHE_HOME/graspformer_jax/jax``, else ``~/.cache/graspformer_jax/jax``)."""
    if path is None:
        path = os.environ.get(CACHE_ENV)
    if path is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "graspformer_jax", "jax")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


# ----------------------------------------------------------------------------- data


def resolve_source(source: str | None) -> Path:
    """The raw Cornell folder: the embedded sample when None; a relative path is tried from the
    working directory, then from the repository root."""
    from graspformer_jax.datasets.cornell import EMBEDDED_CORNELL

    if source is None:
        return EMBEDDED_CORNELL
    path = Path(source).expanduser()
    if path.exists() or path.is_absolute():
        return path
    candidate = (REPO_ROOT / path).resolve()
    return candidate if candidate.exists() else path


def prepare_data(cfg: TrainConfig, workdir: Path, log: Callable[[str], None]) -> Path:
    """The directory holding ``train/`` and ``val/`` shard sets (prepared on first use)."""
    data = cfg.data
    if data.shards is not None:
        root = Path(data.shards).expanduser()
        for split in ("train", "val"):
            if not (root / split).is_dir():
                raise FileNotFoundError(
                    f"{root}: expected shard sets {root / 'train'} and {root / 'val'} "
                    f"(from data_prep), {root / split} is missing")
        return root
    from graspformer_jax.preparation import format_report, prepare_cornell

    src = resolve_source(data.source)
    out = workdir / "data"
    t0 = time.perf_counter()
    report = prepare_cornell(
        src, out, size=data.image_size, rotations=data.rotations,
        val_fraction=data.val_fraction, seed=data.split_seed, split=data.split,
        fold=data.fold, folds=data.folds, val_rotations=data.val_rotations,
        object_map=data.object_map, progress=False,
    )
    fresh = not all((s or {}).get("up_to_date") for s in report["splits"].values())
    if fresh:
        log(format_report(report))
    else:
        log(f"data: {out} up to date ({report['train_images']} train / "
            f"{report['val_images']} val images, {time.perf_counter() - t0:.1f} s)")
    if report["splits"].get("val") is None:
        raise ValueError(f"{src}: the split left no validation images (val_fraction "
                         f"{data.val_fraction})")
    return out


def process_batch_size(global_batch: int, device_count: int, process_count: int) -> int:
    """Rows each process reads per step: ``global_batch / process_count`` (the global batch must
    split evenly over all devices)."""
    if global_batch % device_count:
        raise config_lib.ConfigError(
            f"data.batch_size={global_batch} must be divisible by the {device_count} devices "
            f"(data parallel over {process_count} process(es)); set data.batch_size to a "
            f"multiple of {device_count}")
    return global_batch // process_count


def make_iterators(cfg: TrainConfig, data_dir: Path, process_index: int = 0,
                   process_count: int = 1, extra: list[Path] = ()):
    """Train iterator (this process's share: ``batch_size / process_count`` rows; ``extra``
    training shard sets mixed in) and the whole validation split (every process evaluates
    all of it)."""
    from graspformer_jax.iterator import ShardIterator

    local_batch = cfg.data.batch_size // process_count
    train_source = data_dir / "train"
    if extra:
        from graspformer_jax.training.extra_data import MixedShardSet

        train_source = MixedShardSet([train_source, *extra])
    train_it = ShardIterator(
        train_source, local_batch, shuffle=True, seed=cfg.loop.seed,
        drop_remainder=True, process_index=process_index, process_count=process_count,
        prefetch=cfg.data.prefetch,
        augment=None if cfg.data.augment is None else cfg.data.augment,
    )
    val_it = ShardIterator(
        data_dir / "val", cfg.data.eval_batch_size, shuffle=False, drop_remainder=False,
        prefetch=0, augment=None,
    )
    return train_it, val_it


# ----------------------------------------------------------------------------- validation


def make_evaluator(model, cfg: TrainConfig, val_it) -> Callable[[Any], dict]:
    """evaluate(params) -> {"accuracy", "top_k_accuracy", "n_images"} over the whole val split."""
    from graspformer_jax.evaluation.decode import decode_grasps
    from graspformer_jax.evaluation.metrics import rectangle_accuracy
    from graspformer_jax.training.step import make_eval_step

    eval_step = make_eval_step(model)
    loop = cfg.loop

    def evaluate(params) -> dict:
        preds, gts = [], []
        for position in range(val_it.steps_per_epoch):
            batch = val_it.batch_at(0, position)
            outputs = eval_step(params, batch["image"])
            rows = decode_grasps(outputs, cfg.model, score_threshold=loop.eval_score_threshold,
                                 top_k=loop.eval_candidates, nms_iou=loop.eval_nms_iou)
            for i in np.nonzero(batch["valid"])[0]:
                preds.append(rows[i])
                gts.append(batch["grasps"][i, : int(batch["count"][i])].astype(np.float64))
        result = rectangle_accuracy(preds, gts, k=loop.eval_top_k)
        return {"accuracy": result["accuracy"], "top_k_accuracy": result["top_k_accuracy"],
                "n_images": result["n_images"]}

    return evaluate


# ----------------------------------------------------------------------------- helpers


def total_steps_of(cfg: TrainConfig, steps_per_epoch: int) -> int:
    if cfg.loop.steps is not None:
        return int(cfg.loop.steps)
    if cfg.loop.epochs is None:
        raise config_lib.ConfigError("set loop.epochs or loop.steps")
    return int(cfg.loop.epochs) * steps_per_epoch


def _due(step: int, every: int, steps_per_epoch: int, total: int) -> bool:
    interval = every if every > 0 else steps_per_epoch
    return step % interval == 0 or step == total


def check_resume_config(saved: TrainConfig, cfg: TrainConfig, where: Path) -> None:
    diff = config_lib.config_diff(saved, cfg)
    if diff:
        raise config_lib.ConfigError(
            f"{where}: --resume with a config that differs from the run's saved config at "
            f"{', '.join(diff)}; resume with the same recipe and --set values (or none: the "
            "saved config is used), or start a new --workdir")


def final_losses(records: list[dict], window: int) -> dict:
    """Mean of each train metric over the last ``window`` logged steps."""
    train = [r for r in records if r.get("kind") == "train"]
    if not train:
        return {}
    last = train[-1]["step"]
    tail = [r for r in train if r["step"] > last - max(window, 1)]
    keys = [k for k in tail[-1] if k not in ("kind", "step", "time")]
    return {k: sum(float(r[k]) for r in tail) / len(tail) for k in keys}


def _non_finite(metrics: dict) -> list[str]:
    return [k for k, v in metrics.items() if not math.isfinite(float(v))]


def _init_params_from(init_from: str, params: Any, log: Callable[[str], None]) -> Any:
    from graspformer_jax.models import import_weights

    encoder = import_weights.load_encoder_params(init_from)
    merged = import_weights.merge_encoder_params(params, encoder)
    log(f"init: {len(jax.tree.leaves(encoder))} encoder arrays from {init_from}")
    return jax.device_put(merged)


def _poison_if_asked(batch: dict, step: int) -> dict:
    target = os.environ.get(NAN_ENV)
    if target is not None and step == int(target):
        grasps = batch["grasps"].copy()
        grasps[..., 2:4] = np.inf  # infinite widths and heights: the centres still pick cells
        return {**batch, "grasps": grasps}
    return batch


@jax.jit
def _all_finite(tree) -> jax.Array:
    leaves = [jax.numpy.isfinite(x).all() for x in jax.tree.leaves(tree)
              if jax.numpy.issubdtype(x.dtype, jax.numpy.inexact)]
    return jax.numpy.stack(leaves).all() if leaves else jax.numpy.asarray(True)


def _hang_if_asked(step: int) -> None:
    target = os.environ.get(HANG_ENV)
    if target is not None and step == int(target):
        sys.stdout.flush()
        while True:  # pragma: no cover - killed by the test
            time.sleep(1.0)


class _NullLogger:
    """Stands in for MetricLogger on processes other than 0 (they write no logs)."""

    path = None

    def write(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


@dataclasses.dataclass
class _Start:
    state: Any
    step: int
    restored_from: int | None
    best_accuracy: float | None
    best_step: int | None
    last_accuracy: float | None


def _starting_point(cfg, checkpointer, train_it, init_state, init_key, resume, say,
                    dp=None) -> _Start:
    """The latest checkpoint (``resume``; the iterator is moved to its position) or a fresh
    state (with ``cfg.init_from``'s encoder). Refuses to start afresh over old checkpoints.
    With ``dp`` (a `sharding.DataParallel`) the state is created, or restored, in its layout."""
    restored_from = checkpointer.latest_step() if resume else None
    abstract = jax.eval_shape(init_state, init_key)  # no init compile on resume
    if dp is not None:
        abstract = dp.abstract_state(abstract)  # sharded restore target; sets dp's layout
    if restored_from is not None:
        state, it_state, meta = checkpointer.restore(restored_from, abstract)
        if it_state.get("process_count") == train_it.process_count:
            # The stored iterator state is process 0's; all processes step in lockstep, so
            # (epoch, position) hold for each, with its own process index.
            it_state = {**it_state, "process_index": train_it.process_index}
        train_it.set_state(it_state)
        say(f"resume: step {meta['step']} from {checkpointer.step_dir(restored_from)} "
            f"(epoch {it_state['epoch']}, batch {it_state['position']})")
        return _Start(state, int(meta["step"]), restored_from, meta.get("best_val_accuracy"),
                      meta.get("best_step"), meta.get("val_accuracy"))
    if resume:
        say(f"resume: no checkpoint in {checkpointer.directory}, starting from scratch")
    if checkpointer.all_steps():
        raise FileExistsError(
            f"{checkpointer.directory.parent}: holds checkpoints (steps "
            f"{checkpointer.all_steps()}) of an earlier run; pass --resume to continue it or "
            "choose a new --workdir")
    if dp is None:
        state = jax.jit(init_state)(init_key)
    else:
        state = jax.jit(init_state, out_shardings=dp.state_sharding)(init_key)
    if cfg.init_from:
        state = state.replace(params=_init_params_from(cfg.init_from, state.params, say))
        if dp is not None:
            state = dp.place_state(state)
    return _Start(state, 0, None, None, None, None)


# ----------------------------------------------------------------------------- train


def train(cfg: TrainConfig, workdir: str | Path, *, resume: bool = False,
          log: Callable[[str], None] | None = None) -> TrainResult:
    """Train ``cfg`` in ``workdir`` (created); ``resume`` continues from its latest checkpoint.

    Raises TrainingDiverged on a non-finite loss (the last good checkpoint stays).
    """
    from graspformer_jax.models.detector import GraspDetector, count_params
    from graspformer_jax.training import sharding
    from graspformer_jax.training.optim import make_optimizer
    from graspformer_jax.training.state import create_train_state
    from graspformer_jax.training.step import BATCH_KEYS, make_train_step

    sharding.initialize_distributed()  # no-op unless launched as several processes
    process_index, process_count = jax.process_index(), jax.process_count()
    lead = process_index == 0

    def say(text: str) -> None:
        if lead:
            (log or (lambda t: print(t, flush=True)))(text)

    t_start = time.perf_counter()
    workdir = Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    config_path = workdir / ckpt_lib.CONFIG_FILENAME
    if resume and config_path.exists():
        check_resume_config(config_lib.load_config(config_path), cfg, config_path)
    result_path = workdir / RESULT_FILENAME
    if lead:
        config_lib.save_config(cfg, config_path)
        if result_path.exists():
            result_path.unlink()

    device_count = jax.device_count()
    dp = sharding.DataParallel(fsdp_size=1) if device_count > 1 else None
    process_batch_size(cfg.data.batch_size, device_count, process_count)
    from graspformer_jax.training.extra_data import prepare_extra

    if lead:
        data_dir = prepare_data(cfg, workdir, say)
        extra = prepare_extra(cfg, workdir, say)
    _barrier("graspformer_prepare_data")  # process 0 prepares the shards, the others wait
    if not lead:
        data_dir = prepare_data(cfg, workdir, say) if cfg.data.shards else workdir / "data"
        extra = prepare_extra(cfg, workdir, say)  # complete by now: only checked
    train_it, val_it = make_iterators(cfg, data_dir, process_index, process_count, extra)
    if dp is not None:
        say(f"data parallel: {device_count} devices in {process_count} process(es), "
            f"{cfg.data.batch_size // device_count} rows per device")
    steps_per_epoch = train_it.steps_per_epoch
    total = total_steps_of(cfg, steps_per_epoch)
    batch_size = cfg.data.batch_size

    model = GraspDetector(cfg.model)
    tx = make_optimizer(cfg.optim, None, steps_per_epoch=steps_per_epoch, total_steps=total)
    seed_key = jax.random.key(cfg.loop.seed)
    init_key, step_key = jax.random.split(seed_key)

    def init_state(key):
        return create_train_state(model, tx, key, cfg.data.image_size)

    checkpointer = ckpt_lib.Checkpointer(
        workdir / ckpt_lib.CHECKPOINTS_SUBDIR, keep_last=cfg.loop.keep_last,
        keep_best=cfg.loop.keep_best, async_save=cfg.loop.async_checkpoints)
    start = _starting_point(cfg, checkpointer, train_it, init_state, init_key, resume, say, dp)
    state, start_step, restored_from = start.state, start.step, start.restored_from
    best_acc, best_step, last_acc = start.best_accuracy, start.best_step, start.last_accuracy
    say(f"model: {count_params(state.params):,} parameters; data: {train_it.shards.num_samples} "
        f"train / {val_it.shards.num_samples} val samples, {steps_per_epoch} steps/epoch, "
        f"{total} steps")

    train_step = make_train_step(model, tx, cfg.objective)
    to_device = lambda batch: batch  # noqa: E731  (the plain jit takes host arrays)
    if dp is not None:
        train_step = dp.wrap_step(train_step)

        def to_device(batch):
            return dp.global_batch({k: batch[k] for k in BATCH_KEYS})
    evaluate = make_evaluator(model, cfg, val_it)
    if lead:
        logger = MetricLogger(workdir, tensorboard=cfg.loop.tensorboard,
                              resume_step=start_step if restored_from is not None else None)
    else:
        logger = _NullLogger()
    progress = ProgressLine(total, start_step=start_step)

    def meta_for(step: int, acc: float | None) -> dict:
        return {"config": config_lib.to_dict(cfg), "epoch": step / steps_per_epoch,
                "val_accuracy": acc, "best_val_accuracy": best_acc, "best_step": best_step,
                "total_steps": total}

    def last_good(saved: int | None) -> str:
        if saved is None:
            return "no checkpoint was written"
        return f"the last good checkpoint is {checkpointer.step_dir(saved)}"

    step = start_step
    sums: dict[str, float] = {}
    count = 0
    saved_step = restored_from
    try:
        while step < total:
            batch = to_device(_poison_if_asked(next(train_it), step + 1))
            state, metrics = train_step(state, batch, jax.random.fold_in(step_key, step))
            step += 1
            values = {k: float(v) for k, v in jax.device_get(metrics).items()}
            bad = _non_finite(values)
            if bad:
                terms = ", ".join(f"{k}={values[k]}" for k in bad)
                raise TrainingDiverged(
                    f"non-finite loss at step {step} (epoch {(step - 1) // steps_per_epoch}): "
                    f"{terms}; stopping, {last_good(saved_step)}. Lower optim.lr or set "
                    "optim.clip_norm.")
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            if step % cfg.loop.log_every == 0 or step == total:
                means = {k: v / count for k, v in sums.items()}
                if lead:
                    progress.print(step, (step - 1) // steps_per_epoch, means,
                                   count * batch_size)
                logger.write("train", step, values, tensorboard=means)
                sums, count = {}, 0
            else:
                logger.write("train", step, values)
            acc = None
            t_side = time.perf_counter()
            if _due(step, cfg.loop.eval_every, steps_per_epoch, total):
                t0 = time.perf_counter()
                val = evaluate(ema_params(state))  # the raw params when no EMA is kept
                acc = last_acc = val["accuracy"]
                if best_acc is None or acc >= best_acc:  # ties: the later step (as orbax BestN)
                    best_acc, best_step = acc, step
                record = {**val, "best_accuracy": best_acc}
                logger.write("val", step, record, tensorboard=record)
                say(f"val step {step}: accuracy {acc:.3f} (top-{cfg.loop.eval_top_k} "
                    f"{val['top_k_accuracy']:.3f}, {val['n_images']} images, "
                    f"{time.perf_counter() - t0:.1f} s); best {best_acc:.3f} at step {best_step}")
            if _due(step, cfg.loop.checkpoint_every, steps_per_epoch, total):
                if not bool(_all_finite(state.params)):
                    raise TrainingDiverged(
                        f"non-finite parameters after step {step} (the loss was finite); "
                        f"not saving, {last_good(saved_step)}. Lower optim.lr or set "
                        "optim.clip_norm.")
                checkpointer.save(step, state, iterator_state=train_it.get_state(),
                                  meta=meta_for(step, acc), val_accuracy=acc)
                saved_step = step
            progress.pause(time.perf_counter() - t_side)
            _hang_if_asked(step)
        checkpointer.wait()
    finally:
        train_it.close()
        logger.close()
        try:
            checkpointer.wait()
        finally:
            checkpointer.close()

    final_ckpt = checkpointer.step_dir(step)
    best_ckpt = checkpointer.step_dir(best_step) if best_step is not None else None
    if best_ckpt is not None and not best_ckpt.exists():
        best_ckpt = None
    curves_path = None
    if lead:
        try:
            from graspformer_jax.training.curves import CURVES_FILENAME, plot_run

            curves_path = str(plot_run(logger.path, workdir / CURVES_FILENAME,
                                       title=f"{cfg.recipe}: {workdir.name}"))
        except ValueError as err:  # no points to plot
            say(f"curves: not written ({err})")
    result = TrainResult(
        workdir=str(workdir), steps=step, epochs=step / steps_per_epoch,
        val_accuracy=last_acc, best_val_accuracy=best_acc, best_step=best_step,
        checkpoint=str(final_ckpt), best_checkpoint=None if best_ckpt is None else str(best_ckpt),
        # processes other than 0 keep no metrics file: their final_losses stay empty
        final_losses=(final_losses(read_jsonl(logger.path), cfg.loop.log_every) if lead
                      else {}),
        seconds=round(time.perf_counter() - t_start, 2),
        curves=curves_path,
    )
    if lead:
        config_lib.atomic_write_text(result_path,
                                     json.dumps(dataclasses.asdict(result), indent=2))
    say(summary_line(result, val_it.shards.num_samples))
    return result


def summary_line(result: TrainResult, n_val_images: int) -> str:
    """``done: 288 steps (8.0 epochs) in 2:06; val accuracy 0.750 (top-1, 4 images; best 0.750
    at step 72); checkpoint <path>``: the final accuracy leads (the best is optimistic)."""
    acc = "n/a" if result.val_accuracy is None else f"{result.val_accuracy:.3f}"
    best = ("n/a" if result.best_val_accuracy is None
            else f"{result.best_val_accuracy:.3f} at step {result.best_step}")
    return (f"done: {result.steps} steps ({result.epochs:.1f} epochs) in "
            f"{format_seconds(result.seconds)}; val accuracy {acc} (top-1, {n_val_images} "
            f"images; best {best}); checkpoint {result.checkpoint}")
