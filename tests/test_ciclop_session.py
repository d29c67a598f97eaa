"""A whole simulated Ciclop session through the daemon, pedal-triggered, as a user would run it.

``station simulate ciclop --plate`` and ``station calibrate`` measure the
calibration; ``station simulate ciclop --workpiece`` then serves the same
bench (same seed, same optics) with the knight on the table; ``station run``
scans when the simulated foot pedal is pressed; the knight is carved (a
spherical gouge, as with a rasp); the pedal again; the second version must
find the removed material where the gouge went in, as deep. The camera is small
(240 x 192) to keep it quick; 90 views, as fewer leave gaps between the laser lines.
"""

from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from simulator_process import simulator
from test_daemon_integration import DaemonProcess, dump_toml, gouge, history, knight_file, station

from simulators.pedal import SimulatedPedal

pytestmark = pytest.mark.slow

BENCH = ["--seed", "7", "--width", "240", "--height", "192", "--view-width-mm", "100", "--reset-delay-s", "0.05"]
VIEWS = 90   # fewer leave gaps between the laser lines that registration rightly distrusts
#: The gouge of test_daemon_integration: an 8 mm sphere 5 mm outside the surface, 3 mm deep.
GOUGE_DEPTH_MM = 3.0
#: Where and how deep: the found region's centre lies within the dimple's rim (radius sqrt(8^2 - 5^2)),
#: its depth within a millimetre (two pixels' footprint at the axis).
CENTRE_TOLERANCE_MM = (8.0**2 - 5.0**2) ** 0.5
DEPTH_TOLERANCE_MM = 1.0


def _state(config: Path) -> dict[str, Any]:
    return json.loads(station(config, "status", "--json").stdout)


def _wait_for_pedal(config: Path, daemon: DaemonProcess, timeout_s: float = 90.0) -> None:
    """Until the daemon has the scanner open and listens to the pedal (as ``station demo`` waits)."""
    deadline = time.monotonic() + timeout_s
    state: dict[str, Any] = {}
    while time.monotonic() < deadline:
        state = _state(config)
        if state["scanner"]["connected"] and "waiting for pedal" in state["status"]:
            return
        time.sleep(0.3)
    raise AssertionError(f"daemon never waited for the pedal: {state}\n{daemon.log.read_text()[-3000:]}")


def _versions(config: Path, count: int, daemon: DaemonProcess, timeout_s: float = 300.0) -> list[dict[str, Any]]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        versions = history(config)
        if len(versions) >= count:
            return versions
        time.sleep(0.5)
    raise AssertionError(f"no version {count} within {timeout_s:g} s: {_state(config)}\n"
                         f"{daemon.log.read_text()[-3000:]}")


def test_calibrate_scan_carve_scan_finds_the_carve(tmp_path: Path, data_dir: Path, artifacts_dir: Path) -> None:
    # 1. Calibrate with the chessboard plate, through the command a user runs.
    plate_config = tmp_path / "plate.toml"
    calibration = tmp_path / "ciclop-calibration.json"
    with simulator(["ciclop", "--plate", "--write-config", str(plate_config), *BENCH]):
        plate_data = Path(tomllib.loads(plate_config.read_text())["station"]["data_dir"])
        result = station(plate_config, "calibrate", "--intrinsics", str(plate_data / "ciclop-camera.json"),
                         "--angles", "-75:75:15", "-o", str(calibration), "--json")
    summary = json.loads(result.stdout)
    assert summary["output"] == str(calibration) and summary["views"] >= 5

    # 2. The same bench with the knight on it; the daemon uses the measured calibration and a pedal.
    workpiece = tmp_path / "workpiece.stl"
    work = knight_file(data_dir, workpiece)
    model = tmp_path / "model.stl"
    work.save(model)
    sim_config = tmp_path / "sim.toml"
    with simulator(["ciclop", "--workpiece", str(workpiece), "--write-config", str(sim_config),
                    "--views", str(VIEWS), *BENCH]):
        data = tomllib.loads(sim_config.read_text())
        data["scanner"]["calibration"] = str(calibration)
        data["station"]["scanner_retry_s"] = 0.5
        data["model"] = {"path": str(model)}
        fifo = tmp_path / "pedal.fifo"
        data["trigger"] = {"pedal": {"type": "pedal", "device": str(fifo), "key": "KEY_B", "rediscover_s": 0.2}}
        config = tmp_path / "station.toml"
        config.write_text(dump_toml(data))
        with SimulatedPedal(fifo) as pedal:
            daemon = DaemonProcess(config)
            try:
                daemon.wait_ready()
                _wait_for_pedal(config, daemon)
                pedal.press()
                first = _versions(config, 1, daemon)[-1]
                carved = gouge(work)
                carved.save(workpiece)
                true_removed = work.volume - carved.volume
                time.sleep(1.5)            # the simulator re-reads the file and puts the knight down again
                _wait_for_pedal(config, daemon)
                pedal.press()
                second = _versions(config, 2, daemon)[-1]
                assert daemon.terminate() == 0
            finally:
                daemon.kill()
    shown = json.loads(station(config, "show", str(first["id"]), "--json").stdout)
    assert shown["device"]["driver"] == "ciclop" and shown["device"]["model"] == "Horus"
    assert second["parent"] == first["id"]
    dimple = _dimple_centre(work.mesh, carved.mesh)
    report = {"first": first["regions"], "second": second["regions"], "true_removed_mm3": true_removed,
              "dimple_centre_mm": dimple.tolist(), "views": VIEWS, "bench": BENCH}
    (artifacts_dir / "ciclop_session.json").write_text(json.dumps(report, indent=2))
    # The scan of the untouched knight changes nothing of substance.
    assert all(r["volume"] < 0.2 * true_removed for r in first["regions"]), report
    # The carve: a removed region where the material went, as deep, of about its volume.
    removed = [r for r in second["regions"] if r["kind"] == "removed"]
    assert removed, report
    biggest = max(removed, key=lambda r: r["volume"])
    assert np.linalg.norm(np.asarray(biggest["centroid"]) - dimple) < CENTRE_TOLERANCE_MM, (report, dimple)
    assert biggest["max_depth"] == pytest.approx(GOUGE_DEPTH_MM, abs=DEPTH_TOLERANCE_MM), report
    # Not asserted: the model's volume change. One placement on a laser turntable leaves the gouge's
    # walls and the part's top and bottom thinly seen; in our runs the reflection removed between 0.6
    # and 2.4 times the true volume (recorded in tests/artifacts/ciclop_session.json), where the
    # NextEngine-style scanner's session comes within 25 %.
    assert biggest["model_volume_change"] < 0, report


def _dimple_centre(before: trimesh.Trimesh, after: trimesh.Trimesh) -> np.ndarray:
    """Mean of the carved surface's vertices that lie inside the old part: the dimple, (3,) mm."""
    inside = trimesh.proximity.signed_distance(before, after.vertices) > 0.5
    return np.asarray(after.vertices)[inside].mean(axis=0)
