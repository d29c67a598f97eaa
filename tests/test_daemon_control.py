"""The control socket: JSON lines, permissions, several replies, no daemon."""

from __future__ import annotations

import stat
import threading
from pathlib import Path

import pytest

from station.control import ControlServer, request, stream
from station.errors import DaemonError


def handler(message: dict, send) -> None:
    if message.get("op") == "ping":
        send({"ok": True})
    elif message.get("op") == "count":
        for i in range(int(message["n"])):
            send({"ok": True, "i": i})
    else:
        raise RuntimeError("boom")


@pytest.fixture
def server(tmp_path: Path):
    srv = ControlServer(tmp_path / "run" / "control.sock", handler, mode=0o660)
    srv.start()
    yield srv
    srv.stop()


def test_requests_and_streams(server: ControlServer) -> None:
    assert request(server.path, {"op": "ping"}) == {"ok": True}
    replies = list(stream(server.path, {"op": "count", "n": 3}, timeout_s=0.5))
    assert [r["i"] for r in replies] == [0, 1, 2]
    reply = request(server.path, {"op": "explode"})
    assert reply["ok"] is False and "boom" in reply["error"]
    assert stat.S_IMODE(server.path.stat().st_mode) == 0o660


def test_concurrent_clients(server: ControlServer) -> None:
    results = []

    def ask() -> None:
        results.append(request(server.path, {"op": "ping"}))

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [{"ok": True}] * 8


def test_second_server_refused_and_stale_socket_replaced(server: ControlServer, tmp_path: Path) -> None:
    with pytest.raises(DaemonError, match="already listening"):
        ControlServer(server.path, handler).start()
    server.stop()
    server.path.touch()  # a stale file, as a SIGKILLed daemon leaves
    again = ControlServer(server.path, handler)
    again.start()
    assert request(again.path, {"op": "ping"})["ok"]
    again.stop()


def test_no_daemon_is_a_daemon_error(tmp_path: Path) -> None:
    with pytest.raises(DaemonError, match="no daemon"):
        request(tmp_path / "none.sock", {"op": "ping"})
