"""Numbers both ends of the Digitizer-style links agree on.

Shared by the driver and the simulator; the byte *formats* are not shared
code: each side encodes and parses on its own (see ``PROTOCOL.md``).
"""

from __future__ import annotations

BAUDRATE = 115200
#: Ctrl-X: soft reset, answered by the banner.
SOFT_RESET = b"\x18"
#: Firmware name in the banner.
FIRMWARE_NAME = "DGZ"
#: Oldest firmware the host accepts.
MIN_FIRMWARE_VERSION = (1, 2, 0)
#: Steps per table revolution the firmware supports ($0).
STEPS_PER_REV_CHOICES = (3200, 6400)
#: Laser numbers (T<n>).
LASERS = (1, 2)

#: Error codes after ``error:``.
ERROR_CODES = {
    1: "unknown command",
    2: "bad number format",
    3: "value out of range",
    4: "motor is off",
    5: "unknown laser",
    6: "unknown setting",
    7: "line number or checksum missing where required",
}

#: The simulated camera's socket: request line and frame header magic.
CAMERA_GRAB = b"GRAB\n"
CAMERA_MAGIC = b"DGZF"
