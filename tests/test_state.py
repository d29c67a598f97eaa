"""The state bus: snapshots to every subscriber, slow readers never block."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from station.control import ControlServer
from station.state import StateBus, StationState, initial_state, offline_state
from station.web.backend import SocketBackend


def test_subscribers_get_current_then_updates() -> None:
    bus = StateBus(maxsize=4)
    q = bus.subscribe()
    assert q.get_nowait()["state"] == "starting"
    bus.update("state:changed", state="idle", status="waiting for pedal")
    snap = q.get_nowait()
    assert (snap["state"], snap["status"], snap["event"]) == ("idle", "waiting for pedal", "state:changed")
    assert snap["seq"] == 1


def test_a_full_queue_keeps_the_newest() -> None:
    bus = StateBus(maxsize=2)
    q = bus.subscribe()
    for done in range(10):
        bus.update("scan:progress", state="capturing", progress={"done": done, "total": 10})
    items = [q.get_nowait(), q.get_nowait()]
    assert q.empty()
    assert items[-1]["progress"] == {"done": 9, "total": 10}
    bus.unsubscribe(q)
    bus.update("state:changed", state="idle")
    assert q.empty()


def test_unknown_state_is_refused() -> None:
    with pytest.raises(ValueError):
        StateBus().update("state:changed", state="dancing")


def test_offline_state_has_every_field_of_the_online_one() -> None:
    online, offline = initial_state(), offline_state("connection refused")
    assert set(offline) == set(online) == set(StationState.__annotations__)
    assert offline["state"] == "offline" and offline["placements"] is None
    assert offline["status"] == "daemon not answering: connection refused"


def _next(q: queue.Queue[StationState], want: Callable[[StationState], bool],
          timeout_s: float = 10.0) -> StationState:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = q.get(timeout=0.2)
        except queue.Empty:
            continue
        if want(state):
            return state
    raise AssertionError("no such state within the time-out")


def test_station_web_fans_out_the_daemons_state_through_the_same_bus(tmp_path: Path) -> None:
    """SocketBackend polls a real control socket; its page subscribers see what the daemon's bus holds."""
    daemon_bus = StateBus()
    daemon_bus.update("state:changed", state="idle", status="waiting for pedal")

    def handler(request: dict[str, Any], send: Callable[[dict[str, Any]], None]) -> None:
        send({"ok": True, "state": daemon_bus.snapshot()})

    server = ControlServer(tmp_path / "control.sock", handler)
    server.start()
    backend = SocketBackend(server.path, poll_s=0.05)
    try:
        page = backend.subscribe()
        assert _next(page, lambda s: s["status"] == "waiting for pedal")["state"] == "idle"
        daemon_bus.update("scan:placement", state="idle", status="placement 1 of 2",
                          placements={"done": 1, "total": 2})
        seen = _next(page, lambda s: s["event"] == "scan:placement")
        assert seen["placements"] == {"done": 1, "total": 2}
        server.stop()
        gone = _next(page, lambda s: s["state"] == "offline")
        assert set(gone) == set(seen) and gone["status"].startswith("daemon not answering")
    finally:
        backend.close()
        server.stop()
