"""What the web page asks of the station: live state, "scan now", "check out V".

Two ways to reach the station, one interface (:class:`Backend`):

* :class:`InProcessBackend` — the web server runs inside the daemon
  (:func:`station.web.server.start_web_server`): state comes straight from
  the daemon's :class:`station.state.StateBus`, scans go through the
  daemon's control handler.
* :class:`SocketBackend` — ``station web`` as its own process: it polls the
  daemon's ``status`` over the control socket and fans each new snapshot
  out to its page subscribers; scans are the control socket's ``scan``.

Check-out is a history operation in both (as ``station checkout`` does):
head moves in the database, and it is refused while a scan is running, so
a scan in flight never has its parent changed under it.
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from station.errors import DaemonError
from station.state import BUSY_STATES

logger = logging.getLogger(__name__)

#: How often ``station web`` asks the daemon for its state.
POLL_S = 0.25
#: Control handler signature of :meth:`station.daemon.Daemon.handle`.
ControlHandler = Callable[[dict[str, Any], Callable[[dict[str, Any]], None]], None]


class ActionRefused(Exception):
    """The station will not do this now (busy, scanner missing, daemon absent); HTTP 409/503."""

    def __init__(self, message: str, status: int = 409) -> None:
        super().__init__(message)
        self.status = status


class Backend(Protocol):
    def snapshot(self) -> dict[str, Any]: ...
    def subscribe(self) -> queue.Queue[dict[str, Any]]: ...
    def unsubscribe(self, q: queue.Queue[dict[str, Any]]) -> None: ...
    def scan(self) -> dict[str, Any]: ...
    def checkout(self, history: Any, version_id: int) -> Any: ...
    def use_part(self, history: Any, name: str) -> Any: ...
    def close(self) -> None: ...


def _scan_reply(reply: dict[str, Any]) -> dict[str, Any]:
    if not reply.get("ok"):
        raise ActionRefused(str(reply.get("error") or "the station refused the scan"))
    return {"accepted": True, "queued": bool(reply.get("queued")), "ticket": reply.get("ticket")}


def _checkout(history: Any, version_id: int, state: dict[str, Any]) -> Any:
    if state.get("state") in BUSY_STATES:
        raise ActionRefused(f"a scan is running ({state.get('status')}); check out when it has finished")
    version = history.checkout(version_id)
    logger.info("web: head moved to version %d", version.id)
    return version


class InProcessBackend:
    """The daemon's own bus and control handler (same process).

    Parameters
    ----------
    bus : StateBus
    control : callable or path, optional
        :meth:`Daemon.handle` (or anything with its signature), or the
        control socket's path; ``None`` makes "scan now" unavailable.
    """

    def __init__(self, bus: Any, control: ControlHandler | str | Path | None = None) -> None:
        self.bus = bus
        self.control = control

    def snapshot(self) -> dict[str, Any]:
        return self.bus.snapshot()

    def subscribe(self) -> queue.Queue[dict[str, Any]]:
        return self.bus.subscribe()

    def unsubscribe(self, q: queue.Queue[dict[str, Any]]) -> None:
        self.bus.unsubscribe(q)

    def scan(self) -> dict[str, Any]:
        if self.control is None:
            raise ActionRefused("this page was started without a way to trigger scans", 503)
        if callable(self.control):
            replies: list[dict[str, Any]] = []
            self.control({"op": "scan", "wait": False}, replies.append)
            return _scan_reply(replies[0] if replies else {"ok": False, "error": "no answer"})
        return _socket_scan(Path(self.control))

    def checkout(self, history: Any, version_id: int) -> Any:
        version = _checkout(history, version_id, self.snapshot())
        # The daemon reads head from the history at each scan; the bus only tells the page.
        self.bus.update("history:checkout", head=version.id)
        return version

    def use_part(self, history: Any, name: str) -> Any:
        """This station's next scans belong to part ``name``; the page hears its head."""
        part = history.use_part(name)
        self.bus.update("history:part", head=part.head, part=part.name)
        return part

    def close(self) -> None:
        pass


class SocketBackend:
    """Polls a daemon over its control socket (for ``station web`` in its own process)."""

    def __init__(self, socket_path: str | Path, *, poll_s: float = POLL_S) -> None:
        self.socket_path = Path(socket_path)
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self._subscribers: list[queue.Queue[dict[str, Any]]] = []
        self._state = self._offline("not asked yet")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="web-poll", daemon=True)
        self._thread.start()

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return copy.deepcopy(self._state)

    def subscribe(self) -> queue.Queue[dict[str, Any]]:
        q: queue.Queue[dict[str, Any]] = queue.Queue(64)
        with self._lock:
            self._subscribers.append(q)
            q.put_nowait(copy.deepcopy(self._state))
        return q

    def unsubscribe(self, q: queue.Queue[dict[str, Any]]) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    def scan(self) -> dict[str, Any]:
        return _socket_scan(self.socket_path)

    def checkout(self, history: Any, version_id: int) -> Any:
        version = _checkout(history, version_id, self.snapshot())
        with self._lock:
            self._state = {**self._state, "head": version.id, "event": "history:checkout"}
        self._fan_out()
        return version

    def use_part(self, history: Any, name: str) -> Any:
        part = history.use_part(name)
        with self._lock:
            self._state = {**self._state, "head": part.head, "part": part.name, "event": "history:part"}
        self._fan_out()
        return part

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _poll(self) -> None:
        from station.control import request

        while not self._stop.is_set():
            try:
                reply = request(self.socket_path, {"op": "status"}, timeout_s=2.0)
                state = reply["state"] if reply.get("ok") else self._offline(str(reply.get("error")))
            except (DaemonError, OSError, ValueError, KeyError) as exc:
                state = self._offline(str(exc))
            with self._lock:
                old = self._state
                changed = (state.get("seq"), state.get("status"), state.get("state")) != (
                    old.get("seq"), old.get("status"), old.get("state"))
                if changed:
                    self._state = state
            if changed:
                self._fan_out()
            self._stop.wait(self.poll_s)

    def _fan_out(self) -> None:
        with self._lock:
            snap = copy.deepcopy(self._state)
            for q in self._subscribers:
                while True:
                    try:
                        q.put_nowait(snap)
                        break
                    except queue.Full:
                        try:
                            q.get_nowait()  # each snapshot is complete: the newest supersedes
                        except queue.Empty:
                            pass

    @staticmethod
    def _offline(problem: str) -> dict[str, Any]:
        now = time.time()
        return {"seq": -1, "time_s": now, "event": "daemon:unreachable", "state": "offline", "since_s": now,
                "status": f"daemon not answering: {problem}", "progress": None, "head": None,
                "last_version": None, "last_error": problem,
                "scanner": {"connected": False, "identity": None, "problem": "daemon not answering"},
                "queued": 0, "trigger": None}


def _socket_scan(path: Path) -> dict[str, Any]:
    from station.control import request

    try:
        return _scan_reply(request(path, {"op": "scan", "wait": False}, timeout_s=5.0))
    except DaemonError as exc:
        raise ActionRefused(str(exc), 503) from exc
