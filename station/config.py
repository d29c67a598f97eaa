"""The station's TOML configuration.

Each table is read with the one config helper, :mod:`drivers.config`
(range-checked getters over :class:`~drivers.config.Setting` rows), by the
module that owns its keys:

* ``[station]``, ``[model]``, ``[control]``: here (:data:`TABLES`, the one
  place their defaults live);
* ``[trigger.<name>]``: its ``type`` picks a registered trigger class
  (:data:`drivers.triggers.base.TRIGGERS`), which checks the other keys;
* ``[scanner]``: goes whole to :func:`drivers.base.scanner_from_config`,
  whose driver checks its own keys (:func:`check_scanner`);
* ``[web]``: kept as a dict here, checked by :func:`station.web.security.web_settings`.

Every key, with its default and meaning, is listed by :func:`defaults_table`
(``station run --help``). A refusal is a :class:`station.errors.ConfigError`
whose one-line message names the file, the table and the key
(``station.toml: [control] workers: must be 1..256, got 0``):
:func:`table_errors` maps the helper's ``DriverConfigError`` onto it.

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
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.config import Section, Setting
from drivers.errors import DriverConfigError
from drivers.triggers.base import TRIGGERS, trigger_class, trigger_settings
from station.errors import ConfigError

if TYPE_CHECKING:
    import argparse

    from drivers.base import Scanner

logger = logging.getLogger(__name__)

DEFAULT_CONFIG_PATH = Path("/etc/scan-station/station.toml")

#: More placements than this per version is a configuration mistake.
MAX_PLACEMENTS = 6

#: The station's own tables and their keys, the one place their defaults live.
#: ``[scanner]`` keys belong to each driver (``settings_schema``), ``[trigger.<name>]``
#: keys to each trigger type (``SETTINGS``), ``[web]`` keys to :mod:`station.web.security`.
TABLES: dict[str, tuple[Setting, ...]] = {
    "station": (
        Setting("data_dir", str, "/var/lib/scan-station", "history database and blob store", path=True),
        Setting("database_url", str, "", "SQLAlchemy URL; empty means sqlite:///<data_dir>/history.sqlite3; "
                "a shop's stations share one 'postgresql+psycopg://user@host/db'"),
        Setting("name", str, "", "this station's name, recorded on every version; empty: the host name"),
        Setting("scanner_retry_s", float, 5.0, "seconds between attempts to reach a missing scanner", above=0),
        Setting("busy_policy", str, "queue", "a trigger while scanning: 'queue' (one is kept) or 'refuse'",
                choices=("queue", "refuse")),
        Setting("watchdog_s", float, 0.0, "WATCHDOG=1 interval; 0 takes WATCHDOG_USEC from systemd", minval=0),
        Setting("tolerance", float, 0.0, "change threshold in scan units; 0 lets the core derive it", minval=0),
        Setting("seed", int, 0, "seed for randomised registration steps"),
        Setting("serve_web", bool, False, "serve the bench display ([web]) from the daemon process"),
        Setting("placements", int, 1, "scans per version: after each but the last, lay the part another "
                "way and trigger again; the version uses them all (sees into crevices and what faced the table)",
                minval=1, maxval=MAX_PLACEMENTS),
    ),
    "model": (
        Setting("path", str, "", "initial computer model (mesh or STEP); empty: reconstructed from scan 1",
                path=True),
    ),
    "control": (
        Setting("socket", str, "/run/scan-station/control.sock", "Unix control socket", path=True),
        Setting("group", str, "", "group owning the socket (empty: the daemon's group)"),
        Setting("mode", str, "0660", "socket permissions, octal"),
        Setting("timeout_s", float, 10.0, "a connection that has not sent its request by then is closed",
                minval=0.05, maxval=3600),
        Setting("workers", int, 16, "connections served at once; more are answered 'busy'", minval=1, maxval=256),
    ),
}
#: Every key of the station's own tables.
KEYS: tuple[Setting, ...] = tuple(s for keys in TABLES.values() for s in keys)
#: The top-level tables a config may have.
TOP_TABLES = ("station", "scanner", "model", "control", "trigger", "web")


@contextmanager
def table_errors(where: object, table: str) -> Iterator[None]:
    """A :class:`DriverConfigError` from reading ``[table]`` becomes a ConfigError naming file and table.

    ``station.toml: [scanner] views: must be 1..6400, got 0``: the drivers'
    :mod:`drivers.config` names the key, this adds where it was written.
    """
    try:
        yield
    except DriverConfigError as exc:
        raise ConfigError(f"{where}: [{table}] {exc}") from exc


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


def defaults_table() -> str:
    """The documented keys as a Markdown table (for ``--help`` and docs)."""
    from station.web.security import WEB_SETTINGS

    rows = ["| table | key | default | meaning |", "|---|---|---|---|"]
    sections: list[tuple[str, tuple[Setting, ...]]] = [*TABLES.items(), ("web", WEB_SETTINGS)]
    rows += _rows(sections[:-1])
    rows.append("| [trigger.<name>] | type |  | required: " + " | ".join(TRIGGERS.targets) + " |")
    rows += _rows((f'trigger.<name> (type = "{kind}")', trigger_class(kind).SETTINGS) for kind in TRIGGERS.targets)
    rows += _rows(sections[-1:])
    return "\n".join(rows)


def _rows(sections: Iterable[tuple[str, tuple[Setting, ...]]]) -> list[str]:
    rows = []
    for table, keys in sections:
        for key in keys:
            default = "" if key.required or key.default is None else repr(key.default)
            doc = f"required: {key.doc}" if key.required else key.doc
            rows.append(f"| [{table}] | {key.name} | {default} | {doc} |")
    return rows


def resolve_config_path(path: str | Path | None) -> Path:
    """``--config`` if given, else :data:`DEFAULT_CONFIG_PATH`."""
    return Path(path) if path else DEFAULT_CONFIG_PATH


def config_from_args(args: argparse.Namespace) -> StationConfig:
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
    where = str(path) if path else "config"
    base_dir = path.parent if path else Path.cwd()
    for table in raw:
        if table not in TOP_TABLES:
            raise ConfigError(f"{where}: unknown table [{table}]")
    for name in ("station", "model", "control", "scanner", "web"):
        if not isinstance(raw.get(name, {}), Mapping):
            raise ConfigError(f"{where}: [{name}] must be a table")
    station, model, control = (_read_table(raw.get(name, {}), name, where, base_dir)
                               for name in ("station", "model", "control"))
    with table_errors(where, "control"):
        mode = _octal_mode(control["mode"])
    return StationConfig(
        path=path,
        data_dir=Path(station["data_dir"]),
        database_url=station["database_url"],
        scanner_retry_s=station["scanner_retry_s"],
        busy_policy=station["busy_policy"],
        watchdog_s=station["watchdog_s"],
        tolerance=station["tolerance"] or None,
        seed=station["seed"],
        serve_web=station["serve_web"],
        placements=station["placements"],
        name=station["name"],
        model_path=Path(model["path"]) if model["path"] else None,
        control_socket=Path(control["socket"]),
        control_group=control["group"],
        control_mode=mode,
        control_timeout_s=control["timeout_s"],
        control_workers=control["workers"],
        scanner=dict(raw.get("scanner", {})),
        triggers=_read_triggers(raw.get("trigger", {}), where, base_dir),
        web=dict(raw.get("web", {})),
    )


def _read_table(table: Mapping[str, Any], name: str, where: str, base_dir: Path) -> dict[str, Any]:
    """One of the station's own tables (:data:`TABLES`), checked and defaulted."""
    with table_errors(where, name):
        return Section(table, base_dir=base_dir).read(TABLES[name])


