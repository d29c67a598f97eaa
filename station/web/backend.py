"""What the web page asks of the station: live state, "scan now", "check out V".

Two ways to reach the station, one interface (:class:`Backend`):

* :class:`InProcessBackend` — the web server runs inside the daemon
  (:func:`station.web.server.start_web_server`): state comes straight from
  the daemon's :class:`station.state.StateBus`, scans go through the
  daemon's control handler.
* :class:`SocketBackend` — ``station web`` as its own process: it polls the
  daemon's ``status`` over the control socket and keeps it in a
  :class:`~station.state.StateBus` of its own, the same fan-out as the
  daemon's (so both give the page the same :class:`~station.state.StationState`);
  scans are the control socket's ``scan``.

Check-out is a history operation in both (as ``station checkout`` does):
head moves in the database, and it is refused while a scan is running, so
a scan in flight never has its parent changed under it.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, cast

from station.errors import DaemonError
from station.history import History, Part, Version
from station.state import BUSY_STATES, StateBus, StationState, offline_state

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
    def snapshot(self) -> StationState: ...
    def subscribe(self) -> queue.Queue[StationState]: ...
    def unsubscribe(self, q: queue.Queue[StationState]) -> None: ...
    def scan(self) -> dict[str, Any]: ...
    def checkout(self, history: History, version_id: int) -> Version: ...
    def use_part(self, history: History, name: str) -> Part: ...
    def close(self) -> None: ...


def _scan_reply(reply: dict[str, Any]) -> dict[str, Any]:
    if not reply.get("ok"):
        raise ActionRefused(str(reply.get("error") or "the station refused the scan"))
    return {"accepted": True, "queued": bool(reply.get("queued")), "ticket": reply.get("ticket")}


def _checkout(history: History, version_id: int, state: StationState) -> Version:
    if state["state"] in BUSY_STATES:
        raise ActionRefused(f"a scan is running ({state['status']}); check out when it has finished")
    version = history.checkout(version_id)
    logger.info("web: head moved to version %d", version.id)
    return version


class _BusBackend:
    """What both backends do with their :class:`StateBus`: the page's state, check-out, parts."""

    bus: StateBus

    def snapshot(self) -> StationState:
        return self.bus.snapshot()

    def subscribe(self) -> queue.Queue[StationState]:
        return self.bus.subscribe()

    def unsubscribe(self, q: queue.Queue[StationState]) -> None:
        self.bus.unsubscribe(q)

    def checkout(self, history: History, version_id: int) -> Version:
        version = _checkout(history, version_id, self.snapshot())
        # The daemon reads head from the history at each scan; the bus only tells the page.
        self.bus.update("history:checkout", head=version.id)
        return version

    def use_part(self, history: History, name: str) -> Part:
        """This station's next scans belong to part ``name``; the page hears its head."""
        part = history.use_part(name)
        self.bus.update("history:part", head=part.head, part=part.name)
        return part


class InProcessBackend(_BusBackend):
    """The daemon's own bus and control handler (same process).

    Parameters
    ----------
    bus : StateBus
    control : callable or path, optional
        :meth:`Daemon.handle` (or anything with its signature), or the
        control socket's path; ``None`` makes "scan now" unavailable.
    """

    def __init__(self, bus: StateBus, control: ControlHandler | str | Path | None = None) -> None:
        self.bus = bus
        self.control = control

    def scan(self) -> dict[str, Any]:
        if self.control is None:
            raise ActionRefused("this page was started without a way to trigger scans", 503)
        if callable(self.control):
            replies: list[dict[str, Any]] = []
            self.control({"op": "scan", "wait": False}, replies.append)
            return _scan_reply(replies[0] if replies else {"ok": False, "error": "no answer"})
        return _socket_scan(Path(self.control))

    def close(self) -> None:
        pass


class SocketBackend(_BusBackend):
    """Polls a daemon over its control socket (for ``station web`` in its own process)."""

    def __init__(self, socket_path: str | Path, *, poll_s: float = POLL_S) -> None:
        self.socket_path = Path(socket_path)
        self.poll_s = poll_s
        self.bus = StateBus(state=offline_state("not asked yet"))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="web-poll", daemon=True)
        self._thread.start()

    def scan(self) -> dict[str, Any]:
        return _socket_scan(self.socket_path)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _poll(self) -> None:
        from station.control import request

        while not self._stop.is_set():
            try:
                reply = request(self.socket_path, {"op": "status"}, timeout_s=2.0)
                state = (cast(StationState, reply["state"]) if reply.get("ok")
                         else offline_state(str(reply.get("error"))))
            except (DaemonError, OSError, ValueError, KeyError) as exc:
                state = offline_state(str(exc))
            old = self.bus.snapshot()  # only this thread replaces it
            if _version(state) != _version(old):
                self.bus.replace(state)
            self._stop.wait(self.poll_s)


def _version(state: StationState) -> tuple[Any, ...]:
    # .get: a reply is the daemon's JSON, not checked field by field.
    return state.get("seq"), state.get("status"), state.get("state")


def _socket_scan(path: Path) -> dict[str, Any]:
    from station.control import request

    try:
        return _scan_reply(request(path, {"op": "scan", "wait": False}, timeout_s=5.0))
    except DaemonError as exc:
        raise ActionRefused(str(exc), 503) from exc
