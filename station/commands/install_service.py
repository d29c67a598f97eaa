"""``station install-service [--prefix DIR] [--dry-run]``: the systemd unit, udev rules, a config.

Files written (under ``--prefix``, default ``/``):

* ``etc/systemd/system/scan-station.service`` (``ExecStart`` pointing at this ``station``),
* ``etc/udev/rules.d/70-scan-station.rules``,
* ``etc/scan-station/station.toml``, an example config, only if none exists.

With the real root as prefix (and root privileges) it also creates the
``scan-station`` system user and reloads systemd and udev; otherwise it
prints those commands.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

from core.atomic import atomic_write_bytes
from station.config import DEFAULT_CONFIG_PATH, defaults_table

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
device = "/dev/scan-station/pedal"
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("install-service", help="install the systemd unit and udev rules",
                       description="Install scan-station.service, the udev rules and an example config.")
    p.add_argument("--prefix", default="/", help="install under this root (default /)")
    p.add_argument("--dry-run", action="store_true", help="print what would be done, change nothing")
    p.set_defaults(func=run)


def station_command() -> str:
    """How systemd should start this installation's ``station``."""
    found = shutil.which("station")
    if found:
        return str(Path(found).resolve())
    return f"{shlex.quote(sys.executable)} -m station.cli"


def planned_files(prefix: Path) -> list[tuple[Path, bytes, bool]]:
    """``(path, content, overwrite)`` for every file to install."""
    package = resources.files("station.systemd")
    unit = package.joinpath(UNIT).read_text(encoding="utf-8").replace("@STATION@", station_command())
    rules = package.joinpath(RULES).read_bytes()
    return [
        (prefix / "etc/systemd/system" / UNIT, unit.encode(), True),
        (prefix / "etc/udev/rules.d" / RULES, rules, True),
        (prefix / str(DEFAULT_CONFIG_PATH).lstrip("/"), EXAMPLE_CONFIG.encode(), False),
    ]


def run(args: argparse.Namespace) -> int:
    prefix = Path(args.prefix)
    real_root = prefix.resolve() == Path("/")
    for path, content, overwrite in planned_files(prefix):
        if path.exists() and not overwrite:
            print(f"keep    {path} (exists)", file=sys.stderr)
            continue
        print(f"{'would write' if args.dry_run else 'write'} {path}", file=sys.stderr)
        if not args.dry_run:
            atomic_write_bytes(path, content)
            os.chmod(path, 0o644)
    commands = [
        ["useradd", "--system", "--home-dir", "/var/lib/scan-station", "--shell", "/usr/sbin/nologin",
         "--user-group", "--groups", "plugdev,dialout,input", USER],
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
