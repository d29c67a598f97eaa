"""The bench display's HTTP server (stdlib ``http.server`` with bounds).

Serves the page (``static/``), three.js's ES modules from the npm
``node_modules/three`` that ``scripts/setup.sh`` installs (never copied
into the repository), the API of :mod:`station.web.api` and the live
state as server-sent events on ``/api/events``.

Two ways to run it:

* in the daemon: ``handle = start_web_server(config, history, bus, daemon.handle, triggers=daemon.triggers)``
  then ``handle.stop()`` at shutdown;
* ``station web --config F`` in its own process, talking to the daemon over
  the control socket (:class:`station.web.backend.SocketBackend`).

Security checks happen here, before the API sees a request
(:mod:`station.web.security`): Host, token, and for POSTs Origin + CSRF.

Bounds (:mod:`drivers.unixserver`'s pool and deadlines, :mod:`station.bounded`,
``[web] workers`` and ``timeout_s``): a fixed number of worker threads (a connection beyond it gets a 503 from the
accepting thread and is closed); a request (line, headers, body) not
whole ``timeout_s`` after it began is cut off, as is an idle keep-alive
connection; bodies over 16 KiB and JSON nested too deep get one-line
errors. Each open page holds one worker for its event stream.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import hashlib
import json
import logging
import mimetypes
import queue
import re
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any, cast
from urllib.parse import parse_qs, urlsplit

from drivers.triggers.base import Trigger
from drivers.unixserver import Deadlines, WorkerPool
from station.config import StationConfig
from station.history import History
from station.state import StateBus
from station.web import security
from station.web.api import MAX_BODY_BYTES, Response, WebApi, error
from station.web.backend import Backend, ControlHandler, InProcessBackend
from station.web.security import WebSettings, web_settings

logger = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent
STATIC_DIR = WEB_DIR / "static"
THREE_DIR = WEB_DIR / "node_modules" / "three"
#: The page's files by URL: a fixed list, so no request path is ever joined to a directory.
STATIC_FILES = {"/": "index.html", "/index.html": "index.html", "/app.js": "app.js",
                "/viewer.js": "viewer.js", "/style.css": "style.css"}
#: Only these parts of the three package are served (the module build and the add-ons).
THREE_PREFIXES = ("build/", "examples/jsm/")
#: An SSE stream sends a comment this often, so proxies and the browser keep it open.
KEEPALIVE_S = 15.0
#: How often an idle SSE stream re-checks trigger (pedal) health, which has no bus events.
HEALTH_POLL_S = 1.0


class BoundedHTTPServer(HTTPServer):
    """``HTTPServer`` whose requests run on a :class:`WorkerPool`, each timed by :class:`Deadlines`."""

    daemon_threads = True
    request_queue_size = 64

    def __init__(self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler], *,
                 workers: int, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.pool = WorkerPool(workers, "web-conn")
        self.deadlines = Deadlines("web-deadlines")
        super().__init__(address, handler)

    def process_request(self, request: socket.socket | tuple[bytes, socket.socket],
                        client_address: Any) -> None:
        assert isinstance(request, socket.socket)  # a stream server's request is its connection
        request.settimeout(self.timeout_s)  # also bounds a send to a client that stopped reading
        if not self.pool.submit(lambda: self._work(request, client_address)):
            with contextlib.suppress(OSError):
                request.setblocking(False)
                body = b'{"error": "busy: too many connections to the bench display", "status": 503}'
                request.send(b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                             b"Connection: close\r\nContent-Length: " + str(len(body)).encode() +
                             b"\r\n\r\n" + body)
            self.shutdown_request(request)

    def _work(self, request: socket.socket, client_address: Any) -> None:
        try:
            self.finish_request(request, client_address)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self.deadlines.disarm(request)
            self.shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        logger.exception("web: connection from %s failed", client_address)

    def server_close(self) -> None:
        super().server_close()
        self.pool.close()
        self.deadlines.close()


@dataclass
class WebServerHandle:
    """A running server: ``url`` to open, ``stop()`` to end it (idempotent)."""

    server: BoundedHTTPServer
    thread: threading.Thread
    settings: WebSettings
    backend: Backend
    closing: threading.Event

    @property
    def port(self) -> int:
        return int(self.server.server_address[1])

    @property
    def url(self) -> str:
        host = self.settings.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    @property
    def login_url(self) -> str:
        """The address with ``?token=``: open it once (as Jupyter prints its own)."""
        return security.login_url(self.url, self.settings.token)

    def stop(self) -> None:
        if self.closing.is_set():
            return
        self.closing.set()  # ends the SSE streams at their next wake-up
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5.0)
        self.backend.close()
        logger.info("web page stopped")


def start_web_server(config: StationConfig, history: History, state_bus: StateBus | None = None,
                     control: ControlHandler | str | Path | None = None, *,
                     triggers: Sequence[Trigger] | None = None, backend: Backend | None = None,
                     host: str | None = None, port: int | None = None) -> WebServerHandle:
    """Serve the bench display in a background thread.

    Parameters
    ----------
    config : station.config.StationConfig
        Its ``web`` table is checked here (:func:`security.web_settings`).
    history : station.history.History
    state_bus : station.state.StateBus, optional
        The daemon's bus (in-process); without it pass ``backend``.
    control : callable or path, optional
        :meth:`station.daemon.Daemon.handle`, or the control socket path: "scan now".
    triggers : sequence of drivers.triggers.base.Trigger, optional
        Their health (pedal connected or missing) is shown on the page.
    backend : Backend, optional
        Instead of ``state_bus``/``control`` (``station web`` passes a SocketBackend).
    host, port : optional
        Override ``[web] host`` / ``port``.

    Raises
    ------
    ConfigError
        A bad ``[web]`` table, a non-loopback host without a token, or a
        token file that can be neither read nor written.
    OSError
        The port cannot be bound.
    """
    where = str(config.path or "config")
    settings = web_settings(config.web or {}, where, host=host, port=port)
    settings = security.ensure_token(settings, config.control_socket, config.control_group, where=where)
    if backend is None:
        if state_bus is None:
            raise ValueError("start_web_server needs the daemon's state_bus or a backend")
        backend = InProcessBackend(state_bus, control)
    if not (THREE_DIR / "build" / "three.module.js").is_file():
        logger.warning("three.js is not installed in %s (run scripts/setup.sh): the page will show "
                       "the deviation maps without the 3D view", THREE_DIR)
    api = WebApi(history, backend, settings.csrf, _trigger_health(triggers) if triggers is not None else None)
    closing = threading.Event()
    handler = type("BoundHandler", (_Handler,), {"api": api, "settings": settings, "closing": closing})
    server = BoundedHTTPServer((settings.host, settings.port), handler, workers=settings.workers,
                               timeout_s=settings.timeout_s)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="web",
                              daemon=True)
    thread.start()
    handle = WebServerHandle(server, thread, settings, backend, closing)
    logger.info("bench display at %s (log in with the token in %s: station web --print-url)", handle.url,
                security.token_file_path(settings, config.control_socket))
    return handle


def _trigger_health(triggers: Sequence[Trigger]) -> Callable[[], list[dict[str, Any]]]:
    def health() -> list[dict[str, Any]]:
        out = []
        for trig in triggers:
            status = trig.describe()
            problem = trig.problem
            ok = problem is None and "missing" not in status
            out.append({"name": trig.name, "type": type(trig).__name__.removesuffix("Trigger").lower(),
                        "ok": ok, "status": status, "problem": problem})
        return out

    return health


class _Handler(BaseHTTPRequestHandler):
    api: WebApi
    settings: WebSettings
    closing: threading.Event
    server_version = "ScanStation"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        logger.debug("%s %s", self.address_string(), format % args)

    @property
    def _bounded(self) -> BoundedHTTPServer:
        # Only BoundedHTTPServer serves this handler (start_web_server); the stdlib types it BaseServer.
        return cast(BoundedHTTPServer, self.server)

    def setup(self) -> None:
        super().setup()
        self.timeout_s = self._bounded.timeout_s

    def handle_one_request(self) -> None:
        # The request (line, headers, body) must be whole within timeout_s of its first byte's
        # turn: idle keep-alive and half-sent requests alike are cut off.
        self._bounded.deadlines.arm(self.connection, self.timeout_s)
        try:
            super().handle_one_request()
        except (TimeoutError, ConnectionError, OSError):
            self.close_connection = True

    # -- entry points -------------------------------------------------------------

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_HEAD(self) -> None:
        self._send(error(405, "HEAD is not supported"))

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._send(error(405, "method PUT not allowed"))

    do_DELETE = do_PATCH = do_PUT

    def _dispatch(self, method: str) -> None:
        try:
            self._route(method)
        except Exception as exc:  # one broken request must not take the page down
            logger.exception("web: %s %s failed", method, self.path)
            # The details go to the log only: they may name files and the database.
            self._send(error(500, f"internal error ({type(exc).__name__}; see the station's log)"))

    def _request_read(self) -> None:
        self._bounded.deadlines.disarm(self.connection)

    def _route(self, method: str) -> None:
        url = urlsplit(self.path)
        path = url.path
        headers = {k: v for k, v in self.headers.items()}
        body = self._read_body() if method == "POST" else b""
        if body is None:
            return
        self._request_read()
        port = cast(HTTPServer, self.server).server_port
        if not security.host_allowed(self.settings, self.headers.get("Host"), port):
            self._send(error(421, f"Host {self.headers.get('Host')!r} is not this station's address"))
            return
        query = parse_qs(url.query)
        if method == "GET" and path == "/" and "token" in query:
            self._login(query["token"][0], port)
            return
        if not security.token_ok(self.settings, headers, port):
            self._send(_login_needed(path))
            return
        if method == "POST":
            problem = security.action_problem(self.settings, headers)
            if problem is not None:
                self._send(error(403, problem))
                return
        if path.startswith("/api/"):
            if path == "/api/events" and method == "GET":
                self._events()
                return
            self._send(self.api.handle(method, path, body, query))
            return
        if method != "GET":
            self._send(error(405, f"{method} {path}: not an action"))
            return
        self._send(self._static(path))

    # -- pieces ---------------------------------------------------------------------

    def _read_body(self) -> bytes | None:
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            self._send(error(400, "bad Content-Length"))
            return None
        if length < 0 or length > MAX_BODY_BYTES:
            self.close_connection = True  # the unread body must not be taken for the next request
            self._send(error(413, f"request body over {MAX_BODY_BYTES} bytes"))
            return None
        body = self.rfile.read(length) if length > 0 else b""
        if len(body) < length:
            self.close_connection = True
            return None  # cut off (deadline) or closed mid-body: nothing to answer
        return body

    def _login(self, given: str, port: int) -> None:
        if not security.same_secret(given, self.settings.token):
            self._send(error(401, "wrong access token"))
            return
        self._send(Response(303, b"", "text/plain", {"Location": "/", "Set-Cookie":
                                                     security.token_cookie(self.settings, port)}))

    def _static(self, path: str) -> Response:
        name = STATIC_FILES.get(path)
        if name is not None:
            file = STATIC_DIR / name
        elif path.startswith("/vendor/three/"):
            three = _three_file(path.removeprefix("/vendor/three/"))
            if three is None:
                return error(404, f"{path}: not a file of the three package (is it installed?)")
            file = three
        else:
            return error(404, f"no such page: {path}")
        try:
            data = file.read_bytes()
        except OSError:
            return error(404, f"{path}: not installed")
        kind = mimetypes.guess_type(file.name)[0] or "application/octet-stream"
        if file.suffix == ".js":
            kind = "text/javascript"
        cache = "no-cache" if name is not None else "public, max-age=3600"
        return Response(200, data, f"{kind}; charset=utf-8" if kind.startswith("text/") else kind,
                        {"Cache-Control": cache})

    def _events(self) -> None:
        """Server-sent events: every state snapshot, as it is published."""
        api = self.api
        q = api.backend.subscribe()
        self.send_response(200)
        self._common_headers()
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        last_health: object = None
        idle_s = 0.0
        try:
            self.wfile.write(b"retry: 2000\n\n")
            while not self.closing.is_set():
                try:
                    state = api.decorate(q.get(timeout=HEALTH_POLL_S))
                except queue.Empty:
                    idle_s += HEALTH_POLL_S
                    state = api.decorate(api.backend.snapshot())
                    if state.get("triggers") == last_health:
                        if idle_s >= KEEPALIVE_S:
                            idle_s = 0.0
                            self.wfile.write(b": keepalive\n\n")
                            self.wfile.flush()
                        continue
                idle_s = 0.0
                last_health = state.get("triggers")
                data = json.dumps(state, allow_nan=False, default=str)
                self.wfile.write(f"event: state\nid: {state.get('seq', 0)}\ndata: {data}\n\n".encode())
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass  # the page went away
        finally:
            api.backend.unsubscribe(q)

    def _common_headers(self) -> None:
        # A strict policy: only our own scripts, no framing by other sites.
        self.send_header("Content-Security-Policy", _content_security_policy())
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")

    def _send(self, response: Response) -> None:
        try:
            self.send_response(response.status)
            self._common_headers()
            self.send_header("Content-Type", response.content_type)
            self.send_header("Content-Length", str(len(response.body)))
            for key, value in response.headers.items():
                self.send_header(key, value)
            self.end_headers()
            self.wfile.write(response.body)
        except (BrokenPipeError, ConnectionResetError):
            pass


def _login_needed(path: str) -> Response:
    message = ("this station needs its access token: open the address `station web --print-url` "
               "prints (it ends in ?token=...) or send Authorization: Bearer <token>")
    if path.startswith("/api/"):
        return error(401, message)
    page = ("<!doctype html><meta charset=utf-8><title>Scan Station</title>"
            f"<p>{message.replace('`', '<code>', 1).replace('`', '</code>', 1)}</p>")
    return Response(401, page.encode(), "text/html; charset=utf-8", {"Cache-Control": "no-store"})


@functools.cache
def _content_security_policy() -> str:
    """Only our own scripts run; the page's inline import map is allowed by its hash."""
    try:
        html = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    except OSError:
        html = ""
    allowed = ""
    for block in re.findall(r'<script type="importmap">(.*?)</script>', html, flags=re.S):
        digest = base64.b64encode(hashlib.sha256(block.encode()).digest()).decode()
        allowed += f" 'sha256-{digest}'"
    return ("default-src 'self'; img-src 'self' data: blob:; style-src 'self'; "
            f"script-src 'self'{allowed}; connect-src 'self'; frame-ancestors 'none'")


def _three_file(rel: str) -> Path | None:
    """A file of the installed three package, or None (path tricks included)."""
    if not rel.startswith(THREE_PREFIXES) or "\\" in rel or "\0" in rel:
        return None
    parts = rel.split("/")
    if any(part in ("", ".", "..") for part in parts):
        return None
    file = (THREE_DIR / rel).resolve()
    root = THREE_DIR.resolve()
    if not file.is_relative_to(root) or not file.is_file():
        return None
    return file
