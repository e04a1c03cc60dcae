"""What every config dataclass shares: its ``Literal`` choice fields are checked on creation."""

from __future__ import annotations

import dataclasses
import typing
from functools import cache

from graspformer_jax.errors import ConfigError


@cache
def field_types(cls: type) -> dict[str, typing.Any]:
    """The resolved type of each field of a config dataclass."""
    return typing.get_type_hints(cls)


def check_choices(cfg) -> None:
    """Raise ConfigError when a ``Literal[...]`` field of ``cfg`` holds another value."""
    for f in dataclasses.fields(cfg):
        tp = field_types(type(cfg))[f.name]
        if typing.get_origin(tp) is typing.Literal:
            value = getattr(cfg, f.name)
            if value not in typing.get_args(tp):
                raise ConfigError(f"{type(cfg).__name__}.{f.name}: {value!r} is not one of "
                                  f"{typing.get_args(tp)}")


def require(condition: bool, message: str) -> None:
    """Raise ConfigError(``message``) unless ``condition``."""
    if not condition:
        raise ConfigError(message)
