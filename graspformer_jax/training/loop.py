"""The training loop: ``setup`` (a :class:`Run`), ``run_steps`` (the step loop), ``finish``.

``train(cfg, workdir, resume=...)`` runs a whole :class:`~graspformer_jax.configs.TrainConfig`
and returns a :class:`TrainResult`. Everything that shapes the batch stream and the updates comes
from the config and, on resume, from the checkpoint: the parameters and optimiser state, the
iterator's ``(epoch, position)`` (its shuffling and augmentation are pure functions of
``(seed, epoch, sample)``), and the per-step key ``fold_in(step_key, step)``. Hence a run killed
with SIGKILL and resumed logs the same losses, bit for bit, as one that never stopped.

Devices: always a ``("data", "fsdp")`` mesh over every device of every process (one CPU is a
1 x 1 mesh; ``loop.fsdp`` devices share one copy of the state), the train step jitted once with
its shardings (``sharding.shard_train_step``), each process reading its own
``batch_size / process_count`` rows. Several processes are started by the entry point
(``experiments.train`` calls ``sharding.initialize_distributed``), not here. Only process 0
prints and writes logs, the config and ``result.json``; every process saves and restores the
(orbax) checkpoints.

Validation: top-1 rectangle metric (angle < 30 deg, Jaccard > 0.25) on the held-out split, via
``evaluation.decode.decode_grasps`` and ``evaluation.metrics.rectangle_accuracy``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from graspformer_jax import categories, environment
from graspformer_jax import configs as config_lib
from graspformer_jax.compile_cache import enable_compilation_cache  # noqa: F401 (its old home)
from graspformer_jax.configs import ConfigError, TrainConfig
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.data.prepare import format_report, prepare_folder
from graspformer_jax.data.readers.cornell import EMBEDDED_CORNELL
from graspformer_jax.data.readers.sample import DataError
from graspformer_jax.data.shards import MANIFEST, ShardError, ShardSet, source_record
from graspformer_jax.errors import EXIT_DIVERGED, GraspformerError
from graspformer_jax.evaluation import validation as val_lib
from graspformer_jax.evaluation.decode import decode_grasps
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.models import import_weights
from graspformer_jax.models.detector import GraspDetector, count_params
from graspformer_jax.progress import format_duration
from graspformer_jax.training import pretraining, programs, sharding
from graspformer_jax.training.checkpoints import (
    Checkpointer,
    CheckpointError,
    check_params_match,
    open_for_inference,
)
from graspformer_jax.training.curves import plot_run
from graspformer_jax.training.divergence import likely_cause
from graspformer_jax.training.ema import ema_params
from graspformer_jax.training.extra_data import MixedShardSet, prepare_extra
from graspformer_jax.training.logging import MetricLogger, ProgressLine, read_jsonl
from graspformer_jax.training.optim import (
    learning_rate_table,
    make_schedule,
    optimizer_at,
    warmup_note,
)
from graspformer_jax.training.rundir import RunDir
from graspformer_jax.training.state import create_train_state
from graspformer_jax.training.step import step_inputs

#: The config keys that set a run's length: the only ones ``extend`` lets a resume change.
LENGTH_KEYS = ("loop.steps", "loop.epochs")
REPO_ROOT = Path(__file__).resolve().parents[2]


class TrainingDiverged(GraspformerError, RuntimeError):
    """A non-finite loss term; the run stopped and kept its last good checkpoint."""

    exit_code = EXIT_DIVERGED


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
    machines: list = dataclasses.field(default_factory=list)  # environment.distinct_machines


@dataclasses.dataclass(frozen=True)
class TrainHooks:
    """Explicit hooks into the step loop (tests use them to poison a batch or to stop a run
    where they can kill it). ``edit_batch(step, batch) -> batch`` sees the host batch of step
    ``step`` (1-based) before it is trained on; ``after_step(step)`` runs once the step is
    logged, validated and checkpointed."""

    edit_batch: Callable[[int, dict], dict] | None = None
    after_step: Callable[[int], None] | None = None


# ----------------------------------------------------------------------------- data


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


def prepare_data(cfg: TrainConfig, workdir: Path, log: Callable[[str], None]) -> Path:
    """The directory holding the ``train/`` (and, unless the run has no validation, ``val/``)
    shard sets, prepared on first use."""
    data = cfg.data
    if data.shards is not None:
        root = Path(data.shards).expanduser()
        if not (root / "train").is_dir():
            raise ShardError(f"{root}: expected the shard set {root / 'train'} (from data_prep); "
                             "it is missing")
        return root
    src, out = resolve_source(data.source), RunDir(workdir).data
    t0 = time.perf_counter()
    report = prepare_folder(  # Cornell, VMRD or Jacquard, by the folder's layout
        src, out, size=data.image_size, rotations=data.rotations,
        val_fraction=data.val_fraction, seed=data.split_seed, split=data.split,
        fold=data.fold, folds=data.folds, val_rotations=data.val_rotations,
        object_map=data.object_map, progress=False)
    if not all((s or {}).get("up_to_date") for s in report["splits"].values()):
        log(format_report(report))
    else:
        log(f"data: {out} up to date ({report['train_images']} train / "
            f"{report['val_images']} val images, {time.perf_counter() - t0:.1f} s)")
    return out


def validation_dir(cfg: TrainConfig, data_dir: Path, log: Callable[[str], None]) -> Path | None:
    """``data_dir/val`` when it holds samples; None (said) for a run without validation
    (``data.val_fraction=0``). DataError when validation was asked for and there is none."""
    val = data_dir / "val"
    n = ShardSet(val, verify=False).num_samples if (val / MANIFEST).is_file() else 0
    if n:
        return val
    if cfg.data.val_fraction == 0 and cfg.data.fold is None:
        log("validation: none (data.val_fraction=0): training on every image; the run's result "
            "is its final parameters")
        return None
    why = "has 0 samples" if val.is_dir() else "is missing"
    raise DataError(f"{val}: the validation split {why} (every validation image may have been "
                    "skipped: see the data preparation report); fix the labels, or train without "
                    "validation with --set data.val_fraction=0", "no_validation_images")


def fit_image_size(cfg: TrainConfig, data_dir: Path,
                   log: Callable[[str], None]) -> TrainConfig:
    """``cfg`` with ``data.image_size`` taken from the shard sets in ``data_dir`` (their
    manifests record it), said in one line when it differs from the config's; ConfigError
    when the train and val sets disagree."""
    sizes = {split: ShardSet(data_dir / split, verify=False).image_size
             for split in ("train", "val") if (data_dir / split / MANIFEST).is_file()}
    if sizes.get("val", sizes["train"]) != sizes["train"]:
        raise ConfigError(f"{data_dir}: train images are {sizes['train']} px, val images "
                          f"{sizes['val']} px; prepare both at one --size")
    size = sizes["train"]
    if size != cfg.data.image_size:
        log(f"data: the shards in {data_dir} hold {size} px images: training at {size} px "
            f"(data.image_size was {cfg.data.image_size}; config.json records {size})")
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, image_size=size))
    return cfg


def resume_view(saved: TrainConfig, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` as setup will fit it to the data ``saved`` was fitted to (for the resume
    check): an unset ``model.n_classes`` and, over shards, ``data.image_size`` take the
    saved values."""
    cfg = categories.resume_view(saved, cfg)
    if cfg.data.shards is None or cfg.data.shards != saved.data.shards:
        return cfg
    return dataclasses.replace(cfg, data=dataclasses.replace(
        cfg.data, image_size=saved.data.image_size))


