"""Training metrics: JSON lines, TensorBoard event files and a periodic progress line.

* ``<workdir>/metrics.jsonl``: one JSON object per record, ``{"kind": "train"|"val", "step": int,
  "time": unix seconds, <metric>: float, ...}``, flushed at every record so that a killed run
  keeps what it logged. On resume, records after the restored step are dropped (atomic rewrite)
  so that the file reads like one uninterrupted run.
* ``<workdir>/tensorboard/``: event files written with tensorboardX (a small, maintained writer
  of the TensorBoard format with no TensorFlow dependency; ``purge_step`` on resume makes
  TensorBoard hide the events a killed run wrote after its last checkpoint). Without
  tensorboardX the run says so once and writes the JSON lines only. Viewing the events needs
  TensorBoard itself: ``pip install -e '.[tensorboard]'``.
* The progress line (stdout): step, the weighted total loss, the unweighted terms, images/s
  over the last interval, elapsed, ETA.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

from graspformer_jax.configs import LOSS_TERMS
from graspformer_jax.progress import format_duration
from graspformer_jax.training.rundir import RunDir

#: What the progress line, the curves and the sweep tables show: the weighted total, then the
#: unweighted terms.
TRAIN_TERMS = ("loss", *LOSS_TERMS)


def read_jsonl(path: str | Path) -> list[dict]:
    """All records of a metrics file (a torn last line from a killed writer is skipped)."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as err:
            if number == len(lines):
                break  # the writer was killed mid-line
            raise ValueError(f"{path}:{number}: not a JSON line: {err}") from err
    return records


def truncate_jsonl(path: str | Path, last_step: int) -> int:
    """Keep only records with ``step <= last_step`` (atomic rewrite); returns how many left."""
    path = Path(path)
    records = read_jsonl(path)
    kept = [r for r in records if int(r.get("step", 0)) <= last_step]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        for record in kept:
            f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(kept)


def history(records: list[dict], kind: str, keys: tuple[str, ...] | None = None) -> dict:
    """``{metric: [(step, value), ...]}`` of the records of one kind (non-numeric skipped)."""
    out: dict[str, list] = {}
    for r in records:
        if r.get("kind") != kind:
            continue
        for k, v in r.items():
            if k in ("kind", "step", "time") or (keys is not None and k not in keys):
                continue
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out.setdefault(k, []).append((int(r["step"]), float(v)))
    return out


