"""The station's TOML configuration.

Every key the station reads, with its type, default and meaning, is listed
in :data:`KEYS` — the one place defaults live (``station run --help`` and
the docs are generated from it with :func:`defaults_table`). Values are
checked where they are read (:func:`load_config`); an unknown key or a
wrong value raises :class:`station.errors.ConfigError` whose one-line
message names the file and the key (``station.toml: [control] mode: ...``).

Two tables are not checked here:

* ``[scanner]`` goes whole to :func:`drivers.base.scanner_from_config`;
  the driver checks its own keys (its :class:`DriverConfigError` is
  re-raised as a ``ConfigError`` naming the file by :func:`check_scanner`).
* ``[web]`` is reserved for the web page and passed through as a dict.

Example::

    [station]
    data_dir = "/var/lib/scan-station"

    [scanner]
    driver = "nextengine"
    url = "usb:0x04b4:0x1004"

    [control]
    socket = "/run/scan-station/control.sock"

    [trigger.pedal]
    type = "pedal"
    device = "1a86:e026"

Relative paths are resolved against the config file's directory.
"""

from __future__ import annotations

import logging
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from station.errors import ConfigError

logger = logging.getLogger(__name__)

DEFAULT_CONFIG_PATH = Path("/etc/scan-station/station.toml")

TRIGGER_TYPES = ("pedal", "serial-button", "drop-folder")
SERIAL_MODES = ("line", "byte", "cts", "dsr", "cd", "ri")


@dataclass(frozen=True)
class Key:
    """One documented config key: ``table`` is ``"station"``, ``"trigger.pedal"``..."""

    table: str
    name: str
    kind: type | tuple[type, ...]
    default: Any
    doc: str
    path: bool = False  # resolve relative to the config file


#: Every key and its default. ``None`` as default means "required" for
#: trigger keys marked so in their doc, "not set" otherwise.
KEYS: tuple[Key, ...] = (
    Key("station", "data_dir", str, "/var/lib/scan-station", "history database and blob store", path=True),
    Key("station", "database_url", str, "", "SQLAlchemy URL; empty means sqlite:///<data_dir>/history.sqlite3; "
        "a shop's stations share one 'postgresql+psycopg://user@host/db'"),
    Key("station", "name", str, "", "this station's name, recorded on every version; empty: the host name"),
    Key("station", "scanner_retry_s", (int, float), 5.0, "seconds between attempts to reach a missing scanner"),
    Key("station", "busy_policy", str, "queue", "a trigger while scanning: 'queue' (one is kept) or 'refuse'"),
    Key("station", "watchdog_s", (int, float), 0.0, "WATCHDOG=1 interval; 0 takes WATCHDOG_USEC from systemd"),
    Key("station", "tolerance", (int, float), 0.0, "change threshold in scan units; 0 lets the core derive it"),
    Key("station", "seed", int, 0, "seed for randomised registration steps"),
    Key("station", "serve_web", bool, False, "serve the bench display ([web]) from the daemon process"),
    Key("station", "placements", int, 1, "scans per version: after each but the last, lay the part another "
        "way and trigger again; the version uses them all (sees into crevices and what faced the table)"),
    Key("model", "path", str, "", "initial computer model (mesh or STEP); empty: reconstructed from scan 1", path=True),
    Key("control", "socket", str, "/run/scan-station/control.sock", "Unix control socket", path=True),
    Key("control", "group", str, "", "group owning the socket (empty: the daemon's group)"),
    Key("control", "mode", str, "0660", "socket permissions, octal"),
    Key("control", "timeout_s", (int, float), 10.0, "a connection that has not sent its request by then is closed"),
    Key("control", "workers", int, 16, "connections served at once; more are answered 'busy'"),
    Key("trigger", "type", str, None, "required: " + " | ".join(TRIGGER_TYPES)),
    Key("trigger.pedal", "device", str, "", "evdev device: name, 'vendor:product' or /dev/input/... path"),
    Key("trigger.pedal", "key", str, "", "key that triggers (e.g. KEY_B); empty: any key"),
    Key("trigger.pedal", "grab", bool, True, "grab the device so presses don't reach the console"),
    Key("trigger.pedal", "debounce_s", (int, float), 0.05, "presses closer than this are one press"),
    Key("trigger.pedal", "rediscover_s", (int, float), 2.0, "seconds between searches after an unplug"),
    Key("trigger.serial-button", "port", str, None, "required: serial device or pyserial URL", path=False),
    Key("trigger.serial-button", "mode", str, "line", "one of " + ", ".join(SERIAL_MODES)),
    Key("trigger.serial-button", "baudrate", int, 9600, "line/byte modes"),
    Key("trigger.serial-button", "match", str, "", "line/byte modes: text that triggers; empty: any"),
    Key("trigger.serial-button", "debounce_s", (int, float), 0.05, "presses closer than this are one press"),
    Key("trigger.drop-folder", "path", str, None, "required: folder vendor software exports scans into", path=True),
    Key("trigger.drop-folder", "settle_s", (int, float), 1.0, "a file is complete once its size is stable this long"),
    Key("trigger.drop-folder", "suffixes", list, [".ply", ".obj", ".stl", ".xyz", ".pcd"], "file types ingested"),
)


