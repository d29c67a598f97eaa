"""The one accept loop (drivers.unixserver): its limits, its deadlines, its start and stop."""

from __future__ import annotations

import contextlib
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.unixserver import SocketInUseError, UnixServer

WORKERS = 2
TIMEOUT_S = 0.3


def _echo_line(server_box: list[UnixServer], release: threading.Event):
    def serve(conn: socket.socket) -> None:
        data = b""
        while not data.endswith(b"\n"):
            chunk = conn.recv(64)
            if not chunk:
                return
            data += chunk
        server_box[0].request_read(conn)
        release.wait(10)  # hold the worker, as a scan --wait does
        conn.sendall(b"echo " + data)
    return serve


@pytest.fixture
def held(tmp_path: Path) -> Iterator[tuple[UnixServer, threading.Event]]:
    box: list[UnixServer] = []
    release = threading.Event()
    server = UnixServer(tmp_path / "s.sock", _echo_line(box, release), name="test-sock", backlog=8,
                        workers=WORKERS, busy=lambda conn: conn.send(b"busy\n"),
                        request_timeout_s=TIMEOUT_S, mode=0o600)
    box.append(server)
    server.start()
    yield server, release
    release.set()
    server.stop()


def _connect(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(5.0)
    sock.connect(str(path))
    return sock


def _read_all(sock: socket.socket) -> bytes:
    data = b""
    while chunk := sock.recv(4096):
        data += chunk
    return data


def _read_until_cut(sock: socket.socket) -> bytes:
    """What arrives before the server ends the connection, by a close or a reset.

    A connection cut off while bytes the client sent were still unread on
    the server's side ends in a reset, not an end of file (the kernel's
    choice, by how far the server's thread got before the deadline).
    """
    try:
        return _read_all(sock)
    except ConnectionResetError:
        return b""


def test_workers_beyond_the_limit_are_told_busy_and_the_held_ones_are_answered(
        held: tuple[UnixServer, threading.Event]) -> None:
    server, release = held
    assert stat.S_IMODE(server.path.stat().st_mode) == 0o600
    assert [p.name for p in server.path.parent.iterdir()] == ["s.sock"]  # the temporary name is gone
    clients = [_connect(server.path) for _ in range(WORKERS)]
    for i, sock in enumerate(clients):
        sock.sendall(f"hello {i}\n".encode())
    time.sleep(0.2)
    extra = _connect(server.path)
    assert _read_all(extra) == b"busy\n"  # at once, from the accepting thread
    release.set()
    assert [_read_all(s) for s in clients] == [f"echo hello {i}\n".encode() for i in range(WORKERS)]
    for sock in [*clients, extra]:
        sock.close()


def test_an_idle_or_half_sent_request_is_cut_off_at_its_deadline(
        held: tuple[UnixServer, threading.Event]) -> None:
    server, release = held
    release.set()
    idle, half = _connect(server.path), _connect(server.path)
    half.sendall(b"no newline yet")
    started = time.monotonic()
    with idle, half:
        assert _read_until_cut(idle) == b"" and _read_until_cut(half) == b""
    assert time.monotonic() - started < TIMEOUT_S + 1.5
    # A request sent in time is answered: its deadline was disarmed.
    assert _ask_when_free(server.path, b"ping\n") == b"echo ping\n"


def _ask_when_free(path: Path, request: bytes, *, within_s: float = 3.0) -> bytes:
    """The answer to ``request``, asked again while the server says it is busy.

    A client sees its connection cut (the deadline shuts the socket down)
    before the worker that held it has returned its slot, so a connection
    made at once may still find every worker taken: it is told busy and
    closed, possibly before the request is written (a broken pipe).
    """
    deadline = time.monotonic() + within_s
    while True:
        with _connect(path) as sock:
            try:
                sock.sendall(request)
                answer = _read_all(sock)
            except (BrokenPipeError, ConnectionResetError):
                answer = b"busy\n"
        if answer != b"busy\n" or time.monotonic() > deadline:
            return answer
        time.sleep(0.05)


def test_stop_wakes_the_accept_and_drops_or_keeps_live_connections(tmp_path: Path) -> None:
    for drop in (True, False):
        ended = threading.Event()

        def serve(conn: socket.socket, ended: threading.Event = ended) -> None:
            conn.recv(64)  # blocks until the peer writes or the server shuts it down
            ended.set()

        server = UnixServer(tmp_path / f"{drop}.sock", serve, name="test-stop", backlog=4, workers=4,
                            drop_connections_on_stop=drop)
        server.start()
        with _connect(server.path):
            time.sleep(0.1)
            started = time.monotonic()
            server.stop()
            assert time.monotonic() - started < 1.0  # accept() woken, not polled out
            assert not server.path.exists()
            assert ended.wait(2.0) is drop


def test_a_live_server_is_refused_and_a_stale_socket_replaced(tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))  # bound, never listening: what a killed server leaves
    stale.close()

    def answers(p: Path) -> bool:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
            return probe.connect_ex(str(p)) == 0

    def one(conn: socket.socket) -> None:
        with contextlib.suppress(BrokenPipeError):  # the probe hangs up at once
            conn.sendall(b"1")

    first = UnixServer(path, one, name="t1", backlog=4, workers=1, in_use=answers)
    first.start()
    try:
        with _connect(path) as sock:
            assert _read_all(sock) == b"1"
        second = UnixServer(path, lambda conn: None, name="t2", backlog=4, workers=1, in_use=answers)
        with pytest.raises(SocketInUseError, match="already listening"):
            second.start()
    finally:
        first.stop()
