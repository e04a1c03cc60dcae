"""Checkpoints with orbax-checkpoint's ``CheckpointManager``.

Layout of a run's work directory (``checkpoints/`` is managed by orbax)::

    <workdir>/config.json                 the resolved TrainConfig (atomic JSON)
    <workdir>/checkpoints/<step>/params   model parameters        (StandardSave)
    <workdir>/checkpoints/<step>/train    the rest of TrainState   (StandardSave: step, opt_state)
    <workdir>/checkpoints/<step>/iterator the data iterator state  (JsonSave)
    <workdir>/checkpoints/<step>/meta     step, epoch, config, validation accuracy (JsonSave)

Retention: the last ``keep_last`` checkpoints plus the ``keep_best`` ones with the highest
validation accuracy (orbax ``LatestN`` or ``BestN`` preservation). Steps are finalised by orbax
with an atomic rename, so a process killed mid-save leaves the previous checkpoints intact.
Restores always use an abstract target, so containers come back with their own key types.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as ocm

from graspformer_jax import configs as config_lib
from graspformer_jax.errors import GraspformerError
from graspformer_jax.library_logs import drop_library_noise
from graspformer_jax.models.detector import GraspDetector
from graspformer_jax.training.ema import find_ema
from graspformer_jax.training.optim import make_optimizer
from graspformer_jax.training.rundir import CHECKPOINTS_DIR
from graspformer_jax.training.state import create_train_state

FORMAT_VERSION = 1
_METRIC = "val_accuracy"


class CheckpointError(GraspformerError, RuntimeError):
    """A checkpoint directory that is missing, malformed or does not fit the requested config."""


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def jsonable(value: Any) -> Any:
    """A JSON round trip of ``value`` (NumPy scalars/arrays become Python values)."""
    return json.loads(json.dumps(value, default=_json_default))


def _val_metric(metrics: Mapping[str, Any]) -> float:
    value = metrics.get(_METRIC)
    return float("-inf") if value is None or not math.isfinite(value) else float(value)


def to_abstract(tree: Any) -> Any:
    """``jax.ShapeDtypeStruct`` leaves for a tree of arrays (or of ShapeDtypeStructs)."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def state_fields(state: Any) -> dict[str, Any]:
    """The fields of a TrainState (flax struct dataclass) other than ``params``."""
    names = getattr(state, "__dataclass_fields__", None)
    if names is None:
        raise TypeError(f"expected a TrainState dataclass, got {type(state).__name__}")
    return {name: getattr(state, name) for name in names if name != "params"}


