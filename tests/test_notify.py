"""sd_notify over a datagram socket named in NOTIFY_SOCKET (no systemd needed)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from station.notify import Notifier


def receive(sock: socket.socket) -> dict[str, str]:
    data = sock.recv(4096).decode()
    return dict(line.split("=", 1) for line in data.splitlines())


def test_protocol_lines_arrive(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(2)
        notifier = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000"})
        assert notifier.watchdog_interval_s() == 2.0
        assert notifier.ready("waiting for pedal")
        msg = receive(sock)
        assert msg["READY"] == "1" and msg["STATUS"] == "waiting for pedal"
        assert msg["MAINPID"] == str(os.getpid())
        notifier.status("scanning 12/36")
        assert receive(sock) == {"STATUS": "scanning 12/36"}
        assert notifier.status("scanning 12/36")  # unchanged: nothing sent
        notifier.watchdog()
        assert receive(sock) == {"WATCHDOG": "1"}
        notifier.stopping()
        assert receive(sock)["STOPPING"] == "1"
        notifier.close()


def test_abstract_socket_name() -> None:
    name = f"scan-station-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + name)
        sock.settimeout(2)
        notifier = Notifier({"NOTIFY_SOCKET": "@" + name})
        notifier.watchdog()
        assert receive(sock) == {"WATCHDOG": "1"}
        notifier.close()


def test_without_systemd_everything_is_a_no_op() -> None:
    notifier = Notifier({})
    assert not notifier.enabled
    assert not notifier.ready("x")
    assert notifier.watchdog_interval_s() == 0.0
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "10", "WATCHDOG_PID": "1"}).watchdog_usec == 0


def test_a_listener_that_stops_reading_never_blocks(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        notifier = Notifier({"NOTIFY_SOCKET": str(path)})
        for i in range(200):  # far beyond the kernel's datagram queue (net.unix.max_dgram_qlen)
            notifier.status(f"scanning {i}/200")
        assert notifier.dropped > 0
        sock.settimeout(1)
        assert receive(sock) == {"STATUS": "scanning 0/200"}
        notifier.close()