def lead_first(barrier: str, lead: Callable[[], Any], others: Callable[[], Any]) -> Any:
    """``lead()`` on process 0 while the others wait at ``barrier``, then ``others()`` on them."""
    result = lead() if jax.process_index() == 0 else None
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(barrier)
    return result if jax.process_index() == 0 else others()


def shared_data(cfg: TrainConfig, workdir: Path, log: Callable[[str], None]) -> Path:
    """:func:`prepare_data` on process 0 while the others wait, then its directory for all."""
    return lead_first("graspformer_prepare_data", lambda: prepare_data(cfg, workdir, log),
                      lambda: (prepare_data(cfg, workdir, log) if cfg.data.shards
                               else RunDir(workdir).data))


def shared_extra(cfg: TrainConfig, workdir: Path, log: Callable[[str], None]) -> list[Path]:
    """``data.extra_train``'s training shard sets (``extra_data.prepare_extra``): prepared by
    process 0 while the others wait, then only checked by them."""
    prepare = lambda: prepare_extra(cfg, workdir, log)  # noqa: E731
    return lead_first("graspformer_prepare_extra", prepare, prepare)


def check_batch_layout(cfg: TrainConfig, mesh) -> None:
    """The global batch must split evenly over the devices, and so must each micro-batch."""
    devices, k, batch = mesh.devices.size, cfg.loop.microbatches, cfg.data.batch_size
    if batch % (devices * k):
        raise ConfigError(
            f"data.batch_size={batch} must be divisible by the {devices} device(s) times "
            f"loop.microbatches={k} (data parallel over {jax.process_count()} process(es)); "
            f"set data.batch_size to a multiple of {devices * k}")


