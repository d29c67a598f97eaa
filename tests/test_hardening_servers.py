"""Bounded servers: the control socket and the bench display under idle, half-sent and hostile clients.

Both servers run for real (a :class:`ControlServer` on a Unix socket, the
web server on a loopback port) with short time-outs, so the tests are fast:
1,000 idle connections must not raise the process's thread count beyond
the worker pool and must all be closed after the time-out; a request sent a
byte at a time is cut off at its deadline; JSON nested 30,000 deep gets a
one-line error reply, not a RecursionError.
"""

from __future__ import annotations

import json
import os
import selectors
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_web_common import http, make_station

from station.control import ControlServer, request
from station.state import StateBus
from station.web.security import CSRF_HEADER
from station.web.server import start_web_server

TIMEOUT_S = 0.5
WORKERS = 4
CONNECTIONS = 1000
#: The second account runs the stdlib only, with a Python it may execute.
SYSTEM_PYTHON = "/usr/bin/python3"


def os_threads() -> int:
    """Threads of this process as the kernel counts them (native ones included)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    raise AssertionError("no Threads: line in /proc/self/status")


def ping(req: dict[str, Any], send: Any) -> None:
    send({"ok": True, "op": req.get("op")})


@pytest.fixture
def control(tmp_path: Path) -> Iterator[ControlServer]:
    server = ControlServer(tmp_path / "control.sock", ping, timeout_s=TIMEOUT_S, workers=WORKERS)
    server.start()
    yield server
    server.stop()


def open_idle(connect: Any, n: int) -> list[socket.socket]:
    socks = []
    for _ in range(n):
        sock = connect()
        socks.append(sock)
    return socks


def wait_all_closed(socks: list[socket.socket], timeout_s: float) -> tuple[int, list[bytes]]:
    """Read every socket until the server closes it: (how many closed, what they were sent)."""
    sel = selectors.DefaultSelector()
    got: dict[int, bytes] = {}
    for sock in socks:
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ)
        got[sock.fileno()] = b""
    closed = 0
    deadline = time.monotonic() + timeout_s
    while closed < len(socks) and time.monotonic() < deadline:
        for key, _ in sel.select(timeout=0.2):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            try:
                data = sock.recv(4096)
            except (ConnectionResetError, BlockingIOError):
                data = b""
            if data:
                got[sock.fileno()] += data
                continue
            sel.unregister(sock)
            closed += 1
    sel.close()
    return closed, list(got.values())


def _connect_past_a_full_backlog(sock: socket.socket, path: Path, timeout_s: float = 10.0) -> None:
    """Connect as a client does: a Unix socket's full listen backlog answers EAGAIN, so wait and retry."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            sock.connect(str(path))
            return
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def test_control_socket_1000_idle_connections(control: ControlServer) -> None:
    before = os_threads()
    socks = []
    peak = before
    try:
        for _ in range(CONNECTIONS):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(5.0)
            _connect_past_a_full_backlog(sock, control.path)
            socks.append(sock)
            peak = max(peak, os_threads())
        # A worker pool, not a thread per connection.
        assert peak - before <= WORKERS + 2, (before, peak)
        started = time.monotonic()
        closed, replies = wait_all_closed(socks, timeout_s=10 * TIMEOUT_S + 5)
        took_s = time.monotonic() - started
        assert closed == CONNECTIONS, f"{CONNECTIONS - closed} idle connections still open after {took_s:.1f} s"
        busy = [r for r in replies if r]
        # The pool's few were closed at their deadline, the rest told "busy" at once.
        assert len(busy) >= CONNECTIONS - 2 * WORKERS * 10
        assert all(json.loads(r)["error"].startswith("busy:") for r in busy)
    finally:
        for sock in socks:
            sock.close()
    # And the server still answers.
    assert request(control.path, {"op": "ping"})["ok"] is True
    assert os_threads() - before <= WORKERS + 2


