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

Bounds (:mod:`station.bounded`): at most ``workers`` connections are
served at once (more get ``{"ok": false, "error": "busy: ..."}`` and are
closed); a request not complete ``timeout_s`` after the connection opened
is dropped; a request line is at most :data:`MAX_REQUEST_BYTES` and nested
at most :data:`station.bounded.MAX_JSON_DEPTH` deep, else a one-line error.
"""

from __future__ import annotations

import contextlib
import grp
import json
import logging
import os
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from station.bounded import Deadlines, RequestError, WorkerPool, loads_bounded
from station.errors import DaemonError

logger = logging.getLogger(__name__)

#: ``handler(request, send)``: answers by calling ``send(dict)`` one or more times.
Handler = Callable[[dict[str, Any], Callable[[dict[str, Any]], None]], None]
MAX_REQUEST_BYTES = 64 * 1024
#: Defaults of ``[control] timeout_s`` and ``[control] workers``.
TIMEOUT_S = 10.0
WORKERS = 16


class ControlServer:
    """Serves :data:`Handler` on a Unix socket with a bounded pool of worker threads.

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
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pool: WorkerPool | None = None
        self._deadlines: Deadlines | None = None

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if _answers(self.path):
                raise DaemonError(f"{self.path}: another daemon is already listening")
            self.path.unlink()  # stale socket left by a killed daemon
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # umask so the socket is never briefly wider than its final mode.
        old_umask = os.umask(0o777 & ~self.mode)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old_umask)
        os.chmod(self.path, self.mode)
        if self.group:
            try:
                os.chown(self.path, -1, grp.getgrnam(self.group).gr_gid)
            except (KeyError, PermissionError) as exc:
                logger.warning("cannot give %s to group %s: %s", self.path, self.group, exc)
        sock.listen(64)
        sock.settimeout(0.2)
        self._sock = sock
        self._pool = WorkerPool(self.workers, "control-conn")
        self._deadlines = Deadlines("control-deadlines")
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()
        logger.info("control socket at %s", self.path)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._pool is not None:
            self._pool.close()
        if self._deadlines is not None:
            self._deadlines.close()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            assert self._pool is not None and self._deadlines is not None
            conn.settimeout(self.timeout_s)  # also bounds a send to a client that stopped reading
            self._deadlines.arm(conn, self.timeout_s)
            if not self._pool.submit(lambda conn=conn: self._connection(conn)):
                self._busy(conn)

    def _busy(self, conn: socket.socket) -> None:
        assert self._deadlines is not None
        self._deadlines.disarm(conn)
        with conn:
            conn.setblocking(False)
            with contextlib.suppress(OSError):
                conn.send(b'{"ok": false, "error": "busy: too many connections to the control socket"}\n')

    def _connection(self, conn: socket.socket) -> None:
        # One request per connection; closing it tells the client the answer is complete.
        assert self._deadlines is not None
        with conn, conn.makefile("rb") as reader:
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
                self._deadlines.disarm(conn)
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


def stream(path: str | Path, request: dict[str, Any], *, timeout_s: float | None = 10.0) -> Iterator[dict[str, Any]]:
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
            raise DaemonError(f"{path}: no daemon is running ({exc.strerror.lower()})") from None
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