@dataclass(frozen=True)
class TriggerConfig:
    """One ``[trigger.<name>]`` table with defaults filled in."""

    name: str
    type: str
    settings: Mapping[str, Any]


@dataclass(frozen=True)
class StationConfig:
    """A loaded, checked config.

    ``scanner`` and ``web`` are the raw tables (checked by their owners).
    """

    path: Path | None
    data_dir: Path
    database_url: str
    scanner_retry_s: float
    busy_policy: str
    watchdog_s: float
    tolerance: float | None
    seed: int
    serve_web: bool
    model_path: Path | None
    control_socket: Path
    control_group: str
    control_mode: int
    scanner: Mapping[str, Any] = field(default_factory=dict)
    triggers: tuple[TriggerConfig, ...] = ()
    web: Mapping[str, Any] = field(default_factory=dict)
    placements: int = 1
    name: str = ""
    control_timeout_s: float = 10.0
    control_workers: int = 16

    @property
    def db_url(self) -> str:
        """The database URL, defaulting to SQLite in the data dir."""
        return self.database_url or f"sqlite:///{self.data_dir / 'history.sqlite3'}"

    @property
    def station_name(self) -> str:
        """``[station] name``, or the host name."""
        import socket

        return self.name or socket.gethostname()


#: More placements than this per version is a configuration mistake.
MAX_PLACEMENTS = 6


def defaults_table() -> str:
    """The documented keys as a Markdown table (for ``--help`` and docs)."""
    rows = ["| table | key | default | meaning |", "|---|---|---|---|"]
    for key in KEYS:
        table = "trigger.<name>" if key.table == "trigger" else key.table
        if key.table.startswith("trigger."):
            table = f"trigger.<name> (type = \"{key.table.split('.', 1)[1]}\")"
        default = "" if key.default is None else repr(key.default)
        rows.append(f"| [{table}] | {key.name} | {default} | {key.doc} |")
    return "\n".join(rows)


def resolve_config_path(path: str | Path | None) -> Path:
    """``--config`` if given, else :data:`DEFAULT_CONFIG_PATH`."""
    return Path(path) if path else DEFAULT_CONFIG_PATH


def config_from_args(args: Any) -> StationConfig:
    """The config named by a parsed command line's ``--config`` (or the default path)."""
    return load_config(getattr(args, "config", None))


def load_config(path: str | Path | None) -> StationConfig:
    """Read and check a station config.

    Raises
    ------
    ConfigError
        Missing or unreadable file, bad TOML, an unknown key, a value of the
        wrong type or out of range. The message names the file and key.
    """
    path = resolve_config_path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file (pass --config)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(raw, path)


def config_from_dict(raw: Mapping[str, Any], path: Path | None = None) -> StationConfig:
    """Check an already-parsed config (``path`` is used in messages and for relative paths)."""
    reader = _Reader(path)
    for table in raw:
        if table not in ("station", "scanner", "model", "control", "trigger", "web"):
            raise ConfigError(f"{reader.where}: unknown table [{table}]")
    station = reader.table(raw, "station")
    model = reader.table(raw, "model")
    control = reader.table(raw, "control")
    mode_text = control["mode"]
    try:
        mode = int(mode_text, 8)
    except ValueError:
        raise ConfigError(f"{reader.where}: [control] mode: {mode_text!r} is not an octal mode") from None
    if not 0 <= mode <= 0o777:
        raise ConfigError(f"{reader.where}: [control] mode: {mode_text!r} is out of range")
    if not 0.05 <= control["timeout_s"] <= 3600:
        raise ConfigError(f"{reader.where}: [control] timeout_s: must be 0.05 to 3600")
    if not 1 <= control["workers"] <= 256:
        raise ConfigError(f"{reader.where}: [control] workers: must be 1 to 256")
    if station["busy_policy"] not in ("queue", "refuse"):
        raise ConfigError(f"{reader.where}: [station] busy_policy: must be 'queue' or 'refuse'")
    for name in ("scanner_retry_s",):
        if not station[name] > 0:
            raise ConfigError(f"{reader.where}: [station] {name}: must be positive")
    for name in ("watchdog_s", "tolerance"):
        if station[name] < 0:
            raise ConfigError(f"{reader.where}: [station] {name}: must not be negative")
    if not 1 <= station["placements"] <= MAX_PLACEMENTS:
        raise ConfigError(f"{reader.where}: [station] placements: must be 1 to {MAX_PLACEMENTS}")
    scanner = raw.get("scanner", {})
    web = raw.get("web", {})
    for name, value in (("scanner", scanner), ("web", web)):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{reader.where}: [{name}] must be a table")
    return StationConfig(
        path=path,
        data_dir=Path(station["data_dir"]),
        database_url=station["database_url"],
        scanner_retry_s=float(station["scanner_retry_s"]),
        busy_policy=station["busy_policy"],
        watchdog_s=float(station["watchdog_s"]),
        tolerance=float(station["tolerance"]) or None,
        seed=int(station["seed"]),
        serve_web=bool(station["serve_web"]),
        placements=int(station["placements"]),
        name=station["name"],
        model_path=Path(model["path"]) if model["path"] else None,
        control_socket=Path(control["socket"]),
        control_group=control["group"],
        control_mode=mode,
        control_timeout_s=float(control["timeout_s"]),
        control_workers=int(control["workers"]),
        scanner=dict(scanner),
        triggers=reader.triggers(raw.get("trigger", {})),
        web=dict(web),
    )


