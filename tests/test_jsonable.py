"""The one JSON conversion (core.io.jsonable) turns what the stages hand each other into plain JSON."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from core.io.jsonable import dumps, jsonable


@dataclass(frozen=True)
class _Inner:
    distance_mm: np.float64
    where: Path


@dataclass(frozen=True)
class _Outer:
    name: str
    inner: _Inner
    counts: np.ndarray
    flags: tuple[np.bool_, ...]
    extra: dict[int, float] = field(default_factory=dict)


def test_numpy_dataclasses_paths_and_non_finite_floats_become_plain_json() -> None:
    value = _Outer("part", _Inner(np.float64(1.25), Path("/tmp/scan.ply")),
                   np.array([[1, 2], [3, 4]], dtype=np.int32), (np.bool_(True), np.bool_(False)),
                   {7: float("nan"), 8: np.float32(np.inf), 9: 0.5})
    plain = jsonable(value)
    assert plain == {"name": "part", "inner": {"distance_mm": 1.25, "where": "/tmp/scan.ply"},
                     "counts": [[1, 2], [3, 4]], "flags": [True, False],
                     "extra": {"7": None, "8": None, "9": 0.5}}
    # Every leaf is a plain Python value (json.dumps would take a numpy float, not an int64).
    assert type(plain["counts"][0][0]) is int and type(plain["inner"]["distance_mm"]) is float
    assert type(plain["flags"][0]) is bool
    assert json.loads(dumps(value)) == plain


def test_plain_values_pass_through_and_nan_never_reaches_the_text() -> None:
    assert jsonable({"a": [1, "x", None, True]}) == {"a": [1, "x", None, True]}
    assert jsonable(np.int64(3)) == 3 and jsonable(np.float32(-np.inf)) is None
    assert jsonable({1}) == [1]
    assert dumps([np.nan, np.array([np.nan, 1.0])]) == "[null, [null, 1.0]]"
    assert dumps({"k": 1}, indent=2) == '{\n  "k": 1\n}'


def test_what_json_cannot_hold_is_still_refused() -> None:
    with pytest.raises(TypeError):
        dumps({"obj": object()})
