"""What the shared scanner pipeline needs of a turntable-and-lasers board: the dialect's seam.

The Digitizer-style board (``DGZ`` firmware, :class:`drivers.digitizer.board.DigitizerBoard`)
and the BQ Ciclop's (Horus 0.2, :class:`drivers.ciclop.board.CiclopBoard`) speak different
bytes; the camera, stripe extraction, triangulation, calibration and the scan sequence
(:mod:`drivers.digitizer.scanner`, :mod:`drivers.digitizer.calibrate`) drive either through this.
"""

from __future__ import annotations

from typing import Protocol


class FirmwareBanner(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def version_text(self) -> str: ...


class TurntableBoard(Protocol):
    """A board that turns the table in whole steps and switches line lasers, tracked on the host."""

    port: str
    angle_deg: float
    resends: int

    @property
    def banner(self) -> FirmwareBanner | None: ...
    @property
    def steps_per_rev(self) -> int: ...

    def open(self) -> None: ...
    def close(self) -> None: ...
    def safe_off(self) -> None:
        """Lasers and motor off, whatever state the link is in."""
        ...
    def move_to(self, angle_deg: float) -> float:
        """Turn to an absolute angle and wait for the move to end; the angle reached (whole steps)."""
        ...
    def set_laser(self, laser: int, on: bool, *, force: bool = False) -> None: ...
    def set_motor(self, on: bool, *, force: bool = False) -> None: ...
