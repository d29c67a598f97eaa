"""The version history: a database of versions plus a blob store of their files.

A :class:`History` is opened on a database URL and a data dir. The daemon
is the only writer (:meth:`History.commit`, :meth:`History.recover`); the
CLI's read commands and ``checkout`` open the same database alongside it,
which SQLite allows thanks to WAL mode and a busy timeout.

Commit order (what makes a SIGKILL at any instant harmless):

1. every file is copied into the blob store: temp name, fsync, rename;
2. one transaction inserts the version, its file rows and moves ``head``.

A crash before 2 commits leaves orphan blobs, removed by
:meth:`History.recover` at the next start-up; it never leaves a row
naming a missing blob.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import create_engine, event, inspect, select, text
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.orm import Session, sessionmaker

from station.errors import HistoryError, UnknownVersionError
from station.history.blobs import BlobStore
from station.history.models import RefRow, VersionFileRow, VersionRow

logger = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
BUSY_TIMEOUT_MS = 10_000
HEAD = "head"


@dataclass(frozen=True)
class VersionFile:
    """One stored file of a version; ``path`` is its blob."""

    role: str
    sha256: str
    suffix: str
    size_bytes: int
    path: Path


@dataclass(frozen=True)
class Version:
    """A committed version, as read back from the history.

    ``transform`` is the ``(4, 4)`` scan-to-parent-model transform as nested
    lists (``None`` for version 1 without an initial model); ``regions`` are
    the change regions with the fields of ``changes.json``.
    """

    id: int
    parent: int | None
    created: datetime
    trigger: str
    trigger_detail: Mapping[str, Any]
    device: Mapping[str, str]
    units: str
    points: int
    transform: list[list[float]] | None
    rmse: float | None
    fitness: float | None
    ambiguous: bool
    level_of_detection: float | None
    regions: list[dict[str, Any]]
    model_format: str
    summary: Mapping[str, Any]
    files: Mapping[str, VersionFile]

    def file(self, role: str) -> Path:
        """The blob path of a file role (``scan``, ``model``, ``deviation``...)."""
        try:
            return self.files[role].path
        except KeyError:
            raise HistoryError(f"version {self.id} has no {role} file "
                               f"(it has: {', '.join(sorted(self.files)) or 'none'})") from None

    def to_dict(self) -> dict[str, Any]:
        """The JSON form printed by ``history --json`` and ``show --json``."""
        return {
            "id": self.id, "parent": self.parent, "created": self.created.isoformat(),
            "trigger": self.trigger, "trigger_detail": dict(self.trigger_detail),
            "device": dict(self.device), "units": self.units, "points": self.points,
            "registration": {"transform": self.transform, "rmse": self.rmse,
                             "fitness": self.fitness, "ambiguous": self.ambiguous},
            "rmse": self.rmse, "fitness": self.fitness,
            "level_of_detection": self.level_of_detection,
            "regions": self.regions, "model_format": self.model_format,
            "summary": dict(self.summary),
            "files": {role: {"sha256": f.sha256, "path": str(f.path), "size_bytes": f.size_bytes}
                      for role, f in sorted(self.files.items())},
        }


@dataclass
class NewVersion:
    """What the pipeline hands to :meth:`History.commit`.

    ``files`` maps a role to a finished file anywhere on disk (the pipeline's
    work dir); the history copies it into the blob store. ``identity`` is a
    :class:`drivers.base.DeviceIdentity` or a dict of its fields.
    """

    parent: int | None
    trigger: str
    files: Mapping[str, Path]
    identity: Any = None
    trigger_detail: Mapping[str, Any] = field(default_factory=dict)
    units: str = "mm"
    points: int = 0
    transform: Any = None
    rmse: float | None = None
    fitness: float | None = None
    ambiguous: bool = False
    level_of_detection: float | None = None
    regions: list[dict[str, Any]] = field(default_factory=list)
    model_format: str = ""
    summary: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RecoveryReport:
    """What the start-up check found (and removed)."""

    integrity: str
    versions: int
    missing: list[str]
    corrupt: list[str]
    orphans_removed: list[Path]

    @property
    def ok(self) -> bool:
        return self.integrity == "ok" and not self.missing and not self.corrupt


def make_engine(url: str) -> Engine:
    """An engine with WAL, busy timeout and foreign keys on SQLite."""
    if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url)
    if engine.dialect.name == "sqlite":
        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
            cursor = dbapi_connection.cursor()
            cursor.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
            cursor.execute("PRAGMA journal_mode = WAL")
            # FULL: a committed version survives power loss, not only a crash.
            cursor.execute("PRAGMA synchronous = FULL")
            cursor.execute("PRAGMA foreign_keys = ON")
            cursor.close()
    return engine


def migrate(connection: Connection) -> None:
    """Bring the schema to the latest Alembic revision (idempotent)."""
    from alembic import command
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["connection"] = connection
    command.upgrade(config, "head")


class History:
    """The version tree of one station.

    Parameters
    ----------
    url : str
        SQLAlchemy database URL (``sqlite:////var/lib/scan-station/history.sqlite3``).
    data_dir : Path
        Blobs live in ``data_dir / "blobs"``.
    """

    def __init__(self, url: str, data_dir: str | Path) -> None:
        self.url = url
        self.data_dir = Path(data_dir)
        self.blobs = BlobStore(self.data_dir / "blobs")
        self.engine = make_engine(url)
        try:
            with self.engine.begin() as conn:
                migrate(conn)
        except Exception as exc:
            self.engine.dispose()
            raise HistoryError(f"{url}: cannot open the history database: {exc}") from exc
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @classmethod
    def from_config(cls, config: Any) -> History:
        """Open the history a :class:`station.config.StationConfig` names."""
        return cls(config.db_url, config.data_dir)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> History:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ----------------------------------------------------------

    def versions(self) -> list[Version]:
        """Every version, oldest first."""
        with self._sessions() as session:
            rows = session.scalars(select(VersionRow).order_by(VersionRow.id)).all()
            return [self._version(row) for row in rows]

    def head_id(self) -> int | None:
        with self._sessions() as session:
            ref = session.get(RefRow, HEAD)
            return None if ref is None else ref.version_id

    def head(self) -> Version | None:
        head = self.head_id()
        return None if head is None else self.get(head)

    def resolve(self, ref: int | str) -> int:
        """A version id from ``3``, ``"3"``, ``"v3"`` or ``"head"``."""
        if isinstance(ref, str):
            text_ref = ref.strip().lower()
            if text_ref == HEAD:
                head = self.head_id()
                if head is None:
                    raise UnknownVersionError("the history is empty: there is no head")
                return head
            text_ref = text_ref.removeprefix("v")
            if not text_ref.isdigit():
                raise UnknownVersionError(f"{ref!r} is not a version id (use a number, v3 or head)")
            ref = int(text_ref)
        return int(ref)

    def get(self, ref: int | str) -> Version:
        version_id = self.resolve(ref)
        with self._sessions() as session:
            row = session.get(VersionRow, version_id)
            if row is None:
                raise UnknownVersionError(f"no version {version_id} in {self.url}")
            return self._version(row)

    # -- writing ----------------------------------------------------------

    def commit(self, new: NewVersion, *, move_head: bool = True) -> Version:
        """Store the files, then insert the version (and move head) in one transaction."""
        stored = {}
        for role, path in new.files.items():
            sha, size = self.blobs.put_file(path)
            stored[role] = (sha, Path(path).suffix.lower(), size)
        identity = _identity_dict(new.identity)
        transform = None if new.transform is None else np.asarray(new.transform, dtype=float).reshape(4, 4).tolist()
        row = VersionRow(
            parent_id=new.parent, created=datetime.now(UTC), trigger=new.trigger,
            trigger_detail=_plain(dict(new.trigger_detail)),
            device_driver=identity.get("driver", ""), device_model=identity.get("model", ""),
            device_serial=identity.get("serial", ""), device_firmware=identity.get("firmware", ""),
            device_profile=identity.get("profile", ""),
            device_calibration_hash=identity.get("calibration_hash", ""),
            scan_units=new.units, scan_points=int(new.points), transform=transform,
            rmse=_float(new.rmse), fitness=_float(new.fitness), ambiguous=bool(new.ambiguous),
            level_of_detection=_float(new.level_of_detection), regions=_plain(list(new.regions)),
            model_format=new.model_format, summary=_plain(dict(new.summary)),
            files=[VersionFileRow(role=role, sha256=sha, suffix=suffix, size_bytes=size)
                   for role, (sha, suffix, size) in sorted(stored.items())],
        )
        with self._sessions.begin() as session:
            if new.parent is not None and session.get(VersionRow, new.parent) is None:
                raise UnknownVersionError(f"parent version {new.parent} does not exist")
            session.add(row)
            session.flush()
            if move_head:
                self._set_head(session, row.id)
            version = self._version(row)
        logger.info("committed version %d (parent %s)", version.id, version.parent)
        return version

    def checkout(self, ref: int | str) -> Version:
        """Move head to a version; the next scan's parent is it (a branch if not a leaf)."""
        version = self.get(ref)
        with self._sessions.begin() as session:
            self._set_head(session, version.id)
        logger.info("head moved to version %d", version.id)
        return version

    # -- recovery ---------------------------------------------------------

    def integrity_check(self) -> str:
        """``"ok"`` or SQLite's first complaint (``"not applicable"`` off SQLite)."""
        if self.engine.dialect.name != "sqlite":
            return "not applicable"
        with self.engine.connect() as conn:
            rows = conn.execute(text("PRAGMA integrity_check")).scalars().all()
        return "ok" if rows == ["ok"] else "; ".join(str(r) for r in rows[:5])

    def recover(self, *, remove_orphans: bool = True) -> RecoveryReport:
        """The start-up check: DB integrity, every named blob present and matching.

        With ``remove_orphans`` (the daemon, before it writes anything),
        blobs no row names are deleted: they are an interrupted commit.
        """
        integrity = self.integrity_check()
        missing, corrupt, referenced = [], [], []
        versions = self.versions()
        for version in versions:
            for f in version.files.values():
                referenced.append(f.path)
                problem = self.blobs.verify(f.sha256, f.suffix)
                if problem is None:
                    continue
                (missing if problem.endswith("missing") else corrupt).append(
                    f"version {version.id} {f.role}: {problem}")
        removed = self.blobs.remove_orphans(referenced) if remove_orphans else []
        report = RecoveryReport(integrity, len(versions), missing, corrupt, removed)
        if not report.ok:
            logger.error("history check failed: integrity %s, %d missing, %d corrupt blobs",
                         integrity, len(missing), len(corrupt))
        return report

    def schema_tables(self) -> set[str]:
        return set(inspect(self.engine).get_table_names())

    # -- helpers ----------------------------------------------------------

    @staticmethod
    def _set_head(session: Session, version_id: int) -> None:
        ref = session.get(RefRow, HEAD)
        if ref is None:
            session.add(RefRow(name=HEAD, version_id=version_id))
        else:
            ref.version_id = version_id

    def _version(self, row: VersionRow) -> Version:
        created = row.created if row.created.tzinfo else row.created.replace(tzinfo=UTC)
        transform = None if row.transform is None else [list(r) for r in row.transform]
        return Version(
            id=row.id, parent=row.parent_id, created=created, trigger=row.trigger,
            trigger_detail=row.trigger_detail or {},
            device={"driver": row.device_driver, "model": row.device_model, "serial": row.device_serial,
                    "firmware": row.device_firmware, "profile": row.device_profile,
                    "calibration_hash": row.device_calibration_hash},
            units=row.scan_units, points=row.scan_points, transform=transform, rmse=row.rmse,
            fitness=row.fitness, ambiguous=row.ambiguous, level_of_detection=row.level_of_detection,
            regions=list(row.regions or []), model_format=row.model_format, summary=row.summary or {},
            files={f.role: VersionFile(f.role, f.sha256, f.suffix, f.size_bytes,
                                       self.blobs.path_for(f.sha256, f.suffix)) for f in row.files},
        )


def _identity_dict(identity: Any) -> dict[str, str]:
    if identity is None:
        return {}
    if is_dataclass(identity) and not isinstance(identity, type):
        identity = asdict(identity)
    return {str(k): str(v) for k, v in dict(identity).items()}


def _float(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None


def _plain(value: Any) -> Any:
    """JSON-safe copy (numpy values become Python numbers; NaN becomes None)."""
    from station.output import to_jsonable

    return to_jsonable(value)
