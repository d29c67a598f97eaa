"""The Digitizer cameras: the simulated camera's wire format in golden bytes, and error mapping."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.digitizer.camera import SocketCamera, UvcCamera, camera_from_url
from drivers.errors import DeviceNotFoundError, DeviceTimeoutError, ProtocolError
from simulators.digitizer.camera import CameraServer

# A 3 x 2 frame, frame number 7: "DGZF", width 3, height 2, number 7, length 6 (little endian), pixels.
GOLDEN = (b"DGZF" + b"\x03\x00\x00\x00" + b"\x02\x00\x00\x00" + b"\x07\x00\x00\x00"
          + b"\x06\x00\x00\x00\x00\x00\x00\x00" + bytes([0, 10, 20, 30, 40, 250]))


def _serve_once(path: Path, reply: bytes) -> Iterator[list[bytes]]:
    """A hand-made server: reads one request, answers ``reply``; yields what it received."""
    received: list[bytes] = []
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def run() -> None:
        conn, _ = server.accept()
        with conn:
            received.append(conn.recv(64))
            conn.sendall(reply)
            with contextlib.suppress(OSError):
                conn.recv(64)  # wait for the client to hang up

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield received
    finally:
        thread.join(timeout=2.0)
        server.close()


@pytest.fixture
def golden_server(tmp_path: Path) -> Iterator[tuple[Path, list[bytes]]]:
    path = tmp_path / "cam.sock"
    for received in _serve_once(path, GOLDEN):
        yield path, received


def test_socket_camera_decodes_golden_bytes(golden_server: tuple[Path, list[bytes]]) -> None:
    path, received = golden_server
    camera = camera_from_url(f"sim://{path}")
    assert isinstance(camera, SocketCamera)
    with camera:
        frame = camera.grab(1.0)
    assert received == [b"GRAB\n"]
    np.testing.assert_array_equal(frame, np.array([[0, 10, 20], [30, 40, 250]], dtype=np.uint8))


def test_socket_camera_rejects_a_bad_header(tmp_path: Path) -> None:
    path = tmp_path / "cam.sock"
    for _ in _serve_once(path, b"XXXX" + GOLDEN[4:]):
        with SocketCamera(str(path)) as camera, pytest.raises(ProtocolError, match="bad frame header"):
            camera.grab(1.0)


def test_simulated_camera_server_sends_golden_bytes(tmp_path: Path) -> None:
    frame = np.array([[0, 10, 20], [30, 40, 250]], dtype=np.uint8)
    with CameraServer(tmp_path / "cam.sock", lambda: frame):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as client:
            client.connect(str(tmp_path / "cam.sock"))
            client.sendall(b"GRAB\n")
            data = b""
            while len(data) < len(GOLDEN):
                data += client.recv(64)
    # The server numbers frames from 1.
    assert data == GOLDEN.replace(b"\x07\x00\x00\x00", b"\x01\x00\x00\x00", 1)


def test_stalled_camera_times_out(tmp_path: Path) -> None:
    with CameraServer(tmp_path / "cam.sock", lambda: np.zeros((2, 2), np.uint8), stop_after_frames=1):
        with SocketCamera(f"sim://{tmp_path / 'cam.sock'}") as camera:
            assert camera.grab(1.0).shape == (2, 2)
            with pytest.raises(DeviceTimeoutError, match=r"no frame within 0\.2 s"):
                camera.grab(0.2)


def test_missing_cameras_are_not_found(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFoundError, match="no camera answers"):
        SocketCamera(f"sim://{tmp_path / 'none.sock'}").open()
    with pytest.raises(DeviceNotFoundError, match="/dev/v4l/by-id/no-such-camera"):
        UvcCamera("/dev/v4l/by-id/no-such-camera").open()
