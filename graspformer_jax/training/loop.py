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

from graspformer_jax import configs as config_lib
from graspformer_jax import environment
from graspformer_jax.compile_cache import enable_compilation_cache  # noqa: F401 (its old home)
from graspformer_jax.configs import ConfigError, LoopConfig, TrainConfig
from graspformer_jax.data.iterator import ShardIterator
from graspformer_jax.data.shards import source_record
from graspformer_jax.errors import EXIT_DIVERGED, GraspformerError
from graspformer_jax.evaluation.validation import parts_text
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.models.detector import GraspDetector, count_params
from graspformer_jax.training import init_from, programs, sharding
from graspformer_jax.training.checkpoints import Checkpointer, CheckpointError
from graspformer_jax.training.curves import plot_run
from graspformer_jax.training.divergence import likely_cause
from graspformer_jax.training.ema import ema_params
from graspformer_jax.training.logging import (
    MetricLogger,
    NullLogger,
    ProgressLine,
    final_losses,
    n_val_samples,
    read_jsonl,
    summary_line,
)
from graspformer_jax.training.optim import learning_rate_table, optimizer_at, warmup_note
from graspformer_jax.training.resume import check_extension, check_resume_config, resume_view
from graspformer_jax.training.run_data import run_data
from graspformer_jax.training.rundir import RunDir
from graspformer_jax.training.state import create_train_state
from graspformer_jax.training.step import step_inputs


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


# ----------------------------------------------------------------------------- helpers


def total_steps_of(loop: LoopConfig, steps_per_epoch: int) -> int:
    """The run's length in steps: ``loop.steps``, else ``loop.epochs`` epochs."""
    if loop.steps is not None:
        return int(loop.steps)
    if loop.epochs is None:
        raise ConfigError("set loop.epochs or loop.steps")
    return int(loop.epochs) * steps_per_epoch


def _due(step: int, every: int, steps_per_epoch: int, total: int) -> bool:
    interval = every if every > 0 else steps_per_epoch
    return step % interval == 0 or step == total


@jax.jit
def _all_finite(tree) -> jax.Array:
    leaves = [jnp.isfinite(x).all() for x in jax.tree.leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.stack(leaves).all() if leaves else jnp.asarray(True)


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


def _starting_state(cfg: TrainConfig, checkpointer, train_it, init, init_key, resumed: bool,
                    say) -> tuple[Any, dict | None]:
    """``(state, meta)``: the latest checkpoint's (``resumed``; the iterator moves to its
    position) or a fresh state with ``cfg.init_from``'s encoder (meta None), in the mesh layout.
    ``init``: the run's ``programs.InitProgram``. Refuses to start afresh over an earlier
    run's checkpoints."""
    latest = checkpointer.latest_step() if resumed else None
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
    if resumed:
        say(f"resume: no checkpoint in {checkpointer.directory}, starting from scratch")
    if checkpointer.all_steps():
        raise CheckpointError(
            f"{checkpointer.directory.parent}: holds checkpoints (steps "
            f"{checkpointer.all_steps()}) of an earlier run; pass --resume to continue it or "
            "choose a new --workdir")
    state = init.jitted(init_key)
    if cfg.init_from:
        params = init_from.params_from(cfg.init_from, state.params, say, scope=cfg.init_scope)
        state = state.replace(params=jax.device_put(params, init.shardings.params))
    return state, None


def lead_log(log: Callable[[str], None] | None) -> Callable[[str], None]:
    """``log`` (default: print, flushed) on process 0; a no-op on the other processes."""
    out = log or (lambda text: print(text, flush=True))
    return out if jax.process_index() == 0 else (lambda text: None)


def setup(cfg: TrainConfig, workdir: str | Path, *, resume: bool = False, extend: bool = False,
          log: Callable[[str], None] | None = None, hooks: TrainHooks | None = None) -> Run:
    """Everything a run needs before its first step: the run directory, the mesh, the data,
    the model and optimiser, the (fresh or restored) state, the jitted step and the logs.
    ``extend`` (with ``resume``): the run may be longer than its checkpoint's plan. A config
    that pretrains (``pretrain.source``) is trained by ``studies.pretrain.train``."""
    say, t_start = lead_log(log), time.perf_counter()
    init_from.check_start(cfg)
    files = _open_run_dir(cfg, workdir, resume, extend)
    mesh = sharding.make_mesh(cfg.loop.fsdp)
    sharding.check_batch_layout(cfg.data.batch_size, cfg.loop.microbatches, mesh)
    cfg, train_it, val_it = run_data(cfg, files, extend, say)
    total = total_steps_of(cfg.loop, train_it.steps_per_epoch)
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
        check_extension(cfg.optim, meta, total, train_it.steps_per_epoch, say)
        if jax.process_index() == 0:
            config_lib.save_config(cfg, files.config)
            files.result.unlink(missing_ok=True)
    start = 0 if meta is None else int(meta["step"])
    say(f"model: {count_params(state.params):,} parameters; data: {train_it.shards.num_samples} "
        f"train / {n_val_samples(val_it)} val samples, {train_it.steps_per_epoch} "
        f"steps/epoch, {total} steps; mesh {dict(mesh.shape)} over {jax.process_count()} "
        f"process(es), {cfg.model.dtype} compute, {cfg.loop.microbatches} micro-batch(es)")
    logger = (MetricLogger(files.root, tensorboard=cfg.loop.tensorboard,
                           resume_step=None if meta is None else start, log=say)
              if jax.process_index() == 0 else NullLogger())
    meta = meta or {}
    return Run(
        cfg=cfg, files=files, say=say, hooks=hooks or TrainHooks(), train_it=train_it,
        val_it=val_it, total=total,
        train_step=programs.train_step(program, model, optimizer, cfg, mesh, init.shardings),
        learning_rates=learning_rate_table(cfg.optim, steps_per_epoch=train_it.steps_per_epoch,
                                           total_steps=total),
        to_device=lambda batch: sharding.global_batch_from_process_local(step_inputs(batch),
                                                                         mesh),
        step_key=step_key,
        evaluate=None if val_it is None else programs.make_evaluator(model, cfg.loop, val_it),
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
    run.say(f"val step {run.step}: accuracy {acc:.3f}{parts_text(val)} (top-"
            f"{run.cfg.loop.eval_top_k} {val['top_k_accuracy']:.3f}, {val['n_images']} images, "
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