def make_iterators(cfg: TrainConfig, data_dir: Path, process_index: int = 0,
                   process_count: int = 1, extra: list[Path] = (),
                   val_dir: Path | None = None):
    """Train iterator (this process's share: ``batch_size / process_count`` rows; ``extra``
    training shard sets mixed in) and the whole validation split ``val_dir`` (every process
    evaluates all of it; None without validation)."""
    train_source = MixedShardSet([data_dir / "train", *extra]) if extra else data_dir / "train"
    negatives = cfg.objective.uses_negatives
    train_it = ShardIterator(
        train_source, cfg.data.batch_size // process_count, shuffle=True,
        seed=cfg.loop.seed, drop_remainder=True, process_index=process_index,
        process_count=process_count, prefetch=cfg.data.prefetch, augment=cfg.data.augment,
        include_negatives=negatives)
    val_it = None if val_dir is None else ShardIterator(
        val_dir, cfg.data.eval_batch_size, shuffle=False, drop_remainder=False, prefetch=0,
        augment=None, include_negatives=negatives)
    return train_it, val_it


def make_evaluator(model, cfg: TrainConfig, val_it) -> Callable[[Any], dict]:
    """evaluate(params) -> {"accuracy", "top_k_accuracy", "n_images"[, "mapg", "ap/<name>"]}
    over the whole val split (``evaluation.validation``: mAPg when the data has categories)."""
    eval_step = programs.eval_step(model)
    loop = cfg.loop
    validation = val_lib.Validation(val_it.shards.dir, cfg.model.n_classes, k=loop.eval_top_k)
    keep, decay = validation.decoding()

    def evaluate(params) -> dict:
        images = []
        for position in range(val_it.steps_per_epoch):
            batch = val_it.batch_at(0, position)
            outputs = eval_step(params, batch["image"])
            rows = decode_grasps(outputs, cfg.model, score_threshold=loop.eval_score_threshold,
                                 top_k=loop.eval_candidates, nms_iou=loop.eval_nms_iou,
                                 max_grasps=keep, rank_decay=decay)
            images.extend(val_lib.image_rows(batch, rows))
        return validation.metrics(*(list(column) for column in zip(*images, strict=True)))

    evaluate.mapg_text = validation.mapg_text
    return evaluate


# ----------------------------------------------------------------------------- helpers


def total_steps_of(cfg: TrainConfig, steps_per_epoch: int) -> int:
    if cfg.loop.steps is not None:
        return int(cfg.loop.steps)
    if cfg.loop.epochs is None:
        raise ConfigError("set loop.epochs or loop.steps")
    return int(cfg.loop.epochs) * steps_per_epoch


def _due(step: int, every: int, steps_per_epoch: int, total: int) -> bool:
    interval = every if every > 0 else steps_per_epoch
    return step % interval == 0 or step == total


def check_resume_config(saved: TrainConfig, cfg: TrainConfig, where: Path,
                        extend: bool = False) -> None:
    """A resumed run must keep its saved config; ``extend`` lets only its length change."""
    diff = [k for k in config_lib.config_diff(saved, cfg) if not (extend and k in LENGTH_KEYS)]
    if not diff:
        return
    if all(k in LENGTH_KEYS for k in diff):
        raise ConfigError(
            f"{where}: --resume with another run length ({', '.join(diff)}) than the saved "
            f"run's (loop.steps={saved.loop.steps}, loop.epochs={saved.loop.epochs}); to train "
            "it for longer add --extend (python -m experiments.train --workdir "
            f"{where.parent} --resume --extend --set loop.steps=N)")
    raise ConfigError(
        f"{where}: --resume with a config that differs from the run's saved config at "
        f"{', '.join(diff)}; resume with the same recipe and --set values (or none: the "
        "saved config is used), or start a new --workdir")


