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
    placements    {"done": int, "total": int} or None   placements kept for the next version
    branch        str or None     the last commit's branch note (it lost a head race)
    part          str or None     the part the last commit (or ``station part use``) was for

The fields are typed by :class:`StationState`; :class:`StateChanges` is what
one publish may change. :func:`initial_state` and :func:`offline_state` (what
``station web`` shows while the daemon does not answer) build the same dict.
:class:`StateBus` is the one fan-out: the daemon's bus, and the copy
``station web`` keeps of the daemon's state (:class:`station.web.backend.SocketBackend`).
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from typing import Any, TypedDict, Unpack

logger = logging.getLogger(__name__)

STATES = ("starting", "idle", "capturing", "registering", "detecting", "reflecting", "rendering",
          "committing", "error", "scanner-missing", "stopping")
BUSY_STATES = frozenset({"capturing", "registering", "detecting", "reflecting", "rendering", "committing"})
#: The state ``station web`` shows while the daemon does not answer (never the daemon's own).
OFFLINE = "offline"


class Count(TypedDict):
    """``progress`` (views captured) and ``placements`` (placements kept)."""

    done: int
    total: int


class ScannerState(TypedDict):
    connected: bool
    identity: dict[str, Any] | None
    problem: str | None


class TriggerState(TypedDict):
    source: str
    detail: dict[str, Any]


class StateChanges(TypedDict, total=False):
    """What one :meth:`StateBus.update` may change (the fields of :class:`StationState`).

    The same fields written twice: a TypedDict cannot inherit its keys as
    optional from a total one. The type checker holds the two together
    (:func:`initial_state` must fill a whole :class:`StationState`; each
    ``update(**changes)`` must name fields of this one).
    """

    state: str
    status: str
    progress: Count | None
    head: int | None
    last_version: int | None
    last_error: str | None
    scanner: ScannerState
    queued: int
    trigger: TriggerState | None
    placements: Count | None
    timings: dict[str, Any] | None
    branch: str | None
    part: str | None


class StationState(TypedDict):
    """One snapshot of the station, as published (see the module docstring)."""

    seq: int
    time_s: float
    event: str
    state: str
    since_s: float
    status: str
    progress: Count | None
    head: int | None
    last_version: int | None
    last_error: str | None
    scanner: ScannerState
    queued: int
    trigger: TriggerState | None
    placements: Count | None
    timings: dict[str, Any] | None
    branch: str | None
    part: str | None


def initial_state() -> StationState:
    now = time.time()
    return {"seq": 0, "time_s": now, "event": "station:starting", "state": "starting", "since_s": now,
            "status": "starting", "progress": None, "head": None, "last_version": None,
            "last_error": None, "scanner": {"connected": False, "identity": None, "problem": None},
            "queued": 0, "trigger": None, "placements": None, "timings": None, "branch": None,
            "part": None}


def offline_state(problem: str) -> StationState:
    """What is known while the daemon does not answer: nothing but why."""
    state = initial_state()
    state["seq"], state["event"], state["state"] = -1, "daemon:unreachable", OFFLINE
    state["status"], state["last_error"] = f"daemon not answering: {problem}", problem
    state["scanner"] = {"connected": False, "identity": None, "problem": "daemon not answering"}
    return state


class StateBus:
    """The latest state and a queue per subscriber (publish/subscribe of whole snapshots).

    Parameters
    ----------
    maxsize : int
        Snapshots a subscriber's queue holds; when full the oldest is dropped.
    state : StationState, optional
        The first state (default :func:`initial_state`).

    Examples
    --------
    >>> bus = StateBus()
    >>> q = bus.subscribe()
    >>> bus.update("state:changed", state="idle", status="waiting for pedal")["state"]
    'idle'
    >>> q.get_nowait()["status"]
    'waiting for pedal'
    """

    def __init__(self, maxsize: int = 64, state: StationState | None = None) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[queue.Queue[StationState]] = []
        self._maxsize = maxsize
        self._state = state if state is not None else initial_state()

    def snapshot(self) -> StationState:
        """A copy of the latest state."""
        with self._lock:
            return copy.deepcopy(self._state)

    def subscribe(self) -> queue.Queue[StationState]:
        """A queue that gets the current state now and every later one."""
        q: queue.Queue[StationState] = queue.Queue(self._maxsize)
        with self._lock:
            self._subscribers.append(q)
            q.put_nowait(copy.deepcopy(self._state))
        return q

    def unsubscribe(self, q: queue.Queue[StationState]) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    def update(self, event: str, **changes: Unpack[StateChanges]) -> StationState:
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
            snap = self._fan_out()
        logger.debug("state %s: %s (%s)", event, snap["state"], snap["status"])
        return snap

    def replace(self, state: StationState) -> None:
        """Take a whole snapshot made elsewhere (the daemon's, as ``station web`` polls it) and send it."""
        with self._lock:
            self._state = copy.deepcopy(state)
            self._fan_out()

    def _fan_out(self) -> StationState:
        snap = copy.deepcopy(self._state)
        for q in self._subscribers:
            _put_latest(q, snap)
        return snap


def _put_latest(q: queue.Queue[StationState], item: StationState) -> None:
    while True:
        try:
            q.put_nowait(item)
            return
        except queue.Full:
            try:
                q.get_nowait()  # drop the oldest snapshot; the new one supersedes it
            except queue.Empty:
                pass
