"""The one config helper (drivers/config.py): each getter refuses what it must, naming key, file and table."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from drivers.config import REQUIRED, Section, Setting, range_text
from drivers.errors import DriverConfigError
from drivers.triggers.base import TRIGGERS, trigger_class, trigger_from_config
from drivers.triggers.dropfolder import DropFolderTrigger
from drivers.triggers.serial_button import SerialButtonTrigger
from station.config import load_config
from station.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def refused(call: Any, message: str) -> DriverConfigError:
    with pytest.raises(DriverConfigError) as info:
        call()
    assert str(info.value) == message
    return info.value


# -- each getter, in the drivers' layer (names the key and the value) -------------------------

def test_getint_checks_type_and_bounds() -> None:
    s = Section({"views": 0, "big": 7, "flag": True, "half": 1.5, "ok": 3})
    refused(lambda: s.getint("views", 90, minval=1, maxval=6400), "views: must be 1..6400, got 0")
    refused(lambda: s.getint("big", maxval=6), "big: must be <= 6, got 7")
    refused(lambda: s.getint("flag", 1), "flag: must be integer, got true")
    refused(lambda: s.getint("half", 1), "half: must be integer, got 1.5")
    assert s.getint("ok", minval=3, maxval=3) == 3
    assert s.getint("absent", 90, minval=1) == 90


def test_getfloat_checks_type_bounds_and_accepts_integers() -> None:
    s = Section({"exposure_ms": -3, "speed": 0, "word": "fast", "nan": float("nan"), "gap": 1.0})
    refused(lambda: s.getfloat("exposure_ms", 10.0, minval=1), "exposure_ms: must be >= 1, got -3")
    refused(lambda: s.getfloat("speed", 90.0, above=0), "speed: must be positive, got 0")
    refused(lambda: s.getfloat("word", 1.0), 'word: must be float or integer, got "fast"')
    refused(lambda: s.getfloat("nan", 1.0), "nan: must be a number, got nan")
    refused(lambda: s.getfloat("gap", above=0, below=1), "gap: must be > 0 and < 1, got 1.0")
    refused(lambda: s.getfloat("exposure_ms", minval=0, note="0: auto"), "exposure_ms: must be >= 0 (0: auto), got -3")
    value = Section({"speed": 5}).getfloat("speed", above=0)
    assert value == 5.0 and isinstance(value, float)


def test_getboolean_getchoice_get_getlist_check_types() -> None:
    s = Section({"grab": "yes", "mode": "dtr", "port": 3, "suffixes": [".ply", 1], "ok": "line"})
    refused(lambda: s.getboolean("grab", True), 'grab: must be boolean (true or false), got "yes"')
    refused(lambda: s.getchoice("mode", ("line", "byte"), "line"), 'mode: must be one of line, byte, got "dtr"')
    refused(lambda: s.get("port"), "port: must be string, got 3")
    refused(lambda: s.getlist("suffixes", []), 'suffixes: must be array of strings, got [".ply", 1]')
    assert s.getchoice("ok", ("line", "byte")) == "line"


def test_required_and_unknown_keys_are_named() -> None:
    refused(lambda: Section({}, owner="ciclop driver").get("port", doc="serial device"),
            "port: required by the ciclop driver (serial device)")
    refused(lambda: Section({}).get("port", REQUIRED), "port: required")
    section = Section({"views": 3, "colour": "red"}, owner="digitizer driver")
    section.getint("views", 90)
    refused(section.check_unknown, "colour: unknown setting for the digitizer driver (known: views)")
    refused(lambda: Section({"tokn": "x"}).read((Setting("token", str, ""),)), "tokn: unknown key (known: token)")


def test_paths_resolve_against_the_config_folder_and_defaults_are_not_shared(tmp_path: Path) -> None:
    s = Section({"path": "incoming"}, base_dir=tmp_path)
    assert s.getpath("path") == str((tmp_path / "incoming").resolve())
    default = [".ply"]
    got = Section({}).getlist("suffixes", default)
    got.append(".obj")
    assert default == [".ply"]


def test_range_text() -> None:
    assert range_text(1, 6400) == "1..6400"
    assert range_text(above=0) == "positive"
    assert range_text(minval=0.05, maxval=3600) == "0.05..3600"
    assert range_text(above=0, maxval=10) == "> 0 and <= 10"


def test_a_setting_checks_a_constructor_argument() -> None:
    with pytest.raises(DriverConfigError, match=r"^mode: must be one of line, byte, cts, dsr, cd, ri"):
        SerialButtonTrigger("box", port="/dev/null", mode="dtr")


# -- triggers: a registry, each type owning its keys --------------------------------------------

def test_trigger_types_are_registered_and_own_their_keys(tmp_path: Path) -> None:
    assert TRIGGERS.names() == ("drop-folder", "pedal", "serial-button")
    for kind in TRIGGERS.names():
        cls = trigger_class(kind)
        assert cls.TYPE == kind and cls.SETTINGS
    trigger = trigger_from_config("drop", "drop-folder", {"path": str(tmp_path), "settle_s": 2})
    assert isinstance(trigger, DropFolderTrigger) and trigger.settle_s == 2.0
    assert trigger.suffixes == (".ply", ".obj", ".stl", ".xyz", ".pcd")
    refused(lambda: trigger_class("laser"),
            "type: unknown trigger type 'laser' (one of: drop-folder, pedal, serial-button)")
    refused(lambda: trigger_from_config("drop", "drop-folder", {"path": "x", "settle_s": 0}),
            "settle_s: must be positive, got 0")


def test_the_trigger_base_imports_none_of_its_types() -> None:
    code = ("import sys, drivers.triggers.base; "
            "print(sorted(m for m in sys.modules if m.startswith('drivers.triggers.')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT, timeout=120)
    assert done.stdout.strip() == "['drivers.triggers.base']"


# -- the station: file, table and key in one line ------------------------------------------------

@pytest.mark.parametrize(("text", "message"), [
    ("[control]\ntimeout_s = 0.01\n", "[control] timeout_s: must be 0.05..3600, got 0.01"),
    ('[control]\nworkers = "many"\n', '[control] workers: must be integer, got "many"'),
    ("[station]\nserve_web = 1\n", "[station] serve_web: must be boolean (true or false), got 1"),
    ('[station]\nbusy_policy = "drop"\n', '[station] busy_policy: must be one of queue, refuse, got "drop"'),
    ("[station]\nwatchdog_s = -1\n", "[station] watchdog_s: must be >= 0, got -1"),
    ('[trigger.foot]\ntype = "pedal"\ndebounce_s = -0.1\n', "[trigger.foot] debounce_s: must be >= 0, got -0.1"),
    ('[trigger.foot]\ntype = "pedal"\nkey = "KEY_NOPE"\n', "[trigger.foot] key: unknown key name 'KEY_NOPE'"),
    ('[trigger.box]\ntype = "serial-button"\nport = "p"\nbaudrate = 0\n',
     "[trigger.box] baudrate: must be >= 1, got 0"),
    ('[trigger.drop]\ntype = "drop-folder"\npath = "d"\nsuffixes = ".ply"\n',
     '[trigger.drop] suffixes: must be array of strings, got ".ply"'),
])
def test_station_tables_name_file_table_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "station.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: {message}")
    assert "\n" not in str(info.value)


def test_web_table_names_file_and_key() -> None:
    from station.web.security import web_settings

    with pytest.raises(ConfigError, match=r"^station.toml: \[web\] port: must be 0\.\.65535, got 70000$"):
        web_settings({"port": 70000}, "station.toml")
    with pytest.raises(ConfigError) as info:
        web_settings({"token": "short-secret"}, "station.toml")
    assert str(info.value) == "station.toml: [web] token: use at least 16 characters"  # never the token itself
    assert web_settings({"timeout_s": 5}).timeout_s == 5.0


@pytest.mark.parametrize(("table", "problem"), [
    ('type = "serial-button"\nport = "/dev/ttyACM0"\nbaud = 9600\n',
     "baud: unknown setting for the serial-button trigger"),
    ('type = "serial-button"\nport = "/dev/ttyACM0"\nbaudrate = -5\n', "baudrate: must be >= 1, got -5"),
    ('type = "pedal"\ngrab = "yes"\n', 'grab: must be boolean (true or false), got "yes"'),
])
def test_station_cli_refuses_a_bad_trigger_key_in_one_line(tmp_path: Path, table: str, problem: str) -> None:
    config = tmp_path / "station.toml"
    config.write_text(f'[control]\nsocket = "{tmp_path / "control.sock"}"\n\n[trigger.button]\n{table}')
    done = subprocess.run([sys.executable, "-m", "station.cli", "status", "--config", str(config)],
                          capture_output=True, text=True, timeout=300, check=False, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONDONTWRITEBYTECODE": "1"})
    assert done.returncode == 2, done.stderr
    assert done.stdout == ""
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"station: error: {config}: [trigger.button] {problem}"), lines
