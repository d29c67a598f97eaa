"""The bench display's ``HTTPServer``: a fixed worker pool, each request timed by deadlines."""

from __future__ import annotations

import contextlib
import logging
import socket
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

from drivers.unixserver import Deadlines, WorkerPool

logger = logging.getLogger(__name__)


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
