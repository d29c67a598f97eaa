"""Version history of a station: SQLAlchemy models, a content-addressed blob store, recovery.

Public API::

    from station.history import History, NewVersion, Version

    with History(url, data_dir) as history:       # runs the Alembic migrations
        report = history.recover()                 # daemon start-up only
        v = history.commit(NewVersion(parent=history.head_id(), trigger="pedal",
                                      files={"scan": scan_ply, "model": model_stl}, ...))
        history.versions()                         # list[Version], oldest first
        history.get("v3") / history.get("head")    # Version (UnknownVersionError if none)
        history.checkout(2)                        # move head back: the next scan branches
        v.file("model")                            # blob path of a stored file
        v.to_dict()                                # JSON form (history --json, show --json)

``diff_versions(history, v1, v2, out_dir)`` (in :mod:`station.history.diff`)
compares two versions with the core's change detection.
"""

from station.history.blobs import BlobStore, sha256_file
from station.history.store import History, NewVersion, RecoveryReport, Version, VersionFile

__all__ = ["BlobStore", "History", "NewVersion", "RecoveryReport", "Version", "VersionFile", "sha256_file"]
