"""The version history: a database of parts and versions plus a blob store of their files.

A :class:`History` is opened on a database URL, a data dir and the
station's name. On SQLite (one station) the files live in
``<data_dir>/blobs``; on PostgreSQL (a shop: several stations, one
database, nothing else shared) they live in the database's ``blobs`` and
``blob_chunks`` tables (:mod:`station.history.dbblobs`) and the data dir
only caches them.

Each part has its own tree and ``head``; every version records its part
and the station that scanned it; each station has a current part (the one
its next scan belongs to, :meth:`History.use_part`).

Commit order (what makes a SIGKILL at any instant harmless):

1. every file is stored: into the blob store (temp name, fsync, rename),
   or on PostgreSQL into ``blobs``/``blob_chunks`` in a transaction of its own;
2. one transaction inserts the version and its file rows and moves the
   part's ``head`` by compare-and-set: ``UPDATE refs SET version_id = new
   WHERE part_id = P AND name = 'head' AND version_id = parent``. If head
   moved meanwhile (another station, a check-out) no row matches: the
   version is still committed, as a branch beside head, and the caller is
   told (:class:`Committed`).

A crash before 2 commits leaves orphan blobs, removed by
:meth:`History.recover` at a later start-up; it never leaves a row
naming a missing blob.
"""

from __future__ import annotations

import logging
import re
import socket
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, cast

import numpy as np
from sqlalchemy import CursorResult, and_, func, inspect, select, update
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from station.errors import HistoryError, UnknownVersionError
from station.history import recovery
from station.history.blobs import BlobStore
from station.history.dbblobs import DatabaseBlobs
from station.history.models import PartRow, RefRow, StationRow, VersionFileRow, VersionRow
from station.history.records import (
    VERSION_COLUMNS,
    Committed,
    NewVersion,
    Part,
    RecoveryReport,
    UnknownPartError,
    Version,
    VersionFile,
    finite_float,
    identity_dict,
    plain,
    utc,
)
from station.history.schema import SchemaTooNewError, make_engine, migrate_engine
from station.history.schema import safe_url as _safe

logger = logging.getLogger(__name__)

HEAD = "head"
DEFAULT_PART = "default"
_PART_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

__all__ = ["Committed", "History", "NewVersion", "Part", "RecoveryReport", "UnknownPartError", "Version",
           "VersionFile"]


