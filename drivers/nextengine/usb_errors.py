"""pyusb errors mapped to the driver's error tree (:mod:`drivers.errors`), the device named."""

from __future__ import annotations

import errno

import usb.core

from drivers.errors import (
    CaptureError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceTimeoutError,
    ProtocolError,
)


def translate(exc: usb.core.USBError, url: str, doing: str,
               timeout_ms: int | None = None) -> DeviceError:
    """One pyusb error -> the driver's error tree, with the device named."""
    code = exc.errno
    if isinstance(exc, usb.core.USBTimeoutError) or code == errno.ETIMEDOUT:
        within = f" within {timeout_ms} ms" if timeout_ms is not None else ""
        return DeviceTimeoutError(f"{url}: no answer{within} while {doing}")
    if code in (errno.ENODEV, errno.ENXIO, errno.ESHUTDOWN):
        return DeviceDisconnectedError(f"{url}: device went away while {doing} (unplugged?)")
    if code == errno.EPIPE:
        return CaptureError(f"{url}: device stalled the endpoint while {doing}")
    if code == errno.EOVERFLOW:
        return ProtocolError(f"{url}: device sent more than a frame's worth while {doing}")
    if code in (errno.EACCES, errno.EPERM):
        return DeviceError(f"{url}: permission denied while {doing} (udev rules?)")
    return DeviceError(f"{url}: USB error while {doing}: {exc.strerror or exc}")