def test_control_socket_half_sent_and_dripped_requests_are_cut_off(control: ControlServer) -> None:
    half = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    half.connect(str(control.path))
    half.sendall(b'{"op": "pi')
    drip = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    drip.connect(str(control.path))
    started = time.monotonic()
    stop = threading.Event()

    def dripping() -> None:
        for byte in b'{"op": "ping", "padding": "' + b"x" * 200:
            if stop.is_set():
                return
            try:
                drip.send(bytes([byte]))
            except OSError:
                return
            time.sleep(0.02)

    thread = threading.Thread(target=dripping, daemon=True)
    thread.start()
    try:
        closed, replies = wait_all_closed([half, drip], timeout_s=5.0)
        took_s = time.monotonic() - started
        assert closed == 2 and replies == [b"", b""]
        # Each byte arrived well within the time-out; the deadline is for the whole request.
        assert took_s < TIMEOUT_S + 1.5, took_s
    finally:
        stop.set()
        thread.join(timeout=5)
        half.close()
        drip.close()


@pytest.mark.parametrize("line, expected", [
    (b"[" * 30_000 + b"]" * 30_000 + b"\n", "bad request: request nested deeper than 32 levels"),
    (b'{"op": ' + b"[" * 20_000 + b"]" * 20_000 + b"}\n", "bad request: request nested deeper than 32 levels"),
    (b"x" * 70_000 + b"\n", "bad request: over 65536 bytes"),
    (b"\xff\xfe not json\n", "bad request: not JSON: "),
    (b"[1, 2]\n", "bad request: not a JSON object"),
])
def test_control_socket_bad_requests_get_one_line(control: ControlServer, line: bytes, expected: str) -> None:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(10)
        sock.connect(str(control.path))
        sock.sendall(line)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    assert data.count(b"\n") == 1, data[:300]
    reply = json.loads(data)
    assert reply["ok"] is False and reply["error"].startswith(expected), reply


@pytest.fixture
def web(tmp_path: Path) -> Iterator[dict[str, Any]]:
    config, history = make_station(tmp_path, web={"port": 0, "timeout_s": TIMEOUT_S, "workers": WORKERS})
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting")
    handle = start_web_server(config, history, bus)
    token = handle.settings.token
    yield {"handle": handle, "port": handle.port, "token": token, "history": history, "config": config,
           "csrf": http(handle.port, "GET", "/api/session", token=token).json()["csrf"]}
    handle.stop()
    history.close()


def test_web_1000_idle_connections(web: dict[str, Any]) -> None:
    before = os_threads()
    peak = before
    socks = []
    try:
        for _ in range(CONNECTIONS):
            socks.append(socket.create_connection(("127.0.0.1", web["port"]), timeout=5.0))
            peak = max(peak, os_threads())
        assert peak - before <= WORKERS + 2, (before, peak)
        closed, replies = wait_all_closed(socks, timeout_s=10 * TIMEOUT_S + 5)
        assert closed == CONNECTIONS
        busy = [r for r in replies if r]
        assert all(r.startswith(b"HTTP/1.1 503 ") for r in busy)
    finally:
        for sock in socks:
            sock.close()
    assert http(web["port"], "GET", "/api/state", token=web["token"]).status == 200
    assert os_threads() - before <= WORKERS + 2


def test_web_half_sent_request_is_cut_off(web: dict[str, Any]) -> None:
    with socket.create_connection(("127.0.0.1", web["port"]), timeout=5.0) as sock:
        started = time.monotonic()
        sock.sendall(b"POST /api/checkout HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100\r\n\r\n{")
        data = b""
        while chunk := sock.recv(4096):
            data += chunk
        took_s = time.monotonic() - started
    assert data == b"" and took_s < TIMEOUT_S + 1.5, (data, took_s)


