"""Who may use the bench display, and the ``[web]`` config table.

Rules (issues 9 and 16):

The daemon serves the page in-process when ``[station] serve_web = true``;
``station web`` serves it from its own process.

* One authority: whoever may use the control socket may use the page, and
  nobody else. Every request (the page, ``/api/session`` with its CSRF
  token, every other ``/api`` route) needs the access token. Unless
  ``[web] token`` is set, the token is drawn at random and written to the
  token file (``[web] token_file``, default ``web-token`` beside the control
  socket), mode 0640 and the socket's group (``[control] group``), so a
  user who cannot open the socket cannot read it either. Loopback alone is
  not an identity: any local account can connect to 127.0.0.1. A token
  file already there, owned by this user and closed to others, is reused,
  so the daemon's page and ``station web`` share one token; under systemd
  it lives in ``/run/scan-station`` and is new with every service start.
* As Jupyter does, ``station web`` prints the address with ``?token=...``
  (``station web --print-url`` prints it for a running daemon's page);
  opening it once sets an HttpOnly, SameSite=Strict cookie and redirects to
  the bare address. Scripts send ``Authorization: Bearer <token>``.
* Bound to a loopback address (the default, ``127.0.0.1``) the ``Host``
  header must name the loopback address, so a web site cannot reach it
  through DNS rebinding.
* Bound to any other address it **requires** ``[web] token``: start-up
  fails with a :class:`ConfigError` otherwise.
* Every action (POST) must carry ``X-Station-CSRF`` with the server's
  per-run CSRF token (readable only by same-origin scripts from
  ``GET /api/session``) and, when the browser sends ``Origin``, that origin
  must be the page's own. A cross-site form or ``fetch`` can do neither.
"""

from __future__ import annotations

import contextlib
import grp
import hmac
import ipaddress
import logging
import os
import re
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from drivers.config import Section, Setting
from station.config import table_errors
from station.errors import ConfigError

logger = logging.getLogger(__name__)

#: ``[web]`` keys, read with :mod:`drivers.config` by :func:`web_settings`.
WEB_SETTINGS: tuple[Setting, ...] = (
    Setting("host", str, "127.0.0.1", "address to bind; anything but loopback requires token"),
    Setting("port", int, 8470, "TCP port (0: any free port)", minval=0, maxval=65535),
    Setting("token", str, "", "access token; required when host is not a loopback address "
                              "(empty: a random one in token_file)"),
    Setting("token_file", str, "", "where the access token is written, 0640 with the control socket's group "
                                   "(empty: web-token beside the control socket)"),
    Setting("timeout_s", float, 30.0, "a connection idle or half-sent this long is closed",
            minval=0.1, maxval=3600),
    Setting("workers", int, 16, "connections served at once; more wait in the listen queue",
            minval=1, maxval=256),
)
TOKEN_COOKIE = "station_token"
CSRF_HEADER = "X-Station-CSRF"
#: Shortest token accepted: a guessable token is no protection on a shop network.
MIN_TOKEN_CHARS = 16
TOKEN_FILE_NAME = "web-token"
TOKEN_FILE_MODE = 0o640
_TOKEN_TEXT = re.compile(r"^[A-Za-z0-9_\-]{16,256}$")


@dataclass(frozen=True)
class WebSettings:
    """The checked ``[web]`` table."""

    host: str = "127.0.0.1"
    port: int = 8470
    token: str = field(default="", repr=False)
    token_file: str = ""
    timeout_s: float = 30.0
    workers: int = 16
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
    overrides = {key: value for key, value in (("host", host), ("port", port)) if value is not None}
    with table_errors(where, "web"):
        section = Section({**table, **overrides})
        values = section.read(WEB_SETTINGS)
        token = values["token"]
        if token and len(token) < MIN_TOKEN_CHARS:  # the token itself is never repeated in a message
            section.fail("token", f"use at least {MIN_TOKEN_CHARS} characters")
        if not is_loopback(values["host"]) and not token:
            section.fail("host", f"binding to {values['host']!r} (not loopback) requires [web] token")
    return WebSettings(host=values["host"], port=values["port"], token=token, token_file=values["token_file"],
                       timeout_s=values["timeout_s"], workers=values["workers"])


