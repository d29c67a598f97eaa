"""End to end: the repaired knight on the simulated turntable, captured through the real
driver (in this process and from another process), registered back to its model."""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from core.points.sampling import sample_mesh
from core.registration.align import register
from core.types import PointCloud
from drivers.errors import ChecksumError, DeviceDisconnectedError, DeviceTimeoutError
from drivers.nextengine.scanner import NextEngineScanner
from simulators.clock import FakeClock
from simulators.nextengine.device import VirtualNextEngine
from simulators.nextengine.server import control
from simulators.nextengine.usbvirt import VirtualBackend
from simulators.noise import NOISE_PROFILES
from simulators.workpiece import Workpiece

ROOT = Path(__file__).resolve().parents[1]
STATION = [sys.executable, "-m", "station.cli"]


def _residuals(mesh: trimesh.Trimesh, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    placed = mesh.copy().apply_transform(pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(placed.vertices.astype(np.float32), placed.faces.astype(np.uint32))
    return scene.compute_signed_distance(points.astype(np.float32)).numpy().astype(np.float64)


def test_knight_scan_registers_to_its_model_and_has_the_profiles_noise(data_dir: Path) -> None:
    knight = Workpiece.from_file(data_dir / "knight.stl")
    device = VirtualNextEngine(knight, clock=FakeClock(), seed=7)
    with NextEngineScanner(backend=VirtualBackend([device])) as scanner:
        scan = scanner.capture(views=8)
    assert 50_000 < len(scan.cloud) < 250_000
    sample = sample_mesh(knight.mesh, count=40_000, seed=0)
    result = register(scan.cloud, PointCloud(sample.points, sample.normals), seed=0)
    truth = np.linalg.inv(device.pose)  # turntable -> model
    pts = scan.cloud.points
    moved = pts @ result.transform[:3, :3].T + result.transform[:3, 3]
    expected = pts @ truth[:3, :3].T + truth[:3, 3]
    error = np.linalg.norm(moved - expected, axis=1)
    assert error.max() < 0.005 * knight.size_mm
    # Noise perpendicular to the true surface: the profile's σ within ±30 %.
    residual = _residuals(knight.mesh, device.pose, pts)
    sigma = 1.4826 * np.median(np.abs(residual - np.median(residual)))
    assert sigma == pytest.approx(NOISE_PROFILES["nextengine-macro"].range_sigma_mm, rel=0.3)


# -- the simulator in its own process -------------------------------------------------------

def _wait_for_line(proc: subprocess.Popen, text: str, timeout_s: float) -> str:
    assert proc.stdout is not None
    selector = selectors.DefaultSelector()
    selector.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"simulator exited with {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}")
        if selector.select(timeout=0.5):
            line = proc.stdout.readline()
            if text in line:
                return line
    raise AssertionError(f"no {text!r} line within {timeout_s} s")


@pytest.fixture()
def simulator(tmp_path: Path):
    part = trimesh.creation.box(bounds=[[-15, -10, 0], [15, 10, 25]])
    workpiece = tmp_path / "part.stl"
    Workpiece.from_mesh(part).save(workpiece)
    config = tmp_path / "station.toml"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([*STATION, "simulate", "nextengine", "--workpiece", str(workpiece),
                             "--write-config", str(config), "--seed", "3", "--exposure-s", "0"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = _wait_for_line(proc, "serving at sim://", timeout_s=90)
        yield proc, line, config, workpiece
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


def test_simulator_in_another_process(simulator, tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    proc, line, config_path, workpiece = simulator
    config = tomllib.loads(config_path.read_text())
    assert config["scanner"]["driver"] == "nextengine"
    assert config["station"]["data_dir"] == str(tmp_path / "station-data")
    assert config["control"]["socket"] == str(tmp_path / "station-data" / "station.sock")
    url = config["scanner"]["url"]
    assert line.strip().startswith(f"nextengine simulator serving at {url}")
    socket_path = url[len("sim://"):]
    scanner = NextEngineScanner.from_config({k: v for k, v in config["scanner"].items() if k != "driver"})

    with scanner:
        first = scanner.capture(views=4)
    state = control(socket_path)
    assert state["captures"] == 1 and state["generation"] == 1
    part = trimesh.creation.box(bounds=[[-15, -10, 0], [15, 10, 25]])
    assert np.median(np.abs(_residuals(part, np.array(state["pose"]), first.cloud.points))) < 0.1

    # A fault injected over the socket from this process: detected, then recovered.
    state = control(socket_path, faults={"corrupt_crc_at_view": 1})
    assert state["faults"]["corrupt_crc_at_view"] == 1
    with pytest.raises(ChecksumError, match="CRC-32 mismatch"):
        scanner.open()
        scanner.capture(views=4)
    with scanner:
        assert len(np.unique(scanner.capture(views=4).cloud.fields["view"])) == 4
    # Silence and unplugging travel over the socket as the errno libusb would give.
    quick = NextEngineScanner.from_config({"url": url, "timeout_ms": 300})
    control(socket_path, faults={"silent_at_view": 1})
    with pytest.raises(DeviceTimeoutError, match="within 300 ms"):
        quick.open()
        quick.capture(views=2)
    control(socket_path, faults={"drop_at_view": 0})
    with pytest.raises(DeviceDisconnectedError, match="went away"):
        quick.open()
        quick.capture(views=2)
    with quick:
        assert quick.capture(views=2).views == 2

    # Carve by writing a new file: the next scan sees the new part in a new pose.
    carved = Workpiece.from_mesh(part).drill([0, 0, 25], [0, 0, -1], 4.0, 12.0)
    carved.save(workpiece)
    _wait_for_line(proc, "workpiece generation 2 on the table", timeout_s=60)
    with scanner:
        after = scanner.capture(views=4)
    state = control(socket_path)
    assert state["generation"] == 2
    new_pose = np.array(state["pose"])
    assert np.median(np.abs(_residuals(carved.mesh, new_pose, after.cloud.points))) < 0.1

    # station scan-once through the same config (the CLI in this process, the device in the other).
    from station.cli import main

    out = tmp_path / "scan.ply"
    assert main(["scan-once", "--config", str(config_path), "-o", str(out), "--json", "--views", "2"]) == 0
    assert '"views": 2' in capfd.readouterr().out
    from plyfile import PlyData

    vertex = PlyData.read(str(out))["vertex"]
    assert set(np.unique(vertex["view"])) == {0, 1}

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    assert not Path(socket_path).exists()


# In this process (the CLI's imports are slow on a shared machine; the code path is the same).

def test_simulator_refuses_a_bad_workpiece(tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    from station.cli import main

    bad = tmp_path / "broken.stl"
    bad.write_text("solid nothing\nendsolid\n")
    code = main(["simulate", "nextengine", "--workpiece", str(bad), "--write-config", str(tmp_path / "s.toml")])
    err = capfd.readouterr().err
    assert code == 2
    assert err.startswith("station: error:") and str(bad) in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.toml").exists()


def test_scan_once_with_no_simulator_fails_cleanly(tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    from station.cli import main

    config = tmp_path / "station.toml"
    config.write_text(f'[scanner]\ndriver = "nextengine"\nurl = "sim://{tmp_path}/none.sock"\n')
    assert main(["scan-once", "--config", str(config), "-o", str(tmp_path / "x.ply")]) == 1
    err = capfd.readouterr().err
    assert err.startswith("station: error:") and "no scanner" in err
    config.write_text('[scanner]\ndriver = "nextengine"\nurl = "sim:///x.sock"\ncolour = "red"\n')
    assert main(["scan-once", "--config", str(config), "-o", str(tmp_path / "x.ply")]) == 2
    assert "[scanner] colour: unknown setting" in capfd.readouterr().err
    assert main(["scan-once", "--config", str(tmp_path / "missing.toml"), "-o", str(tmp_path / "x.ply")]) == 2
    assert "missing.toml: no such file" in capfd.readouterr().err
    assert not (tmp_path / "x.ply").exists()
