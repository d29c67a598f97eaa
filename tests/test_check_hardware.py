"""``station check-hardware`` against each driver's simulator (run as its own process, as a user
would), and one clear failing line for each of the Ciclop simulator's fault knobs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh
from simulator_process import simulator
from test_daemon_integration import Simulator as NextEngineProcess

from simulators.ciclop.bench import CiclopSimulator
from simulators.ciclop.firmware import HorusFaults
from simulators.ciclop.pty import HorusPty
from simulators.digitizer.bench import SimulatorFaults
from simulators.digitizer.scene import BenchOptics
from station.cli import main

STATION = [sys.executable, "-m", "station.cli"]
BOARD_CHECKS = ["connect", "turn", "laser 1", "laser 2"]


def _part(tmp_path: Path) -> Path:
    part = tmp_path / "part.stl"
    trimesh.creation.box([30.0, 20.0, 25.0]).export(part)
    return part


def _check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*STATION, "check-hardware", *args], capture_output=True, text=True, timeout=180)


def test_ciclop_simulator_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "station.toml"
    with simulator(["ciclop", "--workpiece", str(_part(tmp_path)), "--write-config", str(config),
                    "--reset-delay-s", "0.05", "--width", "120", "--height", "96"]) as lines:
        port = next(line.split(" on ", 1)[1] for line in lines if line.startswith("ciclop board on "))
        camera = next(line.split(" on ", 1)[1] for line in lines if line.startswith("ciclop camera on "))
        result = _check("--config", str(config), "--json")
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        assert list(report) == ["ok", "firmware", "checks"] and result.stdout.count("\n") == 1
        assert report["ok"] is True and report["firmware"] == "Horus 0.2"
        assert [c["name"] for c in report["checks"]] == [*BOARD_CHECKS, "light sensor 0", "light sensor 1",
                                                          "link", "camera"]
        assert all(set(c) == {"name", "ok", "detail"} and c["ok"] for c in report["checks"])
        assert "120x96 frame" in report["checks"][-1]["detail"]
        # The table, from the command in this process (the JSON run above was a process of its own).
        capsys.readouterr()
        assert main(["check-hardware", "--driver", "ciclop", "--port", port, "--camera", camera]) == 0
        rows = capsys.readouterr().out.splitlines()
        assert rows[0] == f"check-hardware: ciclop at {port}"
        assert rows[-1] == "all 8 checks passed (Horus 0.2)"
        assert all(row.startswith("  ok  ") for row in rows[1:-1])


def test_digitizer_simulator_passes(tmp_path: Path) -> None:
    config = tmp_path / "station.toml"
    with simulator(["digitizer", "--workpiece", str(_part(tmp_path)), "--write-config", str(config),
                    "--reset-delay-s", "0.05", "--width", "120", "--height", "96"]):
        result = _check("--config", str(config), "--json")
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        assert report["ok"] is True and report["firmware"] == "DGZ 1.3.0"
        names = [c["name"] for c in report["checks"]]
        assert names == [*BOARD_CHECKS, "light sensor 1", "light sensor 2", "link", "camera"]
        assert "the board confirms both" in report["checks"][2]["detail"]


def test_nextengine_simulator_passes(tmp_path: Path) -> None:
    config = tmp_path / "station.toml"
    sim = NextEngineProcess(_part(tmp_path), config)   # it prints no "ready": waits for its config instead
    try:
        result = _check("--config", str(config), "--json")
    finally:
        sim.stop()
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["ok"] is True and report["firmware"]
    assert [c["name"] for c in report["checks"]] == ["identify", "turn", "view"]
    assert report["checks"][-1]["detail"].endswith("points in one view")


@pytest.mark.parametrize(("faults", "expected"), [
    (HorusFaults(no_banner=True), "FAILED: connect failed on {port}: {port}: no firmware banner within 0.3 s "
                                    "after the port opened, nor after Ctrl-X"),
    (HorusFaults(banner="Horus 0.1 ['$' for help]"), "FAILED: connect failed on {port}: {port}: firmware Horus 0.1 "
                                                      "is not 0.2"),
    (HorusFaults(stall_at_move=3), "FAILED: turn failed on {port}: {port}: 3 consecutive failures, last: {port}: "
                                   "no reply to 'G1X135' within the timeout"),
    (HorusFaults(stop_answering_after=13), "FAILED: laser 1 failed on {port}: {port}: 3 consecutive failures, last: "
                                          "{port}: no reply to 'M71T1' within the timeout"),
    (HorusFaults(garbage_at=8), "FAILED: link failed on {port}: 1 garbled line(s) from the board"),
    (HorusFaults(drop_after=6), "FAILED: turn failed on {port}: {port}: port went away"),
])
def test_each_fault_knob_fails_in_one_clear_line(faults: HorusFaults, expected: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with HorusPty(faults, reset_delay_s=0.05) as sim:
        code = main(["check-hardware", "--driver", "ciclop", "--port", sim.path, "--timeout-s", "0.3",
                     "--boot-timeout-s", "0.3"])
    out = capsys.readouterr().out.splitlines()
    assert code == 1
    failed = [line for line in out if line.startswith("FAILED")]
    assert len(failed) == 1 and failed[0] == out[-1]
    assert failed[0].startswith(expected.format(port=sim.path)), failed[0]


def test_a_stalled_camera_fails_in_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    optics = BenchOptics.default(width=80, height=64)
    with CiclopSimulator(_part(tmp_path), tmp_path / "cam.sock", optics=optics,
                         faults=SimulatorFaults(camera_stop_after_frames=0)) as sim:
        code = main(["check-hardware", "--driver", "ciclop", "--port", sim.port, "--camera", sim.camera_url,
                     "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 1 and report["ok"] is False
    assert [c["name"] for c in report["checks"] if not c["ok"]] == ["camera"]
    assert report["checks"][-1]["detail"].startswith(f"camera failed on {sim.camera_url}: {sim.camera_url}: "
                                                     "no frame within 5 s")


@pytest.mark.parametrize(("args", "message"), [
    ([], "no scanner driver: pass --driver ciclop|digitizer|nextengine, or --config with a [scanner] driver"),
    (["--driver", "ciclop"], "the ciclop driver needs --port (e.g. /dev/ttyUSB0)"),
    (["--driver", "ciclop", "--url", "usb:0x1:0x2"], "--url is for the nextengine driver; the ciclop board "
                                                     "takes --port"),
    (["--driver", "nextengine", "--port", "/dev/ttyUSB0"], "--port is for a serial board; the nextengine driver "
                                                           "takes --url"),
    (["--driver", "ciclop", "--port", "/dev/x", "--timeout-s", "0"], "--timeout-s must be positive, got 0.0"),
])
def test_bad_arguments_are_one_line_and_exit_2(args: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-hardware", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == f"station: error: {message}\n"


def test_a_missing_port_fails_the_connect_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-hardware", "--driver", "digitizer", "--port", "/dev/does-not-exist", "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report == {"ok": False, "firmware": "", "checks": [
        {"name": "connect", "ok": False, "detail": report["checks"][0]["detail"]}]}
    assert report["checks"][0]["detail"].startswith("connect failed on /dev/does-not-exist: /dev/does-not-exist: "
                                                    "cannot open serial port")
