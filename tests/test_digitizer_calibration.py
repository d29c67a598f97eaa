"""The chessboard calibration routine, run on the simulator, recovers the bench's true geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.capture.calibration import ChessboardPlate, ScannerCalibration
from core.points.sampling import bounding_diagonal, sample_mesh
from core.registration.align import register
from core.types import PointCloud
from drivers.base import scanner_from_config
from drivers.digitizer.board import DigitizerBoard
from drivers.digitizer.calibrate import CalibrationReport, calibrate
from drivers.digitizer.calibration import load_calibration, save_calibration
from drivers.digitizer.camera import SocketCamera
from drivers.errors import CaptureError
from simulators.digitizer.bench import DigitizerSimulator, load_workpiece
from simulators.digitizer.scene import BenchOptics, plate_object

#: Coarser than the routine's default, to keep the test fast; still within tolerance on every seed tried.
ANGLES_DEG = tuple(float(a) for a in range(-75, 76, 15))


def _optics(seed: int) -> BenchOptics:
    return BenchOptics.default(seed=seed, width=200, height=160, view_width_mm=100.0)


def _calibrate(tmp: Path, seed: int) -> CalibrationReport:
    plate = ChessboardPlate()
    obj, _ = plate_object(plate)
    optics = _optics(seed)
    with (DigitizerSimulator(None, tmp / "camera.sock", seed=seed, optics=optics, extra_objects=[obj],
                             supersample=2) as sim,
          DigitizerBoard(sim.port, speed_deg_s=720.0, timeout_s=0.5) as board,
          SocketCamera(sim.camera_url) as camera):
        # Intrinsics come from the camera's own calibration: turning about one axis cannot fix them.
        report = calibrate(board, camera, plate, intrinsics=optics.camera, angles_deg=ANGLES_DEG)
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())
    return report


@pytest.fixture(scope="module")
def calibrated_5(tmp_path_factory: pytest.TempPathFactory) -> CalibrationReport:
    return _calibrate(tmp_path_factory.mktemp("calibration"), 5)


def assert_recovers(cal: ScannerCalibration, true: ScannerCalibration) -> None:
    """Laser planes within 0.5° and 0.5 mm at the axis; axis within 0.2° and 0.5 mm."""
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


@pytest.mark.parametrize("seed", [5, 8])
def test_calibration_recovers_the_simulated_bench(tmp_path: Path, seed: int,
                                                  calibrated_5: CalibrationReport) -> None:
    report = calibrated_5 if seed == 5 else _calibrate(tmp_path, seed)
    cal = report.calibration
    assert_recovers(cal, _optics(seed).true_calibration())
    assert report.views >= 5 and min(report.laser_points.values()) > 150
    # The result is data: it survives its file.
    save_calibration(tmp_path / "cal.json", cal)
    assert load_calibration(tmp_path / "cal.json").digest() == cal.digest()


def test_a_measured_calibration_scans_the_knight(tmp_path: Path, data_dir: Path,
                                                 calibrated_5: CalibrationReport) -> None:
    """Calibrate, then scan the knight on the same bench with the measured calibration."""
    knight = load_workpiece(data_dir / "knight.stl")
    save_calibration(tmp_path / "measured.json", calibrated_5.calibration)
    with DigitizerSimulator(knight, tmp_path / "camera.sock", seed=5, optics=_optics(5)) as sim:
        scanner = scanner_from_config({"driver": "digitizer", "port": sim.port, "camera": sim.camera_url,
                                       "calibration": str(tmp_path / "measured.json"), "views": 24,
                                       "speed_deg_s": 720.0, "timeout_s": 0.5})
        with scanner:
            scan = scanner.capture()
    truth = np.linalg.inv(sim.pose)
    model = sample_mesh(knight, count=8000, seed=1)
    reg = register(scan.cloud, PointCloud(points=model.points, normals=model.normals), seed=0)
    moved = scan.cloud.points @ reg.transform[:3, :3].T + reg.transform[:3, 3]
    expected = scan.cloud.points @ truth[:3, :3].T + truth[:3, 3]
    error_mm = float(np.sqrt(np.mean(np.sum((moved - expected) ** 2, axis=1))))
    size_mm = bounding_diagonal(np.asarray(knight.vertices))
    assert error_mm < 0.005 * size_mm, f"registration {error_mm:.3f} mm off the true pose"
    # The measured calibration puts the scan where the true one would: the cloud itself is in place.
    _, dist, _ = trimesh.proximity.closest_point(sim.posed_model, scan.cloud.points[::10])
    assert np.median(dist) < 0.5 * 100.0 / 200


def test_no_chessboard_is_a_capture_error(tmp_path: Path) -> None:
    optics = BenchOptics.default(seed=1, width=120, height=96)
    with (DigitizerSimulator(None, tmp_path / "camera.sock", seed=1, optics=optics) as sim,
          DigitizerBoard(sim.port, speed_deg_s=720.0) as board, SocketCamera(sim.camera_url) as camera):
        with pytest.raises(CaptureError, match="chessboard found in only 0 of 3 views"):
            calibrate(board, camera, ChessboardPlate(), intrinsics=optics.camera, angles_deg=(0.0, 10.0, 20.0))
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())
