"""Bounds on what a request to the station's servers (control socket, bench display) may be.

* :func:`loads_bounded`: JSON with a size and a nesting limit, one-line
  :class:`RequestError` instead of a ``RecursionError`` from deep inside.

The bounds on connections (a fixed number served at once, a deadline for
the request phase) are the accept loop's, in :mod:`drivers.unixserver`
(:class:`~drivers.unixserver.WorkerPool`, :class:`~drivers.unixserver.Deadlines`),
which the bench display's HTTP server uses too.
"""

from __future__ import annotations

import json
from typing import Any

#: Deepest nesting of arrays/objects a request may have (ours have two levels).
MAX_JSON_DEPTH = 32


class RequestError(ValueError):
    """A request refused before it is handled: too big, too deep, not JSON."""


def json_depth(data: bytes | str) -> int:
    """Deepest ``[``/``{`` nesting in JSON text (strings skipped), without parsing it."""
    text = data.decode("utf-8", "replace") if isinstance(data, bytes) else data
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def loads_bounded(data: bytes | str, *, max_bytes: int, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads`` with limits.

    Raises
    ------
    RequestError
        Over ``max_bytes``, nested deeper than ``max_depth``, or not JSON (one line).
    """
    if len(data) > max_bytes:
        raise RequestError(f"request over {max_bytes} bytes")
    if json_depth(data) > max_depth:
        raise RequestError(f"request nested deeper than {max_depth} levels")
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RequestError(f"not JSON: {first}") from None
