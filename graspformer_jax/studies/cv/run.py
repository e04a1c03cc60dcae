"""Running a cross-validation: every fold trained from scratch with the recipe
(``training.loop.train`` in ``<workdir>/fold<i>/train``, its shards prepared there from the raw
folder with ``data.fold = i``), then scored (:mod:`.score`) and collected (:mod:`.report`).

* ``fold<i>/fold.json``: the fold's result, written last (atomically); a fold that has one is
  not redone. A killed fold resumes from its last checkpoint (or restarts when it had none); a
  fold being run by another live process (``fold<i>/lock``) is left to it.
* A recipe with ``pretrain.source`` pretrains its encoder once, in ``<workdir>/pretrain``
  (:func:`shared_pretraining`), and every fold starts from it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import socket
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax import environment
from graspformer_jax.data.shards import ShardSet
from graspformer_jax.data.sources import MORE_DIR
from graspformer_jax.fileio import atomic_write_text
from graspformer_jax.progress import format_duration
from graspformer_jax.studies import pretrain
from graspformer_jax.studies.cv.plan import (
    FOLD_FILENAME,
    LOCK_FILENAME,
    CVError,
    CVPlan,
    fold_config,
    save_or_check_plan,
)
from graspformer_jax.studies.cv.report import collect
from graspformer_jax.studies.cv.score import add_variants, evaluate_fold, parse_variant
from graspformer_jax.training import loop
from graspformer_jax.training.rundir import (
    CONFIG_FILE,
    MACHINES_FILE,
    PRETRAIN_DIR,
    RESULT_FILE,
)


class LoadMonitor:
    """Samples ``os.getloadavg()[0]`` every ``interval`` seconds in a daemon thread."""

    def __init__(self, interval: float = 30.0):
        self.samples = [os.getloadavg()[0]]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)
        self._thread.start()

    def _run(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> dict:
        self._stop.set()
        self.samples.append(os.getloadavg()[0])
        return {"mean": round(statistics.fmean(self.samples), 2),
                "max": round(max(self.samples), 2), "samples": len(self.samples)}


def cpu_seconds() -> float:
    """User + system CPU seconds of this process so far. On a machine shared with other jobs
    the wall time of a fold says little; its CPU time over the core count estimates the wall
    time it would take on the same machine when quiet."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def acquire_lock(fold_dir: Path) -> bool:
    """Take ``fold_dir/lock`` (O_EXCL); a lock of a dead process on this host is taken over.
    False when a live process holds it."""
    fold_dir.mkdir(parents=True, exist_ok=True)
    path = fold_dir / LOCK_FILENAME
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                owner = {}
            if owner.get("host") == me["host"] and not _pid_alive(int(owner.get("pid", -1))):
                path.unlink(missing_ok=True)  # a killed run's lock
                continue
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return True
    return False


def release_lock(fold_dir: Path) -> None:
    (fold_dir / LOCK_FILENAME).unlink(missing_ok=True)


def fold_status(plan: CVPlan, fold: int, workdir: Path) -> str:
    """``done``, ``running`` (locked by a live process), ``interrupted`` or ``new``."""
    fold_dir = workdir / f"fold{fold}"
    if (fold_dir / FOLD_FILENAME).is_file():
        return "done"
    lock = fold_dir / LOCK_FILENAME
    if lock.exists():
        try:
            owner = json.loads(lock.read_text())
            if owner.get("host") != socket.gethostname() or _pid_alive(int(owner["pid"])):
                return "running"
        except (OSError, json.JSONDecodeError, KeyError, ValueError):
            return "running"
    return "interrupted" if (fold_dir / "train" / CONFIG_FILE).exists() else "new"


def _check_split(data_dir: Path, want, what: str) -> None:
    """``data_dir/val`` must hold exactly the items ``want`` and ``data_dir/train`` none."""
    got = sorted({sid.rsplit("/", 1)[-1] for sid in ShardSet(data_dir / "val").all_source_ids()})
    train = {sid.rsplit("/", 1)[-1] for sid in ShardSet(data_dir / "train").all_source_ids()}
    want = sorted(want)
    if got != want or train & set(want):
        raise CVError(f"{data_dir}: the prepared {what} holds test images {got[:4]}..., "
                      f"the plan {want[:4]}... (or test images in train)")


def check_fold_data(plan: CVPlan, fold: int, data_dir: Path) -> None:
    """The prepared validation shards must hold exactly the planned test images, of every
    source (a guard against the preparation and the plan drawing different folds)."""
    _check_split(data_dir, plan.folds[fold].test_ids, f"fold {fold}")
    for i, more in enumerate(plan.more):
        _check_split(data_dir.parent / MORE_DIR / f"{i}-{more.name}", more.test_ids[fold],
                     f"fold {fold} of {more.name}")


def shared_pretraining(plan: CVPlan, workdir: Path, log: Callable[[str], None]) -> str | None:
    """The folds' pretrained encoder: the recipe's pretraining (``pretrain.source``, from the
    recipe and overrides, never from a fold's data) trained once in ``<workdir>/pretrain``
    and reused by every fold (it sees none of the cross-validated images). None when the
    recipe pretrains nothing. Raises CVError while another process is training it."""
    pre = pretrain.pretraining_config(config_lib.build_config(plan.recipe, plan.overrides))
    if pre is None:
        return None
    directory = workdir / PRETRAIN_DIR
    if not acquire_lock(directory):
        raise CVError(f"{directory}: another live process is training the folds' pretraining; "
                      "run this again once it is done")
    try:
        return str(pretrain.ensure_pretrained(pre, directory, log))
    finally:
        release_lock(directory)


