"""``station install-service [--prefix DIR] [--dry-run] [--device ROLE=VID:PID[:SERIAL]] [--pin-devices]``.

Files written (under ``--prefix``, default ``/``):

* ``etc/scan-station/station.toml``, an example config, only if none exists;
* ``etc/systemd/system/scan-station.service``, rendered from
  ``scan-station.service.in`` for that config (``ExecStart`` pointing at
  this ``station``; devices, paths and network from the config, see
  :mod:`station.systemd.render`);
* ``etc/udev/rules.d/70-scan-station.rules``: the configured devices only,
  by vendor, product and serial, one ``/dev/scan-station/<role>`` symlink each.

The config read is ``--config`` if given, else the one under the prefix
(the example when it was just written). With the real root as prefix (and
root privileges) it also creates the ``scan-station`` system user and
reloads systemd and udev; otherwise it prints those commands.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from core.io.atomic import atomic_write_bytes
from station.config import DEFAULT_CONFIG_PATH, config_from_dict, defaults_table, load_config
from station.errors import ConfigError
from station.systemd.render import render_unit, station_devices, udev_rules

UNIT = "scan-station.service"
RULES = "70-scan-station.rules"
USER = "scan-station"

EXAMPLE_CONFIG = """\
# Scan Station config. Every key, its default and meaning: `station run --help`.

[station]
data_dir = "/var/lib/scan-station"

[scanner]
driver = "nextengine"
url = "usb:0x1209:0x0007"   # your unit's vendor:product
views = 16

# [model]
# path = "/var/lib/scan-station/initial-model.stl"

[control]
socket = "/run/scan-station/control.sock"
group = "scan-station"

[trigger.pedal]
type = "pedal"
device = "0c45:7403"        # your pedal's vendor:product (lsusb), or its name
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("install-service", help="install the systemd unit and udev rules",
                       description="Install scan-station.service, the udev rules and an example config.")
    p.add_argument("--prefix", default="/", help="install under this root (default /)")
    p.add_argument("--dry-run", action="store_true", help="print what would be done, change nothing")
    p.add_argument("--device", action="append", default=[], metavar="ROLE=VID:PID[:SERIAL]",
                   help="identify a configured device that is not plugged in now (role: scanner, camera "
                        "or a trigger's name)")
    p.add_argument("--pin-devices", action="store_true",
                   help="DeviceAllow= the /dev/scan-station/ nodes themselves, not their device classes "
                        "(they must be plugged in when the service starts)")
    p.set_defaults(func=run)


def station_command() -> str:
    """How systemd should start this installation's ``station``."""
    found = shutil.which("station")
    if found:
        return str(Path(found).resolve())
    return f"{shlex.quote(sys.executable)} -m station.cli"


def planned_files(prefix: Path, config_path: Path | None = None, devices: dict[str, str] | None = None,
                  *, pin_devices: bool = False) -> tuple[list[tuple[Path, bytes, bool]], list[str]]:
    """``(path, content, overwrite)`` for every file to install, and warnings for the user.

    Raises
    ------
    ConfigError
        The config is bad, or names a device that cannot be identified.
    """
    config_file = prefix / str(DEFAULT_CONFIG_PATH).lstrip("/")
    if config_path is not None:
        config = load_config(config_path)
    elif config_file.exists():
        config = load_config(config_file)
    else:
        import tomllib

        config = config_from_dict(tomllib.loads(EXAMPLE_CONFIG), DEFAULT_CONFIG_PATH)
    found = station_devices(config, devices)
    rules, warnings = udev_rules(found)
    unit = render_unit(config, found, station_command(), pin_devices=pin_devices)
    return [
        (config_file, EXAMPLE_CONFIG.encode(), False),
        (prefix / "etc/systemd/system" / UNIT, unit.encode(), True),
        (prefix / "etc/udev/rules.d" / RULES, rules.encode(), True),
    ], warnings


def run(args: argparse.Namespace) -> int:
    prefix = Path(args.prefix)
    real_root = prefix.resolve() == Path("/")
    devices = {}
    for spec in args.device:
        role, sep, ident = spec.partition("=")
        if not sep:
            raise ConfigError(f"--device {spec}: expected ROLE=VID:PID[:SERIAL]")
        devices[role] = ident
    config_path = Path(args.config) if getattr(args, "config", None) else None
    files, warnings = planned_files(prefix, config_path, devices, pin_devices=args.pin_devices)
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    for path, content, overwrite in files:
        if path.exists() and not overwrite:
            print(f"keep    {path} (exists)", file=sys.stderr)
            continue
        print(f"{'would write' if args.dry_run else 'write'} {path}", file=sys.stderr)
        if not args.dry_run:
            atomic_write_bytes(path, content)
            os.chmod(path, 0o644)
    commands = [
        # No supplementary groups: the udev rules give the configured devices to this user's group.
        ["useradd", "--system", "--home-dir", "/var/lib/scan-station", "--shell", "/usr/sbin/nologin",
         "--user-group", USER],
        ["systemctl", "daemon-reload"],
        ["udevadm", "control", "--reload"],
        ["udevadm", "trigger"],
    ]
    if args.dry_run or not real_root or os.geteuid() != 0:
        print("then run (as root):", file=sys.stderr)
        for cmd in commands:
            print("  " + shlex.join(cmd), file=sys.stderr)
    else:
        for cmd in commands:
            if cmd[0] == "useradd" and _user_exists(USER):
                continue
            if shutil.which(cmd[0]) is None:
                print(f"skip    {cmd[0]} (not installed)", file=sys.stderr)
                continue
            subprocess.run(cmd, check=True)
    print(f"  systemctl enable --now {UNIT}    # after editing {DEFAULT_CONFIG_PATH}", file=sys.stderr)
    if args.dry_run:
        print("\nconfig keys:\n" + defaults_table(), file=sys.stderr)
    return 0


def _user_exists(name: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True
