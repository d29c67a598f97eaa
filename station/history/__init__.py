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

The names load on first use: ``import station.history.records`` (what
``station history`` reads, :mod:`station.history.listing`) must not cost
SQLAlchemy's import and the models' mapping, which ``History`` needs.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from station.history.blobs import BlobStore, sha256_file
    from station.history.records import (
        Committed,
        NewVersion,
        Part,
        RecoveryReport,
        UnknownPartError,
        Version,
        VersionFile,
    )
    from station.history.store import History

#: Each public name and the module that defines it.
_HOMES = {
    "BlobStore": "blobs", "sha256_file": "blobs", "History": "store",
    "Committed": "records", "NewVersion": "records", "Part": "records", "RecoveryReport": "records",
    "UnknownPartError": "records", "Version": "records", "VersionFile": "records",
}

__all__ = ["BlobStore", "Committed", "History", "NewVersion", "Part", "RecoveryReport", "UnknownPartError",
           "Version", "VersionFile", "sha256_file"]


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # once: later lookups are plain module attributes
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
