"""Typed training configuration: nested frozen dataclasses, named recipes, ``--set`` overrides.

A :class:`TrainConfig` is composed of

* ``model``: a :class:`graspformer_jax.models.detector.DetectorConfig` (a name such as
  ``"swin_test"`` is resolved with ``detector_config(name)``),
* ``data``: a :class:`DataConfig` (shards or a raw source plus prepare options, batch size,
  augmentation, validation split),
* ``objective``: :class:`graspformer_jax.objective.config.ObjectiveConfig` (loss weights,
  target assignment),
* ``optim``: :class:`graspformer_jax.training.optim.OptimConfig`,
* ``loop``: a :class:`LoopConfig` (length, intervals, checkpoint retention, seed).

Overrides are ``key=value`` strings with dotted paths into the nested dataclasses
(``optim.lr=1e-3``, ``model.encoder.depths=2,2,2,2``, ``data.shards=None``). Values are coerced
to the field's declared type: ints, floats, bools (``true/false/yes/no/on/off/1/0``), ``None``
(``none``/``null`` where the field is optional), tuples (``1,2,3`` or ``(1, 2, 3)``) and names
of named model configs for ``model``. Unknown keys raise :class:`ConfigError` listing the valid
ones.

Configs round-trip through JSON (:func:`to_dict` / :func:`from_dict`); :func:`save_config`
writes atomically.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from graspformer_jax.fileio import atomic_write_text  # noqa: F401  (re-exported for the CLIs)

if TYPE_CHECKING:  # the real classes are imported lazily (see _lazy_namespace)
    from graspformer_jax.iterator import Augment
    from graspformer_jax.models.detector import DetectorConfig
    from graspformer_jax.objective.config import ObjectiveConfig
    from graspformer_jax.training.optim import OptimConfig


class ConfigError(ValueError):
    """A bad override, an unknown key or a config that does not fit the code."""


def _lazy_namespace() -> dict[str, type]:
    """The config classes that live in other modules (imported on first use)."""
    from graspformer_jax.iterator import Augment
    from graspformer_jax.models.detector import DetectorConfig
    from graspformer_jax.objective.config import ObjectiveConfig
    from graspformer_jax.training.optim import OptimConfig

    return {
        "Augment": Augment,
        "DetectorConfig": DetectorConfig,
        "ObjectiveConfig": ObjectiveConfig,
        "OptimConfig": OptimConfig,
    }


def resolve_model(model: Any) -> DetectorConfig:
    """A ``DetectorConfig`` from itself or from a named config (``"swin_test"``, ...)."""
    if isinstance(model, str):
        from graspformer_jax.models.detector import detector_config

        try:
            return detector_config(model)
        except (KeyError, ValueError) as err:
            raise ConfigError(f"unknown model config {model!r}: {err}") from err
    return model


@dataclass(frozen=True)
class DataConfig:
    """Where the data comes from and how it is batched.

    ``shards`` is a directory holding ``train/`` and ``val/`` shard sets (``data_prep`` output).
    When it is None the raw Cornell folder ``source`` (None: the sample embedded in the package;
    a relative path is looked up from the working directory, then from the repository root) is
    prepared on first use into ``<workdir>/data`` with ``preparation.prepare_cornell``:
    ``image_size`` pixels, ``rotations`` rotated copies of each training image,
    ``val_rotations`` of each validation image, an image-wise (``split="image"``) or
    object-wise split holding out ``val_fraction`` (or k-fold ``fold`` of ``folds``) drawn
    with ``split_seed``; ``object_map`` is the object-id file of an object-wise split (None: the
    packaged map, which covers the shared 70 samples). ``augment`` is the iterator's online
    augmentation (None: off). ``extra_train`` lists raw Jacquard folders added to the training
    split only (``training/extra_data.py``), with ``extra_rotations`` rotated copies (None: as
    ``rotations``) and the label-free crop ``extra_crop`` ``(x0, y0, side)``.
    """

    shards: str | None = None
    source: str | None = None
    image_size: int = 224
    rotations: int = 18
    val_rotations: int = 1
    val_fraction: float = 0.2
    split: str = "image"
    split_seed: int = 0
    fold: int | None = None
    folds: int = 5
    object_map: str | None = None
    extra_train: tuple[str, ...] = ()
    extra_rotations: int | None = None
    extra_crop: tuple[int, int, int] = (192, 192, 640)
    batch_size: int = 8
    eval_batch_size: int = 8
    augment: Augment | None = field(default_factory=lambda: _lazy_namespace()["Augment"]())
    prefetch: int = 2

    def __post_init__(self):
        if self.image_size % 32:
            raise ValueError(f"DataConfig.image_size must be a multiple of 32, got "
                             f"{self.image_size}")
        if self.batch_size < 1 or self.eval_batch_size < 1:
            raise ValueError("DataConfig: batch sizes must be >= 1")


@dataclass(frozen=True)
class LoopConfig:
    """Length, intervals (in optimiser steps; 0 = once per epoch) and checkpoint retention.

    ``steps`` (when set) wins over ``epochs``. ``eval_every`` / ``checkpoint_every`` 0 means
    at the end of every epoch; a final evaluation and checkpoint always happen. Validation
    decodes ``eval_candidates`` cells per image (score threshold, rotated NMS) and reports
    top-1 and top-``eval_top_k`` rectangle accuracy; top-1 is *the* accuracy.
    """

    epochs: int | None = 10
    steps: int | None = None
    log_every: int = 10
    eval_every: int = 0
    checkpoint_every: int = 0
    keep_last: int = 2
    keep_best: int = 1
    seed: int = 0
    tensorboard: bool = True
    async_checkpoints: bool = True
    eval_score_threshold: float = 0.0
    eval_nms_iou: float = 0.5
    eval_candidates: int = 100
    eval_top_k: int = 5


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (and nothing about where it is written)."""

    recipe: str = "custom"
    model: DetectorConfig = "swin_test"  # type: ignore[assignment]  # resolved in __post_init__
    data: DataConfig = field(default_factory=DataConfig)
    objective: ObjectiveConfig = field(
        default_factory=lambda: _lazy_namespace()["ObjectiveConfig"]()
    )
    optim: OptimConfig = field(default_factory=lambda: _lazy_namespace()["OptimConfig"]())
    loop: LoopConfig = field(default_factory=LoopConfig)
    init_from: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "model", resolve_model(self.model))