def check_extension(cfg: TrainConfig, meta: dict | None, total: int, steps_per_epoch: int,
                    say: Callable[[str], None]) -> None:
    """An extended run (``--extend``) must end after its checkpoint's step; says how the
    learning-rate schedule goes on: a cosine is re-planned over the new total (the rate at the
    resumed step jumps to the longer schedule's), step and constant schedules depend on the
    step alone and continue."""
    if meta is None:
        return
    start, planned = int(meta["step"]), int(meta.get("total_steps") or total)
    if total <= start:
        raise ConfigError(f"--extend: the run is at step {start} and would end at step {total}; "
                          f"set loop.steps above {start} (or loop.epochs to more epochs)")
    if total == planned:
        return
    old, new = (float(make_schedule(cfg.optim, steps_per_epoch=steps_per_epoch,
                                    total_steps=n)(start)) for n in (planned, total))
    how = (f"re-planned over {total} steps: the learning rate at step {start} goes from "
           f"{old:.3g} to {new:.3g}" if cfg.optim.schedule == "cosine"
           else f"a function of the step alone, continues ({new:.3g} at step {start})")
    say(f"extend: {planned} -> {total} steps; the {cfg.optim.schedule} schedule is {how}")


def final_losses(records: list[dict], window: int) -> dict:
    """Mean of each train metric over the last ``window`` logged steps."""
    train = [r for r in records if r.get("kind") == "train"]
    if not train:
        return {}
    last = train[-1]["step"]
    tail = [r for r in train if r["step"] > last - max(window, 1)]
    keys = [k for k in tail[-1] if k not in ("kind", "step", "time")]
    return {k: sum(float(r[k]) for r in tail) / len(tail) for k in keys}


def _is_imported_encoder(path: Path) -> bool:
    """True for an ``experiments.import_swin`` directory or its ``.npz`` (an encoder only)."""
    return path.suffix == ".npz" or (path / import_weights.ENCODER_FILE).is_file()


def _encoder_params_of(init_from: str) -> tuple[dict, str]:
    """``(encoder tree, what it is)`` of ``init_from``: an ``experiments.import_swin`` directory
    or its ``.npz``, or a training workdir / ``checkpoints/`` / step folder, whose final (latest)
    parameters' encoder is taken (pretraining on one dataset, fine-tuning on another)."""
    path = Path(init_from)
    if _is_imported_encoder(path):
        return import_weights.load_encoder_params(path), "imported weights"
    try:
        found = open_for_inference(path, which="latest")
    except CheckpointError as err:
        raise import_weights.WeightImportError(
            f"{path}: no imported encoder here ({import_weights.ENCODER_FILE}; run python -m "
            "experiments.import_swin --src CKPT --config NAME --out DIR) and no training "
            f"run's checkpoint either ({err})") from err
    encoder = jax.tree.map(np.asarray, found.params["encoder"])
    return encoder, f"the {found.origin['params']} parameters of step {found.origin['step']}"


def _init_params_from(init_from: str, params: Any, log: Callable[[str], None], *,
                      scope: str = "encoder") -> Any:
    """``params`` with the encoder subtree of ``init_from`` (:func:`_encoder_params_of`), or
    (``scope="all"``) all of its final parameters (:func:`_all_params_of`)."""
    if scope == "all":
        return _all_params_of(init_from, params, log)
    encoder, what = _encoder_params_of(init_from)
    try:
        merged = import_weights.merge_encoder_params(params, encoder)
    except import_weights.WeightImportError as err:
        raise import_weights.WeightImportError(f"{init_from}: {err}") from err
    log(f"init: {len(jax.tree.leaves(encoder))} encoder arrays from {init_from} ({what})")
    return merged


