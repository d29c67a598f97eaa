"""Who may use the bench display, and the ``[web]`` config table.

Rules (issue 9):

The daemon serves the page in-process when ``[station] serve_web = true``;
``station web`` serves it from its own process.

* Bound to a loopback address (the default, ``127.0.0.1``) the page needs
  no password, but the ``Host`` header must name the loopback address, so a
  web site cannot reach it through DNS rebinding.
* Bound to any other address it **requires** ``[web] token``: start-up
  fails with a :class:`ConfigError` otherwise. The token is sent as
  ``Authorization: Bearer <token>`` or, for the browser (EventSource cannot
  send headers), as the HttpOnly, SameSite=Strict cookie that opening
  ``/?token=<token>`` once sets.
* Every action (POST) must carry ``X-Station-CSRF`` with the server's
  per-run CSRF token (readable only by same-origin scripts from
  ``GET /api/session``) and, when the browser sends ``Origin``, that origin
  must be the page's own. A cross-site form or ``fetch`` can do neither.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import urlsplit

from station.errors import ConfigError

#: ``[web]`` keys: name -> (types, default, doc). Checked by :func:`web_settings`.
WEB_KEYS: dict[str, tuple[tuple[type, ...], Any, str]] = {
    "host": ((str,), "127.0.0.1", "address to bind; anything but loopback requires token"),
    "port": ((int,), 8470, "TCP port (0: any free port)"),
    "token": ((str,), "", "access token; required when host is not a loopback address"),
}
TOKEN_COOKIE = "station_token"
CSRF_HEADER = "X-Station-CSRF"
#: Shortest token accepted: a guessable token is no protection on a shop network.
MIN_TOKEN_CHARS = 16


@dataclass(frozen=True)
class WebSettings:
    """The checked ``[web]`` table."""

    host: str = "127.0.0.1"
    port: int = 8470
    token: str = ""
    csrf: str = field(default_factory=lambda: secrets.token_urlsafe(24), repr=False)

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)


def is_loopback(host: str) -> bool:
    """True for ``127.0.0.0/8``, ``::1`` and ``localhost``."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def web_settings(table: Mapping[str, Any], where: str = "config", *, host: str | None = None,
                 port: int | None = None) -> WebSettings:
    """Check a ``[web]`` table (``host``/``port`` override it, from the command line).

    Raises
    ------
    ConfigError
        Unknown key, wrong type, port out of range, a short token, or a
        non-loopback host without a token. The message names ``where``.
    """
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in WEB_KEYS:
            raise ConfigError(f"{where}: [web] {key}: unknown key (known: {', '.join(sorted(WEB_KEYS))})")
        kinds = WEB_KEYS[key][0]
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            raise ConfigError(f"{where}: [web] {key}: expected {kinds[0].__name__}, got {value!r}")
        values[key] = value
    for key, (_, default, _) in WEB_KEYS.items():
        values.setdefault(key, default)
    if host is not None:
        values["host"] = host
    if port is not None:
        values["port"] = port
    if not 0 <= values["port"] <= 65535:
        raise ConfigError(f"{where}: [web] port: {values['port']} is not a TCP port (0-65535)")
    token = values["token"]
    if token and len(token) < MIN_TOKEN_CHARS:
        raise ConfigError(f"{where}: [web] token: use at least {MIN_TOKEN_CHARS} characters")
    if not is_loopback(values["host"]) and not token:
        raise ConfigError(f"{where}: [web] host: binding to {values['host']!r} (not loopback) "
                          "requires [web] token")
    return WebSettings(host=values["host"], port=values["port"], token=token)


def host_allowed(settings: WebSettings, host_header: str | None, port: int) -> bool:
    """Is the request's ``Host`` one this server answers to?

    On loopback only the loopback names are accepted (DNS-rebinding guard);
    on another address the token is the guard, so any name is allowed.
    """
    if not settings.loopback:
        return True
    if not host_header:
        return False
    parsed = urlsplit(f"//{host_header}")
    try:
        given_port = parsed.port or 80
    except ValueError:
        return False
    return parsed.hostname is not None and is_loopback(parsed.hostname) and given_port == port


def token_ok(settings: WebSettings, headers: Mapping[str, str]) -> bool:
    """With a token configured, does the request carry it (header or cookie)?"""
    if not settings.token:
        return True
    auth = headers.get("Authorization", "")
    if auth.startswith("Bearer ") and hmac.compare_digest(auth[7:].strip(), settings.token):
        return True
    cookie = cookie_value(headers.get("Cookie", ""), TOKEN_COOKIE)
    return cookie is not None and hmac.compare_digest(cookie, settings.token)


def cookie_value(header: str, name: str) -> str | None:
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(header)
    except Exception:  # a malformed Cookie header is simply no cookie
        return None
    morsel = jar.get(name)
    return None if morsel is None else morsel.value


def action_problem(settings: WebSettings, headers: Mapping[str, str]) -> str | None:
    """Why a POST must be refused as possibly cross-site, or None when it may run."""
    origin = headers.get("Origin")
    host = headers.get("Host", "")
    if origin is not None:
        parsed = urlsplit(origin)
        if origin == "null" or parsed.netloc.lower() != host.lower():
            return f"cross-site request refused (Origin {origin!r} is not this page)"
    given = headers.get(CSRF_HEADER, "")
    if not given or not hmac.compare_digest(given, settings.csrf):
        return f"missing or wrong {CSRF_HEADER} header (reload the page)"
    return None


def token_cookie(settings: WebSettings) -> str:
    """``Set-Cookie`` value that remembers the token in this browser."""
    return f"{TOKEN_COOKIE}={settings.token}; Path=/; HttpOnly; SameSite=Strict"
