"""The versions of a part read straight through the database's own driver, for ``station history``.

``station history`` is a new process each time. Importing SQLAlchemy and
mapping the models costs it about 0.7 CPU-s, the query and the JSON a few
milliseconds for 100 versions. This module reads the same rows with the
engine's driver alone (``sqlite3`` from the standard library, or psycopg)
into the same records (:meth:`Version.from_columns` reads a row for both
paths), so the listing is the same whichever read it:
``tests/test_history_listing.py`` compares them byte for byte on SQLite and
PostgreSQL, and holds the column names here to the models' tables.

It only reads, and only what it can read plainly: :func:`open_listing`
gives None for a URL with options or another driver, a database that is
missing, empty or not at this code's schema revision, or a connection that
fails; the caller then opens :class:`station.history.History`, which
migrates, refuses or reports the problem in its usual words.

The rows are read in one snapshot (a read transaction; REPEATABLE READ on
PostgreSQL), in pages of :data:`PAGE_ROWS` versions by the ``(part_id, id)``
index, each page's files by the ``version_id`` index.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

from station.history.blobs import BlobStore
from station.history.records import (
    FILE_COLUMNS,
    VERSION_COLUMNS,
    UnknownPartError,
    Version,
    VersionFile,
)
from station.history.revision import BUSY_TIMEOUT_MS, HEAD_REVISION

logger = logging.getLogger(__name__)

#: Versions read per query.
PAGE_ROWS = 500
DEFAULT_PART = "default"
HEAD = "head"
#: Columns SQLite returns as JSON text and booleans as integers (PostgreSQL's driver converts them).
_JSON_COLUMNS = ("trigger_detail", "transform", "regions", "summary")
_SQLITE = "sqlite:///"
_POSTGRES = "postgresql+psycopg://"


class Listing:
    """An open read-only snapshot of the history database (:func:`open_listing` makes one).

    Parameters
    ----------
    connection : DB-API connection
        sqlite3 or psycopg, in a read transaction.
    engine : str
        ``"sqlite"`` or ``"postgresql"``.
    blobs : BlobStore
        Where the files live (SQLite) or are cached (PostgreSQL).
    station : str
        This station's name (its current part is the default part).
    url : str
        The database's URL: on PostgreSQL a version's files are fetched from
        it, through a :class:`History` opened the first time one is read.
    """

    def __init__(self, connection: Any, engine: str, blobs: BlobStore, station: str, url: str) -> None:
        self.connection = connection
        self.engine = engine
        self.blobs = blobs
        self.station = station
        self.url = url
        self._mark = "?" if engine == "sqlite" else "%s"
        self._history: Any = None

    def __enter__(self) -> Listing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            self.connection.rollback()  # a reader: nothing to commit
        finally:
            self.connection.close()
            if self._history is not None:
                self._history.close()

    def _rows(self, sql: str, params: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        cursor = self.connection.cursor()
        try:
            cursor.execute(sql.replace("?", self._mark), params)
            return list(cursor.fetchall())
        finally:
            cursor.close()

    def current_part_name(self) -> str:
        """The part this station's next scan belongs to (``default`` until one is chosen)."""
        rows = self._rows("SELECT p.name FROM parts p JOIN stations s ON s.part_id = p.id WHERE s.name = ?",
                          (self.station,))
        return rows[0][0] if rows else DEFAULT_PART

    def heads(self) -> dict[str, int | None]:
        """Every part's head, by part name."""
        return {name: head for _, name, head in self._parts()}

    def _parts(self) -> list[tuple[int, str, int | None]]:
        return self._rows("SELECT p.id, p.name, r.version_id FROM parts p "
                          "LEFT JOIN refs r ON r.part_id = p.id AND r.name = ?", (HEAD,))

    def versions(self, part: str | None = None, *, station: str | None = None,
                 page_rows: int = PAGE_ROWS) -> Iterator[Version]:
        """Versions oldest first: every part's, or one part's (and/or one station's), read
        ``page_rows`` at a time.

        Raises
        ------
        UnknownPartError
            No part is called ``part`` (raised before the first version).
        """
        names = {part_id: name for part_id, name, _ in self._parts()}
        where: list[str] = []
        params: list[Any] = []
        if part is not None:
            ids = [part_id for part_id, name in names.items() if name == part]
            if not ids:
                raise UnknownPartError(part)
            where.append("part_id = ?")
            params.append(ids[0])
        if station is not None:
            where.append("station = ?")
            params.append(station)
        return self._pages(names, where, params, page_rows)

    def _pages(self, names: dict[int, str], where: list[str], params: list[Any],
               page_rows: int) -> Iterator[Version]:
        sql = page_sql(where, page_rows)
        after = 0
        while True:
            rows = [dict(zip(VERSION_COLUMNS, row, strict=True)) for row in self._rows(sql, (*params, after))]
            if not rows:
                return
            files = self._files([row["id"] for row in rows])
            for row in rows:
                yield Version.from_columns(self._converted(row), files.get(row["id"], {}),
                                           names.get(row["part_id"], "?"))
            if len(rows) < page_rows:
                return
            after = rows[-1]["id"]

    def _files(self, version_ids: list[int]) -> dict[int, dict[str, VersionFile]]:
        marks = ", ".join("?" * len(version_ids))
        rows = self._rows(f"SELECT version_id, {', '.join(FILE_COLUMNS)} FROM version_files "
                          f"WHERE version_id IN ({marks})", tuple(version_ids))
        out: dict[int, dict[str, VersionFile]] = {}
        for version_id, role, sha256, suffix, size_bytes in rows:
            out.setdefault(version_id, {})[role] = self._file(role, sha256, suffix, size_bytes)
        return out

    def _file(self, role: str, sha256: str, suffix: str, size_bytes: int) -> VersionFile:
        fetch = None
        if self.engine != "sqlite":
            def fetch() -> Path:
                return self._fetch(sha256, suffix)
        return VersionFile(role, sha256, suffix, size_bytes, self.blobs.path_for(sha256, suffix), fetch)

    def _fetch(self, sha256: str, suffix: str) -> Path:
        """A file held in the database, into the local cache (as :class:`History` fetches it)."""
        if self._history is None:
            from station.history.store import History

            self._history = History(self.url, self.blobs.root.parent, station=self.station)
        return self._history.db_blobs.fetch(sha256, suffix)

    def _converted(self, row: dict[str, Any]) -> dict[str, Any]:
        """What SQLAlchemy's SQLite types make of the stored text (psycopg does it itself)."""
        if self.engine != "sqlite":
            return row
        for name in _JSON_COLUMNS:
            if isinstance(row[name], str | bytes):
                row[name] = json.loads(row[name])
        if isinstance(row["created"], str):
            row["created"] = datetime.fromisoformat(row["created"])
        if row["ambiguous"] is not None:
            row["ambiguous"] = bool(row["ambiguous"])
        return row