def _all_params_of(init_from: str, params: Any, log: Callable[[str], None]) -> Any:
    """The final (latest) parameters of the training run ``init_from``, in the dtypes of
    ``params``, whose every array they must match by path and shape."""
    path = Path(init_from)
    if _is_imported_encoder(path):
        raise ConfigError(f"{path}: imported weights hold an encoder only; init_scope=all needs "
                          "a training workdir of the same model (or init_scope=encoder)")
    try:
        found = open_for_inference(path, which="latest")
        check_params_match(found.params, params, f"{path} (init_scope=all)")
    except CheckpointError as err:
        raise CheckpointError(f"init_scope=all: {err}") from err
    loaded = jax.tree.map(lambda new, old: jnp.asarray(new, dtype=old.dtype),
                          found.params, params)
    log(f"init: all {len(jax.tree.leaves(loaded))} arrays from {init_from} (the "
        f"{found.origin['params']} parameters of step {found.origin['step']})")
    return loaded


@jax.jit
def _all_finite(tree) -> jax.Array:
    leaves = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(leaves).all() if leaves else jnp.asarray(True)


class _NullLogger:
    """Stands in for MetricLogger on processes other than 0 (they write no logs)."""

    path = None

    def write(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


# ----------------------------------------------------------------------------- setup


@dataclasses.dataclass
class Run:
    """A set-up run: what ``run_steps`` advances and ``finish`` reports."""

    cfg: TrainConfig
    files: RunDir
    say: Callable[[str], None]
    hooks: TrainHooks
    train_it: ShardIterator
    val_it: ShardIterator | None  # None: a run without validation
    total: int
    train_step: Callable
    learning_rates: np.ndarray  # float32 (total,): the learning rate of each step (0-based)
    to_device: Callable[[dict], Any]
    step_key: Any
    evaluate: Callable[[Any], dict] | None
    checkpointer: Checkpointer
    logger: Any
    progress: ProgressLine
    state: Any
    step: int
    saved_step: int | None
    train_data: dict  # shards.source_record of the training sets (saved in every checkpoint)
    best_acc: float | None = None
    best_step: int | None = None
    last_acc: float | None = None
    sums: dict = dataclasses.field(default_factory=dict)
    count: int = 0
    t_start: float = dataclasses.field(default_factory=time.perf_counter)

    @property
    def steps_per_epoch(self) -> int:
        return self.train_it.steps_per_epoch

    def last_good(self) -> str:
        if self.saved_step is None:
            return "no checkpoint was written"
        return f"the last good checkpoint is {self.checkpointer.step_dir(self.saved_step)}"

    def close(self) -> None:
        """Stop the prefetch thread, close the logs, finish pending checkpoint writes."""
        self.train_it.close()
        self.logger.close()
        try:
            self.checkpointer.wait()
        finally:
            self.checkpointer.close()


def _has_checkpoints(files: RunDir) -> bool:
    """Whether the run directory holds a checkpoint step folder (not a cut save's leftover)."""
    return files.checkpoints.is_dir() and any(p.is_dir() and p.name.isdigit()
                                              for p in files.checkpoints.iterdir())


def _open_run_dir(cfg: TrainConfig, workdir, resume: bool, extend: bool = False) -> RunDir:
    """The run directory, created; ``config.json`` written (checked against on resume) and an
    old ``result.json`` removed (process 0; with ``extend`` only once the extension is checked,
    see ``setup``)."""
    files = RunDir(Path(workdir).absolute())
    files.root.mkdir(parents=True, exist_ok=True)
    if resume and files.config.exists():
        saved = config_lib.load_config(files.config)
        check_resume_config(saved, resume_view(saved, cfg), files.config, extend)
    if jax.process_index() == 0 and not extend:
        config_lib.save_config(cfg, files.config)
        files.result.unlink(missing_ok=True)
    if jax.process_index() == 0:
        environment.record_start(files.machines, resumed=resume)
    return files


def _starting_state(cfg, checkpointer, train_it, init, init_key, resume,
                    say) -> tuple[Any, dict | None]:
    """``(state, meta)``: the latest checkpoint's (``resume``; the iterator moves to its
    position) or a fresh state with ``cfg.init_from``'s encoder (meta None), in the mesh layout.
    ``init``: the run's ``programs.InitProgram``. Refuses to start afresh over an earlier
    run's checkpoints."""
    latest = checkpointer.latest_step() if resume else None
    if latest is not None:
        state, it_state, meta = checkpointer.restore(latest, init.abstract)
        if it_state.get("process_count") == train_it.process_count:
            # The stored iterator state is process 0's; all processes step in lockstep, so
            # (epoch, position) hold for each, with its own process index.
            it_state = {**it_state, "process_index": train_it.process_index}
        train_it.set_state(it_state)
        say(f"resume: step {meta['step']} from {checkpointer.step_dir(latest)} "
            f"(epoch {it_state['epoch']}, batch {it_state['position']})")
        return state, meta
    if resume:
        say(f"resume: no checkpoint in {checkpointer.directory}, starting from scratch")
    if checkpointer.all_steps():
        raise CheckpointError(
            f"{checkpointer.directory.parent}: holds checkpoints (steps "
            f"{checkpointer.all_steps()}) of an earlier run; pass --resume to continue it or "
            "choose a new --workdir")
    state = init.jitted(init_key)
    if cfg.init_from:
        params = _init_params_from(cfg.init_from, state.params, say, scope=cfg.init_scope)
        state = state.replace(params=jax.device_put(params, init.shardings.params))
    return state, None


def setup(cfg: TrainConfig, workdir: str | Path, *, resume: bool = False, extend: bool = False,
          log: Callable[[str], None] | None = None, hooks: TrainHooks | None = None) -> Run:
    """Everything a run needs before its first step: the run directory, the mesh, the data,
    the model and optimiser, the (fresh or restored) state, the jitted step and the logs.
    ``extend`` (with ``resume``): the run may be longer than its checkpoint's plan."""
    lead = jax.process_index() == 0

    def say(text: str) -> None:
        if lead:
            (log or (lambda t: print(t, flush=True)))(text)

    t_start = time.perf_counter()
    cfg, pretrain_cfg = pretraining.planned(cfg, workdir)
    files = _open_run_dir(cfg, workdir, resume, extend)
    if pretrain_cfg is not None and not _has_checkpoints(files):  # a fresh start needs it
        pretraining.ensure_pretrained(pretrain_cfg, files.pretrain, say)
    mesh = sharding.make_mesh(cfg.loop.fsdp)
    check_batch_layout(cfg, mesh)
    data_dir = shared_data(cfg, files.root, say)
    cfg = fit_image_size(cfg, data_dir, say)  # the image size of the shards
    cfg = categories.fit_model_to_data(cfg, data_dir, say)  # n_classes from the manifest
    if lead and not extend:
        config_lib.save_config(cfg, files.config)
    extra = shared_extra(cfg, files.root, say)
    train_it, val_it = make_iterators(cfg, data_dir, jax.process_index(), jax.process_count(),
                                      extra, validation_dir(cfg, data_dir, say))
    total = total_steps_of(cfg, train_it.steps_per_epoch)
    if warmup_note(cfg.optim, total):
        say(warmup_note(cfg.optim, total))
    model = GraspDetector(cfg.model)
    optimizer = optimizer_at(cfg.optim, fused_norm=sharding.params_replicated(mesh))
    init_key, step_key = jax.random.split(jax.random.key(cfg.loop.seed))

    def init_state(key):
        return create_train_state(model, optimizer(0.0), key, cfg.data.image_size)

    program = programs.program_key(cfg, mesh)
    init = programs.init_state(program, init_state, init_key, mesh)
    checkpointer = Checkpointer(files.checkpoints, keep_last=cfg.loop.keep_last,
                                keep_best=cfg.loop.keep_best,
                                async_save=cfg.loop.async_checkpoints)
    state, meta = _starting_state(cfg, checkpointer, train_it, init, init_key, resume, say)
    if extend:  # the config is written only now: a refused extension leaves the run as it was
        check_extension(cfg, meta, total, train_it.steps_per_epoch, say)
        if lead:
            config_lib.save_config(cfg, files.config)
            files.result.unlink(missing_ok=True)
    start = 0 if meta is None else int(meta["step"])
    say(f"model: {count_params(state.params):,} parameters; data: {train_it.shards.num_samples} "
        f"train / {n_val_samples(val_it)} val samples, {train_it.steps_per_epoch} "
        f"steps/epoch, {total} steps; mesh {dict(mesh.shape)} over {jax.process_count()} "
        f"process(es), {cfg.model.dtype} compute, {cfg.loop.microbatches} micro-batch(es)")
    logger = (MetricLogger(files.root, tensorboard=cfg.loop.tensorboard,
                           resume_step=None if meta is None else start, log=say)
              if lead else _NullLogger())
    meta = meta or {}
    return Run(
        cfg=cfg, files=files, say=say, hooks=hooks or TrainHooks(), train_it=train_it,
        val_it=val_it, total=total,
        train_step=programs.train_step(program, model, optimizer, cfg, mesh, init.shardings),
        learning_rates=learning_rate_table(cfg.optim, steps_per_epoch=train_it.steps_per_epoch,
                                           total_steps=total),
        to_device=lambda batch: sharding.global_batch_from_process_local(step_inputs(batch),
                                                                         mesh),
        step_key=step_key, evaluate=None if val_it is None else make_evaluator(model, cfg, val_it),
        checkpointer=checkpointer, logger=logger,
        progress=ProgressLine(total, start_step=start), state=state, step=start,
        saved_step=None if not meta else start,
        train_data=source_record(getattr(train_it.shards, "parts", [train_it.shards])),
        best_acc=meta.get("best_val_accuracy"),
        best_step=meta.get("best_step"), last_acc=meta.get("val_accuracy"), t_start=t_start)


# ----------------------------------------------------------------------------- steps


def train_one_step(run: Run) -> dict[str, float]:
    """Advance ``run`` by one optimiser step; returns its metrics (host floats). Raises
    TrainingDiverged on a non-finite loss term."""
    batch = next(run.train_it)
    if run.hooks.edit_batch is not None:
        batch = run.hooks.edit_batch(run.step + 1, batch)
    key = jax.random.fold_in(run.step_key, run.step)
    run.state, metrics = run.train_step(run.state, run.to_device(batch), key,
                                        run.learning_rates[run.step])
    run.step += 1
    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        terms = ", ".join(f"{k}={values[k]}" for k in bad)
        cause = likely_cause(bad, batch, run.cfg.model.n_classes, run.cfg.optim)
        raise TrainingDiverged(
            f"non-finite loss at step {run.step} (epoch {(run.step - 1) // run.steps_per_epoch}"
            f"): {terms}; stopping, {run.last_good()}. Likely cause: {cause}.")
    return values


def log_step(run: Run, values: dict[str, float]) -> None:
    """metrics.jsonl every step; the progress line and TensorBoard (interval means) every
    ``loop.log_every`` steps and at the last."""
    for k, v in values.items():
        run.sums[k] = run.sums.get(k, 0.0) + v
    run.count += 1
    if run.step % run.cfg.loop.log_every and run.step != run.total:
        run.logger.write("train", run.step, values)
        return
    means = {k: v / run.count for k, v in run.sums.items()}
    if jax.process_index() == 0:
        run.progress.print(run.step, (run.step - 1) // run.steps_per_epoch, means,
                           run.count * run.cfg.data.batch_size)
    run.logger.write("train", run.step, values, tensorboard=means)
    run.sums, run.count = {}, 0


def validate(run: Run) -> float:
    """Validation accuracy of the current parameters (logged; tracks the best)."""
    t0 = time.perf_counter()
    val = run.evaluate(ema_params(run.state))  # the raw params when no EMA is kept
    acc = run.last_acc = val["accuracy"]
    if run.best_acc is None or acc >= run.best_acc:  # ties: the later step (as orbax BestN)
        run.best_acc, run.best_step = acc, run.step
    record = {**val, "best_accuracy": run.best_acc}
    run.logger.write("val", run.step, record, tensorboard=record)
    run.say(f"val step {run.step}: accuracy {acc:.3f} (top-{run.cfg.loop.eval_top_k} "
            f"{val['top_k_accuracy']:.3f}, {val['n_images']} images, "
            f"{time.perf_counter() - t0:.1f} s){run.evaluate.mapg_text(val)}; best "
            f"{run.best_acc:.3f} at step {run.best_step}")
    return acc


def save_checkpoint(run: Run, acc: float | None) -> None:
    """A checkpoint of the current state (refused when a parameter is not finite)."""
    if not bool(_all_finite(run.state.params)):
        raise TrainingDiverged(
            f"non-finite parameters after step {run.step} (the loss was finite); not saving, "
            f"{run.last_good()}. Lower optim.lr or set optim.clip_norm.")
    meta = {"config": config_lib.to_dict(run.cfg), "epoch": run.step / run.steps_per_epoch,
            "val_accuracy": acc, "best_val_accuracy": run.best_acc, "best_step": run.best_step,
            "total_steps": run.total, "train_data": run.train_data}
    run.checkpointer.save(run.step, run.state, iterator_state=run.train_it.get_state(),
                          meta=meta, val_accuracy=acc)
    run.saved_step = run.step


def run_steps(run: Run) -> None:
    """Train until ``loop.steps`` (or ``epochs``), validating and checkpointing when due."""
    loop = run.cfg.loop
    while run.step < run.total:
        log_step(run, train_one_step(run))
        t_side = time.perf_counter()
        acc = None
        if run.evaluate is not None and _due(run.step, loop.eval_every, run.steps_per_epoch,
                                             run.total):
            acc = validate(run)
        if _due(run.step, loop.checkpoint_every, run.steps_per_epoch, run.total):
            save_checkpoint(run, acc)
        run.progress.pause(time.perf_counter() - t_side)
        if run.hooks.after_step is not None:
            run.hooks.after_step(run.step)
    run.checkpointer.wait()


# ----------------------------------------------------------------------------- finish


def finish(run: Run) -> TrainResult:
    """The run's curves, ``result.json`` and summary line (process 0 writes and prints)."""
    lead = jax.process_index() == 0
    best_ckpt = None if run.best_step is None else run.checkpointer.step_dir(run.best_step)
    curves = None
    if lead:
        try:
            weights = {t: run.cfg.objective.weight(t) for t in config_lib.LOSS_TERMS}
            curves = str(plot_run(run.logger.path, run.files.curves, weights=weights,
                                  title=f"{run.cfg.recipe}: {run.files.root.name}"))
        except ValueError as err:  # no points to plot
            run.say(f"curves: not written ({err})")
    result = TrainResult(
        workdir=str(run.files.root), steps=run.step, epochs=run.step / run.steps_per_epoch,
        val_accuracy=run.last_acc, best_val_accuracy=run.best_acc, best_step=run.best_step,
        checkpoint=str(run.checkpointer.step_dir(run.step)),
        best_checkpoint=str(best_ckpt) if best_ckpt is not None and best_ckpt.exists() else None,
        # processes other than 0 keep no metrics file: their final_losses stay empty
        final_losses=(final_losses(read_jsonl(run.logger.path), run.cfg.loop.log_every)
                      if lead else {}),
        seconds=round(time.perf_counter() - run.t_start, 2), curves=curves,
        machines=environment.machines_of(run.files.machines) if lead else [])
    if lead:
        atomic_write_text(run.files.result, json.dumps(dataclasses.asdict(result), indent=2))
    run.say(summary_line(result, n_val_samples(run.val_it)))
    return result


def summary_line(result: TrainResult, n_val_images: int) -> str:
    """``done: 288 steps (8.0 epochs) in 2:06; val accuracy 0.750 (top-1, 4 images; best 0.750
    at step 72); checkpoint <path>``: the final accuracy leads (the best is optimistic)."""
    acc = "n/a" if result.val_accuracy is None else f"{result.val_accuracy:.3f}"
    best = ("n/a" if result.best_val_accuracy is None
            else f"{result.best_val_accuracy:.3f} at step {result.best_step}")
    val = (f"val accuracy {acc} (top-1, {n_val_images} images; best {best})" if n_val_images
           else "no validation")
    return (f"done: {result.steps} steps ({result.epochs:.1f} epochs) in "
            f"{format_duration(result.seconds)}; {val}; checkpoint {result.checkpoint}")


def n_val_samples(val_it: ShardIterator | None) -> int:
    return 0 if val_it is None else val_it.shards.num_samples


def train(cfg: TrainConfig, workdir: str | Path, *, resume: bool = False, extend: bool = False,
          log: Callable[[str], None] | None = None,
          hooks: TrainHooks | None = None) -> TrainResult:
    """Train ``cfg`` in ``workdir`` (created); ``resume`` continues from its latest checkpoint,
    ``extend`` also lets it run longer than planned (:func:`check_extension`).

    Raises TrainingDiverged on a non-finite loss (the last good checkpoint stays).
    """
    run = setup(cfg, workdir, resume=resume, extend=extend, log=log, hooks=hooks)
    try:
        run_steps(run)
    finally:
        run.close()
    return finish(run)
