"""``station web``: the bench display as its own process, talking to the running daemon.

The daemon can also serve the page in-process
(:func:`station.web.server.start_web_server`); this command is for when it
does not, or for a second page on another port. Live state is polled from
the daemon's control socket; the history is read from the database (and
check-out writes head there, as ``station checkout`` does).

It prints the address to open with ``?token=...`` (the token from the
token file, readable by the control socket's group only), as Jupyter
does; ``station web --print-url`` prints that address for the page the
daemon serves itself, and serves nothing.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Any

from station.cli import add_config_option
from station.config import config_from_args

logger = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("web", help="serve the bench display (web page) for a running daemon",
                       description="Serve the bench display on [web] host:port (default 127.0.0.1:8470) "
                                   "until SIGTERM/SIGINT. A host other than loopback requires [web] token.")
    add_config_option(p)
    p.add_argument("--host", help="address to bind (overrides [web] host)")
    p.add_argument("--port", type=int, help="TCP port (overrides [web] port; 0 picks a free one)")
    p.add_argument("--print-url", action="store_true",
                   help="print the address (with ?token=) of the page already served, and exit")
    p.set_defaults(func=run)


def print_url(config: Any, args: argparse.Namespace) -> int:
    from station.web.security import login_url, read_token_file, token_file_path, web_settings

    settings = web_settings(config.web, str(config.path), host=args.host, port=args.port)
    path = token_file_path(settings, config.control_socket)
    token = settings.token or read_token_file(path)
    if not token:
        print(f"station: error: {path}: no access token to read (is the page served, and are you in "
              "the control socket's group?)", file=sys.stderr)
        return 2
    if settings.port == 0:
        print("station: error: [web] port is 0 (any free port): the address is in the daemon's log",
              file=sys.stderr)
        return 2
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    print(login_url(f"http://{host}:{settings.port}/", token))
    return 0


def run(args: argparse.Namespace) -> int:
    from station.history import History
    from station.web.backend import SocketBackend
    from station.web.security import web_settings
    from station.web.server import start_web_server

    if not args.verbose:
        logging.getLogger().setLevel(logging.INFO)
    config = config_from_args(args)
    if args.print_url:
        return print_url(config, args)
    # Check [web] before opening anything, so a bad table is one clear line.
    web_settings(config.web, str(config.path), host=args.host, port=args.port)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    with History.from_config(config) as history:
        backend = SocketBackend(config.control_socket)
        try:
            handle = start_web_server(config, history, backend=backend, host=args.host, port=args.port)
        except OSError as exc:
            backend.close()
            print(f"station: error: cannot serve on {args.host or config.web.get('host', '127.0.0.1')}:"
                  f"{args.port if args.port is not None else config.web.get('port', 8470)}: {exc.strerror}",
                  file=sys.stderr)
            return 1
        # The address to open on stdout (with the token, as Jupyter prints it), so a person can
        # open it and a script (or a test) can find an ephemeral port.
        print(handle.login_url, flush=True)
        try:
            stop.wait()
        finally:
            handle.stop()
    return 0
