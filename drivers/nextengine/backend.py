"""A pyusb backend that reaches a simulated scanner in another process over a Unix socket.

``usb.core.find(backend=SocketBackend("/run/nxs.sock"))`` finds the devices
the simulator (``station simulate nextengine``) serves; every pyusb call is
forwarded as one request and answered with the device's bytes, so the
driver above the backend runs exactly as on real hardware.

Messages both ways: ``<II`` (JSON length, binary length), a UTF-8 JSON
object, then raw bytes (OUT data, IN replies, frames). A failed transfer
answers ``{"error": errno, "message": ...}`` and is raised as pyusb's
:class:`usb.core.USBError` (``ETIMEDOUT`` as :class:`usb.core.USBTimeoutError`),
as libusb would. A simulator that cannot be reached has no devices; one that
goes away mid-session is an unplugged device (``ENODEV``).
"""

from __future__ import annotations

import errno
import json
import logging
import socket
import struct
import threading
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

from drivers.nextengine.constants import LIBUSB_ERROR_OTHER, LIBUSB_ERRORS

logger = logging.getLogger(__name__)

_PREFIX = struct.Struct("<II")
#: Slack on top of a transfer's own timeout before the socket gives up.
SOCKET_MARGIN_S = 5.0


def send_message(sock: socket.socket, message: dict[str, Any], data: bytes = b"") -> None:
    body = json.dumps(message).encode()
    sock.sendall(_PREFIX.pack(len(body), len(data)) + body + data)


def recv_message(sock: socket.socket) -> tuple[dict[str, Any], bytes]:
    json_len, bin_len = _PREFIX.unpack(_recv_exact(sock, _PREFIX.size))
    message = json.loads(_recv_exact(sock, json_len))
    return message, _recv_exact(sock, bin_len)


def _recv_exact(sock: socket.socket, count: int) -> bytes:
    chunks = bytearray()
    while len(chunks) < count:
        chunk = sock.recv(min(count - len(chunks), 1 << 20))
        if not chunk:
            raise ConnectionError("simulator closed the connection")
        chunks += chunk
    return bytes(chunks)


