"""The unit and udev rules for one station, rendered from its config.

The shipped ``scan-station.service.in`` is a template: ``station
install-service`` fills in what depends on the config (see
:func:`render_unit`) and writes udev rules that match only the devices the
config names (:func:`udev_rules`), each by vendor, product and, where
known, serial number, each with its own symlink under ``/dev/scan-station/``.

What comes from the config:

* devices: the scanner (``[scanner]`` url or port, and a camera), each
  pedal and serial button; their identities from the config itself
  (``usb:0xVID:0xPID[:SERIAL]``, ``vendor:product``, an input device's
  name) or, for a device path, from udev (``udevadm info``) when it is
  plugged in, or from ``--device ROLE=VID:PID[:SERIAL]``;
* ``DeviceAllow=``: the device classes of those devices only (or, with
  ``pin``, their ``/dev/scan-station/`` nodes: those must then be plugged
  in when the service starts, as systemd resolves a path once);
* network: none at all (``PrivateNetwork=yes``, Unix sockets only) unless
  the daemon serves the page or keeps its history in a database server;
  then ``IPAddressDeny=any`` with ``IPAddressAllow=localhost`` (and the
  database host's addresses, resolved now);
* ``ReadWritePaths=`` for a data dir or drop folder outside
  ``/var/lib/scan-station`` (``BindPaths=`` under ``/home``, which is
  otherwise hidden).
"""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from urllib.parse import urlsplit

from station.config import StationConfig
from station.errors import ConfigError

UNIT_TEMPLATE = "scan-station.service.in"
STATE_DIR = Path("/var/lib/scan-station")
GROUP = "scan-station"
HOME_DIRS = (Path("/home"), Path("/root"), Path("/run/user"))
#: systemd's device groups (``/proc/devices`` names) by udev subsystem.
DEVICE_CLASSES = {"usb": ("char-usb_device",), "tty": ("char-ttyACM", "char-ttyUSB"),
                  "input": ("char-input",), "video4linux": ("char-video4linux",)}
_HEX4 = re.compile(r"^[0-9a-fA-F]{4}$")


@dataclass(frozen=True)
class Device:
    """One device the station uses, as udev will match it."""

    role: str          # symlink /dev/scan-station/<role>
    subsystem: str     # usb | tty | input | video4linux
    vendor: str = ""   # 4 hex digits
    product: str = ""
    serial: str = ""
    name: str = ""     # an input device's name, when that is all the config says
    source: str = ""   # what in the config named it

    @property
    def symlink(self) -> str:
        return f"scan-station/{self.role}"


def station_devices(config: StationConfig, overrides: Mapping[str, str] | None = None) -> list[Device]:
    """Every device the config names, identified (``overrides``: role -> ``VID:PID[:SERIAL]``).

    Raises
    ------
    ConfigError
        A device that cannot be identified (not plugged in and no override).
    """
    overrides = dict(overrides or {})
    where = str(config.path or "config")
    found: list[Device] = []
    scanner = dict(config.scanner)
    driver = str(scanner.get("driver", ""))
    if driver == "nextengine":
        url = str(scanner.get("url", ""))
        if url.startswith("usb:"):
            parts = url.split(":")
            vendor, product = (_hex4(p, where, "[scanner] url") for p in parts[1:3])
            serial = str(scanner.get("serial") or (parts[3] if len(parts) > 3 else ""))
            found.append(Device("scanner", "usb", vendor, product, serial, source=f"[scanner] url = {url!r}"))
    elif "port" in scanner:
        device = _path_device("scanner", "tty", str(scanner["port"]), overrides, where, "[scanner] port")
        if device is not None:
            found.append(device)
    camera = str(scanner.get("camera") or "")
    if camera.startswith("/dev/"):
        device = _path_device("camera", "video4linux", camera, overrides, where, "[scanner] camera")
        if device is not None:
            found.append(device)
    for trig in config.triggers:
        key = f"[trigger.{trig.name}]"
        if trig.type == "pedal":
            spec = str(trig.settings.get("device") or "")
            match = re.match(r"^([0-9a-fA-F]{4}):([0-9a-fA-F]{4})$", spec)
            if match:
                found.append(Device(trig.name, "input", match[1].lower(), match[2].lower(),
                                    source=f"{key} device = {spec!r}"))
            elif spec.startswith("/dev/"):
                device = _path_device(trig.name, "input", spec, overrides, where, f"{key} device")
                if device is not None:
                    found.append(device)
            elif spec:
                found.append(Device(trig.name, "input", name=spec, source=f"{key} device = {spec!r}"))
            else:
                raise ConfigError(f"{where}: {key} device: empty; name the pedal (name, vendor:product "
                                  "or /dev/input/...) so only it is given to the service")
        elif trig.type == "serial-button":
            device = _path_device(trig.name, "tty", str(trig.settings.get("port") or ""), overrides, where,
                                  f"{key} port")
            if device is not None:
                found.append(device)
    roles = [d.role for d in found]
    if len(set(roles)) != len(roles):
        raise ConfigError(f"{where}: two devices would share the symlink of {roles}")
    return found