def check_scanner(config: StationConfig) -> Any:
    """Build (not open) the configured scanner; driver errors become ConfigError.

    Returns
    -------
    Scanner
        From :func:`drivers.base.scanner_from_config`.
    """
    from drivers.base import scanner_from_config
    from drivers.errors import DriverConfigError

    where = config.path or "config"
    if not config.scanner:
        raise ConfigError(f"{where}: [scanner] is missing (set at least driver = ...)")
    try:
        return scanner_from_config(config.scanner)
    except DriverConfigError as exc:
        raise ConfigError(f"{where}: [scanner] {exc}") from exc


class _Reader:
    """Checks tables against :data:`KEYS`, resolving paths against the file."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.where = str(path) if path else "config"
        self.base = path.parent if path else Path.cwd()

    def table(self, raw: Mapping[str, Any], name: str, label: str | None = None,
              keys: tuple[Key, ...] | None = None) -> dict[str, Any]:
        label = label or name
        given = raw.get(name, {}) if label == name else raw
        if not isinstance(given, Mapping):
            raise ConfigError(f"{self.where}: [{label}] must be a table")
        keys = keys if keys is not None else tuple(k for k in KEYS if k.table == name)
        known = {k.name: k for k in keys}
        for key in given:
            if key not in known:
                raise ConfigError(f"{self.where}: [{label}] {key}: unknown key "
                                  f"(known: {', '.join(sorted(known))})")
        out: dict[str, Any] = {}
        for key in keys:
            if key.name not in given:
                if key.default is None:
                    raise ConfigError(f"{self.where}: [{label}] {key.name}: missing ({key.doc})")
                out[key.name] = list(key.default) if isinstance(key.default, list) else key.default
                continue
            value = given[key.name]
            # bool is an int in Python; don't let `true` pass as a number.
            if (isinstance(value, bool) and key.kind is not bool) or not isinstance(value, key.kind):
                raise ConfigError(f"{self.where}: [{label}] {key.name}: expected {_kind_name(key.kind)}, "
                                  f"got {value!r}")
            if key.path and value:
                value = str((self.base / Path(value).expanduser()).resolve())
            out[key.name] = value
        return out

    def triggers(self, raw: Any) -> tuple[TriggerConfig, ...]:
        if not isinstance(raw, Mapping):
            raise ConfigError(f"{self.where}: [trigger] must hold [trigger.<name>] tables")
        found = []
        for name, table in raw.items():
            label = f"trigger.{name}"
            if not isinstance(table, Mapping):
                raise ConfigError(f"{self.where}: [{label}] must be a table")
            kind = table.get("type")
            if kind not in TRIGGER_TYPES:
                raise ConfigError(f"{self.where}: [{label}] type: {kind!r} is not one of "
                                  f"{', '.join(TRIGGER_TYPES)}")
            keys = tuple(k for k in KEYS if k.table in ("trigger", f"trigger.{kind}"))
            settings = self.table(table, name, label=label, keys=keys)
            if kind == "serial-button" and settings["mode"] not in SERIAL_MODES:
                raise ConfigError(f"{self.where}: [{label}] mode: {settings['mode']!r} is not one of "
                                  f"{', '.join(SERIAL_MODES)}")
            if settings.get("debounce_s", 0) < 0:
                raise ConfigError(f"{self.where}: [{label}] debounce_s: must not be negative")
            if kind == "drop-folder" and not settings["settle_s"] > 0:
                raise ConfigError(f"{self.where}: [{label}] settle_s: must be positive")
            settings.pop("type")
            found.append(TriggerConfig(name=str(name), type=kind, settings=settings))
        return tuple(found)


def _kind_name(kind: type | tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "true or false", list: "a list"}
    if isinstance(kind, tuple):
        return "a number" if float in kind else " or ".join(names.get(k, k.__name__) for k in kind)
    return names.get(kind, kind.__name__)