class SocketBackend(usb.backend.IBackend):
    """pyusb backend forwarding every call to a simulator at ``path``."""

    def __init__(self, path: str) -> None:
        super().__init__()
        self.path = path
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._descriptors: dict[int, dict[str, Any]] = {}

    # -- transport --------------------------------------------------------------------

    def request(self, message: dict[str, Any], data: bytes = b"",
                timeout_ms: int = 1000) -> tuple[dict[str, Any], bytes]:
        """One request/answer; raises USBError for transfer failures and lost simulators."""
        with self._lock:
            try:
                if self._sock is None:
                    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                    sock.settimeout(SOCKET_MARGIN_S)
                    try:
                        sock.connect(self.path)
                    except OSError:
                        sock.close()
                        raise
                    self._sock = sock
                self._sock.settimeout(timeout_ms / 1000.0 + SOCKET_MARGIN_S)
                send_message(self._sock, message, data)
                reply, payload = recv_message(self._sock)
            except TimeoutError as exc:
                self._drop()
                raise usb.core.USBTimeoutError(f"simulator at {self.path} did not answer",
                                               LIBUSB_ERRORS[errno.ETIMEDOUT], errno.ETIMEDOUT) from exc
            except (OSError, ConnectionError, ValueError) as exc:
                self._drop()
                raise usb.core.USBError(f"simulator at {self.path} unreachable: {exc}",
                                        LIBUSB_ERRORS[errno.ENODEV], errno.ENODEV) from exc
        if "error" in reply:
            code = int(reply["error"])
            text = str(reply.get("message", "transfer failed"))
            libusb_code = LIBUSB_ERRORS.get(code, LIBUSB_ERROR_OTHER)
            if code == errno.ETIMEDOUT:
                raise usb.core.USBTimeoutError(text, libusb_code, code)
            raise usb.core.USBError(text, libusb_code, code)
        return reply, payload

    def _drop(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def close(self) -> None:
        """Close the connection to the simulator (reopened on the next call)."""
        with self._lock:
            self._drop()

    # -- IBackend ----------------------------------------------------------------------

    def enumerate_devices(self) -> list[int]:
        try:
            reply, _ = self.request({"op": "enumerate"})
        except usb.core.USBError as exc:
            logger.info("no simulator at %s (%s)", self.path, exc)
            return []
        self._descriptors = {int(d["id"]): d["descriptors"] for d in reply["devices"]}
        return sorted(self._descriptors)

    def _descriptor(self, dev: int, kind: str) -> SimpleNamespace:
        fields = dict(self._descriptors[dev][kind])
        if "port_numbers" in fields:
            fields["port_numbers"] = tuple(fields["port_numbers"])
        return SimpleNamespace(extra_descriptors=b"", **fields)

    def get_device_descriptor(self, dev: int) -> SimpleNamespace:
        return self._descriptor(dev, "device")

    def get_configuration_descriptor(self, dev: int, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError(f"no configuration {config}")
        return self._descriptor(dev, "configuration")

    def get_interface_descriptor(self, dev: int, intf: int, alt: int, config: int) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError(f"no interface {intf} alt {alt}")
        return self._descriptor(dev, "interface")

    def get_endpoint_descriptor(self, dev: int, ep: int, intf: int, alt: int,
                                config: int) -> SimpleNamespace:
        if (ep, intf, alt, config) != (0, 0, 0, 0):
            raise IndexError(f"no endpoint {ep}")
        return self._descriptor(dev, "endpoint")

    def open_device(self, dev: int) -> int:
        reply, _ = self.request({"op": "open", "id": dev})
        return int(reply["handle"])

    def close_device(self, dev_handle: int) -> None:
        try:
            self.request({"op": "close", "handle": dev_handle})
        except usb.core.USBError:
            pass  # the simulator is gone: nothing left to close

    def set_configuration(self, dev_handle: int, config_value: int) -> None:
        self.request({"op": "set_configuration", "handle": dev_handle, "value": config_value})

    def get_configuration(self, dev_handle: int) -> int:
        reply, _ = self.request({"op": "get_configuration", "handle": dev_handle})
        return int(reply["value"])

    def set_interface_altsetting(self, dev_handle: int, intf: int, altsetting: int) -> None:
        self.request({"op": "claim", "handle": dev_handle, "interface": intf})

    def claim_interface(self, dev_handle: int, intf: int) -> None:
        self.request({"op": "claim", "handle": dev_handle, "interface": intf})

    def release_interface(self, dev_handle: int, intf: int) -> None:
        try:
            self.request({"op": "release", "handle": dev_handle, "interface": intf})
        except usb.core.USBError:
            pass

    def is_kernel_driver_active(self, dev_handle: int, intf: int) -> bool:
        return False

    def ctrl_transfer(self, dev_handle: int, bmRequestType: int, bRequest: int, wValue: int,
                      wIndex: int, data: Any, timeout: int) -> int:
        length = len(data) * data.itemsize
        outgoing = b"" if bmRequestType & 0x80 else bytes(data)
        _, reply = self.request({"op": "ctrl", "handle": dev_handle, "request_type": bmRequestType,
                                 "request": bRequest, "value": wValue, "index": wIndex,
                                 "length": length, "timeout_ms": timeout}, outgoing, timeout)
        if bmRequestType & 0x80:
            data[:len(reply)] = type(data)(data.typecode, reply)
            return len(reply)
        return length

    def bulk_read(self, dev_handle: int, ep: int, intf: int, buff: Any, timeout: int) -> int:
        _, frame = self.request({"op": "bulk_read", "handle": dev_handle, "ep": ep,
                                 "length": len(buff) * buff.itemsize, "timeout_ms": timeout},
                                timeout_ms=timeout)
        buff[:len(frame)] = type(buff)(buff.typecode, frame)
        return len(frame)

    def bulk_write(self, dev_handle: int, ep: int, intf: int, data: Any, timeout: int) -> int:
        raise usb.core.USBError(f"no OUT endpoint {ep:#04x}", -9, errno.EPIPE)

    def clear_halt(self, dev_handle: int, ep: int) -> None:
        self.request({"op": "clear_halt", "handle": dev_handle, "ep": ep})

    def reset_device(self, dev_handle: int) -> None:
        self.request({"op": "reset", "handle": dev_handle})
