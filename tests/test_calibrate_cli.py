"""``station calibrate`` on the simulated Digitizer bench: the written file recovers the true geometry.

The simulator runs as its own process (``station simulate digitizer --plate``),
as a user would run it; ``station calibrate`` runs in-process through
:func:`station.cli.main`. Refusals (no plate, bad options, an output that
cannot be written) are checked to leave no file behind and, where they are
bad input, to come before any device is touched.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from simulator_process import simulator
from test_digitizer_calibration import assert_recovers

from drivers.base import scanner_from_config
from drivers.digitizer.calibration import load_calibration
from simulators.digitizer.bench import DigitizerSimulator
from simulators.digitizer.cli import station_config
from simulators.digitizer.scene import BenchOptics
from station.cli import main
from station.config import load_config

STATION = [sys.executable, "-m", "station.cli"]
#: Coarser than the command's default, to keep the test fast (as tests/test_digitizer_calibration.py).
ANGLES = ("--angles", "-75:75:15")


@pytest.fixture(scope="module")
def plate_bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A running ``station simulate digitizer --plate``; yields its station config."""
    tmp = tmp_path_factory.mktemp("plate-bench")
    config = tmp / "station.toml"
    with simulator(["digitizer", "--plate", "--write-config", str(config), "--seed", "5", "--width", "200",
                    "--height", "160", "--view-width-mm", "100", "--reset-delay-s", "0.05"]):
        yield config


def test_calibrate_writes_the_configs_calibration_and_recovers_the_bench(
        plate_bench: Path, capfd: pytest.CaptureFixture[str]) -> None:
    config = load_config(plate_bench)
    data_dir = config.data_dir
    output = Path(config.scanner["calibration"])
    assert not output.exists()   # a new scanner: the config names a file that is not there yet
    # Without a calibration file the scanner cannot even be built; calibrate must not need one.
    capfd.readouterr()
    code = main(["--config", str(plate_bench), "calibrate", "--intrinsics", str(data_dir / "digitizer-camera.json"),
                 *ANGLES, "--json"])
    out, err = capfd.readouterr()
    assert code == 0, err
    summary = json.loads(out)
    assert summary["output"] == str(output) and summary["intrinsics"] == "given"
    written = load_calibration(output)
    assert summary["digest"] == written.digest()
    assert_recovers(written, load_calibration(data_dir / "digitizer-true-calibration.json"))
    assert summary["views"] >= 5 and summary["angles"] == 11
    assert min(laser["points"] for laser in summary["lasers"].values()) > 150
    assert 0 < summary["reprojection_px"] < 1.0
    assert summary["previous"] is None
    # No temporary files left beside it, and the station config now builds a scanner.
    assert sorted(p.name for p in output.parent.glob(".*")) == []
    scanner_from_config(config.scanner)

    # Again, in text form, to another file seeded with the first: the change since is reported.
    again = output.parent / "again.json"
    shutil.copyfile(output, again)
    code = main(["--config", str(plate_bench), "calibrate", "-o", str(again), "--intrinsics",
                 str(data_dir / "digitizer-camera.json"), "--angles", "-60,-30,0,30,60"])
    out, err = capfd.readouterr()
    assert code == 0, err
    lines = out.splitlines()
    assert re.fullmatch(r"calibrated from [345] chessboard views at 5 table angles", lines[0]), lines[0]
    assert lines[1].startswith("  reprojection error  ") and lines[1].endswith(" px RMS")
    assert [line.split()[:2] for line in lines[2:4]] == [["laser", "1"], ["laser", "2"]]
    assert "mm residual over" in lines[2] and lines[4].startswith("  turntable axis      ")
    assert lines[5].startswith(f"  since {written.digest()}: axis moved ")
    assert lines[-1] == f"wrote calibration {load_calibration(again).digest()} to {again}"


