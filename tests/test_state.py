"""The state bus: snapshots to every subscriber, slow readers never block."""

from __future__ import annotations

import pytest

from station.state import StateBus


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