def _octal_mode(text: str) -> int:
    try:
        mode = int(text, 8)
    except ValueError:
        raise DriverConfigError("mode", f"{text!r} is not an octal mode") from None
    if not 0 <= mode <= 0o777:
        raise DriverConfigError("mode", f"{text!r} is out of range (0000..0777)")
    return mode


def _read_triggers(raw: object, where: str, base_dir: Path) -> tuple[TriggerConfig, ...]:
    """Every ``[trigger.<name>]`` table, each checked by its trigger type (:mod:`drivers.triggers`)."""
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{where}: [trigger] must hold [trigger.<name>] tables")
    found = []
    for name, table in raw.items():
        label = f"trigger.{name}"
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: [{label}] must be a table")
        with table_errors(where, label):
            kind = Section(table).getchoice("type", TRIGGERS.targets, doc=" | ".join(TRIGGERS.targets))
            rest = {key: value for key, value in table.items() if key != "type"}
            settings = trigger_settings(kind, rest, base_dir)
        found.append(TriggerConfig(name=str(name), type=kind, settings=settings))
    return tuple(found)


def check_scanner(config: StationConfig) -> Scanner:
    """Build (not open) the configured scanner; driver errors become ConfigError.

    Returns
    -------
    Scanner
        From :func:`drivers.base.scanner_from_config`.
    """
    from drivers.base import scanner_from_config

    where = config.path or "config"
    if not config.scanner:
        raise ConfigError(f"{where}: [scanner] is missing (set at least driver = ...)")
    with table_errors(where, "scanner"):
        return scanner_from_config(config.scanner)
