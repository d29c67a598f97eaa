"""Grouping benchmark rows into per-class summary tables (Markdown via :mod:`bench.results`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def finite(values: Sequence[float]) -> np.ndarray:
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return a[np.isfinite(a)]


def median(values: Sequence[float]) -> float:
    a = finite(values)
    return float(np.median(a)) if len(a) else float("nan")


def share(flags: Sequence[bool]) -> str:
    """``"k / n (p %)"``; ``"-"`` for no cases."""
    n = len(flags)
    if n == 0:
        return "-"
    k = int(sum(bool(f) for f in flags))
    return f"{k} / {n} ({100.0 * k / n:.0f} %)"


def grouped(rows: Sequence[Any], key: Callable[[Any], tuple], summarise: Callable[[list[Any]], list[object]]
            ) -> list[list[object]]:
    """One output row per distinct ``key(row)`` (sorted), the key's fields then ``summarise(group)``."""
    groups: dict[tuple, list[Any]] = {}
    for row in rows:
        groups.setdefault(key(row), []).append(row)
    return [[*k, *summarise(g)] for k, g in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0])))]


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("**pass**" if ok else "**FAIL**")
