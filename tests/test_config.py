"""Station config: defaults, checks where read, unknown keys named with the file."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import KEYS, config_from_dict, defaults_table, load_config
from station.errors import ConfigError


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "station.toml"
    path.write_text(text)
    return path


def test_defaults_fill_in_and_relative_paths_resolve(tmp_path: Path) -> None:
    path = write(tmp_path, '[station]\ndata_dir = "data"\n[scanner]\ndriver = "nextengine"\nurl = "sim:///x.sock"\n')
    config = load_config(path)
    assert config.data_dir == (tmp_path / "data").resolve()
    assert config.db_url == f"sqlite:///{(tmp_path / 'data').resolve() / 'history.sqlite3'}"
    assert config.control_mode == 0o660
    assert config.busy_policy == "queue"
    assert config.scanner == {"driver": "nextengine", "url": "sim:///x.sock"}
    assert config.triggers == ()
    assert config.tolerance is None


def test_triggers_are_typed_and_defaulted(tmp_path: Path) -> None:
    path = write(tmp_path, """
[trigger.foot]
type = "pedal"
device = "1a86:e026"
[trigger.box]
type = "serial-button"
port = "/dev/ttyACM0"
mode = "cts"
[trigger.drop]
type = "drop-folder"
path = "incoming"
""")
    config = load_config(path)
    by_name = {t.name: t for t in config.triggers}
    assert by_name["foot"].type == "pedal"
    assert by_name["foot"].settings["debounce_s"] == 0.05
    assert by_name["box"].settings["mode"] == "cts"
    assert by_name["drop"].settings["path"] == str((tmp_path / "incoming").resolve())


@pytest.mark.parametrize(("text", "fragment"), [
    ('[station]\ndata_dirr = "x"\n', "[station] data_dirr: unknown key"),
    ('[bogus]\nx = 1\n', "unknown table [bogus]"),
    ('[control]\nmode = "0999"\n', "[control] mode"),
    ('[station]\nscanner_retry_s = true\n', "[station] scanner_retry_s: must be float or integer, got true"),
    ('[station]\nscanner_retry_s = -1\n', "[station] scanner_retry_s: must be positive, got -1"),
    ('[station]\nplacements = 0\n', "[station] placements: must be 1..6, got 0"),
    ('[control]\nworkers = 0\n', "[control] workers: must be 1..256, got 0"),
    ('[trigger.x]\ntype = "laser"\n', '[trigger.x] type: must be one of pedal, serial-button, drop-folder, got "laser"'),
    ('[trigger.x]\nport = "p"\n', "[trigger.x] type: required"),
    ('[trigger.x]\ntype = "serial-button"\n', "[trigger.x] port: required by the serial-button trigger"),
    ('[trigger.x]\ntype = "pedal"\nport = "/dev/tty"\n', "[trigger.x] port: unknown setting for the pedal trigger"),
    ('[trigger.x]\ntype = "serial-button"\nport = "p"\nmode = "dtr"\n', '[trigger.x] mode: must be one of line'),
    ('[station\n', "not valid TOML"),
])
def test_bad_values_name_file_and_key(tmp_path: Path, text: str, fragment: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    message = str(info.value)
    assert str(path) in message
    assert fragment in message
    assert "\n" not in message


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")


def test_web_table_is_passed_through() -> None:
    config = config_from_dict({"web": {"host": "0.0.0.0", "port": 8080, "anything": [1]}})
    assert config.web == {"host": "0.0.0.0", "port": 8080, "anything": [1]}


def test_defaults_table_lists_every_key() -> None:
    from drivers.triggers.base import TRIGGERS, trigger_class
    from station.web.security import WEB_SETTINGS

    table = defaults_table()
    for key in KEYS:
        assert f"| {key.name} |" in table
    for kind in TRIGGERS.names():
        for key in trigger_class(kind).SETTINGS:
            assert f'| [trigger.<name> (type = "{kind}")] | {key.name} |' in table
    for key in WEB_SETTINGS:
        assert f"| [web] | {key.name} |" in table


def test_driver_setting_errors_name_the_file_and_key(tmp_path: Path) -> None:
    from station.config import check_scanner

    path = write(tmp_path, '[scanner]\ndriver = "nextengine"\nurl = "sim:///x.sock"\nexposure = 3\n')
    with pytest.raises(ConfigError) as info:
        check_scanner(load_config(path))
    assert str(path) in str(info.value) and "[scanner] exposure" in str(info.value)
    path = write(tmp_path, '[scanner]\ndriver = "laserbeam"\n')
    with pytest.raises(ConfigError, match=r"\[scanner\] driver: unknown driver 'laserbeam'"):
        check_scanner(load_config(path))
    with pytest.raises(ConfigError, match=r"\[scanner\] is missing"):
        check_scanner(load_config(write(tmp_path, "")))
