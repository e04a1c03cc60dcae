"""Every numeric config field, found by its type (not by what the config code declares), and
the probe values each one is tried with: 0, -1, NaN and an absurd value. ``tests/test_config.py``
checks that each probe the config refuses is one ``error:`` line naming the key;
``tests/test_train_cli.py`` trains with the probes it accepts."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import types
import typing

from graspformer_jax import configs as C

#: What a newcomer types by mistake: zero, a negative number, NaN and an absurd size.
PROBES = ("0", "-1", "nan", "1e12")


def _arms(tp) -> tuple:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return tuple(a for a in typing.get_args(tp) if a is not type(None))
    return (tp,)


def is_numeric(tp) -> bool:
    """int or float (not bool), optional or not, or a tuple of them."""
    arms = _arms(tp)
    if len(arms) != 1:
        return False
    tp = arms[0]
    if typing.get_origin(tp) is tuple:
        items = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return bool(items) and all(a in (int, float) for a in items)
    return tp in (int, float)


def numeric_fields(cls=C.TrainConfig, prefix: str = "") -> list[tuple[str, dataclasses.Field]]:
    """``(dotted key, field)`` of every numeric leaf under ``cls``, sections walked."""
    found = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        sections = [a for a in _arms(tp) if dataclasses.is_dataclass(a)]
        if sections:
            found += numeric_fields(sections[0], f"{prefix}{f.name}.")
        elif is_numeric(tp):
            found.append((prefix + f.name, f))
    return found


def probe(key: str, text: str) -> tuple[int, str]:
    """``train --set KEY=TEXT --print-config`` in process: (exit status, stderr)."""
    from experiments import train  # the CLI a user types --set into

    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = train.main(["--set", f"{key}={text}", "--print-config"])
    return code, err.getvalue()


def accepted_probes() -> dict[str, list[str]]:
    """``{key: [probe texts the config accepts]}`` (the others are errors)."""
    accepted: dict[str, list[str]] = {}
    for key, _ in numeric_fields():
        for text in PROBES:
            if probe(key, text)[0] == 0:
                accepted.setdefault(key, []).append(text)
    return accepted
