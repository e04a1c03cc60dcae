"""Pretrain, then train: the encoder's pretraining on other data before a run
(``TrainConfig.pretrain``), composed above the training loop.

A run whose config sets ``pretrain.source`` (and no ``init_from``) first trains the pretraining
run of :func:`pretraining_config` in ``<workdir>/pretrain``, then starts from its final encoder
(``init_from=<workdir>/pretrain``; the decoder and head start fresh unless ``init_scope`` is
``"all"``, which takes every parameter): :func:`train`, what ``experiments.train`` and the
sweeps call. One command therefore trains both, and the saved ``config.json`` names the
encoder it started from. A finished pretraining is reused, an interrupted one resumed; one of
other settings is refused.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from graspformer_jax import configs as config_lib
from graspformer_jax.configs import ConfigError, PretrainConfig, TrainConfig
from graspformer_jax.training import loop
from graspformer_jax.training.rundir import RunDir


def pretraining_config(cfg: TrainConfig) -> TrainConfig | None:
    """The pretraining run of ``cfg``: its own config on ``pretrain.source`` (plus
    ``pretrain.extra_train`` with ``pretrain.extra_rotations``), an image-wise split of that
    folder holding out ``pretrain.val_fraction`` for monitoring (whatever the run's own
    ``data.val_fraction``: a final run on every image keeps the same pretraining),
    ``pretrain.steps`` long (None: as long as ``cfg``), with no pretraining, ``init_from`` or
    ``init_scope`` of its own. None when ``cfg`` pretrains nothing (no ``pretrain.source``, or
    an explicit ``init_from``, which wins)."""
    pre = cfg.pretrain
    if pre.source is None or cfg.init_from:
        return None
    data = dataclasses.replace(cfg.data, source=pre.source, shards=None, split="image",
                               val_fraction=pre.val_fraction, fold=None, object_map=None,
                               extra_train=pre.extra_train, extra_rotations=pre.extra_rotations)
    loop = cfg.loop if pre.steps is None else dataclasses.replace(cfg.loop, steps=pre.steps)
    return dataclasses.replace(cfg, data=data, loop=loop, init_from=None, init_scope="encoder",
                               pretrain=PretrainConfig())


def planned(cfg: TrainConfig, workdir: str | Path) -> tuple[TrainConfig, TrainConfig | None]:
    """``(run config, pretraining config)``: ``cfg`` with ``init_from`` set to
    ``<workdir>/pretrain`` and the run to train there, or ``(cfg, None)`` without pretraining.
    Raises ConfigError for ``init_scope="all"`` with nothing to start from."""
    pre = pretraining_config(cfg)
    if pre is None:
        if cfg.init_scope == "all" and not cfg.init_from:
            raise ConfigError("init_scope=all: nothing to start from; set init_from=WORKDIR "
                              "or pretrain.source")
        return cfg, None
    return dataclasses.replace(cfg, init_from=str(RunDir(workdir).pretrain)), pre


def ensure_pretrained(pre: TrainConfig, directory: str | Path,
                      log: Callable[[str], None]) -> Path:
    """Train ``pre`` in ``directory`` unless a finished run of the same config is there
    (reused); an interrupted one is resumed. Returns ``directory``. Raises ConfigError when
    ``directory`` holds a pretraining of other settings."""
    files = RunDir(Path(directory))
    if files.result.exists():
        saved = config_lib.load_config(files.config)
        diff = config_lib.config_diff(saved, loop.resume_view(saved, pre))
        if diff:
            raise ConfigError(f"{files.root}: holds a finished pretraining of other settings "
                              f"({', '.join(diff)}); remove it or choose another --workdir")
        log(f"pretrain: reusing the finished pretraining in {files.root}")
        return files.root
    resume = files.config.exists()
    log(f"pretrain: {'resuming' if resume else 'training'} the encoder on {pre.data.source} "
        f"(+ {', '.join(pre.data.extra_train) or 'nothing'}) in {files.root}")
    loop.train(pre, files.root, resume=resume, log=lambda text: log(f"pretrain {text}"))
    return files.root


def before_run(cfg: TrainConfig, workdir: str | Path,
               log: Callable[[str], None] | None = None) -> TrainConfig:
    """The config to train in ``workdir``: ``cfg`` itself, or, when it pretrains
    (:func:`planned`), ``cfg`` starting from ``<workdir>/pretrain``, trained there first
    (:func:`ensure_pretrained`) unless the run already holds checkpoints (it then resumes
    from them, not from the encoder). ``log`` as ``loop.train``'s (process 0 only)."""
    run_cfg, pre = planned(cfg, workdir)
    files = RunDir(Path(workdir))
    if pre is not None and not files.has_checkpoints():
        ensure_pretrained(pre, files.pretrain, loop.lead_log(log))
    return run_cfg


def train(cfg: TrainConfig, workdir: str | Path, *, resume: bool = False, extend: bool = False,
          log: Callable[[str], None] | None = None,
          hooks: loop.TrainHooks | None = None) -> loop.TrainResult:
    """``loop.train`` of ``cfg`` in ``workdir`` after its pretraining (:func:`before_run`);
    the same arguments and result."""
    return loop.train(before_run(cfg, workdir, log), workdir, resume=resume, extend=extend,
                      log=log, hooks=hooks)
