"""Serve simulated scanners on a Unix socket, for a driver in another process.

The far end of :class:`drivers.nextengine.backend.SocketBackend`: each
connection sends ``<II`` (JSON length, binary length) + JSON + bytes and
gets one answer of the same shape. Besides the USB operations
(``enumerate``, ``open``, ``ctrl``, ``bulk_read``, ...) two simulator
operations exist, so a test in another process can steer the bench:
``{"op": "faults", "set": {...}}`` (fault knobs; answers all knobs) and
``{"op": "state"}`` (captures, workpiece generation, true pose...).
:func:`control` is the client side of those two.
"""

from __future__ import annotations

import array
import errno
import json
import logging
import socket
import struct
from pathlib import Path
from typing import Any

import usb.core

from core.io.jsonable import jsonable
from drivers.unixserver import UnixServer
from simulators.nextengine.device import DeviceSideError, VirtualNextEngine
from simulators.nextengine.usbvirt import DeviceRef, Handle, VirtualBackend, usb_error

logger = logging.getLogger(__name__)

_PREFIX = struct.Struct("<II")
#: Connections served at once (one per open driver, plus control() calls).
CLIENTS = 32


def _send(sock: socket.socket, message: dict[str, Any], data: bytes = b"") -> None:
    body = json.dumps(message).encode()
    sock.sendall(_PREFIX.pack(len(body), len(data)) + body + data)


def _recv(sock: socket.socket) -> tuple[dict[str, Any], bytes] | None:
    head = _read(sock, _PREFIX.size)
    if head is None:
        return None
    json_len, bin_len = _PREFIX.unpack(head)
    body = _read(sock, json_len)
    data = _read(sock, bin_len) if bin_len else b""
    if body is None or data is None:
        return None
    return json.loads(body), data


def _read(sock: socket.socket, count: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < count:
        chunk = sock.recv(min(count - len(buf), 1 << 20))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


class NextEngineServer:
    """Serve ``devices`` at ``socket_path`` from background threads.

    Use as a context manager, or call :meth:`start` and :meth:`stop`.
    """

    def __init__(self, devices: list[VirtualNextEngine], socket_path: str | Path) -> None:
        self.devices = devices
        self.backend = VirtualBackend(devices)
        self.socket_path = Path(socket_path)
        self._server = UnixServer(self.socket_path, self._serve, name="nextengine-sim", backlog=8,
                                  workers=CLIENTS)

    def start(self) -> None:
        self._server.start()
        logger.info("serving %d simulated scanner(s) at %s", len(self.devices), self.socket_path)

    def stop(self) -> None:
        self._server.stop()  # also shuts down the connections: each _serve returns

    def __enter__(self) -> NextEngineServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _serve(self, conn: socket.socket) -> None:
        handles: dict[int, Handle] = {}
        while True:
            try:
                request = _recv(conn)
            except OSError:
                return
            if request is None:
                return
            message, data = request
            try:
                reply, payload = self._dispatch(message, data, handles)
            except usb.core.USBError as exc:
                reply, payload = {"error": exc.errno or errno.EIO, "message": exc.strerror or str(exc)}, b""
            except (KeyError, ValueError, TypeError, IndexError) as exc:
                reply, payload = {"error": errno.EINVAL, "message": f"bad request: {exc}"}, b""
            try:
                _send(conn, reply, payload)
            except OSError:
                return

    def _dispatch(self, message: dict[str, Any], data: bytes,
                  handles: dict[int, Handle]) -> tuple[dict[str, Any], bytes]:
        op = message["op"]
        backend = self.backend
        if op == "enumerate":
            devices = [{"id": ref.index, "descriptors": jsonable(self.devices[ref.index].descriptors())}
                       for ref in backend.enumerate_devices()]
            return {"devices": devices}, b""
        if op == "faults":
            device = self.devices[int(message.get("id", 0))]
            return {"faults": device.set_faults(**message.get("set", {}))}, b""
        if op == "state":
            return {"state": self.devices[int(message.get("id", 0))].state()}, b""
        if op == "open":
            handle = backend.open_device(DeviceRef(int(message["id"])))
            key = max(handles, default=0) + 1
            handles[key] = handle
            return {"handle": key}, b""
        handle = handles[int(message["handle"])]
        if op == "close":
            backend.close_device(handles.pop(int(message["handle"])))
            return {}, b""
        if op == "set_configuration":
            backend.set_configuration(handle, int(message["value"]))
            return {}, b""
        if op == "get_configuration":
            return {"value": backend.get_configuration(handle)}, b""
        if op in ("claim", "release"):
            if op == "claim":
                backend.claim_interface(handle, int(message["interface"]))
            return {}, b""
        if op == "ctrl":
            length = int(message["length"])
            request_type = int(message["request_type"])
            buffer = array.array("B", bytes(length) if request_type & 0x80 else data)
            count = backend.ctrl_transfer(handle, request_type, int(message["request"]),
                                          int(message["value"]), int(message["index"]), buffer,
                                          int(message["timeout_ms"]))
            return {}, buffer[:count].tobytes() if request_type & 0x80 else b""
        if op == "bulk_read":
            # Straight to the device: the reply carries only the frame, not a whole buffer.
            try:
                frame = handle.device.bulk_read(handle.session, int(message["ep"]),
                                                int(message["length"]), int(message["timeout_ms"]))
            except DeviceSideError as exc:
                raise usb_error(exc) from None
            return {}, frame
        if op == "clear_halt":
            backend.clear_halt(handle, int(message["ep"]))
            return {}, b""
        if op == "reset":
            backend.reset_device(handle)
            return {}, b""
        raise ValueError(f"unknown op {op!r}")

def control(socket_path: str | Path, *, faults: dict[str, Any] | None = None,
            timeout_s: float = 10.0) -> dict[str, Any]:
    """From any process: set fault knobs (if given) and return the simulator's state."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(socket_path))
        if faults:
            _send(sock, {"op": "faults", "set": faults})
            answer = _recv(sock)
            if answer is None or "error" in answer[0]:
                raise ValueError(f"{socket_path}: faults refused: {answer[0] if answer else 'no answer'}")
        _send(sock, {"op": "state"})
        answer = _recv(sock)
        if answer is None or "error" in answer[0]:
            raise ValueError(f"{socket_path}: no state: {answer[0] if answer else 'no answer'}")
        return answer[0]["state"]

