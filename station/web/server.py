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

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.triggers.base import Trigger
from station.config import StationConfig
from station.history import History
from station.state import StateBus
from station.web import security
from station.web.api import WebApi
from station.web.backend import Backend, ControlHandler, InProcessBackend
from station.web.bounded_http import BoundedHTTPServer
from station.web.handler import RequestHandler
from station.web.security import WebSettings, web_settings
from station.web.static import THREE_DIR

logger = logging.getLogger(__name__)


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
    handler = type("BoundHandler", (RequestHandler,), {"api": api, "settings": settings, "closing": closing})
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


