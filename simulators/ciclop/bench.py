"""The whole simulated Ciclop in one process: the Horus board on a pty, the camera on a socket.

The Digitizer-style bench (:class:`simulators.digitizer.bench.DigitizerSimulator`)
with the Horus firmware in place of the DGZ one: the same seeded workpiece
pose, optics and frame rendering (the camera sees the table at the angle
the Horus board has stepped to, with the lasers it has on).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import trimesh

from simulators.ciclop.firmware import HorusFaults
from simulators.ciclop.pty import HorusPty
from simulators.clock import Clock
from simulators.digitizer.bench import DigitizerSimulator


class CiclopSimulator(DigitizerSimulator):
    """Board, camera and workpiece of a simulated Ciclop.

    Parameters
    ----------
    board_faults : HorusFaults
        The Horus board's fault knobs; the rest as :class:`DigitizerSimulator`
        (its ``faults.camera_stop_after_frames`` stalls the camera).
    """

    board: HorusPty  # type: ignore[assignment]

    def __init__(self, workpiece: str | Path | trimesh.Trimesh | None, socket_path: str | Path, *,
                 board_faults: HorusFaults | None = None, **kwargs: Any) -> None:
        self.board_faults = board_faults or HorusFaults()
        super().__init__(workpiece, socket_path, **kwargs)

    def _make_board(self, reset_delay_s: float, clock: Clock | None, seed: int) -> HorusPty:  # type: ignore[override]
        return HorusPty(self.board_faults, reset_delay_s=reset_delay_s, clock=clock, seed=seed)
