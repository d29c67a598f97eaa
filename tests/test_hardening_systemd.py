"""The rendered unit passes ``systemd-analyze verify`` and scores ≤ 2.0 in ``systemd-analyze security``;
the udev rules match only the configured devices.

``station install-service`` renders the unit from the template for a
config; each config here stands for a kind of station: the example (USB
scanner and pedal, SQLite, no page), a Digitizer-style station serving the
page with its data dir and drop folder outside the state dir, one whose
history is on a database server, and pinned device nodes. systemd-analyze
runs offline (no running systemd needed); ``scripts/setup.sh --test``
installs it.
"""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from station.cli import main

ANALYZE = shutil.which("systemd-analyze")
MAX_EXPOSURE = 2.0
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="needs systemd-analyze (scripts/setup.sh --test)")

DIGITIZER = """\
[station]
data_dir = "/srv/scans"
serve_web = true
[scanner]
driver = "digitizer"
port = "/dev/serial/by-id/usb-Arduino_Uno_1234-if00"
camera = "/dev/video0"
[trigger.pedal]
type = "pedal"
device = "PCsensor FootSwitch"
[trigger.drop]
type = "drop-folder"
path = "/home/shop/exports"
[trigger.button]
type = "serial-button"
port = "/dev/ttyUSB3"
"""
SHOP_DATABASE = """\
[station]
database_url = "postgresql+psycopg://station@192.0.2.10/shop"
[scanner]
driver = "nextengine"
url = "usb:0x1209:0x0007:NX-0042"
[trigger.pedal]
type = "pedal"
device = "0c45:7403"
"""
DEVICES = ["--device", "scanner=2341:0043:85736323838351F0A1B2", "--device", "camera=046d:0825:C0FFEE",
           "--device", "button=0403:6001:A10KZ3"]


def install(tmp_path: Path, config: str | None, *extra: str) -> tuple[Path, str]:
    prefix = tmp_path / "root"
    if config is not None:
        path = prefix / "etc/scan-station/station.toml"
        path.parent.mkdir(parents=True)
        path.write_text(config)
    assert main(["install-service", "--prefix", str(prefix), *extra]) == 0
    unit = prefix / "etc/systemd/system/scan-station.service"
    return unit, (prefix / "etc/udev/rules.d/70-scan-station.rules").read_text()


def service(unit: Path) -> dict[str, list[str]]:
    """Every key of [Service] with all its values (systemd keys repeat)."""
    values: dict[str, list[str]] = {}
    section = ""
    for line in unit.read_text().splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        elif section == "Service" and "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            values.setdefault(key, []).append(value)
    return values


def exposure(unit: Path) -> tuple[float, str]:
    assert ANALYZE is not None
    out = subprocess.run([ANALYZE, "security", "--offline=true", "--no-pager", str(unit)], capture_output=True,
                         text=True, timeout=120)
    found = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out.stdout)
    assert found, out.stdout[-2000:] + out.stderr[-2000:]
    return float(found[1]), out.stdout


def verify(unit: Path) -> None:
    assert ANALYZE is not None
    out = subprocess.run([ANALYZE, "verify", "--no-pager", unit.name], capture_output=True, text=True,
                         timeout=120, cwd=unit.parent)
    assert out.returncode == 0 and not out.stderr.strip(), out.stderr


def test_the_shipped_template_is_not_a_unit() -> None:
    """Only the rendered unit is installed or verified: the package ships no unit with a placeholder."""
    files = {f.name for f in resources.files("station.systemd").iterdir()}
    assert "scan-station.service.in" in files and "scan-station.service" not in files
    assert not any(name.endswith(".rules") for name in files)  # the rules are written from the config


@needs_analyze
@pytest.mark.parametrize("name, config, extra", [
    ("example", None, ()),
    ("digitizer-web-home", DIGITIZER, DEVICES),
    ("shop-database", SHOP_DATABASE, ()),
    ("pinned", SHOP_DATABASE, ("--pin-devices",)),
])
def test_rendered_unit_verifies_and_is_hardened(tmp_path: Path, name: str, config: str | None,
                                                extra: tuple[str, ...]) -> None:
    unit, _rules = install(tmp_path, config, *extra)
    text = unit.read_text()
    assert not re.search(r"@[A-Z_]+@", text)
    verify(unit)
    score, report = exposure(unit)
    assert score <= MAX_EXPOSURE, report
    s = service(unit)
    assert "SupplementaryGroups" not in s and "systemd-udev-settle" not in text
    assert s["SystemCallFilter"][0] == "@system-service"
    assert s["ProtectProc"] == ["invisible"] and s["ProcSubset"] == ["pid"] and s["PrivateUsers"] == ["yes"]
    assert s["IPAddressDeny"] == ["any"] and s["DevicePolicy"] == ["closed"]
    assert not any(v.startswith("char-input") for v in s.get("DeviceAllow", [])) or \
        any("pedal" in line or "input" in line for line in _rules.splitlines())