def test_web_deep_json_and_non_ascii_csrf_and_no_leaks(web: dict[str, Any]) -> None:
    port, token = web["port"], web["token"]
    headers = {CSRF_HEADER: web["csrf"], "Origin": f"http://127.0.0.1:{port}"}
    deep = b"[" * 8000 + b"]" * 8000
    reply = http(port, "POST", "/api/checkout", body=deep, headers=headers, token=token)
    assert reply.status == 400 and reply.json()["error"] == \
        "request body: request nested deeper than 32 levels", reply.body
    # A CSRF header that is not ASCII is a wrong token, not a server error.
    reply = http(port, "POST", "/api/checkout", body={"version": 1}, token=token,
                 headers={**headers, CSRF_HEADER: "çsrf-ünïcode-✓".encode().decode("latin-1")})
    assert reply.status == 403, reply.body
    reply = http(port, "GET", "/?token=" + "%C3%A9" * 20)  # é, as a browser sends it
    assert reply.status in (400, 401), reply.body
    assert web["history"].head_id() == 4
    # Errors name what was asked for, never the database or the data dir.
    for path in ("/api/versions/99", "/api/versions/99/deviation.png", "/api/versions/99/download/model"):
        reply = http(port, "GET", path, token=token)
        body = reply.body.decode()
        assert reply.status == 404 and "sqlite:/" not in body and str(web["config"].data_dir) not in body, body


def test_token_file_is_the_sockets_groups_and_others_get_nothing(web: dict[str, Any]) -> None:
    config = web["config"]
    token_file = config.control_socket.parent / "web-token"
    info = token_file.stat()
    assert info.st_mode & 0o777 == 0o640 and info.st_gid == os.getegid()
    assert token_file.read_text().strip() == web["token"] and len(web["token"]) >= 32
    port = web["port"]
    for path in ("/", "/app.js", "/api/session", "/api/state", "/api/versions", "/api/events"):
        assert http(port, "GET", path).status == 401, path
    assert http(port, "POST", "/api/scan", body={}, headers={CSRF_HEADER: web["csrf"]}).status == 401
    assert http(port, "GET", "/api/state", headers={"Authorization": "Bearer " + "x" * 43}).status == 401


@pytest.mark.skipif(os.geteuid() != 0 or not Path(SYSTEM_PYTHON).exists(),
                    reason="needs root to act as a second account (nobody) and /usr/bin/python3")
def test_a_second_account_cannot_read_the_token(tmp_path: Path) -> None:
    """User ``nobody`` (not in the socket's group) can neither read the token nor use the page."""
    import pwd
    import subprocess

    shared = Path("/tmp") / f"station-second-account-{os.getpid()}"
    shared.mkdir(mode=0o755)
    try:
        config, history = make_station(shared, web={"port": 0})
        os.chmod(shared, 0o755)
        handle = start_web_server(config, history, StateBus())
        try:
            nobody = pwd.getpwnam("nobody")
            probe = (
                "import sys, urllib.request, urllib.error\n"
                "try:\n    open(sys.argv[1]).read(); print('read')\n"
                "except PermissionError:\n    print('denied')\n"
                "try:\n    urllib.request.urlopen(sys.argv[2] + 'api/session', timeout=10); print('page')\n"
                "except urllib.error.HTTPError as e:\n    print(e.code)\n")
            out = subprocess.run([SYSTEM_PYTHON, "-c", probe, str(shared / "web-token"), handle.url],
                                 user=nobody.pw_uid, group=nobody.pw_gid, extra_groups=[],
                                 capture_output=True, text=True, timeout=60, cwd="/")
            assert out.stdout.split() == ["denied", "401"], (out.stdout, out.stderr[-500:])
        finally:
            handle.stop()
            history.close()
    finally:
        import shutil

        shutil.rmtree(shared, ignore_errors=True)


def test_print_url_gives_the_login_address(web: dict[str, Any], tmp_path: Path, capsys: Any) -> None:
    from station.cli import main

    config = web["config"]
    (tmp_path / "print.toml").write_text(
        f'[station]\ndata_dir = "{config.data_dir}"\n[control]\nsocket = "{config.control_socket}"\n'
        "[web]\nport = 8499\n")
    assert main(["--config", str(tmp_path / "print.toml"), "web", "--print-url"]) == 0
    assert capsys.readouterr().out.strip() == f"http://127.0.0.1:8499/?token={web['token']}"