class History:
    """The version trees of a station, or of a shop of stations sharing one database.

    Parameters
    ----------
    url : str
        SQLAlchemy URL (``sqlite:////var/lib/scan-station/history.sqlite3`` or
        ``postgresql+psycopg://user@host/db``).
    data_dir : Path
        Blobs (SQLite) or the blob cache (PostgreSQL) live in ``data_dir / "blobs"``.
    station : str, optional
        This station's name, recorded on its versions (default: the host name).
    """

    def __init__(self, url: str, data_dir: str | Path, *, station: str | None = None) -> None:
        self.url = url
        self.data_dir = Path(data_dir)
        self.station = station or socket.gethostname()
        self.blobs = BlobStore(self.data_dir / "blobs")
        try:
            self.engine = make_engine(url)
        except (SQLAlchemyError, ImportError, ValueError) as exc:
            raise HistoryError(f"{_safe(url)}: cannot use this database URL: {exc}") from None
        try:
            migrate_engine(self.engine, url)
        except SchemaTooNewError:
            self.engine.dispose()
            raise
        except Exception as exc:
            self.engine.dispose()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise HistoryError(f"{_safe(url)}: cannot open the history database: {first}") from exc
        self.shared = self.engine.dialect.name != "sqlite"
        self.db_blobs = DatabaseBlobs(self.engine, self.blobs) if self.shared else None
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._part_names: dict[int, str] = {}

    @classmethod
    def from_config(cls, config: Any) -> History:
        """Open the history a :class:`station.config.StationConfig` names."""
        return cls(config.db_url, config.data_dir, station=config.station_name)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> History:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- parts --------------------------------------------------------------

    def parts(self) -> list[Part]:
        """Every part, by name, with its head and number of versions."""
        with self._sessions() as session:
            counts = dict(session.execute(
                select(VersionRow.part_id, func.count()).group_by(VersionRow.part_id)).all())
            heads = dict(session.execute(
                select(RefRow.part_id, RefRow.version_id).where(RefRow.name == HEAD)).all())
            rows = session.scalars(select(PartRow).order_by(PartRow.name)).all()
            return [self._part(row, heads.get(row.id), counts.get(row.id, 0)) for row in rows]

    def part(self, name: str | None = None) -> Part:
        """One part (default: this station's current part)."""
        with self._sessions() as session:
            row = self._part_row(session, name)
            head = session.scalar(select(RefRow.version_id).where(RefRow.part_id == row.id,
                                                                    RefRow.name == HEAD))
            count = session.scalar(select(func.count()).where(VersionRow.part_id == row.id)) or 0
            return self._part(row, head, count)

    def current_part_name(self) -> str:
        """The part this station's next scan belongs to (``default`` until one is chosen)."""
        with self._sessions() as session:
            return self._current_part_name(session)

    def _current_part_name(self, session: Session) -> str:
        name = session.scalar(select(PartRow.name).join(StationRow, StationRow.part_id == PartRow.id)
                              .where(StationRow.name == self.station))
        return name or DEFAULT_PART

    def use_part(self, name: str) -> Part:
        """Make ``name`` this station's current part."""
        with self._sessions.begin() as session:
            row = self._part_row(session, name)
            station = session.get(StationRow, self.station)
            if station is None:
                session.add(StationRow(name=self.station, part_id=row.id))
            else:
                station.part_id = row.id
        logger.info("station %s: current part is %s", self.station, name)
        return self.part(name)

    def new_part(self, name: str, model: str | Path | None = None) -> Part:
        """Create a part, optionally with its starting model (mesh or STEP file)."""
        if not _PART_NAME.match(name):
            raise HistoryError(f"{name!r} is not a part name (letters, digits, . _ -; up to 128)")
        sha, suffix = None, ""
        if model is not None:
            sha, _ = self.put_file(model)
            suffix = Path(model).suffix.lower()
        try:
            with self._sessions.begin() as session:
                row = PartRow(name=name, created=datetime.now(UTC), station=self.station,
                              model_sha256=sha, model_suffix=suffix)
                session.add(row)
                session.flush()
                session.add(RefRow(part_id=row.id, name=HEAD, version_id=None))
        except IntegrityError:
            raise HistoryError(f"part {name} exists already") from None
        logger.info("part %s created%s", name, f" with model {Path(model).name}" if model else "")
        return self.part(name)

    def stations(self) -> list[str]:
        """Every station name that committed a version or chose a part."""
        with self._sessions() as session:
            names = set(session.scalars(select(VersionRow.station).distinct()))
            names |= set(session.scalars(select(StationRow.name)))
        return sorted(n for n in names if n)

    # -- reading ----------------------------------------------------------

    def versions(self, part: str | None = None, *, station: str | None = None) -> list[Version]:
        """Versions oldest first: every part's, or one part's (and/or one station's)."""
        with self._sessions() as session:
            query = self._filtered(session, part, station).order_by(VersionRow.id)
            return [self._version(row) for row in session.scalars(query).all()]

    def page(self, part: str | None = None, *, station: str | None = None, limit: int = 50,
             before: int | None = None) -> tuple[list[Version], int]:
        """Newest first, at most ``limit`` versions with ids below ``before``; and the total count."""
        with self._sessions() as session:
            query = self._filtered(session, part, station)
            total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
            if before is not None:
                query = query.where(VersionRow.id < before)
            rows = session.scalars(query.order_by(VersionRow.id.desc()).limit(limit)).all()
            return [self._version(row) for row in rows], total

    def parent_links(self, part: str | None = None) -> list[tuple[int, int | None]]:
        """``(id, parent id)`` of every version of a part (default: the current part), oldest first."""
        with self._sessions() as session:
            part_id = self._part_row(session, part).id
            return [(vid, parent) for vid, parent in session.execute(
                select(VersionRow.id, VersionRow.parent_id).where(VersionRow.part_id == part_id)
                .order_by(VersionRow.id)).all()]

    def children(self, version_id: int) -> list[int]:
        with self._sessions() as session:
            return list(session.scalars(select(VersionRow.id).where(VersionRow.parent_id == version_id)
                                        .order_by(VersionRow.id)))

    def head_id(self, part: str | None = None) -> int | None:
        """The head of a part (default: this station's current part)."""
        with self._sessions() as session:
            row = self._part_row(session, part)
            return session.scalar(select(RefRow.version_id).where(RefRow.part_id == row.id,
                                                                  RefRow.name == HEAD))

    def head(self, part: str | None = None) -> Version | None:
        head = self.head_id(part)
        return None if head is None else self.get(head)

    def resolve(self, ref: int | str, part: str | None = None) -> int:
        """A version id from ``3``, ``"3"``, ``"v3"`` or ``"head"`` (of ``part``)."""
        if isinstance(ref, str):
            text_ref = ref.strip().lower()
            if text_ref == HEAD:
                head = self.head_id(part)
                if head is None:
                    raise UnknownVersionError(f"part {part or self.current_part_name()} has no versions: "
                                              "there is no head")
                return head
            text_ref = text_ref.removeprefix("v")
            if not text_ref.isdigit():
                raise UnknownVersionError(f"{ref!r} is not a version id (use a number, v3 or head)")
            ref = int(text_ref)
        return int(ref)

    def get(self, ref: int | str, part: str | None = None) -> Version:
        version_id = self.resolve(ref, part)
        with self._sessions() as session:
            row = session.get(VersionRow, version_id)
            if row is None:
                raise UnknownVersionError(f"no version {version_id} in the history")
            return self._version(row)

    # -- writing ----------------------------------------------------------

    def commit(self, new: NewVersion, *, move_head: bool = True) -> Version:
        """:meth:`commit_version`, returning only the version."""
        return self.commit_version(new, move_head=move_head).version

    def commit_version(self, new: NewVersion, *, move_head: bool = True) -> Committed:
        """Store the files, then insert the version and compare-and-set head in one transaction."""
        stored = {}
        for role, path in new.files.items():
            sha, size = self.put_file(path)
            stored[role] = (sha, Path(path).suffix.lower(), size)
        with self._sessions.begin() as session:
            part = self._part_row(session, new.part)
            if new.parent is not None:
                parent = session.get(VersionRow, new.parent)
                if parent is None:
                    raise UnknownVersionError(f"parent version {new.parent} does not exist")
                if parent.part_id != part.id:
                    raise HistoryError(f"parent version {new.parent} belongs to another part than "
                                       f"{part.name}")
            row = self._new_row(new, part.id, stored)
            session.add(row)
            session.flush()
            moved = move_head and self._move_head(session, part.id, row.id, expected=new.parent)
            head = session.scalar(select(RefRow.version_id).where(RefRow.part_id == part.id,
                                                                  RefRow.name == HEAD))
            version = self._version(row)
        committed = Committed(version, moved, head)
        if move_head and not moved:
            logger.warning("%s", committed.branch_note)
        logger.info("committed version %d (part %s, parent %s)", version.id, version.part, version.parent)
        return committed

    def update_summary(self, version_id: int, values: dict[str, Any]) -> None:
        """Merge ``values`` into a committed version's ``summary`` (what is known only after its
        commit: the commit's own duration, the cycle's peak memory). Files, tree and head are untouched."""
        with self._sessions.begin() as session:
            row = session.get(VersionRow, version_id)
            if row is None:
                raise UnknownVersionError(f"no version {version_id}")
            row.summary = {**(row.summary or {}), **plain(dict(values))}

    def checkout(self, ref: int | str, part: str | None = None) -> Version:
        """Move its part's head to a version; the next scan's parent is it (a branch if not a leaf)."""
        version = self.get(ref, part)
        with self._sessions.begin() as session:
            part_id = session.scalar(select(VersionRow.part_id).where(VersionRow.id == version.id))
            session.execute(update(RefRow).where(RefRow.part_id == part_id, RefRow.name == HEAD)
                            .values(version_id=version.id))
        logger.info("head of part %s moved to version %d", version.part, version.id)
        return version

    # -- recovery ---------------------------------------------------------

    def integrity_check(self) -> str:
        """``"ok"`` or the first complaints (SQLite's own check; on PostgreSQL, the file rows)."""
        return recovery.integrity_check(self)

    def recover(self, *, remove_orphans: bool = True, deep: bool | None = None) -> RecoveryReport:
        """The start-up check (:func:`station.history.recovery.recover`)."""
        return recovery.recover(self, remove_orphans=remove_orphans, deep=deep)

    def schema_tables(self) -> set[str]:
        return set(inspect(self.engine).get_table_names())

    # -- helpers ----------------------------------------------------------

    def put_file(self, path: str | Path) -> tuple[str, int]:
        if self.db_blobs is not None:
            return self.db_blobs.put_file(path)
        return self.blobs.put_file(path)

    def _file(self, role: str, sha256: str, suffix: str, size_bytes: int) -> VersionFile:
        cache = self.blobs.path_for(sha256, suffix)
        fetch = None
        if self.db_blobs is not None:
            db_blobs = self.db_blobs

            def fetch() -> Path:
                return db_blobs.fetch(sha256, suffix)
        return VersionFile(role, sha256, suffix, size_bytes, cache, fetch)

    def all_files(self) -> list[tuple[int, VersionFile]]:
        """Every file row and part model, as ``(version id or 0, file)``."""
        with self._sessions() as session:
            rows = session.execute(select(VersionFileRow.version_id, VersionFileRow.role, VersionFileRow.sha256,
                                          VersionFileRow.suffix, VersionFileRow.size_bytes)).all()
            models = session.execute(select(PartRow.name, PartRow.model_sha256, PartRow.model_suffix)
                                     .where(PartRow.model_sha256.is_not(None))).all()
        out = [(vid, self._file(role, sha, suffix, size)) for vid, role, sha, suffix, size in rows]
        # sha is never None here (the query's filter); the test restates that for the checker.
        out += [(0, self._file(f"{name} model", sha, suffix, 0)) for name, sha, suffix in models
                if sha is not None]
        return out

    def _part_row(self, session: Session, name: str | None) -> PartRow:
        name = name or self._current_part_name(session)
        row = session.scalar(select(PartRow).where(PartRow.name == name))
        if row is None:
            raise UnknownPartError(name)
        return row

    def _part(self, row: PartRow, head: int | None, count: int) -> Part:
        model = None if row.model_sha256 is None else self._file("model", row.model_sha256,
                                                                 row.model_suffix, 0)
        return Part(row.id, row.name, utc(row.created), row.station, head, count, model)

    def _filtered(self, session: Session, part: str | None, station: str | None) -> Any:
        query = select(VersionRow)
        if part is not None:
            query = query.where(VersionRow.part_id == self._part_row(session, part).id)
        if station is not None:
            query = query.where(VersionRow.station == station)
        return query

    @staticmethod
    def _move_head(session: Session, part_id: int, new_id: int, *, expected: int | None) -> bool:
        """Compare-and-set: head becomes ``new_id`` only if it still is ``expected``."""
        current = RefRow.version_id.is_(None) if expected is None else RefRow.version_id == expected
        # An UPDATE's result is a CursorResult (rowcount); Session.execute is typed as plain Result.
        result = cast(CursorResult[Any], session.execute(
            update(RefRow).where(and_(RefRow.part_id == part_id, RefRow.name == HEAD, current))
            .values(version_id=new_id)))
        return result.rowcount == 1

    def _new_row(self, new: NewVersion, part_id: int, stored: dict[str, tuple[str, str, int]]) -> VersionRow:
        identity = identity_dict(new.identity)
        transform = (None if new.transform is None
                     else np.asarray(new.transform, dtype=float).reshape(4, 4).tolist())
        return VersionRow(
            part_id=part_id, station=self.station,
            parent_id=new.parent, created=datetime.now(UTC), trigger=new.trigger,
            trigger_detail=plain(dict(new.trigger_detail)),
            device_driver=identity.get("driver", ""), device_model=identity.get("model", ""),
            device_serial=identity.get("serial", ""), device_firmware=identity.get("firmware", ""),
            device_profile=identity.get("profile", ""),
            device_calibration_hash=identity.get("calibration_hash", ""),
            scan_units=new.units, scan_points=int(new.points), transform=transform,
            rmse=finite_float(new.rmse), fitness=finite_float(new.fitness), ambiguous=bool(new.ambiguous),
            level_of_detection=finite_float(new.level_of_detection), regions=plain(list(new.regions)),
            model_format=new.model_format, summary=plain(dict(new.summary)),
            files=[VersionFileRow(role=role, sha256=sha, suffix=suffix, size_bytes=size)
                   for role, (sha, suffix, size) in sorted(stored.items())],
        )

    def _part_name(self, part_id: int) -> str:
        if part_id not in self._part_names:
            with self._sessions() as session:
                self._part_names = dict(session.execute(select(PartRow.id, PartRow.name)).all())
        return self._part_names.get(part_id, "?")

    def _version(self, row: VersionRow) -> Version:
        files = {f.role: self._file(f.role, f.sha256, f.suffix, f.size_bytes) for f in row.files}
        return Version.from_columns({name: getattr(row, name) for name in VERSION_COLUMNS}, files,
                                    self._part_name(row.part_id))