def run_fold(plan: CVPlan, fold: int, workdir: Path, log: Callable[[str], None] = print,
             variants: Sequence[str] = ()) -> dict:
    """Train (or resume) and evaluate one fold; returns its ``fold.json`` record. A finished
    fold is read back, not redone (only ``variants`` it lacks are evaluated and added)."""
    fold_dir = workdir / f"fold{fold}"
    done = fold_dir / FOLD_FILENAME
    if done.is_file():
        record = json.loads(done.read_text())
        if add_variants(record, plan, fold, fold_dir / "train", variants):
            atomic_write_text(done, json.dumps(record, indent=2) + "\n")
            log(f"fold {fold}: variants added: {', '.join(variants)}")
        return record
    if not acquire_lock(fold_dir):
        raise CVError(f"{fold_dir}: another live process is running this fold")
    try:
        train_dir = fold_dir / "train"
        trained_earlier = (train_dir / RESULT_FILE).exists()
        encoder = None if trained_earlier else shared_pretraining(plan, workdir, log)
        cfg = fold_config(plan, fold)
        cfg = cfg if encoder is None else dataclasses.replace(cfg, init_from=encoder)
        resume = (train_dir / CONFIG_FILE).exists()
        monitor, t0, cpu0 = LoadMonitor(), time.perf_counter(), cpu_seconds()
        if trained_earlier:
            log(f"fold {fold}: trained earlier, evaluating")
            trained = json.loads((train_dir / RESULT_FILE).read_text())
        else:
            log(f"fold {fold}: {'resuming' if resume else 'training'} "
                f"({len(plan.folds[fold].test_ids)} test images, objects "
                f"{', '.join(plan.folds[fold].test_objects)})")
            trained = dataclasses.asdict(loop.train(cfg, train_dir, resume=resume,
                                                    log=lambda t: log(f"fold {fold} {t}")))
        check_fold_data(plan, fold, train_dir / "data")
        t1 = time.perf_counter()
        result = evaluate_fold(plan, fold, train_dir, fold_dir / "eval")
        record = {"fold": fold, "test_ids": list(plan.folds[fold].test_ids),
                  "test_objects": list(plan.folds[fold].test_objects),
                  "train_seconds": trained["seconds"], "eval_seconds":
                  round(time.perf_counter() - t1, 2), "wall_seconds":
                  round(time.perf_counter() - t0, 2), "resumed": resume,
                  "load_average": monitor.stop(), "cpu_count": os.cpu_count(),
                  "cpu_seconds": round(cpu_seconds() - cpu0, 1),
                  "machines": environment.machines_of(train_dir / MACHINES_FILE),
                  "train_steps": trained["steps"], "final_losses": trained["final_losses"],
                  "monitor_val_accuracy": trained["val_accuracy"], **result}
        add_variants(record, plan, fold, train_dir, variants)
        atomic_write_text(done, json.dumps(record, indent=2) + "\n")
        log(f"fold {fold}: top-1 {record['accuracy']:.3f}, top-{record['k']} "
            f"{record['top_k_accuracy']:.3f} on {record['n_images']} images (final parameters, "
            f"step {record['evaluated_step']}){_parts_text(record)}; train "
            f"{trained['seconds'] / 60:.1f} min, load {record['load_average']['mean']}")
        return record
    finally:
        release_lock(fold_dir)


def _parts_text(record: dict) -> str:
    """``"; cornell_sample 0.909 (11), cornell_crops 0.925 (160)"`` for a fold of several
    sources, else ``""``."""
    parts = record.get("parts") or {}
    return "".join(f"; {name} {r['accuracy']:.3f} ({r['n_images']})"
                   for name, r in parts.items())


def progress_line(done: int, total: int, elapsed: float, spent: Sequence[float],
                  jobs: int = 1) -> str:
    """``cv: 2/5 folds, 0.06 folds/min, elapsed 33:10, ETA 49:45`` (rate from this run's
    folds; the ETA assumes ``jobs`` folds at a time)."""

    if spent:
        per_fold = statistics.fmean(spent)
        eta = per_fold * -(-(total - done) // max(jobs, 1))
        rate = 60.0 / per_fold * max(jobs, 1)
    else:
        eta, rate = float("nan"), float("nan")
    return (f"cv: {done}/{total} folds, {rate:.2f} folds/min, elapsed "
            f"{format_duration(elapsed)}, ETA {format_duration(eta)}")


def run_cv(plan: CVPlan, workdir: Path, *, folds: Sequence[int] | None = None,
           variants: Sequence[str] = (), log: Callable[[str], None] = print) -> dict:
    """Run the given folds (default: all) one after the other in this process, skipping the
    finished ones (adding the ``variants`` they lack) and those another process is running;
    collect after each fold."""
    for v in variants:
        parse_variant(v)  # bad variants fail before any work
    save_or_check_plan(plan, workdir)
    wanted = list(range(plan.n_folds)) if folds is None else list(folds)
    t0, spent = time.perf_counter(), []
    for f in wanted:
        status = fold_status(plan, f, workdir)
        if status == "running":
            log(f"fold {f}: run by another process, skipped")
            continue
        if status == "done":
            log(f"fold {f}: finished earlier, skipped")
            run_fold(plan, f, workdir, log, variants)  # only adds missing variants
            continue
        t_fold = time.perf_counter()
        run_fold(plan, f, workdir, log, variants)
        spent.append(time.perf_counter() - t_fold)
        summary = collect(plan, workdir)
        log(progress_line(summary["folds_done"], plan.n_folds, time.perf_counter() - t0, spent))
    return collect(plan, workdir)
