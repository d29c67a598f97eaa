"""USB foot pedals: evdev device handling, and a pure ``input_event`` decoder.

Most foot pedals are HID keyboards sending one key. The kernel delivers
``struct input_event`` records (``struct timeval`` time, ``__u16 type``,
``__u16 code``, ``__s32 value``) from ``/dev/input/event*``;
:class:`InputEventDecoder` turns raw bytes into :class:`InputEvent` values
and :class:`PressDetector` turns those into debounced presses. Both are
pure, so tests feed real records (from :mod:`simulators.pedal`, through a
FIFO) through exactly the code that reads a real pedal.

:class:`PedalTrigger` finds the device (by name, ``vendor:product`` or a
``/dev/input/by-id/...`` path), grabs it so presses don't type into the
console, reads raw bytes from its file descriptor, and re-discovers it after
an unplug. A FIFO path is read the same way (no grab): that is how the
simulated pedal is attached.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import select
import stat
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

from drivers.config import Setting
from drivers.errors import DriverConfigError
from drivers.triggers.base import Debouncer, Trigger, TriggerEvent

logger = logging.getLogger(__name__)
wire = logging.getLogger(__name__ + ".wire")

#: ``struct input_event`` on 64-bit Linux: timeval (two longs), type, code, value.
INPUT_EVENT = struct.Struct("@llHHi")
EV_SYN, EV_KEY = 0x00, 0x01
KEY_RELEASE, KEY_PRESS, KEY_REPEAT = 0, 1, 2
_VENDOR_PRODUCT = re.compile(r"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4})$")


@dataclass(frozen=True)
class InputEvent:
    """One decoded record; ``time_s`` is the kernel's timestamp."""

    time_s: float
    type: int
    code: int
    value: int


class InputEventDecoder:
    """Bytes → :class:`InputEvent`; keeps a partial record between reads."""

    def __init__(self) -> None:
        self._buffer = b""

    def feed(self, data: bytes) -> list[InputEvent]:
        self._buffer += data
        whole = len(self._buffer) // INPUT_EVENT.size * INPUT_EVENT.size
        chunk, self._buffer = self._buffer[:whole], self._buffer[whole:]
        events = [InputEvent(sec + usec / 1e6, kind, code, value)
                  for sec, usec, kind, code, value in INPUT_EVENT.iter_unpack(chunk)]
        if events:
            wire.debug("%d input events: %s", len(events), events)
        return events


class PressDetector:
    """Key-down events of one key (or any) → presses, debounced on the kernel clock.

    Auto-repeat (value 2, a pedal held down) is not a new press; a bouncing
    contact (down/up/down within ``debounce_s``) is one press.
    """

    def __init__(self, key_code: int | None = None, debounce_s: float = 0.05) -> None:
        self.key_code = key_code
        self._debounce = Debouncer(debounce_s)

    def feed(self, event: InputEvent) -> bool:
        if event.type != EV_KEY or event.value != KEY_PRESS:
            return False
        if self.key_code is not None and event.code != self.key_code:
            return False
        return self._debounce.accept(event.time_s)


def key_code(name: str) -> int | None:
    """``"KEY_B"`` or ``"48"`` → 48; empty → None (any key).

    Raises
    ------
    DriverConfigError
        Not a key name evdev knows (key ``key``).
    """
    if not name:
        return None
    if name.isdigit():
        return int(name)
    from evdev import ecodes

    code = ecodes.ecodes.get(name.upper())
    if code is None:
        raise DriverConfigError("key", f"unknown key name {name!r} (use e.g. KEY_B, or a number)")
    return int(code)


