"""What a resumed run may change: nothing in its saved config but, with ``--extend``, its
length (``loop.steps`` / ``loop.epochs``); and how an extension continues the learning-rate
schedule.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from graspformer_jax import categories
from graspformer_jax import configs as config_lib
from graspformer_jax.configs import ConfigError, OptimConfig, TrainConfig
from graspformer_jax.training.optim import make_schedule

#: The config keys that set a run's length: the only ones ``extend`` lets a resume change.
LENGTH_KEYS = ("loop.steps", "loop.epochs")


def resume_view(saved: TrainConfig, cfg: TrainConfig) -> TrainConfig:
    """``cfg`` as setup will fit it to the data ``saved`` was fitted to (for the resume
    check): an unset ``model.n_classes`` and, over shards, ``data.image_size`` take the
    saved values."""
    cfg = categories.resume_view(saved, cfg)
    if cfg.data.shards is None or cfg.data.shards != saved.data.shards:
        return cfg
    return dataclasses.replace(cfg, data=dataclasses.replace(
        cfg.data, image_size=saved.data.image_size))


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


def check_extension(optim: OptimConfig, meta: dict | None, total: int, steps_per_epoch: int,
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
    old, new = (float(make_schedule(optim, steps_per_epoch=steps_per_epoch,
                                    total_steps=n)(start)) for n in (planned, total))
    how = (f"re-planned over {total} steps: the learning rate at step {start} goes from "
           f"{old:.3g} to {new:.3g}" if optim.schedule == "cosine"
           else f"a function of the step alone, continues ({new:.3g} at step {start})")
    say(f"extend: {planned} -> {total} steps; the {optim.schedule} schedule is {how}")
