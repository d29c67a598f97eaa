"""The control socket: newline-delimited JSON over a Unix stream socket.

Each connection carries one request, a JSON object with an ``op``; the daemon
answers with one JSON object per line and then closes the connection: ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.
Requests the daemon understands (see :meth:`station.daemon.Daemon.handle`):

``{"op": "ping"}``
    ``{"ok": true, "pid": ...}``
``{"op": "status"}``
    ``{"ok": true, "state": {...}}`` (the :mod:`station.state` dict)
``{"op": "scan", "wait": false}``
    ``{"ok": true, "accepted": true, "queued": bool, "ticket": int}``, or
    ``{"ok": false, "refused": true, "error": "busy: ..."}``. With
    ``"wait": true`` a second line follows when the scan ends:
    ``{"ok": true, "event": "committed", "version": id}``,
    ``{"ok": true, "event": "placement", "placement": k, "placements": n}``
    (``[station] placements`` > 1: scan k of the n a version takes was kept,
    lay the part another way and scan again) or
    ``{"ok": false, "event": "failed", "error": "..."}``.

The socket is created with the configured mode (0660) and group, so
workshop users in that group can trigger scans without root.

Bounds (:mod:`drivers.unixserver`, :mod:`station.bounded`): at most ``workers`` connections are
served at once (more get ``{"ok": false, "error": "busy: ..."}`` and are
closed); a request not complete ``timeout_s`` after the connection opened
is dropped; a request line is at most :data:`MAX_REQUEST_BYTES` and nested
at most :data:`station.bounded.MAX_JSON_DEPTH` deep, else a one-line error.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import threading
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any

from drivers.unixserver import SocketInUseError, UnixServer
from station.bounded import RequestError, loads_bounded
from station.errors import DaemonError

logger = logging.getLogger(__name__)

#: ``handler(request, send)``: answers by calling ``send(dict)`` one or more times.
Handler = Callable[[dict[str, Any], Callable[[dict[str, Any]], None]], None]
MAX_REQUEST_BYTES = 64 * 1024
#: Defaults of ``[control] timeout_s`` and ``[control] workers``.
TIMEOUT_S = 10.0
WORKERS = 16
#: Connections the kernel queues before the accepting thread takes them.
BACKLOG = 64


class ControlServer:
    """Serves :data:`Handler` on a Unix socket (:class:`drivers.unixserver.UnixServer`).

    Parameters
    ----------
    path : path
    handler : Handler
    mode : int
    group : str
    timeout_s : float
        A connection that has not sent its whole request by then is closed.
    workers : int
        Connections served at once.
    """

    def __init__(self, path: str | Path, handler: Handler, *, mode: int = 0o660, group: str = "",
                 timeout_s: float = TIMEOUT_S, workers: int = WORKERS) -> None:
        self.path = Path(path)
        self.handler = handler
        self.mode = mode
        self.group = group
        self.timeout_s = timeout_s
        self.workers = workers
        # Connections waiting for a scan (--wait) are told why it ended after the socket stops.
        self._server = UnixServer(self.path, self._connection, name="control", backlog=BACKLOG,
                                  workers=workers, busy=_busy, request_timeout_s=timeout_s,
                                  mode=mode, group=group, in_use=_answers,
                                  drop_connections_on_stop=False)

    def start(self) -> None:
        """Listen at ``path``; a stale socket of a killed daemon is replaced.

        Raises
        ------
        DaemonError
            Another daemon answers at ``path``.
        """
        try:
            self._server.start()
        except SocketInUseError:
            raise DaemonError(f"{self.path}: another daemon is already listening") from None
        logger.info("control socket at %s", self.path)

    def stop(self) -> None:
        self._server.stop()

    def _connection(self, conn: socket.socket) -> None:
        # One request per connection; closing it tells the client the answer is complete.
        with conn.makefile("rb") as reader:
            lock = threading.Lock()

            def send(reply: dict[str, Any]) -> None:
                data = (json.dumps(reply, allow_nan=False) + "\n").encode()
                with lock:
                    conn.sendall(data)

            try:
                try:
                    line = reader.readline(MAX_REQUEST_BYTES + 1)
                except TimeoutError:
                    return
                if not line or (not line.endswith(b"\n") and len(line) <= MAX_REQUEST_BYTES):
                    return  # closed, or cut off by its deadline, before the request was whole
                self._server.request_read(conn)
                conn.settimeout(None)  # answering may take a whole scan (--wait)
                if len(line) > MAX_REQUEST_BYTES:
                    send({"ok": False, "error": f"bad request: over {MAX_REQUEST_BYTES} bytes"})
                    return
                try:
                    request = loads_bounded(line, max_bytes=MAX_REQUEST_BYTES)
                    if not isinstance(request, dict):
                        raise RequestError("not a JSON object")
                except RequestError as exc:
                    send({"ok": False, "error": f"bad request: {exc}"})
                    return
                try:
                    self.handler(request, send)
                except (BrokenPipeError, ConnectionResetError):
                    return
                except Exception as exc:  # one bad request must not kill the server
                    logger.exception("control request %r failed", request.get("op"))
                    send({"ok": False, "error": f"internal error: {exc}"})
            except OSError:
                return


def _busy(conn: socket.socket) -> None:
    conn.send(b'{"ok": false, "error": "busy: too many connections to the control socket"}\n')


def stream(path: str | Path, request: dict[str, Any], *, timeout_s: float | None = 10.0) -> Generator[dict[str, Any], None, None]:
    """Send one request and yield each reply line until the daemon closes or the caller stops.

    Raises
    ------
    DaemonError
        Nobody listens at ``path``, or no reply within ``timeout_s``.
    """
    path = Path(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise DaemonError(f"{path}: no daemon is running ({(exc.strerror or str(exc)).lower()})") from None
        except PermissionError:
            raise DaemonError(f"{path}: permission denied (are you in the station's group?)") from None
        sock.sendall((json.dumps(request) + "\n").encode())
        with sock.makefile("rb") as reader:
            while True:
                try:
                    line = reader.readline()
                except TimeoutError:
                    raise DaemonError(f"{path}: the daemon did not answer within {timeout_s} s") from None
                if not line:
                    return
                yield json.loads(line)
    finally:
        sock.close()


def request(path: str | Path, message: dict[str, Any], *, timeout_s: float = 10.0) -> dict[str, Any]:
    """Send one request and return the first reply."""
    with contextlib.closing(stream(path, message, timeout_s=timeout_s)) as replies:
        for reply in replies:
            return reply
    raise DaemonError(f"{path}: the daemon closed the connection without answering")


def _answers(path: Path) -> bool:
    try:
        return bool(request(path, {"op": "ping"}, timeout_s=1.0).get("ok"))
    except (DaemonError, OSError, ValueError):
        return False
