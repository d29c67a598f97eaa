"""Bounds shared by the station's two servers (control socket, bench display).

* :class:`WorkerPool`: at most ``workers`` connections served at once, by a
  fixed pool of threads; a connection beyond that is answered "busy" at
  once by the accepting thread and closed (no thread, no queue).
* :class:`Deadlines`: one thread that shuts down any connection still
  sending its request ``timeout_s`` after it began (idle, half-sent, or
  dripping a byte at a time). A connection that has sent its request and is
  being answered (a ``scan --wait``, the page's event stream) is not timed.
* :func:`loads_bounded`: JSON with a size and a nesting limit, one-line
  :class:`RequestError` instead of a ``RecursionError`` from deep inside.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import logging
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

logger = logging.getLogger(__name__)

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


class Deadlines:
    """Shuts down sockets whose request phase outlived its deadline (one thread for all).

    Parameters
    ----------
    name : str
        Thread name.
    clock : callable, optional
        Monotonic seconds.
    """

    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Condition()
        self._heap: list[tuple[float, int, socket.socket]] = []
        self._armed: dict[int, int] = {}  # id(sock) -> entry number still in force
        self._count = itertools.count()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def arm(self, sock: socket.socket, timeout_s: float) -> None:
        """Shut ``sock`` down unless :meth:`disarm` is called within ``timeout_s``."""
        with self._lock:
            n = next(self._count)
            self._armed[id(sock)] = n
            heapq.heappush(self._heap, (self._clock() + timeout_s, n, sock))
            self._lock.notify()

    def disarm(self, sock: socket.socket) -> None:
        with self._lock:
            self._armed.pop(id(sock), None)

    def close(self) -> None:
        with self._lock:
            self._closing = True
            self._lock.notify()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        with self._lock:
            while not self._closing:
                now = self._clock()
                while self._heap and self._heap[0][0] <= now:
                    _, n, sock = heapq.heappop(self._heap)
                    if self._armed.get(id(sock)) == n:
                        del self._armed[id(sock)]
                        with contextlib.suppress(OSError):
                            sock.shutdown(socket.SHUT_RDWR)  # the handler's read ends; it closes
                while self._heap and self._heap[0][1] != self._armed.get(id(self._heap[0][2])):
                    heapq.heappop(self._heap)  # disarmed entries
                wait_s = (self._heap[0][0] - now) if self._heap else None
                self._lock.wait(timeout=wait_s)


class WorkerPool:
    """At most ``workers`` connections handled at once by a fixed pool of threads.

    Parameters
    ----------
    workers : int
    name : str
        Prefix of the worker threads' names.
    """

    def __init__(self, workers: int, name: str) -> None:
        self.workers = workers
        self._slots = threading.BoundedSemaphore(workers)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)

    def submit(self, work: Callable[[], None]) -> bool:
        """Run ``work`` on a free worker; False (and nothing run) when all are busy."""
        if not self._slots.acquire(blocking=False):
            return False

        def run() -> None:
            try:
                work()
            except Exception:  # a handler's bug must not leak its slot
                logger.exception("connection handler failed")
            finally:
                self._slots.release()

        try:
            self._pool.submit(run)
        except RuntimeError:  # shut down meanwhile
            self._slots.release()
            return False
        return True

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