def token_file_path(settings: WebSettings, control_socket: Path) -> Path:
    """``[web] token_file``, or ``web-token`` beside the control socket."""
    return Path(settings.token_file) if settings.token_file else Path(control_socket).parent / TOKEN_FILE_NAME


def read_token_file(path: Path) -> str | None:
    """The token in ``path`` when it is one we may trust: well formed and closed to other users."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as fh:
        info = os.fstat(fh.fileno())
        if info.st_mode & 0o007:
            logger.warning("%s is readable by other users: not using it", path)
            return None
        text = fh.read(1024).decode("ascii", "replace").strip()
    return text if _TOKEN_TEXT.match(text) else None


def ensure_token(settings: WebSettings, control_socket: Path, group: str = "", *,
                 where: str = "config") -> WebSettings:
    """These settings with the access token in force, written to the token file.

    A configured ``[web] token`` is used as it is; else a valid token file of
    ours is reused; else a new random token is written (0640, ``group``).

    Raises
    ------
    ConfigError
        The token file can be neither read nor written (names the file).
    """
    path = token_file_path(settings, control_socket)
    token = settings.token
    if not token:
        existing = read_token_file(path)
        if existing is not None and (_owned_by_us(path) or not os.access(path.parent, os.W_OK)):
            return _with_token(settings, existing)
        token = secrets.token_urlsafe(32)
    try:
        write_token_file(path, token, group)
    except OSError as exc:
        if settings.token:  # configured: the file is only a convenience for `station web --print-url`
            logger.warning("cannot write the token file %s: %s", path, exc.strerror or exc)
            return settings
        raise ConfigError(f"{path}: cannot write the bench display's token file ({exc.strerror or exc}); "
                          f"set [web] token_file in {where}") from None
    return _with_token(settings, token)


def write_token_file(path: Path, token: str, group: str = "") -> None:
    """Write ``token`` atomically, mode 0640, owned by ``group`` (the control socket's)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(token.encode("ascii") + b"\n")
            fh.flush()
            if group:
                try:
                    os.fchown(fh.fileno(), -1, grp.getgrnam(group).gr_gid)
                except (KeyError, PermissionError) as exc:
                    logger.warning("cannot give %s to group %s: %s", path, group, exc)
            os.fchmod(fh.fileno(), TOKEN_FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _owned_by_us(path: Path) -> bool:
    try:
        return path.stat().st_uid == os.geteuid()
    except OSError:
        return False


def _with_token(settings: WebSettings, token: str) -> WebSettings:
    from dataclasses import replace

    return replace(settings, token=token)


def login_url(url: str, token: str) -> str:
    """The address to open once: ``url`` with ``?token=`` (the token is then kept in a cookie)."""
    return f"{url}?token={token}"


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


def same_secret(given: str | None, secret: str) -> bool:
    """Constant-time comparison of text that may hold any characters (bytes, not str)."""
    if not given or not secret:
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), secret.encode("utf-8"))


def token_ok(settings: WebSettings, headers: Mapping[str, str], port: int = 0) -> bool:
    """Does the request carry the access token (``Authorization: Bearer`` or the cookie)?

    Without a token in force nothing is let in: :func:`ensure_token` gives every server one.
    """
    if not settings.token:
        return False
    auth = headers.get("Authorization", "")
    if auth.startswith("Bearer ") and same_secret(auth[7:].strip(), settings.token):
        return True
    cookie = cookie_value(headers.get("Cookie", ""), cookie_name(port))
    return same_secret(cookie, settings.token)


def cookie_name(port: int) -> str:
    """Cookies are not kept apart by port: each station on this host gets its own name."""
    return f"{TOKEN_COOKIE}_{port}" if port else TOKEN_COOKIE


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
    if not same_secret(headers.get(CSRF_HEADER, ""), settings.csrf):
        return f"missing or wrong {CSRF_HEADER} header (reload the page)"
    return None


def token_cookie(settings: WebSettings, port: int = 0) -> str:
    """``Set-Cookie`` value that remembers the token in this browser."""
    return f"{cookie_name(port)}={settings.token}; Path=/; HttpOnly; SameSite=Strict"
