"""CiclopScanner on the simulated Ciclop: the shared pipeline through the Horus board's dialect."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from drivers.base import scanner_from_config
from drivers.ciclop.scanner import CiclopScanner
from drivers.digitizer.calibration import save_calibration
from drivers.errors import CaptureError, DeviceDisconnectedError, DriverConfigError
from simulators.ciclop.bench import CiclopSimulator
from simulators.ciclop.firmware import HorusFaults
from simulators.digitizer.bench import SimulatorFaults
from simulators.digitizer.scene import BenchOptics

BOX_MM = (30.0, 30.0, 40.0)


def _sim(tmp: Path, **kwargs: object) -> CiclopSimulator:
    return CiclopSimulator(trimesh.creation.box(BOX_MM), tmp / "camera.sock", seed=2,
                           optics=BenchOptics.default(seed=2, width=120, height=96, view_width_mm=100.0),
                           **kwargs)  # type: ignore[arg-type]


def _config(sim: CiclopSimulator, tmp: Path, **extra: object) -> dict[str, object]:
    cal = tmp / "calibration.json"
    save_calibration(cal, sim.true_calibration())
    return {"driver": "ciclop", "port": sim.port, "camera": sim.camera_url, "calibration": str(cal),
            "views": 12, "speed_deg_s": 180.0, "acceleration_deg_s2": 1440.0, "timeout_s": 0.5,
            "boot_timeout_s": 1.0, "frame_timeout_s": 1.0, **extra}


def test_scan_of_a_box_lies_on_the_box(tmp_path: Path) -> None:
    with _sim(tmp_path) as sim:
        with scanner_from_config(_config(sim, tmp_path)) as scanner:
            scan = scanner.capture()
        posed = sim.posed_model
        assert posed is not None
        state = sim.board.firmware.snapshot()
    assert not any(state.lasers.values()) and not state.motor_on         # everything off afterwards
    assert scan.identity.driver == "ciclop" and scan.identity.model == "Horus" and scan.identity.firmware == "0.2"
    assert scan.views == 12 and scan.meta["steps_per_rev"] == 3200
    cloud = scan.cloud
    assert len(cloud) > 200
    assert set(np.unique(cloud.fields["laser"])) == {1, 2}
    assert set(np.unique(cloud.fields["view"])) <= set(range(12))
    # Every view was taken at the angle the board reported (whole steps of 0.1125 deg).
    angles = np.unique(cloud.fields["angle_deg"])
    assert np.allclose(angles, np.round(angles / 0.1125) * 0.1125, atol=1e-3)
    distance = np.abs(trimesh.proximity.signed_distance(posed, cloud.points))
    assert np.median(distance) < 0.5 * 100.0 / 120   # under half a pixel's footprint at the axis


def test_a_board_that_hangs_mid_scan_ends_the_scan(tmp_path: Path) -> None:
    with _sim(tmp_path, board_faults=HorusFaults(stall_at_move=4)) as sim:
        scanner = scanner_from_config(_config(sim, tmp_path))
        with scanner, pytest.raises(DeviceDisconnectedError, match="no reply to 'G1X"):
            scanner.capture()


def test_camera_that_stops_delivering_ends_the_scan(tmp_path: Path) -> None:
    with _sim(tmp_path, faults=SimulatorFaults(camera_stop_after_frames=5)) as sim:
        with scanner_from_config(_config(sim, tmp_path)) as scanner, pytest.raises(CaptureError, match="view 1"):
            scanner.capture()
        assert not any(sim.board.firmware.snapshot().lasers.values())


@pytest.mark.parametrize(("extra", "message"), [
    ({"line_numbers": True}, r"^line_numbers: unknown setting for the ciclop driver"),
    ({"exposure": -1.0}, r"^exposure: must be >= 0"),
    ({"camera_width": 0}, r"^camera_width: must be positive"),
    ({"views": 0}, r"^views: must be 1\.\.6400"),
    ({"acceleration_deg_s2": "fast"}, r"^acceleration_deg_s2: must be float"),
])
def test_config_errors_name_the_key(tmp_path: Path, extra: dict[str, object], message: str) -> None:
    good = {"port": "/dev/ttyUSB0", "camera": "/dev/video0", "calibration": str(tmp_path / "none.json")}
    with pytest.raises(DriverConfigError, match=message):
        CiclopScanner.from_config({**good, **extra})
    with pytest.raises(DriverConfigError, match=r"^port: required by the ciclop driver"):
        CiclopScanner.from_config({"camera": "/dev/video0", "calibration": "c.json"})
