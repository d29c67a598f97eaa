"""What every scanner driver offers the station, and how one is chosen.

A scanner driver is a class with ``open()``, an idempotent ``close()``,
``with`` support, ``identify()`` and ``capture()``. The station picks one by
the ``driver`` key of its config's ``[scanner]`` table and hands the rest of
that table to the driver's ``from_config``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from core.types import PointCloud
from drivers.registry import Registry

#: ``progress(views_done, views_total)``, called from the capturing thread.
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class DeviceIdentity:
    """Who made a scan: recorded with every version."""

    driver: str
    model: str
    serial: str
    firmware: str
    profile: str = ""
    calibration_hash: str = ""


@dataclass(frozen=True)
class Scan:
    """One complete capture.

    Attributes
    ----------
    cloud : PointCloud
        All views merged, in the turntable frame, in ``units``. Its fields
        hold at least ``view`` ((n,) int32, the turntable view index).
    identity : DeviceIdentity
    mode : str
    views : int
    started_s, finished_s : float
        Wall-clock times (seconds since the epoch) from the driver's clock.
    units : str
    meta : mapping
        Anything else the device reported.
    """

    cloud: PointCloud
    identity: DeviceIdentity
    mode: str
    views: int
    started_s: float
    finished_s: float
    units: str = "mm"
    meta: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class Scanner(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def identify(self) -> DeviceIdentity: ...
    def capture(self, views: int | None = None, progress: ProgressCallback | None = None) -> Scan: ...
    def __enter__(self) -> Scanner: ...
    def __exit__(self, *exc: object) -> None: ...


#: driver name -> "module:callable" taking the ``[scanner]`` settings (without ``driver``).
SCANNER_FACTORIES: dict[str, str] = {
    "nextengine": "drivers.nextengine.scanner:NextEngineScanner.from_config",
    "digitizer": "drivers.digitizer.scanner:DigitizerScanner.from_config",
    "ciclop": "drivers.ciclop.scanner:CiclopScanner.from_config",
}
#: The scanner drivers, imported when a config names one.
SCANNERS = Registry("driver", "driver", SCANNER_FACTORIES)


def scanner_from_config(settings: Mapping[str, Any]) -> Scanner:
    """Build (but do not open) the scanner a ``[scanner]`` table describes.

    Raises
    ------
    DriverConfigError
        Unknown driver, or a setting the driver rejects (names the key).
    """
    settings = dict(settings)
    factory = SCANNERS.load(settings.pop("driver", None))
    scanner: Scanner = factory(settings)
    return scanner
