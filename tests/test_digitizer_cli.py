"""``station simulate digitizer`` runs in the foreground and writes a config the station can scan with."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh
from simulator_process import simulator

from drivers.base import scanner_from_config
from station.config import load_config

STATION = [sys.executable, "-m", "station.cli"]


def test_simulate_digitizer_serves_until_stopped(tmp_path: Path) -> None:
    part = tmp_path / "part.stl"
    trimesh.creation.box([30.0, 20.0, 25.0]).export(part)
    config = tmp_path / "station.toml"
    with simulator(["digitizer", "--workpiece", str(part), "--write-config", str(config), "--seed", "3",
                    "--reset-delay-s", "0.05", "--width", "120", "--height", "96", "--views", "6"]) as lines:
        assert any(line.startswith("digitizer board on /dev/pts/") for line in lines)
        loaded = load_config(config)
        assert loaded.scanner["driver"] == "digitizer"
        assert loaded.data_dir == tmp_path / "station-data" and loaded.control_socket.parent == loaded.data_dir
        with scanner_from_config(loaded.scanner) as scanner:
            scan = scanner.capture()
        assert scan.views == 6 and len(scan.cloud) > 50
        # Any rest pose (on a corner too): nothing higher than the box's diagonal.
        assert np.all(scan.cloud.points[:, 2] < np.linalg.norm([30.0, 20.0, 25.0]) + 1.0)


def test_missing_workpiece_is_bad_input(tmp_path: Path) -> None:
    result = subprocess.run([*STATION, "simulate", "digitizer", "--workpiece", str(tmp_path / "none.stl"),
                             "--write-config", str(tmp_path / "s.toml")], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == f"station: error: {tmp_path / 'none.stl'}: no such workpiece file"