@pytest.fixture
def empty_bench(tmp_path: Path) -> Iterator[tuple[Path, DigitizerSimulator]]:
    """An in-process simulator with nothing on the table, and a config for it."""
    optics = BenchOptics.default(seed=1, width=120, height=96)
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    with DigitizerSimulator(None, tmp_path / "camera.sock", seed=1, optics=optics) as sim:
        config = tmp_path / "station.toml"
        config.write_text(station_config(data_dir, sim.port, sim.camera_url, data_dir / "calibration.json", 6))
        camera = {k: getattr(optics.camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}
        (tmp_path / "camera.json").write_text(json.dumps(camera))
        yield config, sim


def test_no_plate_is_refused_in_one_line_and_leaves_the_old_file(
        empty_bench: tuple[Path, DigitizerSimulator], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    config, sim = empty_bench
    output = tmp_path / "data" / "calibration.json"
    output.write_text("the previous calibration\n")
    capfd.readouterr()
    code = main(["--config", str(config), "calibrate", "--intrinsics", str(tmp_path / "camera.json"),
                 "--angles", "0,10,20"])
    out, err = capfd.readouterr()
    assert code == 1
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(
        "station: error: calibration refused: chessboard found in only 0 of 3 views (need 3)"), err
    assert output.read_text() == "the previous calibration\n"
    assert sorted(p.name for p in output.parent.iterdir()) == ["calibration.json"]
    state = sim.board.firmware.snapshot()
    assert not state.motor_on and not any(state.lasers.values())


def test_intrinsics_for_another_camera_size_are_bad_input(
        empty_bench: tuple[Path, DigitizerSimulator], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    config, sim = empty_bench
    wrong = json.loads((tmp_path / "camera.json").read_text()) | {"width": 640, "height": 480}
    (tmp_path / "wrong.json").write_text(json.dumps(wrong))
    capfd.readouterr()
    code = main(["--config", str(config), "calibrate", "--intrinsics", str(tmp_path / "wrong.json")])
    _, err = capfd.readouterr()
    assert code == 2
    assert err == (f"station: error: {tmp_path / 'wrong.json'}: intrinsics are for 640x480 pixels, "
                   "the camera delivers 120x96\n")
    assert not (tmp_path / "data" / "calibration.json").exists()
    assert sim.board.firmware.snapshot().angle_deg == 0.0   # refused before the table moved


def _offline_config(tmp_path: Path, **scanner: str) -> Path:
    """A config whose devices do not exist: anything refused here was refused before opening them."""
    table = {"driver": "digitizer", "port": str(tmp_path / "no-such-tty"),
             "camera": f"sim://{tmp_path / 'no-such.sock'}", "calibration": str(tmp_path / "cal.json")} | scanner
    body = "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items() if v)
    path = tmp_path / "station.toml"
    path.write_text(f"[station]\ndata_dir = {json.dumps(str(tmp_path / 'data'))}\n\n[scanner]\n{body}")
    return path


@pytest.mark.parametrize(("output", "problem"), [
    ("file.txt/cal.json", "cannot write calibration ("),
    ("a-directory", "is a directory, not a calibration file path"),
])
def test_unwritable_output_is_bad_input_and_writes_nothing(
        tmp_path: Path, capfd: pytest.CaptureFixture[str], output: str, problem: str) -> None:
    (tmp_path / "file.txt").write_text("not a directory\n")
    (tmp_path / "a-directory").mkdir()
    config = _offline_config(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    capfd.readouterr()
    code = main(["--config", str(config), "calibrate", "-o", str(tmp_path / output)])
    out, err = capfd.readouterr()
    assert code == 2   # not 1: the missing board was never opened
    assert out == "" and err.count("\n") == 1
    assert err.startswith(f"station: error: {tmp_path / output}: {problem}"), err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize(("options", "scanner", "problem"), [
    (["--plate-squares", "9x7"], {}, "--plate-squares: one count must be odd and one even"),
    (["--plate-squares", "nine"], {}, "--plate-squares must look like 9x6"),
    (["--plate-squares", "10x7"], {}, "--corner-height-mm is required for a plate other than the standard"),
    (["--square-mm", "0"], {}, "--square-mm must be positive"),
    (["--plate-margin-mm", "1,2,3"], {}, "--plate-margin-mm needs four margins"),
    (["--angles", "0,10"], {}, "--angles: need at least 3 different angles"),
    (["--angles=-60:60:-15"], {}, "--angles START:STOP:STEP needs a step toward STOP"),
    (["--lasers", "1,3"], {}, "--lasers: each of 1, 2 at most once"),
    ([], {"calibration": ""}, "no output file: pass -o"),
    (["--intrinsics", "missing.json"], {}, "missing.json: camera intrinsics file not found"),
])
def test_bad_options_are_refused_before_the_devices(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str],
        options: list[str], scanner: dict[str, str], problem: str) -> None:
    monkeypatch.chdir(tmp_path)
    config = _offline_config(tmp_path, **scanner)
    capfd.readouterr()
    code = main(["--config", str(config), "calibrate", *options])
    out, err = capfd.readouterr()
    assert code == 2
    assert out == "" and err.count("\n") == 1 and err.startswith("station: error: ") and problem in err, err
    assert not (tmp_path / "cal.json").exists()


def test_a_config_for_another_driver_is_refused(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "station.toml"
    config.write_text('[scanner]\ndriver = "nextengine"\n')
    capfd.readouterr()
    assert main(["--config", str(config), "calibrate", "-o", str(tmp_path / "cal.json")]) == 2
    _, err = capfd.readouterr()
    assert err == (f"station: error: {config}: [scanner] driver is 'nextengine': "
                   'station calibrate is for driver = "digitizer"\n')


def test_a_plate_of_another_size_is_described_by_its_options(tmp_path: Path) -> None:
    """The options become the plate the fit uses (corner count, squares, heights, margins)."""
    import argparse

    from station.commands.calibrate import _plate

    args = argparse.Namespace(plate_squares="10x7", square_mm=10.0, corner_height_mm=25.0,
                              plate_margin_mm="5,6,7,8")
    plate = _plate(args)
    assert (plate.inner_cols, plate.inner_rows, plate.square_mm) == (9, 6, 10.0)
    assert plate.plate_min_mm == (-15.0, -16.0) and plate.plate_max_mm == (97.0, 68.0)
    assert plate.corner_heights_mm()[0] == 25.0
    no_margin = _plate(argparse.Namespace(**(vars(args) | {"plate_margin_mm": None})))
    assert no_margin.plate_min_mm == (-10.0, -10.0) and no_margin.plate_max_mm == (90.0, 60.0)
    standard = _plate(argparse.Namespace(plate_squares="9x6", square_mm=8.0, corner_height_mm=None,
                                         plate_margin_mm=None))
    from core.capture.calibration import ChessboardPlate

    assert standard == ChessboardPlate()
