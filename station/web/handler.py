"""The bench display's HTTP request handler: security checks, then the API, events or a file.

Host, token, and for POSTs Origin + CSRF are checked here
(:mod:`station.web.security`) before :class:`station.web.api.WebApi` sees a request.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any, cast
from urllib.parse import parse_qs, urlsplit

from station.web import security
from station.web.api import MAX_BODY_BYTES, WebApi
from station.web.bounded_http import BoundedHTTPServer
from station.web.responses import Response, error
from station.web.security import WebSettings
from station.web.static import content_security_policy, static_response

logger = logging.getLogger(__name__)

#: An SSE stream sends a comment this often, so proxies and the browser keep it open.
KEEPALIVE_S = 15.0
#: How often an idle SSE stream re-checks trigger (pedal) health, which has no bus events.
HEALTH_POLL_S = 1.0


class RequestHandler(BaseHTTPRequestHandler):
    """One connection's requests: the security checks, then the API, the event stream or a file.

    :func:`station.web.server.start_web_server` binds ``api``, ``settings`` and ``closing``
    in a subclass.
    """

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
        self._send(static_response(path))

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
        self.send_header("Content-Security-Policy", content_security_policy())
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
