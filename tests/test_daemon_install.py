"""``station install-service``: unit, udev rules and example config under a prefix."""

from __future__ import annotations

import configparser
from pathlib import Path

from station.cli import main
from station.config import load_config


def test_install_under_a_prefix_and_dry_run(tmp_path: Path) -> None:
    dry = tmp_path / "dry"
    assert main(["install-service", "--prefix", str(dry), "--dry-run"]) == 0
    assert not dry.exists()
    assert main(["install-service", "--prefix", str(tmp_path)]) == 0
    unit_path = tmp_path / "etc/systemd/system/scan-station.service"
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # systemd keys are case-sensitive
    unit.read(unit_path)
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert service["Restart"] == "on-failure"
    assert service["WatchdogSec"].endswith("s") and service["User"] == "scan-station"
    assert service["StateDirectory"] == "scan-station" and service["RuntimeDirectory"] == "scan-station"
    assert service["NoNewPrivileges"] == "yes" and service["ProtectSystem"] == "strict"
    assert "@STATION@" not in service["ExecStart"] and service["ExecStart"].endswith(" run --config /etc/scan-station/station.toml")
    rules = (tmp_path / "etc/udev/rules.d/70-scan-station.rules").read_text()
    # The example config's scanner (USB) and pedal, and no serial port: it names none.
    assert 'SUBSYSTEM=="input"' in rules and 'SUBSYSTEM=="usb"' in rules and 'SUBSYSTEM=="tty"' not in rules
    config_path = tmp_path / "etc/scan-station/station.toml"
    config = load_config(config_path)  # the example is a valid config
    assert config.scanner["driver"] == "nextengine" and config.triggers[0].type == "pedal"
    config_path.write_text("# edited by the shop\n")
    assert main(["install-service", "--prefix", str(tmp_path)]) == 0
    assert config_path.read_text() == "# edited by the shop\n"  # never overwritten
