"""One conversion path into typed configs, for JSON and for ``--set key=value`` text.

:func:`from_jsonable` rebuilds a field's value from its JSON form (lists become tuples, objects
dataclasses, a model name a :class:`DetectorConfig`) and checks it against the field's type.
Override text takes the same path after one type-blind step, :func:`literal_from_text`: the
text is read as a Python literal (``3e-4``, ``1_000``, ``(1, 2)``, ``'x'``, ``{'rotate': 5}``);
``none``/``null`` is None, ``true/yes/on`` and ``false/no/off`` are booleans, ``a,b`` is a
tuple, and anything else (bare words, paths) stays the string it is. When that reading does not
fit the field, the one-item tuple of it and then the raw text are tried (``3`` for a tuple
field, ``2024`` for a folder name). Unknown keys raise :class:`ConfigError` listing the valid
ones. ``data.augment=off`` switches an optional section off, ``data.augment=default`` turns it
back on with its defaults, ``model=swin_cpu`` picks a named model config.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import json
import os
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from graspformer_jax.configs.base import check_value, field_range, field_types
from graspformer_jax.configs.model import DetectorConfig, detector_config
from graspformer_jax.configs.train import TrainConfig
from graspformer_jax.errors import ConfigError
from graspformer_jax.fileio import atomic_write_text

#: Config types that a name stands for (``model=swin_cpu``), recognised by type.
NAMED_CONFIGS = {DetectorConfig: detector_config}
_WORDS = {"none": None, "null": None, "true": True, "yes": True, "on": True,
          "false": False, "no": False, "off": False}


# ----------------------------------------------------------------------------- type helpers


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _arms(tp: Any) -> tuple:
    """The non-None types of a union (or the type itself)."""
    return tuple(a for a in typing.get_args(tp) if a is not type(None)) if _is_union(tp) else (tp,)


def _allows_none(tp: Any) -> bool:
    return _is_union(tp) and type(None) in typing.get_args(tp)


def _type_name(tp: Any) -> str:
    if _is_union(tp):
        return " or ".join("None" if a is type(None) else _type_name(a)
                           for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _is_section(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) and isinstance(tp, type)


# ----------------------------------------------------------------------------- JSON -> typed


def from_jsonable(value: Any, tp: Any, key: str) -> Any:
    """``value`` (JSON-like: None, bool, number, str, list, dict) as a value of type ``tp``;
    ConfigError naming ``key`` when it does not fit."""
    if _is_union(tp):
        return _from_union(value, tp, key)
    if _is_section(tp):
        return _section(value, tp, key)
    if typing.get_origin(tp) is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{key}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if typing.get_origin(tp) is tuple or tp is tuple:
        return _sequence(value, tp, key)
    if tp is bool and (isinstance(value, bool) or (isinstance(value, int) and value in (0, 1))):
        return bool(value)
    if tp is int and isinstance(value, (int, float)) and not isinstance(value, bool) \
            and float(value).is_integer():
        return int(value)
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp is str and isinstance(value, str):
        return value
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")


def _from_union(value: Any, tp: Any, key: str) -> Any:
    arms = _arms(tp)
    if value is None and _allows_none(tp):
        return None
    if value is False and _allows_none(tp) and all(_is_section(a) for a in arms):
        return None  # an optional section switched off: data.augment=off
    if isinstance(value, Mapping) and any(_is_section(a) for a in arms):
        return _section(value, next(a for a in arms if _is_section(a)), key)
    for arm in arms:
        try:
            return from_jsonable(value, arm, key)
        except ConfigError:
            continue
    raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")


def _section(value: Any, tp: type, key: str) -> Any:
    """A nested config from a mapping, a preset name, or ``default`` / True."""
    if isinstance(value, Mapping):
        return from_dict(tp, value, prefix=f"{key}.")
    if isinstance(value, str) and tp in NAMED_CONFIGS:
        try:
            return NAMED_CONFIGS[tp](value)
        except ConfigError as err:
            raise ConfigError(f"{key}: {err}") from err
    if value is True or value == "default":
        return tp()
    raise ConfigError(f"{key}: set the fields of this section (e.g. {key}.<field>=...), or "
                      f"{key}=default, got {value!r}")


def _sequence(value: Any, tp: Any, key: str) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    args = typing.get_args(tp)
    if args and not (len(args) == 2 and args[1] is Ellipsis):  # fixed length: tuple[int, str]
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} items, got {value!r}")
        return tuple(from_jsonable(v, a, key) for v, a in zip(value, args, strict=True))
    item = args[0] if args else Any
    return tuple(v if item is Any else from_jsonable(v, item, key) for v in value)


def from_dict(cls: type, data: Mapping[str, Any], prefix: str = "") -> Any:
    """Rebuild config class ``cls`` from :func:`to_dict` output. Unknown keys and values
    outside their field's range raise ConfigError naming the dotted key; missing keys take
    the defaults."""
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key(s) {', '.join(prefix + k for k in unknown)} for "
                          f"{cls.__name__}; valid: {', '.join(prefix + n for n in names)}")
    hints = field_types(cls)
    values = {k: from_jsonable(v, hints[k], prefix + k) for k, v in data.items()}
    ranges = {f.name: field_range(f) for f in dataclasses.fields(cls)}
    for k, v in values.items():
        check_value(v, ranges[k], prefix + k)  # here, to name the dotted key
    return cls(**values)


def to_dict(cfg: Any) -> Any:
    """The JSON form of a (nested) config dataclass: tuples become lists."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {str(k): to_dict(v) for k, v in cfg.items()}
    return cfg


