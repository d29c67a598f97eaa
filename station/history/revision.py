"""The schema revisions this code knows, apart from :mod:`station.history.schema`.

Kept free of SQLAlchemy and Alembic so :mod:`station.history.listing` can
tell whether a database is at the code's revision without loading them.
"""

from __future__ import annotations

#: The newest revision in ``migrations/versions`` (a test checks they agree).
HEAD_REVISION = "0002"
KNOWN_REVISIONS = ("0001", "0002")
#: How long a SQLite reader or writer waits for another's lock.
BUSY_TIMEOUT_MS = 10_000
