"""The systemd notify protocol (``sd_notify``) without libsystemd.

systemd names a datagram socket in ``NOTIFY_SOCKET`` (a path, or an abstract
name starting with ``@``); the service sends ``KEY=value`` lines to it.
Without ``NOTIFY_SOCKET`` every call is a no-op, so the daemon runs the
same under systemd, in a terminal and in tests (which bind their own
datagram socket and read what arrives).
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

logger = logging.getLogger(__name__)


class Notifier:
    """Sends notifications to the socket in ``env["NOTIFY_SOCKET"]``."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.address = env.get("NOTIFY_SOCKET", "")
        watchdog_usec = env.get("WATCHDOG_USEC", "")
        watchdog_pid = env.get("WATCHDOG_PID", "")
        self.watchdog_usec = int(watchdog_usec) if watchdog_usec.isdigit() else 0
        if watchdog_pid.isdigit() and int(watchdog_pid) != os.getpid():
            self.watchdog_usec = 0  # the watchdog is meant for another process
        self._sock: socket.socket | None = None
        self._last_status = ""
        self.dropped = 0  # messages the listener had no room for

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def watchdog_interval_s(self, configured_s: float = 0.0) -> float:
        """How often to send WATCHDOG=1: half systemd's timeout, or the configured value; 0 = never."""
        if configured_s > 0:
            return configured_s
        return self.watchdog_usec / 2e6

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines; returns False when nobody listens."""
        if not self.address:
            return False
        message = "\n".join(f"{key}={value}" for key, value in fields.items()).encode()
        target = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            if self._sock is None:
                # Non-blocking: a listener that stops reading must never stall the state machine.
                self._sock = socket.socket(socket.AF_UNIX,
                                           socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
            self._sock.sendto(message, target)
        except BlockingIOError:
            self.dropped += 1
            logger.debug("sd_notify to %s: queue full, dropped %r", self.address, message)
            return False
        except OSError as exc:
            logger.warning("sd_notify to %s failed: %s", self.address, exc)
            return False
        return True

    def ready(self, status: str) -> bool:
        """READY=1 (after the device probe) with the first status line."""
        self._last_status = status
        return self.send(READY=1, STATUS=status, MAINPID=os.getpid())

    def status(self, status: str) -> bool:
        """A STATUS= line, sent only when it changed."""
        if status == self._last_status:
            return True
        self._last_status = status
        return self.send(STATUS=status)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def stopping(self) -> bool:
        return self.send(STOPPING=1, STATUS="stopping")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
