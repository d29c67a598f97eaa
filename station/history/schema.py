"""Engines and schema migrations of the history database, safe with several stations.

Every station that opens the database brings it to the latest Alembic
revision of its own code (:func:`migrate_engine`):

* on PostgreSQL, under a transaction-level advisory lock, so when several
  stations start at once one migrates and the others wait for it, then
  find nothing left to do;
* a database already at a revision this code does not know (another
  station runs newer code) is refused with one line
  (:class:`SchemaTooNewError`): an older station never writes into a
  schema it does not understand;
* the common case, a database already at :data:`HEAD_REVISION`, costs one
  ``SELECT`` and never loads Alembic (``station history`` stays fast).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Connection, Engine

from station.errors import HistoryError
from station.history.revision import BUSY_TIMEOUT_MS as BUSY_TIMEOUT_MS
from station.history.revision import HEAD_REVISION as HEAD_REVISION
from station.history.revision import KNOWN_REVISIONS as KNOWN_REVISIONS

logger = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
#: pg_advisory_xact_lock key of schema migrations ("scanstat" in ASCII).
MIGRATION_LOCK_KEY = 0x7363616E73746174


class SchemaTooNewError(HistoryError):
    """The database was migrated by a newer version of the station's code."""


def make_engine(url: str) -> Engine:
    """An engine with WAL, busy timeout and foreign keys on SQLite."""
    if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, pool_pre_ping=not url.startswith("sqlite"))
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


def current_revision(conn: Connection) -> str | None:
    """The database's Alembic revision (None for an empty database)."""
    if not inspect(conn).has_table("alembic_version"):
        return None
    return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()


def migrate_engine(engine: Engine, url: str) -> None:
    """Bring the schema to :data:`HEAD_REVISION`, or refuse a newer one.

    Raises
    ------
    SchemaTooNewError
        The database is at a revision this code does not know.
    """
    with engine.connect() as conn:
        if _check_revision(conn, url) == HEAD_REVISION:
            conn.rollback()
            return
        conn.rollback()
    with engine.connect() as conn:
        sqlite = engine.dialect.name == "sqlite"
        if sqlite:
            # Batch migrations rebuild tables; SQLite checks foreign keys per statement otherwise.
            conn.exec_driver_sql("PRAGMA foreign_keys = OFF")
            conn.commit()  # ends SQLAlchemy's autobegun (empty) transaction; the pragma stays
        try:
            with conn.begin():
                if engine.dialect.name == "postgresql":
                    conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK_KEY})
                revision = _check_revision(conn, url)  # again: another station may have migrated
                if revision != HEAD_REVISION:
                    logger.warning("%s: migrating the history schema from %s to %s", safe_url(url),
                                   revision or "empty", HEAD_REVISION)
                    migrate(conn)
            if sqlite:
                problems = conn.exec_driver_sql("PRAGMA foreign_key_check").all()
                conn.commit()
                if problems:
                    raise HistoryError(f"{safe_url(url)}: migration left broken references: {problems[:3]}")
        finally:
            if sqlite:
                conn.rollback()
                conn.exec_driver_sql("PRAGMA foreign_keys = ON")
                conn.commit()


def _check_revision(conn: Connection, url: str) -> str | None:
    revision = current_revision(conn)
    if revision is not None and revision not in KNOWN_REVISIONS:
        raise SchemaTooNewError(
            f"{safe_url(url)}: the history database is at schema revision {revision}, newer than this "
            f"station's code knows ({HEAD_REVISION}): upgrade scan-station on this station first")
    return revision


def migrate(connection: Connection) -> None:
    """Run the Alembic migrations up to head on ``connection`` (idempotent)."""
    from alembic import command
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["connection"] = connection
    command.upgrade(config, "head")


def safe_url(url: str) -> str:
    """A URL without its password, for messages."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # an unparsable URL is shown as given: it holds no parsed password
        return url
