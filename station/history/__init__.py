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
        history.new_part("bracket", model=step)    # a part with its own tree and head
        history.use_part("bracket")                # this station's next scan belongs to it
        history.commit_version(new).moved_head     # False: head moved meanwhile, a branch
        v.file("model")                            # blob path of a stored file
        v.to_dict()                                # JSON form (history --json, show --json)

``diff_versions(history, v1, v2, out_dir)`` (in :mod:`station.history.diff`)
compares two versions with the core's change detection.
"""

from station.history.blobs import BlobStore, sha256_file
from station.history.records import (
           Committed,
           NewVersion,
           Part,
           RecoveryReport,
           Version,
           VersionFile,
)
from station.history.store import History, UnknownPartError

__all__ = ["BlobStore", "Committed", "History", "NewVersion", "Part", "RecoveryReport", "UnknownPartError",
           "Version", "VersionFile", "sha256_file"]