def _hex4(text: str, where: str, key: str) -> str:
    text = text.lower().removeprefix("0x")
    if not _HEX4.match(text):
        raise ConfigError(f"{where}: {key}: {text!r} is not a 4-digit hex USB id")
    return text


def _path_device(role: str, subsystem: str, spec: str, overrides: Mapping[str, str], where: str,
                 key: str) -> Device | None:
    """A device the config names by path: identified from ``overrides`` or udev; None for a URL."""
    if role in overrides:
        parts = overrides[role].split(":", 2)
        if len(parts) < 2:
            raise ConfigError(f"--device {role}={overrides[role]}: expected VID:PID[:SERIAL]")
        return Device(role, subsystem, _hex4(parts[0], "--device", role), _hex4(parts[1], "--device", role),
                      parts[2] if len(parts) > 2 else "", source=f"--device {role}={overrides[role]}")
    if not spec.startswith("/dev/"):
        return None  # a pyserial URL (socket://, rfc2217://): no local device
    props = udev_properties(spec)
    vendor, product = props.get("ID_VENDOR_ID", ""), props.get("ID_MODEL_ID", "")
    if not (_HEX4.match(vendor) and _HEX4.match(product)):
        raise ConfigError(f"{where}: {key} = {spec!r}: cannot tell which device that is (not plugged in, or "
                          f"no udev); plug it in or pass --device {role}=VID:PID[:SERIAL]")
    return Device(role, subsystem, vendor.lower(), product.lower(), props.get("ID_SERIAL_SHORT", ""),
                  source=f"{key} = {spec!r}")