def _plain(value: Any) -> Any:
    """Python float for numeric scalars (NumPy / JAX included), the value otherwise."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)) or hasattr(value, "dtype"):
        return float(value)
    return value


def final_losses(records: list[dict], window: int) -> dict:
    """Mean of each train metric over the last ``window`` logged steps."""
    train = [r for r in records if r.get("kind") == "train"]
    if not train:
        return {}
    last = train[-1]["step"]
    tail = [r for r in train if r["step"] > last - max(window, 1)]
    keys = [k for k in tail[-1] if k not in ("kind", "step", "time")]
    return {k: sum(float(r[k]) for r in tail) / len(tail) for k in keys}


class NullLogger:
    """Stands in for MetricLogger on processes other than 0 (they write no logs)."""

    path = None

    def write(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def summary_line(result, n_val_images: int) -> str:
    """``done: 288 steps (8.0 epochs) in 2:06; val accuracy 0.750 (top-1, 4 images; best 0.750
    at step 72); checkpoint <path>`` of a ``loop.TrainResult``: the final accuracy leads (the
    best is optimistic)."""
    acc = "n/a" if result.val_accuracy is None else f"{result.val_accuracy:.3f}"
    best = ("n/a" if result.best_val_accuracy is None
            else f"{result.best_val_accuracy:.3f} at step {result.best_step}")
    val = (f"val accuracy {acc} (top-1, {n_val_images} images; best {best})" if n_val_images
           else "no validation")
    return (f"done: {result.steps} steps ({result.epochs:.1f} epochs) in "
            f"{format_duration(result.seconds)}; {val}; checkpoint {result.checkpoint}")


def n_val_samples(val_it) -> int:
    """The samples of a validation iterator (0 for None: a run without validation)."""
    return 0 if val_it is None else val_it.shards.num_samples


class MetricLogger:
    """JSONL + TensorBoard sink for a run's scalars.

    ``resume_step``: when resuming, records after this step are dropped first. ``log`` gets
    the one line saying that event files are off because tensorboardX is missing.
    """

    def __init__(self, workdir: str | Path, *, tensorboard: bool = True,
                 resume_step: int | None = None, log: Callable[[str], None] = print):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.path = RunDir(self.workdir).metrics
        if resume_step is not None and self.path.exists():
            truncate_jsonl(self.path, resume_step)
        elif resume_step is None and self.path.exists():
            self.path.unlink()  # a fresh run starts a fresh file
        self._file = open(self.path, "a")  # noqa: SIM115  (closed in close())
        self._tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                log("tensorboard: no event files (tensorboardX is not installed: pip install "
                    "tensorboardX); metrics.jsonl and curves.png are written as usual")
                return
            self._tb = SummaryWriter(
                str(RunDir(self.workdir).tensorboard),
                purge_step=None if resume_step is None else resume_step + 1,
            )

    def write(self, kind: str, step: int, values: Mapping[str, Any],
              tensorboard: Mapping[str, Any] | None = None) -> dict:
        """Append a JSON line ``{kind, step, time, **values}``; ``tensorboard`` (e.g. interval
        means) also goes to the event files as ``<kind>/<name>``."""
        record = {"kind": kind, "step": int(step), "time": round(time.time(), 3)}
        record.update({k: _plain(v) for k, v in values.items()})
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None and tensorboard:
            for k, v in tensorboard.items():
                v = _plain(v)
                if isinstance(v, float):
                    self._tb.add_scalar(f"{kind}/{k}", v, int(step))
            self._tb.flush()
        return record

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> MetricLogger:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class ProgressLine:
    """Formats and prints the periodic training line, e.g.

    ``step 120/600 (20%) ep 2 | loss(weighted) 1.2340 | terms(unweighted) box 0.8120 angle
    2.1010 class 0.0000 conf 0.1200 size 0.3100 | 48.1 img/s | 0:41 elapsed, ETA 2:45``

    ``loss`` is the weighted sum that is optimised; the terms beside it are before their
    weights (``objective.<term>_weight``). Rates are over the last interval; the interval that
    holds the compile is marked.
    """

    def __init__(self, total_steps: int, *, start_step: int = 0, stream: TextIO | None = None,
                 terms: tuple[str, ...] = TRAIN_TERMS):
        self.total_steps = total_steps
        self.terms = terms
        self.stream = stream
        self.start_time = time.perf_counter()
        self._last_time = self.start_time
        self._last_step = start_step
        self._start_step = start_step
        self._steady_time = 0.0
        self._steady_steps = 0
        self._first = True

    def pause(self, seconds: float) -> None:
        """Leave ``seconds`` (validation, checkpointing) out of the next interval's rate."""
        self._last_time += seconds

    def line(self, step: int, epoch: int, means: Mapping[str, float], images: int) -> str:
        now = time.perf_counter()
        dt = max(now - self._last_time, 1e-9)
        steps = step - self._last_step
        rate = images / dt
        if not self._first:  # ETA from steady-state intervals (not the compile)
            self._steady_time += dt
            self._steady_steps += steps
        per_step = (self._steady_time / self._steady_steps if self._steady_steps
                    else dt / max(steps, 1))
        eta = per_step * (self.total_steps - step) if not self._first else float("nan")
        note = " (incl. compile)" if self._first else ""
        self._first = False
        self._last_time, self._last_step = now, step
        pct = 100.0 * step / max(self.total_steps, 1)
        total = f"loss(weighted) {means['loss']:.4f} | " if "loss" in means else ""
        terms = " ".join(f"{k} {means[k]:.4f}" for k in self.terms if k in means and k != "loss")
        return (f"step {step}/{self.total_steps} ({pct:.0f}%) ep {epoch} | {total}"
                f"terms(unweighted) {terms} | "
                f"{rate:.1f} img/s{note} | {format_duration(now - self.start_time)} elapsed, "
                f"ETA {format_duration(eta)}")

    def print(self, step: int, epoch: int, means: Mapping[str, float], images: int) -> str:
        text = self.line(step, epoch, means, images)
        stream = self.stream or sys.stdout
        stream.write(text + "\n")
        stream.flush()
        return text
