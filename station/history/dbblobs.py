"""Version files held in the shared database (PostgreSQL), streamed in chunks.

A blob is one ``blobs`` row (hash, size, chunk count) and its
``blob_chunks`` rows of at most :data:`CHUNK_BYTES` each, written in one
transaction: a crash mid-write leaves nothing, and the row is only visible
once every chunk is. Two stations storing the same content at once is
harmless: the second ``INSERT ... ON CONFLICT DO NOTHING`` waits for the
first to commit and then skips.

Reading streams the chunks (a server-side cursor) into the station's local
content-addressed cache (:class:`station.history.blobs.BlobStore`), the
same layout the SQLite history keeps its files in, so every consumer of a
version's files reads a local path. A blob's name is its hash, so the
cache can never be stale.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import delete, func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.engine import Engine

from core.io.atomic import atomic_path
from station.errors import HistoryError
from station.history.blobs import BlobStore, sha256_file
from station.history.models import BlobChunkRow, BlobRow, PartRow, VersionFileRow

logger = logging.getLogger(__name__)

CHUNK_BYTES = 1 << 20
#: An unreferenced blob younger than this may be another station's commit in flight.
ORPHAN_AGE = timedelta(hours=1)


class DatabaseBlobs:
    """Blobs in ``blobs``/``blob_chunks``, materialised on demand into ``cache``."""

    def __init__(self, engine: Engine, cache: BlobStore) -> None:
        self.engine = engine
        self.cache = cache

    def put_file(self, source: str | Path) -> tuple[str, int]:
        """Stream a file into the database (idempotent); returns ``(sha256, size_bytes)``."""
        source = Path(source)
        sha = sha256_file(source)
        size = source.stat().st_size
        chunks = max(1, -(-size // CHUNK_BYTES))
        with self.engine.begin() as conn:
            claimed = conn.execute(
                pg_insert(BlobRow).values(sha256=sha, size_bytes=size, chunks=chunks,
                                          created=datetime.now(UTC))
                .on_conflict_do_nothing().returning(BlobRow.sha256)).first()
            if claimed is None:
                return sha, size  # stored already, by us or another station
            digest = hashlib.sha256()
            with source.open("rb") as fh:
                for seq in range(chunks):
                    data = fh.read(CHUNK_BYTES)
                    digest.update(data)
                    conn.execute(pg_insert(BlobChunkRow).values(sha256=sha, seq=seq, data=data))
            if digest.hexdigest() != sha:
                raise HistoryError(f"{source}: changed while it was being stored")
        return sha, size

    def iter_chunks(self, sha256: str) -> Iterator[bytes]:
        """The blob's bytes in order, one chunk in memory at a time."""
        with self.engine.connect() as conn:
            rows = conn.execution_options(stream_results=True, yield_per=4).execute(
                select(BlobChunkRow.data).where(BlobChunkRow.sha256 == sha256).order_by(BlobChunkRow.seq))
            for (data,) in rows:
                yield bytes(data)

    def fetch(self, sha256: str, suffix: str) -> Path:
        """The blob as a local file (streamed into the cache the first time)."""
        target = self.cache.path_for(sha256, suffix)
        if target.is_file():
            return target
        digest = hashlib.sha256()
        with atomic_path(target) as tmp, tmp.open("wb") as out:
            for data in self.iter_chunks(sha256):
                digest.update(data)
                out.write(data)
            if digest.hexdigest() != sha256:
                raise HistoryError(f"blob {sha256[:12]}... is missing or damaged in the database")
        return target

    def verify(self, sha256: str) -> str | None:
        """``None`` when the stored chunks hash to the name, else the problem."""
        digest = hashlib.sha256()
        seen = 0
        for data in self.iter_chunks(sha256):
            digest.update(data)
            seen += 1
        if seen == 0:
            return f"blob {sha256}: missing"
        actual = digest.hexdigest()
        return None if actual == sha256 else f"blob {sha256}: content hash is {actual[:12]}..., not its name"

    def shallow_problems(self) -> list[str]:
        """File rows whose blob row is missing or whose chunks do not add up (SQL only)."""
        with self.engine.connect() as conn:
            missing = conn.execute(
                select(VersionFileRow.version_id, VersionFileRow.role)
                .outerjoin(BlobRow, BlobRow.sha256 == VersionFileRow.sha256)
                .where(BlobRow.sha256.is_(None))).all()
            sizes = (select(BlobChunkRow.sha256, func.sum(func.length(BlobChunkRow.data)).label("n"),
                            func.count().label("k")).group_by(BlobChunkRow.sha256).subquery())
            short = conn.execute(
                select(BlobRow.sha256).outerjoin(sizes, sizes.c.sha256 == BlobRow.sha256)
                .where((func.coalesce(sizes.c.n, 0) != BlobRow.size_bytes)
                       | (func.coalesce(sizes.c.k, 0) != BlobRow.chunks))).scalars().all()
        return ([f"version {v} {role}: blob missing" for v, role in missing]
                + [f"blob {sha}: chunks do not add up to its size" for sha in short])

    def remove_orphans(self) -> list[str]:
        """Delete blobs no version or part names, older than :data:`ORPHAN_AGE`."""
        cutoff = datetime.now(UTC) - ORPHAN_AGE
        referenced = select(VersionFileRow.sha256).union(
            select(PartRow.model_sha256).where(PartRow.model_sha256.is_not(None)))
        with self.engine.begin() as conn:
            gone = conn.execute(
                delete(BlobRow).where(BlobRow.created < cutoff, BlobRow.sha256.not_in(referenced))
                .returning(BlobRow.sha256)).scalars().all()
        for sha in gone:
            logger.warning("removed orphan blob %s from the database (an interrupted commit)", sha)
        return list(gone)

    def present(self, hashes: Iterable[str]) -> set[str]:
        """Which of ``hashes`` the database holds."""
        wanted = list(set(hashes))
        with self.engine.connect() as conn:
            return set(conn.execute(select(BlobRow.sha256).where(BlobRow.sha256.in_(wanted))).scalars())