class Checkpointer:
    """Periodic, final and best-by-validation checkpoints of a training run.

    ``directory`` is the ``checkpoints/`` folder (created unless ``read_only``).
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        keep_last: int = 2,
        keep_best: int = 1,
        async_save: bool = True,
        read_only: bool = False,
    ):
        self.directory = Path(directory).absolute()
        if read_only:
            drop_library_noise()  # orbax's warnings on every read-only open
        if keep_last < 1:
            raise ValueError(f"keep_last must be >= 1, got {keep_last}")
        if not read_only and self.directory.is_dir():
            # Leftovers of a save cut by a kill; removed here, synchronously, before orbax looks
            # (orbax's own cleanup below may run in a background thread).
            for leftover in self.directory.glob("*.orbax-checkpoint-tmp-*"):
                shutil.rmtree(leftover, ignore_errors=True)
        policies = [ocm.LatestN(n=keep_last)]
        if keep_best > 0:
            policies.append(
                ocm.BestN(get_metric_fn=_val_metric, n=keep_best,
                          keep_checkpoints_without_metrics=False)
            )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=None if read_only else ocm.AnyPreservationPolicy(policies),
            best_fn=_val_metric,
            best_mode="max",
            create=not read_only,
            read_only=read_only,
            cleanup_tmp_directories=not read_only,  # leftovers of a save cut by a kill
            enable_async_checkpointing=async_save,
        )
        handlers = {
            "params": ocp.StandardCheckpointHandler(),
            "train": ocp.StandardCheckpointHandler(),
            "iterator": ocp.JsonCheckpointHandler(),
            "meta": ocp.JsonCheckpointHandler(),
        }
        self._manager = ocp.CheckpointManager(
            self.directory, options=options, item_handlers=handlers
        )

    # -- queries
    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def best_step(self) -> int | None:
        """The step with the highest validation accuracy (None when no checkpoint has one)."""
        scored = [s for s in self.all_steps() if (m := self._manager.metrics(s)) and _METRIC in m]
        if not scored:
            return None
        return max(scored, key=lambda s: (_val_metric(self._manager.metrics(s)), s))

    def step_dir(self, step: int) -> Path:
        return self.directory / str(step)

    # -- save / restore
    def save(
        self,
        step: int,
        state: Any,
        *,
        iterator_state: Mapping[str, Any],
        meta: Mapping[str, Any],
        val_accuracy: float | None = None,
    ) -> Path:
        """Save ``state`` (a TrainState), the iterator's state and ``meta`` at ``step``."""
        metrics = None if val_accuracy is None else {_METRIC: float(val_accuracy)}
        meta = jsonable({**meta, "step": int(step), "format_version": FORMAT_VERSION,
                         _METRIC: metrics and metrics[_METRIC]})
        saved = self._manager.save(
            int(step),
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(state.params),
                train=ocp.args.StandardSave(state_fields(state)),
                iterator=ocp.args.JsonSave(jsonable(dict(iterator_state))),
                meta=ocp.args.JsonSave(meta),
            ),
            metrics=metrics,
            force=True,
        )
        if not saved:
            raise CheckpointError(f"orbax refused to save step {step} in {self.directory}")
        return self.step_dir(step)

    def restore(self, step: int, target_state: Any) -> tuple[Any, dict, dict]:
        """Restore ``(state, iterator_state, meta)`` at ``step``; ``target_state`` gives the
        structure (a real or abstract TrainState)."""
        abstract = to_abstract(target_state)
        restored = self._manager.restore(
            int(step),
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(abstract.params),
                train=ocp.args.StandardRestore(state_fields(abstract)),
                iterator=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ),
        )
        state = target_state.replace(params=restored["params"], **restored["train"])
        return state, dict(restored["iterator"]), dict(restored["meta"])

    def restore_meta(self, step: int) -> dict:
        restored = self._manager.restore(int(step), args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))
        return dict(restored["meta"])

    def restore_params(self, step: int, abstract_params: Any) -> Any:
        restored = self._manager.restore(int(step), args=ocp.args.Composite(
            params=ocp.args.StandardRestore(to_abstract(abstract_params))))
        return restored["params"]

    def params_metadata(self, step: int) -> Any:
        """The stored parameter tree's metadata (shapes and dtypes), without reading arrays:
        of the ``params`` item alone (the manager's ``item_metadata`` reads every item's,
        the optimiser state's included, about 3x as long)."""
        return ocp.StandardCheckpointHandler().metadata(self.step_dir(step) / "params")

    def wait(self) -> None:
        """Block until pending async saves are written (their errors surface here)."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------- inference


def _is_step_dir(path: Path) -> bool:
    return path.is_dir() and path.name.isdigit() and (path / "params").is_dir()


def _has_steps(path: Path) -> bool:
    return path.is_dir() and any(_is_step_dir(p) for p in path.iterdir())


def resolve_checkpoint(path: str | Path, which: str = "latest") -> tuple[Path, int]:
    """``(checkpoints_dir, step)`` for a workdir, a ``checkpoints/`` dir or one step's dir.

    ``which`` picks the step of a workdir or checkpoints dir: ``"latest"`` or ``"best"``
    (highest validation accuracy, falling back to the latest). Report a score on the split
    that chose "best" and you report a leak: use "best" only with a separate test set.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such directory")
    if _is_step_dir(path):
        return path.parent.absolute(), int(path.name)
    directory = path / CHECKPOINTS_DIR if _has_steps(path / CHECKPOINTS_DIR) else path
    if not _has_steps(directory):
        raise CheckpointError(
            f"{path}: not a checkpoint directory (expected a training workdir holding "
            f"{CHECKPOINTS_DIR}/<step>/, a {CHECKPOINTS_DIR}/ folder, or a <step>/ folder "
            "with params/ inside)"
        )
    if which not in ("best", "latest"):
        raise ValueError(f"which must be 'best' or 'latest', got {which!r}")
    ckpt = Checkpointer(directory, read_only=True)
    try:
        step = (ckpt.best_step() if which == "best" else None) or ckpt.latest_step()
    finally:
        ckpt.close()
    if step is None:
        raise CheckpointError(f"{directory}: holds no finished checkpoint")
    return directory.absolute(), step


def _tree_shapes(tree: Any) -> dict[str, tuple[tuple[int, ...], str]]:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {
        jax.tree_util.keystr(path): (tuple(leaf.shape), str(np.dtype(leaf.dtype)))
        for path, leaf in flat
    }


def check_params_match(stored: Any, expected: Any, where: str) -> None:
    """Raise CheckpointError naming the first differences between two parameter trees."""
    stored = getattr(stored, "tree", stored)  # orbax TreeMetadata wraps the tree
    a, b = _tree_shapes(stored), _tree_shapes(expected)
    problems = [f"missing in checkpoint: {k}" for k in sorted(set(b) - set(a))]
    problems += [f"not in the model: {k}" for k in sorted(set(a) - set(b))]
    problems += [
        f"{k}: checkpoint {a[k][0]} {a[k][1]} vs model {b[k][0]} {b[k][1]}"
        for k in sorted(set(a) & set(b)) if a[k][0] != b[k][0]
    ]
    if problems:
        more = f" (+{len(problems) - 8} more)" if len(problems) > 8 else ""
        raise CheckpointError(
            f"{where}: the checkpoint's parameters do not fit the model config: "
            + "; ".join(problems[:8]) + more
        )


