"""A pyusb backend whose devices are simulated (after PyFtdi's ``tests/backend/usbvirt.py``).

``usb.core.find(backend=VirtualBackend([device]))`` finds the simulated
scanner as if it were plugged in; the driver above the backend cannot tell
the difference. Devices are described in data (their ``descriptors()``);
failures come back as :class:`usb.core.USBError` with the ``errno`` that
libusb would give (``ETIMEDOUT`` as :class:`usb.core.USBTimeoutError`,
``EPIPE`` for a stall, ``ENODEV`` after an unplug).
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import usb.backend
import usb.core

from drivers.nextengine.constants import LIBUSB_ERROR_OTHER, LIBUSB_ERRORS
from simulators.nextengine.device import DeviceSideError, VirtualNextEngine

logger = logging.getLogger(__name__)


def usb_error(exc: DeviceSideError) -> usb.core.USBError:
    """The pyusb exception libusb would have raised for ``exc``."""
    code = LIBUSB_ERRORS.get(exc.code, LIBUSB_ERROR_OTHER)
    if exc.code == errno.ETIMEDOUT:
        return usb.core.USBTimeoutError(str(exc), code, exc.code)
    return usb.core.USBError(str(exc), code, exc.code)


@dataclass(frozen=True)
class DeviceRef:
    """What ``enumerate_devices`` yields: which simulated device."""

    index: int


@dataclass
class Handle:
    """What ``open_device`` returns."""

    device: VirtualNextEngine
    session: int
    configuration: int = 0


def descriptor(fields: dict[str, Any]) -> SimpleNamespace:
    """A descriptor object pyusb can read attributes from."""
    return SimpleNamespace(extra_descriptors=b"", **fields)


class VirtualBackend(usb.backend.IBackend):
    """pyusb backend over a list of :class:`VirtualNextEngine` devices."""

    def __init__(self, devices: Sequence[VirtualNextEngine]) -> None:
        super().__init__()
        self.devices = list(devices)

    def enumerate_devices(self) -> Iterator[DeviceRef]:
        for index, device in enumerate(self.devices):
            if device.present:
                yield DeviceRef(index)

    def _device(self, dev: DeviceRef) -> VirtualNextEngine:
        return self.devices[dev.index]

    def get_device_descriptor(self, dev: DeviceRef) -> SimpleNamespace:
        return descriptor(self._device(dev).descriptors()["device"])

    def get_configuration_descriptor(self, dev: DeviceRef, config: int) -> SimpleNamespace:
        if config != 0:
            raise IndexError(f"no configuration {config}")
        return descriptor(self._device(dev).descriptors()["configuration"])

    def get_interface_descriptor(self, dev: DeviceRef, intf: int, alt: int, config: int) -> SimpleNamespace:
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError(f"no interface {intf} alt {alt}")
        return descriptor(self._device(dev).descriptors()["interface"])

    def get_endpoint_descriptor(self, dev: DeviceRef, ep: int, intf: int, alt: int,
                                config: int) -> SimpleNamespace:
        if (ep, intf, alt, config) != (0, 0, 0, 0):
            raise IndexError(f"no endpoint {ep}")
        return descriptor(self._device(dev).descriptors()["endpoint"])

    def open_device(self, dev: DeviceRef) -> Handle:
        device = self._device(dev)
        try:
            return Handle(device, device.attach())
        except DeviceSideError as exc:
            raise usb_error(exc) from None

    def close_device(self, dev_handle: Handle) -> None:
        dev_handle.session = -1

    def set_configuration(self, dev_handle: Handle, config_value: int) -> None:
        self._check(dev_handle)
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle: Handle) -> int:
        self._check(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle: Handle, intf: int, altsetting: int) -> None:
        self._check(dev_handle)

    def claim_interface(self, dev_handle: Handle, intf: int) -> None:
        self._check(dev_handle)

    def release_interface(self, dev_handle: Handle, intf: int) -> None:
        pass  # always possible, even on a device that went away

    def is_kernel_driver_active(self, dev_handle: Handle, intf: int) -> bool:
        return False

    def ctrl_transfer(self, dev_handle: Handle, bmRequestType: int, bRequest: int, wValue: int,
                      wIndex: int, data: Any, timeout: int) -> int:
        length = len(data) * data.itemsize
        outgoing = bytes(data) if not bmRequestType & 0x80 else b""
        try:
            reply = dev_handle.device.control(dev_handle.session, bmRequestType, bRequest, wValue,
                                              wIndex, outgoing, length, timeout)
        except DeviceSideError as exc:
            raise usb_error(exc) from None
        if bmRequestType & 0x80:
            data[:len(reply)] = type(data)(data.typecode, reply)
            return len(reply)
        return length

    def bulk_read(self, dev_handle: Handle, ep: int, intf: int, buff: Any, timeout: int) -> int:
        try:
            frame = dev_handle.device.bulk_read(dev_handle.session, ep, len(buff) * buff.itemsize, timeout)
        except DeviceSideError as exc:
            raise usb_error(exc) from None
        buff[:len(frame)] = type(buff)(buff.typecode, frame)
        return len(frame)

    def bulk_write(self, dev_handle: Handle, ep: int, intf: int, data: Any, timeout: int) -> int:
        raise usb.core.USBError(f"no OUT endpoint {ep:#04x}", -9, errno.EPIPE)

    def clear_halt(self, dev_handle: Handle, ep: int) -> None:
        try:
            dev_handle.device.clear_halt(dev_handle.session, ep)
        except DeviceSideError as exc:
            raise usb_error(exc) from None

    def reset_device(self, dev_handle: Handle) -> None:
        try:
            dev_handle.session = dev_handle.device.attach()
        except DeviceSideError as exc:
            raise usb_error(exc) from None

    def _check(self, dev_handle: Handle) -> None:
        try:
            dev_handle.device.check(dev_handle.session, 0)
        except DeviceSideError as exc:
            raise usb_error(exc) from None
