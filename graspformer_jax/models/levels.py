"""The detector's three output levels: names and strides, defined once.

A level is named by its stride in input pixels per cell: ``"s8"`` (stride 8, the finest),
``"s16"`` and ``"s32"``. The encoder returns its stages under these names, the decoder fuses
them, each has its own head, and the targets, losses and decoding are keyed the same way.
"""

from __future__ import annotations

STRIDES = (8, 16, 32)


def level_name(stride: int) -> str:
    """8 -> ``"s8"``."""
    return f"s{int(stride)}"


def level_stride(name: str) -> int:
    """``"s8"`` -> 8."""
    if not (name.startswith("s") and name[1:].isdigit()):
        raise ValueError(f"{name!r} is not a level name like 's8'")
    return int(name[1:])


LEVELS = tuple(level_name(s) for s in STRIDES)  # ("s8", "s16", "s32")