def abstract_params(model_cfg: Any, image_size: int) -> Any:
    """Shapes and dtypes of ``GraspDetector(model_cfg)``'s parameters (no compute): a fresh
    tree of ``jax.ShapeDtypeStruct`` leaves (a copy of the cached one; callers may edit it)."""
    return jax.tree.map(lambda leaf: leaf, _abstract_params(model_cfg, image_size))


@functools.lru_cache(maxsize=16)
def _abstract_params(model_cfg: Any, image_size: int) -> Any:
    """:func:`abstract_params`, traced once per (frozen, hashable) model config and size:
    tracing the model's init takes seconds, and a process loading several checkpoints (a
    cross-validation, the eval and export CLIs) asks for the same tree again."""
    model = GraspDetector(model_cfg)
    images = jax.ShapeDtypeStruct((1, image_size, image_size, 3), jnp.uint8)
    variables = jax.eval_shape(lambda x: model.init(jax.random.key(0), x), images)
    return variables["params"]


@dataclasses.dataclass(frozen=True)
class InferenceCheckpoint:
    """What :func:`open_for_inference` read: the config, the parameters, and where they came
    from (``origin``: ``step``, ``which`` = best / latest / "step folder", ``params`` = ema /
    raw; ``train_data``: the training images' ``source_ids`` and ``source_sizes``, empty for
    checkpoints written before they were recorded)."""

    cfg: Any
    params: Any
    origin: dict
    train_data: dict


def load_for_inference(
    checkpoint_dir: str | Path, *, which: str = "latest", expected_model: Any = None,
    ema: bool = True,
) -> tuple[Any, Any]:
    """``(TrainConfig, params)`` of :func:`open_for_inference`."""
    found = open_for_inference(checkpoint_dir, which=which, expected_model=expected_model,
                               ema=ema)
    return found.cfg, found.params


def _stored_config(meta: dict, where: str, expected_model: Any):
    """The TrainConfig of a checkpoint's meta item (checked against ``expected_model``)."""
    if "config" not in meta:
        raise CheckpointError(f"{where}: the meta item holds no config")
    try:
        cfg = config_lib.config_from_json(meta["config"])
    except (config_lib.ConfigError, TypeError) as err:
        raise CheckpointError(f"{where}: stored config does not fit this code: {err}") from err
    if expected_model is not None:
        expected = config_lib.resolve_model(expected_model)
        diff = config_lib.config_diff(cfg.model, expected, "model.")
        if diff:
            raise CheckpointError(
                f"{where}: model config mismatch with the checkpoint at {', '.join(diff)}")
    return cfg


def open_for_inference(
    checkpoint_dir: str | Path, *, which: str = "latest", expected_model: Any = None,
    ema: bool = True,
) -> InferenceCheckpoint:
    """The parameters of a training workdir, its ``checkpoints/`` or a step dir, with their
    origin. ``which`` picks the step (latest: the final parameters, the default). A run
    trained with ``optim.ema_decay > 0`` gives its EMA parameters unless ``ema=False``.

    ``expected_model`` (a DetectorConfig or name), when given, must equal the checkpoint's model
    config, otherwise CheckpointError lists the differing keys.
    """
    directory, step = resolve_checkpoint(checkpoint_dir, which)
    where = f"{directory / str(step)}"
    ckpt = Checkpointer(directory, read_only=True)
    try:
        try:
            meta = ckpt.restore_meta(step)
        except Exception as err:  # orbax raises several types for unreadable items
            raise CheckpointError(f"{where}: cannot read the meta item: {err}") from err
        cfg = _stored_config(meta, where, expected_model)
        target = abstract_params(cfg.model, cfg.data.image_size)
        check_params_match(ckpt.params_metadata(step), target, where)
        params = ckpt.restore_params(step, target)
        use_ema = bool(ema and getattr(cfg.optim, "ema_decay", 0.0) > 0)
        if use_ema:
            params = restore_ema_params(ckpt, step, cfg)
    finally:
        ckpt.close()
    picked = "step folder" if _is_step_dir(Path(checkpoint_dir)) else which
    origin = {"step": int(step), "which": picked, "params": "ema" if use_ema else "raw",
              "checkpoint": where}
    return InferenceCheckpoint(cfg, params, origin, dict(meta.get("train_data") or {}))


def restore_ema_params(checkpointer, step: int, cfg) -> Any:
    """The EMA parameters of checkpoint ``step`` of a run trained with ``cfg`` (restores the
    whole train state against an abstract target built from the config)."""
    model = GraspDetector(cfg.model)
    total = int(cfg.loop.steps or 1)
    tx = make_optimizer(cfg.optim, steps_per_epoch=1, total_steps=total)
    abstract = jax.eval_shape(
        lambda key: create_train_state(model, tx, key, cfg.data.image_size), jax.random.key(0))
    state, _, _ = checkpointer.restore(step, abstract)
    found = find_ema(state.opt_state)
    if found is None:
        raise ValueError(f"checkpoint step {step}: the optimiser state holds no EMA")
    return found.ema
