"""The files of a training run's work directory, named once::

    <workdir>/config.json     the resolved TrainConfig (written first; an export bundle holds one)
    <workdir>/metrics.jsonl   one JSON line per logged train / val record
    <workdir>/tensorboard/    TensorBoard event files
    <workdir>/checkpoints/    orbax checkpoints, one folder per step
    <workdir>/data/           the shards prepared on first use (when data.shards is None)
    <workdir>/data_extra/     the extra training sets (data.extra_train; data/sources.py)
    <workdir>/pretrain/       the encoder's pretraining run, a run directory of its own
                              (when pretrain.source is set; studies/pretrain.py)
    <workdir>/curves.png      loss terms and validation accuracy against the step
    <workdir>/machines.json   the machine and library versions of each start and resume
                              (graspformer_jax/environment.py)
    <workdir>/result.json     what the finished run reports (written last)
    <workdir>/diverged.json   a sweep's record of a run that stopped on a non-finite loss
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
CHECKPOINTS_DIR = "checkpoints"
DATA_DIR = "data"
PRETRAIN_DIR = "pretrain"
CURVES_FILE = "curves.png"
RESULT_FILE = "result.json"
MACHINES_FILE = "machines.json"
DIVERGED_FILE = "diverged.json"


@dataclasses.dataclass(frozen=True)
class RunDir:
    """The paths of one run directory (``RunDir(workdir).config`` is its config.json)."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def metrics(self) -> Path:
        return self.root / METRICS_FILE

    @property
    def tensorboard(self) -> Path:
        return self.root / TENSORBOARD_DIR

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS_DIR

    @property
    def data(self) -> Path:
        return self.root / DATA_DIR

    @property
    def pretrain(self) -> Path:
        return self.root / PRETRAIN_DIR

    @property
    def curves(self) -> Path:
        return self.root / CURVES_FILE

    @property
    def result(self) -> Path:
        return self.root / RESULT_FILE

    @property
    def machines(self) -> Path:
        return self.root / MACHINES_FILE

    def has_checkpoints(self) -> bool:
        """Whether ``checkpoints/`` holds a step folder (not a cut save's leftover)."""
        return self.checkpoints.is_dir() and any(p.is_dir() and p.name.isdigit()
                                                 for p in self.checkpoints.iterdir())
