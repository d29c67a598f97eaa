"""The chessboard calibration routine, run on the simulator, recovers the bench's true geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.calibration import ChessboardPlate
from drivers.digitizer.board import DigitizerBoard
from drivers.digitizer.calibrate import DEFAULT_ANGLES_DEG, calibrate
from drivers.digitizer.calibration import load_calibration, save_calibration
from drivers.digitizer.camera import SocketCamera
from drivers.errors import CaptureError
from simulators.digitizer.bench import DigitizerSimulator
from simulators.digitizer.scene import BenchOptics, plate_object

ANGLES_DEG = DEFAULT_ANGLES_DEG


@pytest.mark.parametrize("seed", [5, 8])
def test_calibration_recovers_the_simulated_bench(tmp_path: Path, seed: int) -> None:
    plate = ChessboardPlate()
    obj, _ = plate_object(plate)
    optics = BenchOptics.default(seed=seed, width=200, height=160, view_width_mm=100.0)
    with (DigitizerSimulator(None, tmp_path / "camera.sock", seed=seed, optics=optics, extra_objects=[obj],
                             supersample=2) as sim,
          DigitizerBoard(sim.port, speed_deg_s=720.0, timeout_s=0.5) as board,
          SocketCamera(sim.camera_url) as camera):
        # Intrinsics come from the camera's own calibration: turning about one axis cannot fix them.
        report = calibrate(board, camera, plate, intrinsics=optics.camera, angles_deg=ANGLES_DEG)
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())
    cal, true = report.calibration, sim.true_calibration()
    for n in (1, 2):
        got, want = cal.lasers[n], true.lasers[n]
        assert got.angle_to_deg(want) < 0.5, f"laser {n} normal off by {got.angle_to_deg(want):.2f} deg"
        sign = np.sign(got.normal @ want.normal)
        # Where it matters: the planes' offset at the axis, where the workpiece stands.
        p0 = true.axis.origin_mm
        offset = sign * (got.normal @ p0 - got.distance_mm) - (want.normal @ p0 - want.distance_mm)
        assert abs(offset) < 0.5, f"laser {n} plane off by {offset:.2f} mm at the axis"
    axis_deg = np.degrees(np.arccos(min(1.0, cal.axis.direction @ true.axis.direction)))
    assert axis_deg < 0.2
    assert np.linalg.norm(cal.axis.origin_mm - true.axis.origin_mm) < 0.5
    assert report.views >= 9 and min(report.laser_points.values()) > 200
    # The result is data: it survives its file.
    save_calibration(tmp_path / "cal.json", cal)
    assert load_calibration(tmp_path / "cal.json").digest() == cal.digest()


def test_no_chessboard_is_a_capture_error(tmp_path: Path) -> None:
    optics = BenchOptics.default(seed=1, width=120, height=96)
    with (DigitizerSimulator(None, tmp_path / "camera.sock", seed=1, optics=optics) as sim,
          DigitizerBoard(sim.port, speed_deg_s=720.0) as board, SocketCamera(sim.camera_url) as camera):
        with pytest.raises(CaptureError, match="chessboard found in only 0 of 3 views"):
            calibrate(board, camera, ChessboardPlate(), intrinsics=optics.camera, angles_deg=(0.0, 10.0, 20.0))
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())