# ----------------------------------------------------------------------------- text -> typed


def literal_from_text(text: str) -> Any:
    """The type-blind reading of override text (see the module docstring)."""
    raw = text.strip()
    if raw.lower() in _WORDS:
        return _WORDS[raw.lower()]
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        pass
    try:
        return float(raw)  # inf, nan
    except ValueError:
        pass
    if "," in raw:
        parts = raw[1:-1] if raw[:1] in "([" and raw[-1:] in ")]" else raw
        return tuple(literal_from_text(p) for p in parts.split(",") if p.strip())
    return raw


def value_from_text(text: str, tp: Any, key: str) -> Any:
    """Override text as a value of type ``tp``: :func:`literal_from_text`, then the JSON path
    (trying the one-item tuple and the raw text when the literal does not fit)."""
    value = literal_from_text(text)
    readings = [value]
    if value is not None and not isinstance(value, (tuple, list)):
        readings.append((value,))
    if not isinstance(value, str):
        readings.append(text.strip())
    first_error = None
    for reading in readings:
        try:
            return from_jsonable(reading, tp, key)
        except ConfigError as err:
            first_error = first_error or err
    raise first_error


def apply_override(cfg: Any, assignment: str) -> Any:
    """Apply one ``dotted.key=value`` override to a config dataclass, returning a new one."""
    if "=" not in assignment:
        raise ConfigError(f"override {assignment!r} must look like key=value")
    key, text = assignment.split("=", 1)
    if not key.strip():
        raise ConfigError(f"override {assignment!r} has an empty key")
    return _set_path(cfg, key.strip().split("."), text, "", f"{key.strip()}={text.strip()}")


def apply_overrides(cfg: Any, assignments: Iterable[str]) -> Any:
    for assignment in assignments:
        cfg = apply_override(cfg, assignment)
    return cfg


def _set_path(obj: Any, path: list[str], text: str, done: str, assignment: str) -> Any:
    name, rest = path[0], path[1:]
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        close = difflib.get_close_matches(name, names, n=3)
        hint = f" (did you mean {', '.join(done + c for c in close)}?)" if close else ""
        raise ConfigError(f"unknown config key {done + name!r}{hint}; valid keys under "
                          f"{done or 'the top level'}: {', '.join(done + n for n in names)}")
    tp = field_types(type(obj))[name]
    current = getattr(obj, name)
    if rest:
        if current is None and any(_is_section(a) for a in _arms(tp)):
            raise ConfigError(f"{done + name!r} is None; set {done + name}=default first")
        if not _is_section(type(current)):
            raise ConfigError(f"{done + name!r} is a {_type_name(tp)}, it has no field "
                              f"{rest[0]!r}")
        new_value = _set_path(current, rest, text, done + name + ".", assignment)
    else:
        new_value = value_from_text(text, tp, done + name)
    try:
        return dataclasses.replace(obj, **{name: new_value})
    except ConfigError as err:
        raise ConfigError(f"{assignment}: {err}") from err


def valid_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key ``--set`` accepts: the leaves, and the sections settable whole (an
    optional section: None / default; a named config: its name)."""
    keys = []
    for f in dataclasses.fields(cls):
        tp, key = field_types(cls)[f.name], prefix + f.name
        sections = [a for a in _arms(tp) if _is_section(a)]
        if not sections:
            keys.append(key)
            continue
        if _allows_none(tp) or sections[0] in NAMED_CONFIGS:
            keys.append(key)
        keys.extend(valid_keys(sections[0], key + "."))
    return keys


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two configs of the same class."""
    return _dict_diff(to_dict(a), to_dict(b), prefix)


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


# ----------------------------------------------------------------------------- files


def config_from_json(text_or_dict: str | Mapping[str, Any]) -> TrainConfig:
    data = json.loads(text_or_dict) if isinstance(text_or_dict, str) else text_or_dict
    return from_dict(TrainConfig, data)


def config_to_json(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=2, sort_keys=False)


def format_config(cfg: TrainConfig) -> str:
    """The config for a terminal: one compact JSON line per section."""
    return "\n".join(f"  {k}: {json.dumps(v, separators=(', ', ': '))}"
                     for k, v in to_dict(cfg).items())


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
