"""Numbers both ends of the Horus 0.2 link agree on (from the firmware's source).

Shared by the driver and the simulator; the byte *formats* are not shared
code: each side encodes and parses on its own (see ``PROTOCOL.md``).
"""

from __future__ import annotations

BAUDRATE = 115200
#: Ctrl-X: soft reset, answered by the banner.
SOFT_RESET = b"\x18"
#: Real-time characters the firmware picks out of the byte stream at once, mid-line and mid-move.
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
#: The banner's firmware name and the version this driver speaks.
FIRMWARE_NAME = "Horus"
FIRMWARE_VERSION = "0.2"
#: Laser outputs the board has (T1..T4); the Ciclop wires two.
BOARD_LASERS = (1, 2, 3, 4)
CICLOP_LASERS = (1, 2)
#: Light sensors (LDR) the Ciclop board reads: ``M50 T<n>`` reads ADC channel n (0..1023).
LIGHT_SENSORS = (0, 1)
#: The firmware's defaults (defaults.h, DEFAULTS_HORUS): 200-step motor at 1/16 microstepping.
DEFAULT_STEPS_PER_DEG = 16 / 1.8
DEFAULT_MAX_RATE_DEG_S = 180.0
DEFAULT_ACCELERATION_DEG_S2 = 180.0
#: The firmware switches a laser off by itself after this long on.
LASER_TIMEOUT_S = 255.0
#: Longest line the firmware's buffer holds (LINE_BUFFER_SIZE - 1).
MAX_LINE_CHARS = 79
#: Axis settings: ``$100`` steps/deg, ``$110`` max rate deg/s, ``$120`` acceleration deg/s^2, ``$130`` travel.
SETTING_STEPS_PER_DEG = 100
SETTING_MAX_RATE = 110
SETTING_ACCELERATION = 120

#: Status codes and the text the firmware prints after ``error: `` (report.c); codes without
#: text of their own print ``Invalid gcode ID:<code>``.
ERROR_TEXTS = {
    1: "Expected command letter",
    2: "Bad number format",
    3: "Invalid statement",
    4: "Value < 0",
    5: "Setting disabled",
    6: "Value < 3 usec",
    7: "EEPROM read fail. Using defaults",
    8: "Not idle",
    9: "Alarm lock",
    10: "Homing not enabled",
    11: "Line overflow",
    20: "Unsupported command",
    21: "Modal group violation",
    22: "Undefined feed rate",
}
#: What the other gcode codes mean (gcode.h), for messages.
GCODE_ERRORS = {
    23: "command value not an integer",
    24: "axis command conflict",
    25: "word repeated",
    26: "no axis words",
    27: "invalid line number",
    28: "value word missing",
    36: "unused words",
}
ALARM_ABORT = "Abort during cycle"
UNLOCK_HINT = "['$H'|'$X' to unlock]"