def page_sql(conditions: list[str], page_rows: int = PAGE_ROWS) -> str:
    """One page of versions: ``conditions`` (``"part_id = ?"``...) and ``id > ?``, oldest first."""
    return (f"SELECT {', '.join(VERSION_COLUMNS)} FROM versions WHERE "
            f"{' AND '.join([*conditions, 'id > ?'])} ORDER BY id LIMIT {int(page_rows)}")


def open_listing(url: str, data_dir: str | Path, station: str) -> Listing | None:
    """A read snapshot of the history at ``url``, or None where :class:`History` must open it.

    None for: a URL this module does not read plainly (another driver,
    ``:memory:``, query options on SQLite), a SQLite file that does not
    exist yet, a database not at :data:`HEAD_REVISION` (it needs migrating,
    or is newer than this code), and a connection or query that fails.
    """
    blobs = BlobStore(Path(data_dir) / "blobs")
    try:
        listing = _connect(url, blobs, station)
    except Exception as exc:  # the driver's own errors: History reports them in its words
        logger.debug("listing without SQLAlchemy not possible for this database: %s", exc)
        return None
    if listing is None:
        return None
    try:
        revision = listing._rows("SELECT version_num FROM alembic_version")
    except Exception as exc:  # no alembic_version: an empty database, History migrates it
        logger.debug("no schema revision: %s", exc)
        revision = []
    if [row[0] for row in revision] != [HEAD_REVISION]:
        listing.close()
        return None
    return listing


def _connect(url: str, blobs: BlobStore, station: str) -> Listing | None:
    if url.startswith(_SQLITE):
        path = url.removeprefix(_SQLITE)
        if not path or path == ":memory:" or "?" in path or not Path(path).is_file():
            return None
        import sqlite3

        connection = sqlite3.connect(path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None)
        connection.execute("BEGIN")  # one snapshot for every page
        return Listing(connection, "sqlite", blobs, station, url)
    if url.startswith(_POSTGRES):
        import psycopg

        # SQLAlchemy's URL for psycopg is a libpq URI once its driver name is gone.
        shop = psycopg.connect("postgresql://" + url.removeprefix(_POSTGRES))
        shop.read_only = True
        shop.isolation_level = psycopg.IsolationLevel.REPEATABLE_READ
        return Listing(shop, "postgresql", blobs, station, url)
    return None