class PedalTrigger(Trigger):
    """A foot pedal read through evdev (or a FIFO of ``input_event`` records)."""

    TYPE = "pedal"
    SETTINGS = (
        Setting("device", str, "", "evdev device: name, 'vendor:product' or /dev/input/... path"),
        Setting("key", str, "", "key that triggers (e.g. KEY_B); empty: any key"),
        Setting("grab", bool, True, "grab the device so presses don't reach the console"),
        Setting("debounce_s", float, 0.05, "presses closer than this are one press", minval=0),
        Setting("rediscover_s", float, 2.0, "seconds between searches after an unplug", above=0),
    )

    @classmethod
    def read_settings(cls, table: Mapping[str, Any], base_dir: Path | None = None) -> dict[str, Any]:
        values = super().read_settings(table, base_dir)
        key_code(values["key"])  # an unknown key name is a config error at start-up, not in the reader
        return values

    @classmethod
    def from_settings(cls, name: str, values: Mapping[str, Any]) -> Self:
        return cls(name, device=values["device"], key=values["key"], grab=values["grab"],
                   debounce_s=values["debounce_s"], rediscover_s=values["rediscover_s"])

    def __init__(self, name: str, *, device: str, key: str = "", grab: bool = True,
                 debounce_s: float = 0.05, rediscover_s: float = 2.0) -> None:
        super().__init__(name)
        self.device = device
        self.key_code = key_code(key)
        self.grab = grab
        self.debounce_s = debounce_s
        self.rediscover_s = rediscover_s
        self.connected_path: str | None = None
        self._detector = PressDetector(self.key_code, debounce_s)

    def describe(self) -> str:
        return "waiting for pedal" if self.connected_path else f"pedal missing ({self.device or 'any'})"

    def run(self) -> None:
        while not self.stopping.is_set():
            try:
                with self._opened() as fd:
                    if fd is None:
                        self.stopping.wait(self.rediscover_s)
                        continue
                    self._read(fd)
            except OSError as exc:
                if exc.errno not in (errno.ENODEV, errno.EIO, errno.ENOENT, errno.EBADF):
                    # A pedal that misbehaves must not end the trigger for good.
                    logger.error("pedal %s: %s; looking for it again", self.device, exc)
                    self.problem = f"{self.device}: {exc.strerror or exc}"
            if not self.stopping.is_set():
                logger.warning("pedal %s unplugged; looking for it again", self.connected_path)
                self.connected_path = None
                self.stopping.wait(self.rediscover_s)

    def _read(self, fd: int) -> None:
        decoder = InputEventDecoder()
        while not self.stopping.is_set():
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                continue
            data = os.read(fd, INPUT_EVENT.size * 64)
            if not data:
                return  # writer gone: an unplugged device (or the FIFO's far end closed)
            for event in decoder.feed(data):
                if self._detector.feed(event):
                    self.emit(TriggerEvent(self.name, "press", event.time_s,
                                           detail={"code": event.code, "device": self.connected_path}))

    @contextlib.contextmanager
    def _opened(self) -> Iterator[int | None]:
        path = Path(self.device) if "/" in self.device else None
        if path is not None and path.exists() and stat.S_ISFIFO(path.stat().st_mode):
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
            self.connected_path = str(path)
            try:
                yield fd
            finally:
                os.close(fd)
            return
        self.problem = None
        device = self._find_evdev()
        if device is None:
            self.problem = self.problem or f"no input device matches {self.device!r}"
            yield None
            return
        self.problem = None
        try:
            if self.grab:
                try:
                    device.grab()
                except OSError as exc:
                    logger.warning("cannot grab %s (%s): its presses also reach the console", device.path, exc)
            self.connected_path = device.path
            logger.info("pedal %r at %s", device.name, device.path)
            yield device.fd
        finally:
            with contextlib.suppress(OSError):
                device.close()

    def _find_evdev(self) -> Any:
        try:
            import evdev
        except ImportError:  # pragma: no cover - evdev is a Linux dependency
            self.problem = "python-evdev is not installed"
            return None
        spec = self.device
        if "/" in spec:
            path = os.path.realpath(spec)
            if not os.path.exists(path):
                return None
            try:
                return evdev.InputDevice(path)
            except OSError as exc:
                # Not (or no longer, or not yet) an input device: look again later.
                self.problem = f"{spec}: cannot open as an input device ({exc.strerror or exc})"
                return None
        match = _VENDOR_PRODUCT.match(spec)
        for path in evdev.list_devices():
            try:
                device = evdev.InputDevice(path)
            except OSError:
                continue
            if match and (device.info.vendor, device.info.product) == (int(match[1], 16), int(match[2], 16)):
                return device
            if not match and (not spec or spec.lower() in device.name.lower()) and \
                    evdev.ecodes.EV_KEY in device.capabilities():
                return device
            device.close()
        return None