# ----------------------------------------------------------------------------- type handling


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, localns=_lazy_namespace())


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _allows_none(tp: Any) -> bool:
    return tp is type(None) or tp is Any or (_is_union(tp) and type(None) in typing.get_args(tp))


def _type_name(tp: Any) -> str:
    if _is_union(tp):
        arms = typing.get_args(tp)
        return " or ".join("None" if a is type(None) else _type_name(a) for a in arms)
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0"}


def _split_sequence(text: str) -> list[str]:
    text = text.strip()
    if text[:1] in "([" and text[-1:] in ")]":
        text = text[1:-1]
    return [part.strip() for part in text.split(",") if part.strip()]


def coerce_string(text: str, tp: Any, key: str = "value") -> Any:
    """Parse an override string into a value of type ``tp`` (raises ConfigError)."""
    raw = text.strip()
    if _allows_none(tp) and raw.lower() in ("none", "null"):
        return None
    if _is_union(tp) and _allows_none(tp) and raw.lower() in _FALSE and all(
            dataclasses.is_dataclass(a) for a in typing.get_args(tp) if a is not type(None)):
        return None  # an optional section switched off: data.augment=off
    if tp is Any:
        try:
            return json.loads(raw)
        except json.JSONDecodeError:
            return raw
    if _is_union(tp):
        for arm in typing.get_args(tp):
            if arm is type(None):
                continue
            try:
                return coerce_string(raw, arm, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {text!r}")
    if tp in (tuple, list):
        tp = tuple[Any, ...] if tp is tuple else list[Any]
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        for choice in typing.get_args(tp):
            if str(choice) == raw:
                return choice
        raise ConfigError(f"{key}: {text!r} is not one of {typing.get_args(tp)}")
    if origin in (tuple, list):
        args = typing.get_args(tp)
        parts = _split_sequence(raw)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(parts) != len(args):
                raise ConfigError(
                    f"{key}: expected {len(args)} comma-separated values, got {text!r}"
                )
            items = [coerce_string(p, a, key) for p, a in zip(parts, args, strict=True)]
        else:
            item_tp = args[0] if args else Any
            items = [coerce_string(p, item_tp, key) for p in parts]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if raw.lower() in _TRUE:
            return True
        if raw.lower() in _FALSE:
            return False
        raise ConfigError(f"{key}: expected a bool (true/false), got {text!r}")
    if tp is int:
        try:
            return int(raw.replace("_", ""))
        except ValueError:
            try:
                as_float = float(raw)
            except ValueError:
                as_float = None
            if as_float is not None and as_float.is_integer():
                return int(as_float)
            raise ConfigError(f"{key}: expected an int, got {text!r}") from None
    if tp is float:
        try:
            return float(raw)
        except ValueError:
            raise ConfigError(f"{key}: expected a float, got {text!r}") from None
    if tp is str:
        return raw
    if dataclasses.is_dataclass(tp):
        if _type_name(tp) == "DetectorConfig":
            return resolve_model(raw)
        if raw.lower() in ("default", "true", "on", "yes"):
            return tp()
        raise ConfigError(f"{key}: set the fields of this section (e.g. {key}.<field>=...), "
                          f"or {key}=default" + (f" or {key}=None" if _allows_none(tp) else ""))
    raise ConfigError(f"{key}: unsupported field type {_type_name(tp)}")


def _from_jsonable(value: Any, tp: Any, key: str) -> Any:
    """Rebuild a typed value from its JSON form (lists become tuples, dicts dataclasses)."""
    if value is None:
        if _allows_none(tp):
            return None
        raise ConfigError(f"{key}: null is not allowed for a {_type_name(tp)}")
    if tp is Any:
        return value
    if _is_union(tp):
        for arm in typing.get_args(tp):
            if arm is type(None):
                continue
            try:
                return _from_jsonable(value, arm, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not fit {_type_name(tp)}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, str) and _type_name(tp) == "DetectorConfig":
            return resolve_model(value)
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected an object for {_type_name(tp)}, got {value!r}")
        return from_dict(tp, value, prefix=f"{key}.")
    if tp in (tuple, list):
        tp = tuple[Any, ...] if tp is tuple else list[Any]
    origin = typing.get_origin(tp)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} items, got {value!r}")
            items = [_from_jsonable(v, a, key) for v, a in zip(value, args, strict=True)]
        else:
            item_tp = args[0] if args else Any
            items = [_from_jsonable(v, item_tp, key) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{key}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{key}: {value!r} is not a {_type_name(tp)}")


# ----------------------------------------------------------------------------- dict / JSON


def to_dict(cfg: Any) -> Any:
    """A JSON-able form of a (nested) config dataclass: tuples become lists."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    return cfg


def from_dict(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Rebuild ``cls`` from :func:`to_dict` output. Unknown keys raise ConfigError; missing
    keys take the defaults."""
    hints = _field_types(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + k for k in unknown)} for "
            f"{cls.__name__}; valid: {', '.join(prefix + n for n in names)}"
        )
    kwargs = {k: _from_jsonable(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


def config_from_json(text_or_dict: str | Mapping[str, Any]) -> TrainConfig:
    data = json.loads(text_or_dict) if isinstance(text_or_dict, str) else text_or_dict
    return from_dict(TrainConfig, data)


def config_to_json(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=False)


def format_config(cfg: TrainConfig) -> str:
    """The config for a terminal: one compact JSON line per section."""
    data = to_dict(cfg)
    return "\n".join(f"  {k}: {json.dumps(v, separators=(', ', ': '))}" for k, v in data.items())


def save_config(cfg: TrainConfig, path: str | os.PathLike) -> None:
    """Write the config as JSON, atomically."""
    atomic_write_text(path, config_to_json(cfg) + "\n")


def load_config(path: str | os.PathLike) -> TrainConfig:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the config: {err}") from err
    try:
        return config_from_json(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: not valid JSON: {err}") from err
    except (ConfigError, TypeError) as err:
        raise ConfigError(f"{path}: config does not fit this code: {err}") from err


# ----------------------------------------------------------------------------- overrides


def valid_keys(cls: type, prefix: str = "") -> list[str]:
    """All dotted leaf keys of a config class (nested dataclasses expanded)."""
    keys = []
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = prefix + f.name
        if _is_union(tp):
            arms = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)]
            tp = arms[0] if arms else tp
            if arms:
                keys.append(key)  # settable whole: None / default
        if dataclasses.is_dataclass(tp):
            if _type_name(tp) == "DetectorConfig":
                keys.append(key)  # also settable whole, by name
            keys.extend(valid_keys(tp, key + "."))
        else:
            keys.append(key)
    return keys


def _set_path(obj: Any, path: list[str], text: str, done: str) -> Any:
    name, rest = path[0], path[1:]
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        here = done + name
        close = difflib.get_close_matches(name, names, n=3)
        hint = f" (did you mean {', '.join(done + c for c in close)}?)" if close else ""
        raise ConfigError(
            f"unknown config key {here!r}{hint}; valid keys under {done or 'the top level'}: "
            f"{', '.join(done + n for n in names)}"
        )
    tp = _field_types(type(obj))[name]
    current = getattr(obj, name)
    if rest:
        if current is None and any(dataclasses.is_dataclass(a) for a in typing.get_args(tp)):
            raise ConfigError(f"{done + name!r} is None; set {done + name}=default first")
        if not (dataclasses.is_dataclass(current) and not isinstance(current, type)):
            raise ConfigError(f"{done + name!r} is a {_type_name(tp)}, it has no field {rest[0]!r}")
        new_value = _set_path(current, rest, text, done + name + ".")
    else:
        new_value = coerce_string(text, tp, done + name)
    try:
        return dataclasses.replace(obj, **{name: new_value})
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{done + name}={text}: {err}") from err


def apply_override(cfg: Any, assignment: str) -> Any:
    """Apply one ``dotted.key=value`` override to a config dataclass, returning a new one."""
    if "=" not in assignment:
        raise ConfigError(f"override {assignment!r} must look like key=value")
    key, text = assignment.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"override {assignment!r} has an empty key")
    return _set_path(cfg, key.split("."), text, "")