@needs_analyze
def test_what_each_station_is_given(tmp_path: Path) -> None:
    # The example: no page, SQLite: no network at all.
    unit, _ = install(tmp_path / "a", None)
    s = service(unit)
    assert s["PrivateNetwork"] == ["yes"] and s["RestrictAddressFamilies"] == ["AF_UNIX"]
    assert s["ProtectHome"] == ["yes"] and "ReadWritePaths" not in s
    assert sorted(s["DeviceAllow"]) == ["char-input rw", "char-usb_device rw"]
    # The page on loopback, the data dir and a drop folder elsewhere, a camera and a serial button.
    unit, _ = install(tmp_path / "b", DIGITIZER, *DEVICES)
    s = service(unit)
    assert "PrivateNetwork" not in s and s["IPAddressAllow"] == ["localhost"]
    assert s["ReadWritePaths"] == ["/srv/scans"] and s["BindPaths"] == ["/home/shop/exports"]
    assert s["ProtectHome"] == ["tmpfs"]  # the rest of /home stays hidden
    assert sorted(s["DeviceAllow"]) == ["char-input rw", "char-ttyACM rw", "char-ttyUSB rw",
                                        "char-video4linux rw"]
    # A database server: its address, and localhost, nothing else.
    unit, _ = install(tmp_path / "c", SHOP_DATABASE)
    assert service(unit)["IPAddressAllow"] == ["localhost 192.0.2.10"]
    unit, _ = install(tmp_path / "d", SHOP_DATABASE, "--pin-devices")
    assert sorted(service(unit)["DeviceAllow"]) == ["/dev/scan-station/pedal rw", "/dev/scan-station/scanner rw"]


def rule_lines(rules: str) -> list[str]:
    return [line for line in rules.replace("\\\n", "").splitlines() if line and not line.startswith("#")]


def test_udev_rules_match_only_the_configured_devices(tmp_path: Path) -> None:
    _, rules = install(tmp_path / "b", DIGITIZER, *DEVICES)
    lines = rule_lines(rules)
    assert len(lines) == 4
    symlinks = [re.search(r'SYMLINK\+="([^"]+)"', line)[1] for line in lines]  # type: ignore[index]
    assert sorted(symlinks) == ["scan-station/button", "scan-station/camera", "scan-station/pedal",
                                "scan-station/scanner"]  # one each
    by_link = dict(zip(symlinks, lines, strict=True))
    scanner = by_link["scan-station/scanner"]
    assert 'SUBSYSTEM=="tty"' in scanner and 'ATTRS{idVendor}=="2341"' in scanner
    assert 'ATTRS{serial}=="85736323838351F0A1B2"' in scanner
    assert 'ATTRS{serial}=="A10KZ3"' in by_link["scan-station/button"]
    assert 'ATTRS{name}=="PCsensor FootSwitch"' in by_link["scan-station/pedal"]
    # No blanket matches: not every pedal-named device, FTDI/CH340 adapter or Uno.
    assert not re.search(r'ATTRS\{name\}=="[^"]*\*', rules) and "1a86" not in rules
    _, rules = install(tmp_path / "c", SHOP_DATABASE)
    lines = rule_lines(rules)
    assert len(lines) == 2
    assert 'ATTR{serial}=="NX-0042"' in lines[0] and 'ATTR{idProduct}=="0007"' in lines[0]


def test_a_device_that_cannot_be_identified_is_one_line(tmp_path: Path, capsys: Any) -> None:
    prefix = tmp_path / "root"
    config = prefix / "etc/scan-station/station.toml"
    config.parent.mkdir(parents=True)
    config.write_text(DIGITIZER)
    assert main(["install-service", "--prefix", str(prefix)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[scanner] port" in err[0] and "--device scanner=VID:PID" in err[0], err
    assert not (prefix / "etc/systemd/system/scan-station.service").exists()


def test_unit_keys_parse(tmp_path: Path) -> None:
    unit, _ = install(tmp_path, None)
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(unit)
    assert parser["Service"]["Type"] == "notify" and parser["Service"]["WatchdogSec"] == "120s"