def udev_properties(path: str) -> dict[str, str]:
    """``udevadm info --query=property`` of a device node; empty when it is not there."""
    if shutil.which("udevadm") is None or not Path(path).exists():
        return {}
    try:
        out = subprocess.run(["udevadm", "info", "--query=property", f"--name={path}"], capture_output=True,
                             text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def udev_rules(devices: Sequence[Device], group: str = GROUP) -> tuple[str, list[str]]:
    """The rules file for ``devices`` and warnings (a device matched without its serial number)."""
    lines = ["# Scan Station: the devices of this station's config, and only those, for the service user.",
             "# Written by `station install-service` from the config; run it again after changing devices.",
             "# After editing: udevadm control --reload && udevadm trigger", ""]
    warnings = []
    grant = f'GROUP="{group}", MODE="0660"'
    for d in devices:
        lines.append(f"# {d.role}: {d.source}")
        attr = "ATTR" if d.subsystem == "usb" else "ATTRS"
        match = [f'SUBSYSTEM=="{d.subsystem}"']
        match += ['ENV{DEVTYPE}=="usb_device"'] if d.subsystem == "usb" else []
        match += ['KERNEL=="event*"'] if d.subsystem == "input" else []
        match += ['KERNEL=="video*"', 'ATTR{index}=="0"'] if d.subsystem == "video4linux" else []
        if d.name:
            match.append(f'ATTRS{{name}}=="{_udev_quote(d.name)}"')
        else:
            match += [f'{attr}{{idVendor}}=="{d.vendor}"', f'{attr}{{idProduct}}=="{d.product}"']
        if d.serial:
            match.append(f'{attr}{{serial}}=="{_udev_quote(d.serial)}"')
        else:
            which = f"input device named {d.name!r}" if d.name else f"{d.vendor}:{d.product} device"
            warnings.append(f"{d.role}: matched without a serial number: every {which} plugged in gets the "
                            f"service's group (add the serial to the config or --device {d.role}=VID:PID:SERIAL)")
        lines.append(", ".join(match) + f", \\\n  {grant}, SYMLINK+=\"{d.symlink}\", TAG+=\"systemd\"")
        lines.append("")
    if not devices:
        lines.append("# (the config names no local device)")
    return "\n".join(lines).rstrip() + "\n", warnings


def _udev_quote(text: str) -> str:
    if any(ch in text for ch in '"\\\n'):
        raise ConfigError(f"{text!r}: a device name or serial with quotes or backslashes cannot be matched")
    return text


def render_unit(config: StationConfig, devices: Sequence[Device], station: str, *,
                pin_devices: bool = False) -> str:
    """The unit for this config: the template with its ``@...@`` lines filled in."""
    template = resources.files("station.systemd").joinpath(UNIT_TEMPLATE).read_text(encoding="utf-8")
    fills = {"@STATION@": station, "@DEVICES@": _device_lines(devices, pin_devices),
             "@NETWORK@": _network_lines(config), "@PATHS@": _path_lines(config)}
    for key, value in fills.items():
        template = template.replace(key, value)
    leftover = re.findall(r"@[A-Z_]+@", template)
    if leftover:
        raise RuntimeError(f"{UNIT_TEMPLATE}: unfilled {leftover}")
    return template


def _device_lines(devices: Sequence[Device], pin: bool) -> str:
    lines = ["DevicePolicy=closed"]
    if pin:
        lines += [f"DeviceAllow=/dev/{d.symlink} rw" for d in devices]
    else:
        # Classes, not paths: systemd resolves a path once, at start, so a device plugged in
        # later would stay locked out. Within a class the nodes' modes decide: only the
        # configured ones are the service group's (the udev rules), and it has no other groups.
        classes = sorted({c for d in devices for c in DEVICE_CLASSES[d.subsystem]})
        lines += [f"DeviceAllow={c} rw" for c in classes]
    return "\n".join(lines)


def _network_lines(config: StationConfig) -> str:
    web_host = str(config.web.get("host", "127.0.0.1")) if config.serve_web else None
    db_host = _database_host(config.db_url)
    if web_host is None and db_host is None:
        return ("# No network: the page is not served from here and the history is in SQLite.\n"
                "PrivateNetwork=yes\nRestrictAddressFamilies=AF_UNIX\nIPAddressDeny=any")
    lines = ["RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6"]
    from station.web.security import is_loopback

    if web_host is not None and not is_loopback(web_host):
        lines.insert(0, f"# The page is served on {web_host}: any address may connect (the token guards it).")
        return "\n".join(lines)
    allow = ["localhost"]
    if db_host is not None and not is_loopback(db_host):
        allow += _addresses(db_host)
    lines += ["IPAddressDeny=any", f"IPAddressAllow={' '.join(allow)}"]
    return "\n".join(lines)


def _database_host(url: str) -> str | None:
    if url.startswith("sqlite"):
        return None
    host = urlsplit(url).hostname
    return host or "localhost"


def _addresses(host: str) -> list[str]:
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise ConfigError(f"[station] database_url: cannot resolve {host!r} for IPAddressAllow= "
                          f"({exc.strerror or exc})") from None
    return sorted({str(info[4][0]) for info in infos})


def _path_lines(config: StationConfig) -> str:
    paths = [config.data_dir.resolve()]
    paths += [Path(str(t.settings["path"])).resolve() for t in config.triggers if t.type == "drop-folder"]
    outside = [p for p in dict.fromkeys(paths) if not p.is_relative_to(STATE_DIR)]
    home = [p for p in outside if any(p.is_relative_to(h) for h in HOME_DIRS)]
    lines = [f"ProtectHome={'tmpfs' if home else 'yes'}"]
    lines += [f"ReadWritePaths={p}" for p in outside if p not in home]
    # Under a hidden home only a bind mount lets a path through.
    lines += [f"BindPaths={p}" for p in home]
    return "\n".join(lines)
