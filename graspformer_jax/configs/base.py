"""What every config dataclass shares: its ``Literal`` choice fields and the ranges of its
numeric fields are checked on creation (:func:`check_fields`, called by each class's
``__post_init__``).

A numeric field declares its range where it is defined, with :func:`ranged`::

    image_size: int = ranged(224, "[32, 4096]")        # closed bounds
    val_fraction: float = ranged(0.2, "[0, 1)")        # 1 excluded
    depths: tuple[int, ...] = ranged((2, 2, 6, 2), "[1, 64]")   # each item

None (an optional field left unset) is always allowed; NaN and infinities never are.
``tests/test_config.py`` walks every numeric field (found by its type) and fails for one
without a declared range.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from functools import cache

from graspformer_jax.errors import ConfigError

#: The metadata key of a field's :class:`Range`.
RANGE = "range"
_INTERVAL = re.compile(r"^\s*([\[(])\s*([^,\s]+)\s*,\s*([^,\s]+)\s*([\])])\s*$")


@dataclasses.dataclass(frozen=True)
class Range:
    """An interval of allowed values: ``[low, high]``, either end open when marked."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    @classmethod
    def parse(cls, text: str) -> Range:
        """``"[0, 1)"`` -> Range(0, 1, high_open=True); ``_`` may group digits."""
        m = _INTERVAL.match(text)
        if not m:
            raise ValueError(f"a range reads like '[0, 1)', got {text!r}")
        low, high = (float(v.replace("_", "")) for v in m.group(2, 3))
        if not low <= high:
            raise ValueError(f"range {text!r}: its low end is above its high end")
        return cls(low, high, m.group(1) == "(", m.group(4) == ")")

    def __contains__(self, value) -> bool:
        v = float(value)
        if not math.isfinite(v):
            return False
        above = v > self.low if self.low_open else v >= self.low
        below = v < self.high if self.high_open else v <= self.high
        return above and below

    def __str__(self) -> str:
        def num(v: float) -> str:
            return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)

        return (f"{'(' if self.low_open else '['}{num(self.low)}, {num(self.high)}"
                f"{')' if self.high_open else ']'}")


def ranged(default, interval: str):
    """A dataclass field with ``default`` whose value (each item, for a tuple) must lie in
    ``interval`` (``"[low, high]"``, ``(`` / ``)`` for open ends)."""
    return dataclasses.field(default=default, metadata={RANGE: Range.parse(interval)})


def field_range(f: dataclasses.Field) -> Range | None:
    """The declared range of a config field, or None."""
    return f.metadata.get(RANGE)


def check_value(value, allowed: Range | None, key: str) -> None:
    """ConfigError naming ``key`` unless ``value`` (None, a number, or a tuple of numbers)
    lies in ``allowed``."""
    if allowed is None or value is None:
        return
    items = value if isinstance(value, (tuple, list)) else (value,)
    for item in items:
        if isinstance(item, bool) or not isinstance(item, (int, float)) or item not in allowed:
            what = f"each item of {key}" if items is value else key
            raise ConfigError(f"{what} must be in {allowed}, got {value!r}")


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


def check_fields(cfg) -> None:
    """:func:`check_choices`, then every numeric field against its declared range."""
    check_choices(cfg)
    for f in dataclasses.fields(cfg):
        check_value(getattr(cfg, f.name), field_range(f), f"{type(cfg).__name__}.{f.name}")


def require(condition: bool, message: str) -> None:
    """Raise ConfigError(``message``) unless ``condition``."""
    if not condition:
        raise ConfigError(message)
