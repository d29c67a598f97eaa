"""The simulated NextEngine's fault knobs and the USB-level error it raises.

The knobs are described in :mod:`simulators.nextengine.device`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


class DeviceSideError(Exception):
    """A USB-level failure as the bus would report it (an ``errno`` code)."""

    def __init__(self, code: int, message: str) -> None:
        self.code = code
        super().__init__(message)


@dataclass
class FaultKnobs:
    """Faults to inject (see the module docstring). ``None`` / ``False`` is off."""

    stall_at_view: int | None = None
    silent_at_view: int | None = None
    drop_at_view: int | None = None
    corrupt_crc_at_view: int | None = None
    short_frame_at_view: int | None = None
    unplugged: bool = False

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def update(self, **values: Any) -> None:
        """Set knobs by name; unknown names or bad values raise ValueError."""
        for name, value in values.items():
            if name not in self.names():
                raise ValueError(f"unknown fault knob {name!r} (known: {', '.join(self.names())})")
            if name == "unplugged":
                if not isinstance(value, bool):
                    raise ValueError("unplugged must be true or false")
            elif value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
                raise ValueError(f"{name} must be a view index >= 0 or null")
            setattr(self, name, value)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
