"""Errors raised by the drivers.

::

    DeviceError
     ├── DeviceNotFoundError          nothing answers at that address / ID
     ├── DeviceTimeoutError           (also TimeoutError) no reply in time
     ├── DeviceDisconnectedError      the device went away (ENODEV, EOF, hang-up)
     ├── ProtocolError                bytes that do not follow the protocol
     │    └── ChecksumError           a frame or line failed its CRC / checksum
     ├── FirmwareError                unknown or too-old firmware
     ├── CaptureError                 a capture could not be completed; no partial scan returned
     └── DriverConfigError            a driver setting is missing or wrong (names the key)

Messages are one line and name the device (URL, port or serial number).
"""

from __future__ import annotations


class DeviceError(Exception):
    """Base of every driver error."""


class DeviceNotFoundError(DeviceError):
    """No device answers at the configured address."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """The device did not answer in time."""


class DeviceDisconnectedError(DeviceError):
    """The device went away during use."""


class ProtocolError(DeviceError):
    """The device sent something the protocol does not allow."""


class ChecksumError(ProtocolError):
    """A frame or line failed its checksum."""


class FirmwareError(DeviceError):
    """The device runs firmware this driver does not support."""


class CaptureError(DeviceError):
    """A capture could not be completed."""


class DriverConfigError(DeviceError, ValueError):
    """A driver setting in the station config is missing or wrong.

    Parameters
    ----------
    key : str
        The setting's name, as written in the config file.
    problem : str
    """

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"{key}: {problem}")
