"""The few statistics the studies report: mean and sample standard deviation, and
percentages as they are printed in their tables (accuracies are fractions in [0, 1])."""

from __future__ import annotations

import statistics
from collections.abc import Iterable, Mapping


def mean_std(values: Iterable[float | None]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (ddof 1; 0 for one value) of the values that are
    not None; ``(None, None)`` when there is none."""
    kept = [float(v) for v in values if v is not None]
    if not kept:
        return None, None
    return statistics.fmean(kept), (statistics.stdev(kept) if len(kept) > 1 else 0.0)


def pct(fraction: float) -> str:
    """``0.8714`` -> ``"87.1"`` (percent, one decimal)."""
    return f"{100 * fraction:.1f}"


def pct_pm(mean: float | None, std: float | None) -> str:
    """``(0.871, 0.098)`` -> ``"87.1 ± 9.8"`` (percent); ``""`` for a missing mean."""
    return "" if mean is None else f"{pct(mean)} ± {pct(std)}"


def pct_pm_of(stat: Mapping) -> str:
    """:func:`pct_pm` of a ``{"mean": ..., "std": ...}`` record."""
    return pct_pm(stat["mean"], stat["std"])


def signed_points(fraction: float) -> str:
    """A difference in percentage points with its sign (``+4.3``; ``0.0``, never ``-0.0``)."""
    points = round(100 * fraction, 1) + 0.0
    return f"{points:+.1f}" if points else "0.0"
