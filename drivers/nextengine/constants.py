"""Numbers of the NextEngine-style USB protocol, shared by the driver and the simulator.

Identifiers, request codes, frame types and sizes only: no encoding or
decoding lives here (the simulator parses the bytes on its own, so the
golden-byte tests keep both sides honest). See ``PROTOCOL.md``.
"""

from __future__ import annotations

import errno

#: SIMULATED placeholder IDs (pid.codes' open VID with one of its test PIDs):
#: NOT a NextEngine ID. A real unit's IDs go in the station config's
#: ``url = "usb:0xVID:0xPID"``.
SIM_VENDOR_ID = 0x1209
SIM_PRODUCT_ID = 0x0007

#: Vendor-specific interface: class 0xFF, subclass 'N', protocol 1.
INTERFACE_CLASS = 0xFF
INTERFACE_SUBCLASS = 0x4E
INTERFACE_PROTOCOL = 0x01
INTERFACE_NUMBER = 0
CONFIGURATION_VALUE = 1

#: Bulk IN endpoint carrying frames.
EP_FRAMES_IN = 0x81
BULK_MAX_PACKET = 512

#: bmRequestType for vendor requests to the interface.
VENDOR_IN = 0xC1
VENDOR_OUT = 0x41

# Control requests (bRequest).
REQ_IDENTIFY = 0x01
REQ_FIRMWARE = 0x02
REQ_SERIAL = 0x03
REQ_CALIBRATION = 0x04
REQ_SET_MODE = 0x10
REQ_GET_MODE = 0x11
REQ_SET_TURNTABLE = 0x20
REQ_GET_TURNTABLE = 0x21
REQ_START_CAPTURE = 0x30
REQ_ABORT = 0x31
REQ_STATUS = 0x32

# Reply lengths (wLength) of the IN requests.
IDENTIFY_LENGTH = 32
STRING_LENGTH = 32
CALIBRATION_LENGTH = 32
MODE_LENGTH = 1
TURNTABLE_LENGTH = 4
STATUS_LENGTH = 8
START_CAPTURE_LENGTH = 8

IDENTIFY_MAGIC = b"NXSI"
PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0

#: Capability bits in the identify block.
CAP_RANGE_IMAGE = 0x01
CAP_POINT_BLOCK = 0x02
CAP_NORMALS = 0x04

MODES = {"macro": 0, "wide": 1}

#: What a capture sends per view.
CONTENT_RANGE_IMAGE = 1
CONTENT_POINT_BLOCK = 2
CONTENTS = {"range": CONTENT_RANGE_IMAGE, "points": CONTENT_POINT_BLOCK}

# Frames on the bulk IN endpoint.
FRAME_MAGIC = b"NXSF"
FRAME_VERSION = 1
FRAME_HEADER_LENGTH = 24
FRAME_CAPTURE_BEGIN = 0x01
FRAME_RANGE_IMAGE = 0x02
FRAME_POINT_BLOCK = 0x03
FRAME_CAPTURE_END = 0x04
#: ``view`` field of frames that belong to no view.
NO_VIEW = 0xFFFF
#: One bulk transfer carries one frame of at most this many bytes.
MAX_FRAME_BYTES = 8 * 1024 * 1024
CAPTURE_BEGIN_LENGTH = 12
CAPTURE_END_LENGTH = 12
#: Bytes per point in a point block: xyz float32, normal int16 x3, row, col uint16.
POINT_RECORD_LENGTH = 22
#: Normals are sent as int16 components scaled by this.
NORMAL_SCALE = 32767

#: Status block states.
STATE_IDLE = 0
STATE_CAPTURING = 1
STATE_DONE = 2
STATE_ERROR = 3

#: Turntable angles travel as hundredths of a degree.
CENTIDEGREES_PER_DEGREE = 100
MAX_VIEWS = 360

#: libusb's error codes (``LIBUSB_ERROR_*``) for the errno values a transfer fails
#: with: pyusb's ``USBError`` carries both, so the socket backend and the simulator's
#: virtual backend raise what libusb would.
LIBUSB_ERRORS = {errno.EIO: -1, errno.ENODEV: -4, errno.ETIMEDOUT: -7, errno.EOVERFLOW: -8,
                 errno.EPIPE: -9}
#: ``LIBUSB_ERROR_OTHER``: any errno not in :data:`LIBUSB_ERRORS`.
LIBUSB_ERROR_OTHER = -99