def apply_overrides(cfg: Any, assignments: Iterable[str]) -> Any:
    for assignment in assignments:
        cfg = apply_override(cfg, assignment)
    return cfg


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configs of the same class."""
    da, db = to_dict(a), to_dict(b)
    return _dict_diff(da, db, prefix)


def _dict_diff(da: Any, db: Any, prefix: str) -> list[str]:
    if isinstance(da, dict) and isinstance(db, dict):
        out = []
        for k in list(da) + [k for k in db if k not in da]:
            if k not in da or k not in db:
                out.append(prefix + k)
            else:
                out.extend(_dict_diff(da[k], db[k], prefix + k + "."))
        return out
    return [] if da == db else [prefix.rstrip(".")]


# ----------------------------------------------------------------------------- recipes


def _objective(**kwargs: Any) -> ObjectiveConfig:
    return _lazy_namespace()["ObjectiveConfig"](**kwargs)


def _optim(**kwargs: Any) -> OptimConfig:
    return _lazy_namespace()["OptimConfig"](**kwargs)


def recipe_default() -> TrainConfig:
    """The no-argument run: the embedded 20-image Cornell sample (16 train / 4 val images, each
    training image rotated 18 times), the small ``swin_cpu`` model at 96x96, AdamW with warm-up
    and cosine decay; a few minutes on a 2-core CPU, compile included."""
    return TrainConfig(
        recipe="default",
        model="swin_cpu",
        data=DataConfig(image_size=96, rotations=18, batch_size=8, eval_batch_size=4,
                        val_fraction=0.2),
        optim=_optim(name="adamw", lr=2e-3, weight_decay=0.05, schedule="cosine",
                     warmup_steps=30, clip_norm=1.0),
        loop=LoopConfig(epochs=8, log_every=12, keep_last=2),
    )


def recipe_cornell_sample_cpu() -> TrainConfig:
    """The learning recipe on the 70-image Cornell sample (56 train / 14 val images, image-wise
    split), <= 60 minutes on 2 CPU cores. Values and their reasons: docs/objective.md,
    "cornell_sample_cpu recipe" (swin_cpu with window 5 at 160 px, box weight 0.5 with the
    box-centre clip, AdamW with warm-up and cosine decay, 1800 steps of batch 8, online +-10 deg
    rotation). Measured there (run r4, the same config): 0.929 top-1 on the 14 val images."""
    cfg = TrainConfig(
        recipe="cornell_sample_cpu",
        model="swin_cpu",
        data=DataConfig(source="../shared/data/cornell_sample", image_size=160, rotations=18,
                        batch_size=8, eval_batch_size=7, val_fraction=0.2, split="image",
                        split_seed=0,
                        augment=dataclasses.replace(_lazy_namespace()["Augment"](), rotate=10.0)),
        objective=_objective(box_weight=0.5, clip_box_centre=True),
        optim=_optim(name="adamw", lr=1e-3, weight_decay=0.05, schedule="cosine",
                     warmup_steps=100, clip_norm=1.0, final_lr_ratio=0.0),
        loop=LoopConfig(epochs=None, steps=1800, log_every=50, eval_every=300,
                        checkpoint_every=600, keep_last=2, seed=0, eval_candidates=20),
    )
    return apply_override(cfg, "model.encoder.window_size=5")


def recipe_paper() -> TrainConfig:
    """The paper's setting: Swin-T, batch 64, SGD momentum 0.99, lr 1e-3 / 10 every 10 epochs."""
    return TrainConfig(
        recipe="paper",
        model="swin_t",
        data=DataConfig(image_size=224, batch_size=64, eval_batch_size=32),
        objective=_objective(),
        optim=_optim(),
        loop=LoopConfig(epochs=30, log_every=20, keep_last=3),
    )


RECIPES: dict[str, Callable[[], TrainConfig]] = {
    "default": recipe_default,
    "cornell_sample_cpu": recipe_cornell_sample_cpu,
    "paper": recipe_paper,
}


def get_recipe(name: str) -> TrainConfig:
    try:
        return RECIPES[name]()
    except KeyError:
        raise ConfigError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}") from None


def build_config(recipe: str = "default", overrides: Iterable[str] = ()) -> TrainConfig:
    """A named recipe with ``key=value`` overrides applied in order."""
    return apply_overrides(get_recipe(recipe), overrides)
