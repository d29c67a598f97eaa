"""The start-up check of a history: database integrity, every named blob present and matching.

SQLite: ``PRAGMA integrity_check`` and every blob file re-hashed. PostgreSQL
(files in the database): every file row's blob present with all its chunks
(SQL only), and with ``deep`` every blob streamed and re-hashed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import text

from station.history.records import RecoveryReport

if TYPE_CHECKING:
    from station.history.store import History

logger = logging.getLogger(__name__)


def integrity_check(history: History) -> str:
    """``"ok"`` or the first complaints (SQLite's own check; on PostgreSQL, the file rows)."""
    if history.db_blobs is not None:
        problems = history.db_blobs.shallow_problems()
        return "ok" if not problems else "; ".join(problems[:5])
    with history.engine.connect() as conn:
        rows = conn.execute(text("PRAGMA integrity_check")).scalars().all()
    return "ok" if rows == ["ok"] else "; ".join(str(r) for r in rows[:5])


def recover(history: History, *, remove_orphans: bool = True, deep: bool | None = None) -> RecoveryReport:
    """The start-up check: integrity, every named blob present and matching its hash.

    With ``remove_orphans`` (the daemon, before it writes anything),
    blobs no row names are deleted: they are an interrupted commit. On
    PostgreSQL only blobs older than an hour go (another station may be
    committing), and by default only sizes are checked (``deep`` hashes
    every blob, streaming it).
    """
    deep = not history.shared if deep is None else deep
    integrity = history.integrity_check()
    missing: list[str] = []
    corrupt: list[str] = []
    files = history.all_files()
    count = len({vid for vid, _ in files})
    checked: dict[str, str | None] = {}
    for vid, f in files:
        if history.shared and not deep:
            continue
        if f.sha256 not in checked:
            checked[f.sha256] = (history.db_blobs.verify(f.sha256) if history.db_blobs is not None
                                 else history.blobs.verify(f.sha256, f.suffix))
        problem = checked[f.sha256]
        if problem is not None:
            label = f"version {vid} {f.role}" if vid else f"part model {f.role}"
            (missing if problem.endswith("missing") else corrupt).append(f"{label}: {problem}")
    removed: list[Path] = []
    if remove_orphans:
        if history.db_blobs is not None:
            history.db_blobs.remove_orphans()
        removed = history.blobs.remove_orphans([f.cache_path for _, f in files])
    report = RecoveryReport(integrity, count, missing, corrupt, removed)
    if not report.ok:
        logger.error("history check failed: integrity %s, %d missing, %d corrupt blobs",
                     integrity, len(missing), len(corrupt))
    return report
