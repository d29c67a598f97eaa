"""Keeping stdout clean for machine-readable output."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np


def to_jsonable(value: Any) -> Any:
    """Turn numpy arrays and scalars (and NaN) into plain JSON values."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating | float):
        f = float(value)
        return f if np.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    return value


@contextlib.contextmanager
def stdout_reserved() -> Iterator[Any]:
    """Point file descriptor 1 at stderr while the body runs.

    Libraries that write to stdout from C++ (Open3D) cannot be silenced
    from Python alone, so the descriptor itself is moved. Yields a text
    stream bound to the real stdout for the one JSON object.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    real = os.fdopen(os.dup(saved), "w")
    try:
        yield real
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        real.flush()
        real.close()


def print_json(stream: Any, obj: Any) -> None:
    """Write one JSON object and a newline."""
    stream.write(json.dumps(to_jsonable(obj), allow_nan=False))
    stream.write("\n")
    stream.flush()
