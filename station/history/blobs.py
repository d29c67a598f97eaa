"""A content-addressed file store: each file is named by its SHA-256.

Layout: ``<root>/<first two hex digits>/<64 hex digits><suffix>``. A blob is
written under a temporary name in the same directory, fsynced and renamed
(:mod:`core.io.atomic`), so a name in the store always holds complete
content. Blobs are written *before* the database row naming them commits;
a crash between the two leaves an orphan that
:meth:`BlobStore.remove_orphans` deletes at the next start-up.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

logger = logging.getLogger(__name__)

_CHUNK_BYTES = 1 << 20
_SHA256 = re.compile(r"[0-9a-f]{64}")


# hashlib and core.io.atomic (tempfile) are imported where blobs are hashed or written:
# `station history` only names blob paths, and pays for every import it makes.


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


class BlobStore:
    """Files named by their content under ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path_for(self, sha256: str, suffix: str = "") -> Path:
        """Where the blob with this hash (and suffix) lives."""
        if not _SHA256.fullmatch(sha256):
            raise ValueError(f"not a SHA-256 hex digest: {sha256!r}")
        return self.root.joinpath(sha256[:2], f"{sha256}{suffix}")  # one parse, not two: a listing makes thousands

    def put_file(self, source: str | Path) -> tuple[str, int]:
        """Copy a file into the store (durably); returns ``(sha256, size_bytes)``.

        Storing the same content twice is a no-op, so re-running a commit
        after a crash does not duplicate anything.
        """
        from core.io.atomic import atomic_path

        source = Path(source)
        sha = sha256_file(source)
        target = self.path_for(sha, source.suffix.lower())
        if not (target.exists() and sha256_file(target) == sha):
            with atomic_path(target) as tmp:
                shutil.copyfile(source, tmp)
        return sha, target.stat().st_size

    def put_bytes(self, data: bytes, suffix: str = "") -> tuple[str, int]:
        """Store bytes; returns ``(sha256, size_bytes)``."""
        import hashlib

        from core.io.atomic import atomic_path

        sha = hashlib.sha256(data).hexdigest()
        target = self.path_for(sha, suffix)
        if not (target.exists() and sha256_file(target) == sha):
            with atomic_path(target) as tmp:
                tmp.write_bytes(data)
        return sha, len(data)

    def verify(self, sha256: str, suffix: str = "") -> str | None:
        """``None`` when the blob is present and matches, else the problem."""
        path = self.path_for(sha256, suffix)
        if not path.is_file():
            return f"{path}: missing"
        actual = sha256_file(path)
        if actual != sha256:
            return f"{path}: content hash is {actual[:12]}..., not its name"
        return None

    def iter_files(self) -> Iterator[Path]:
        """Every file under the root, including leftover temporaries."""
        if not self.root.is_dir():
            return
        for sub in sorted(self.root.iterdir()):
            if sub.is_dir():
                yield from sorted(p for p in sub.iterdir() if p.is_file())

    def remove_orphans(self, referenced: Iterable[Path]) -> list[Path]:
        """Delete files not in ``referenced`` (temporaries, interrupted commits).

        Only the daemon calls this, at start-up, before it writes anything:
        it is the store's single writer, so no commit can be in flight.
        """
        keep = {Path(p).resolve() for p in referenced}
        removed = []
        for path in self.iter_files():
            if path.resolve() not in keep:
                logger.warning("removing orphan blob %s (from an interrupted commit)", path)
                os.unlink(path)
                removed.append(path)
        return removed
