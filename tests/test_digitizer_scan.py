"""DigitizerScanner end to end on the simulated bench: frames -> stripes ->
triangulation -> merged cloud, plus the faults that must end a scan cleanly."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial import cKDTree

from core.errors import InputError
from core.points.sampling import bounding_diagonal, point_spacing, sample_mesh
from core.registration.align import register
from core.types import PointCloud
from drivers.base import scanner_from_config
from drivers.digitizer.calibration import save_calibration
from drivers.digitizer.scanner import DigitizerScanner
from drivers.errors import CaptureError, DeviceDisconnectedError, DriverConfigError
from simulators.digitizer.bench import DigitizerSimulator, SimulatorFaults, load_workpiece
from simulators.digitizer.firmware import FirmwareFaults
from simulators.digitizer.scene import BenchOptics

#: Test resolution: 200 x 160 pixels over a 100 mm wide view (0.5 mm per pixel at the axis).
OPTICS = {"width": 200, "height": 160, "view_width_mm": 100.0}
VIEWS = 36


def _config(sim: DigitizerSimulator, tmp: Path, **extra: object) -> dict[str, object]:
    cal = tmp / "calibration.json"
    save_calibration(cal, sim.true_calibration())
    return {"driver": "digitizer", "port": sim.port, "camera": sim.camera_url, "calibration": str(cal),
            "views": VIEWS, "speed_deg_s": 720.0, "timeout_s": 0.5, "boot_timeout_s": 1.0,
            "frame_timeout_s": 1.0, **extra}


@pytest.fixture(scope="module")
def knight(data_dir: Path) -> trimesh.Trimesh:
    return load_workpiece(data_dir / "knight.stl")


@pytest.fixture(scope="module")
def knight_scan(knight: trimesh.Trimesh, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[tuple[DigitizerSimulator, object, float]]:
    tmp = tmp_path_factory.mktemp("digitizer")
    optics = BenchOptics.default(seed=11, **OPTICS)
    with DigitizerSimulator(knight, tmp / "camera.sock", seed=11, optics=optics) as sim:
        scanner = scanner_from_config(_config(sim, tmp))
        started = time.monotonic()
        with scanner:
            scan = scanner.capture()
        yield sim, scan, time.monotonic() - started


def _box_sim(tmp: Path, **faults: object) -> DigitizerSimulator:
    camera_stop = faults.pop("camera_stop_after_frames", None)
    return DigitizerSimulator(trimesh.creation.box([30.0, 30.0, 40.0]), tmp / "camera.sock", seed=2,
                              optics=BenchOptics.default(seed=2, width=120, height=96, view_width_mm=100.0),
                              faults=SimulatorFaults(FirmwareFaults(**faults), camera_stop)) # type: ignore[arg-type]


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance of ``(n, 3)`` points to a mesh's surface, ``(n,)``."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def test_knight_scan_registers_to_the_model(knight: trimesh.Trimesh, knight_scan: tuple,
                                            artifacts_dir: Path) -> None:
    sim, scan, seconds = knight_scan
    cloud = scan.cloud
    size = bounding_diagonal(np.asarray(knight.vertices))
    posed = sim.posed_model
    # Noise: distance of every scan point to the true surface (the scan is in the turntable frame).
    dist = _surface_distance(posed, cloud.points)
    # Coverage: model surface within two scan spacings of a scan point.
    spacing = point_spacing(cloud.points)
    model_pts = sample_mesh(posed, count=20000, seed=0).points
    near, _ = cKDTree(cloud.points).query(model_pts, distance_upper_bound=2 * spacing)
    coverage = float(np.mean(np.isfinite(near)))
    # Registration of the scan onto the knight model in its own frame; truth is the inverse pose.
    model = sample_mesh(knight, count=10000, seed=1)
    reg = register(cloud, PointCloud(points=model.points, normals=model.normals), seed=0)
    truth = np.linalg.inv(sim.pose)
    moved = cloud.points @ reg.transform[:3, :3].T + reg.transform[:3, 3]
    expected = cloud.points @ truth[:3, :3].T + truth[:3, 3]
    reg_error = float(np.sqrt(np.mean(np.sum((moved - expected) ** 2, axis=1))))
    report = {"points": len(cloud), "views": scan.views, "seconds": round(seconds, 2),
              "noise_median_mm": float(np.median(dist)), "noise_rms_mm": float(np.sqrt(np.mean(dist**2))),
              "noise_p95_mm": float(np.percentile(dist, 95)), "coverage": coverage,
              "registration_error_mm": reg_error, "size_mm": size, "rmse_mm": float(reg.rmse)}
    (artifacts_dir / "digitizer_knight_scan.json").write_text(json.dumps(report, indent=2))
    assert reg_error < 0.005 * size, report
    assert np.median(dist) < 0.5 * 100.0 / OPTICS["width"], report    # under half a pixel's footprint
    assert coverage > 0.5, report
    assert seconds < 60, report


def test_scan_fields_and_identity(knight_scan: tuple) -> None:
    sim, scan, _ = knight_scan
    f = scan.cloud.fields
    assert set(np.unique(f["laser"])) == {1, 2}
    assert f["view"].dtype == np.int32 and f["view"].min() == 0 and f["view"].max() == VIEWS - 1
    np.testing.assert_allclose(np.unique(f["angle_deg"]), np.arange(VIEWS) * 360.0 / VIEWS, atol=0.12)
    assert scan.units == "mm" and scan.identity.driver == "digitizer"
    assert scan.identity.calibration_hash == sim.true_calibration().digest()
    assert scan.cloud.points[:, 2].min() > 1.0                       # the table top is not in the scan
    state = sim.board.firmware.snapshot()
    assert not state.motor_on and not any(state.lasers.values())    # idle: motor and lasers off


def test_camera_that_stops_delivering_ends_the_scan(tmp_path: Path) -> None:
    with _box_sim(tmp_path, camera_stop_after_frames=7) as sim:
        scanner = scanner_from_config(_config(sim, tmp_path, frame_timeout_s=0.3))
        with scanner, pytest.raises(CaptureError, match="stopped delivering frames"):
            scanner.capture(views=8)
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())


def test_ctrl_c_mid_scan_switches_everything_off(tmp_path: Path) -> None:
    def interrupt(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with _box_sim(tmp_path) as sim:
        scanner = scanner_from_config(_config(sim, tmp_path))
        with scanner, pytest.raises(KeyboardInterrupt):
            scanner.board.set_laser(1, True)
            scanner.capture(views=8, progress=interrupt)
        state = sim.board.firmware.snapshot()
        assert not state.motor_on and not any(state.lasers.values())


def test_board_dropped_mid_scan(tmp_path: Path) -> None:
    with _box_sim(tmp_path, drop_after=12) as sim:
        scanner = scanner_from_config(_config(sim, tmp_path))
        with scanner, pytest.raises(DeviceDisconnectedError):
            scanner.capture(views=8)


def test_scan_with_checksum_fault_and_garbage(tmp_path: Path) -> None:
    with _box_sim(tmp_path, checksum_error_at=6, garbage_at=9) as sim:
        with scanner_from_config(_config(sim, tmp_path)) as scanner:
            scan = scanner.capture(views=8)
        assert scan.meta["board_resends"] == 1
        # On the box's surface within the noise (speckle): half a pixel's footprint (0.83 mm) typically.
        dist = _surface_distance(sim.posed_model, scan.cloud.points)
        footprint_mm = 100.0 / 120
        assert len(dist) > 100 and np.median(dist) < 0.5 * footprint_mm and np.percentile(dist, 95) < 2 * footprint_mm


def test_config_errors(tmp_path: Path) -> None:
    with _box_sim(tmp_path) as sim:
        good = _config(sim, tmp_path)
        good.pop("driver")
        with pytest.raises(DriverConfigError, match=r"^colour: unknown setting"):
            DigitizerScanner.from_config({**good, "colour": "red"})
        with pytest.raises(DriverConfigError, match=r"^port: required"):
            DigitizerScanner.from_config({k: v for k, v in good.items() if k != "port"})
        with pytest.raises(DriverConfigError, match=r"^views: must be int"):
            DigitizerScanner.from_config({**good, "views": "many"})
        with pytest.raises(DriverConfigError, match=r"^views: must be 1\.\.6400"):
            DigitizerScanner.from_config({**good, "views": 0})
        bad = tmp_path / "bad.json"
        bad.write_text('{"format": "scan-station/digitizer-calibration", "version": 1, "camera": {}}')
        with pytest.raises(InputError, match=r"bad\.json: calibration lacks 'fx'"):
            DigitizerScanner.from_config({**good, "calibration": str(bad)})
        with pytest.raises(InputError, match="not found"):
            DigitizerScanner.from_config({**good, "calibration": str(tmp_path / "none.json")})


def test_workpiece_file_is_reread_when_it_changes(tmp_path: Path) -> None:
    path = tmp_path / "part.stl"
    trimesh.creation.box([20.0, 20.0, 20.0]).export(path)
    with DigitizerSimulator(path, tmp_path / "camera.sock", seed=4, watch_interval_s=0.05,
                            optics=BenchOptics.default(seed=4, width=80, height=64)) as sim:
        assert sim.posed_model is not None
        before = sim.posed_model.volume
        trimesh.creation.box([20.0, 20.0, 35.0]).export(tmp_path / "next.stl")
        (tmp_path / "next.stl").replace(path)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and abs(sim.posed_model.volume - before) < 1.0:
            time.sleep(0.05)
        assert sim.posed_model.volume == pytest.approx(20 * 20 * 35)
        assert sim.posed_model.bounds[0, 2] == pytest.approx(0.0, abs=1e-9)   # put down on the table
