"""The daemon's state, published on an in-process bus.

The daemon's state-machine thread is the only publisher; anyone in the
process (the control socket's ``watch``, the web page) subscribes and gets a
queue of state dicts. A slow subscriber never blocks the daemon: when its
queue is full the oldest dict is dropped (each dict is a full snapshot, so
the newest is all a late reader needs).

State dict fields (all JSON-safe)::

    seq           int     increases by one per publish
    time_s        float   seconds since the epoch
    event         str     namespaced cause: "station:started", "state:changed",
                          "scan:progress", "scan:committed", "scan:failed",
                          "trigger:received", "trigger:queued", "trigger:refused",
                          "scanner:missing", "scanner:connected", "station:stopping"
    state         str     one of STATES
    since_s       float   when ``state`` was entered
    status        str     one human line ("waiting for pedal", "scanning 12/36",
                          "scanner missing: ...")
    progress      {"done": int, "total": int} or None   views captured this scan
    head          int or None     version the next scan is compared with
    last_version  int or None     id committed by the most recent scan
    last_error    str or None     why the most recent scan failed
    scanner       {"connected": bool, "identity": {...} or None, "problem": str or None}
    queued        int     triggers waiting (0 or 1)
    trigger       {"source": str, "detail": {...}} or None   what started the current scan
    timings       {"stage": str or None, "elapsed_s": float or None, "started_at_s": float or None,
                   "done_s": {stage: s}} or None   the current (or last) cycle's stage times
                  (:mod:`station.timings`: capture, register, detect, reflect, render, commit)
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from typing import Any

logger = logging.getLogger(__name__)

STATES = ("starting", "idle", "capturing", "registering", "detecting", "reflecting", "rendering",
          "committing", "error", "scanner-missing", "stopping")
BUSY_STATES = frozenset({"capturing", "registering", "detecting", "reflecting", "rendering", "committing"})


def initial_state() -> dict[str, Any]:
    now = time.time()
    return {"seq": 0, "time_s": now, "event": "station:starting", "state": "starting", "since_s": now,
            "status": "starting", "progress": None, "head": None, "last_version": None,
            "last_error": None, "scanner": {"connected": False, "identity": None, "problem": None},
            "queued": 0, "trigger": None, "placements": None, "timings": None}


class StateBus:
    """Publish/subscribe of state snapshots.

    Examples
    --------
    >>> bus = StateBus()
    >>> q = bus.subscribe()
    >>> bus.update("state:changed", state="idle", status="waiting for pedal")["state"]
    'idle'
    >>> q.get_nowait()["status"]
    'waiting for pedal'
    """

    def __init__(self, maxsize: int = 64) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[queue.Queue[dict[str, Any]]] = []
        self._maxsize = maxsize
        self._state = initial_state()

    def snapshot(self) -> dict[str, Any]:
        """A copy of the latest state."""
        with self._lock:
            return copy.deepcopy(self._state)

    def subscribe(self) -> queue.Queue[dict[str, Any]]:
        """A queue that gets the current state now and every later one."""
        q: queue.Queue[dict[str, Any]] = queue.Queue(self._maxsize)
        with self._lock:
            self._subscribers.append(q)
            q.put_nowait(copy.deepcopy(self._state))
        return q

    def unsubscribe(self, q: queue.Queue[dict[str, Any]]) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    def update(self, event: str, **changes: Any) -> dict[str, Any]:
        """Merge ``changes`` into the state, stamp it, and send it to every subscriber."""
        with self._lock:
            state = self._state
            if "state" in changes and changes["state"] != state["state"]:
                if changes["state"] not in STATES:
                    raise ValueError(f"unknown state {changes['state']!r}")
                state["since_s"] = time.time()
            state.update(changes)
            state["seq"] += 1
            state["time_s"] = time.time()
            state["event"] = event
            snap = copy.deepcopy(state)
            for q in self._subscribers:
                _put_latest(q, snap)
        logger.debug("state %s: %s (%s)", event, snap["state"], snap["status"])
        return snap


def _put_latest(q: queue.Queue[dict[str, Any]], item: dict[str, Any]) -> None:
    while True:
        try:
            q.put_nowait(item)
            return
        except queue.Full:
            try:
                q.get_nowait()  # drop the oldest snapshot; the new one supersedes it
            except queue.Empty:
                pass
