"""Plain JSON values from what the stages hand each other (numpy, dataclasses, paths).

One conversion for every JSON the project writes: ``changes.json``, the CLI's
``--json`` output, the control socket, the web API, history records, the
simulated scanner's socket. It lives at the bottom (``core.io``) because the
core writes JSON too and may import nothing above it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any


def jsonable(value: Any) -> Any:
    """A copy of ``value`` made of dicts, lists, strings, numbers, booleans and None.

    * a dataclass instance becomes a dict of its fields;
    * a mapping becomes a dict with ``str`` keys; a list, tuple or set a list;
    * a numpy array its nested list, a numpy scalar the Python number or bool;
    * a float NaN or infinity becomes None (JSON has neither);
    * a path becomes its string.

    Anything else is returned as it is (``json.dumps`` then refuses what it cannot write).
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [jsonable(v) for v in value]
    if isinstance(value, bool):
        return value
    if isinstance(value, float):  # numpy's float64 is one too: made a plain float
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, PurePath):
        return str(value)
    # numpy is looked up, not imported: a process that never loaded it (the
    # CLI's history listing) holds no numpy value, and importing it costs ~0.1 s.
    np = sys.modules.get("numpy")
    if np is not None:
        if isinstance(value, np.ndarray):
            return jsonable(value.tolist())
        if isinstance(value, np.bool_):
            return bool(value)
        if isinstance(value, np.integer):
            return int(value)
        if isinstance(value, np.floating):
            f = float(value)
            return f if math.isfinite(f) else None
    return value


def dumps(value: Any, *, indent: int | None = None) -> str:
    """``json.dumps`` of :func:`jsonable` (``value``); never writes NaN."""
    return json.dumps(jsonable(value), indent=indent, allow_nan=False)
