"""``station backup -o FILE``: a consistent copy of a SQLite history while the daemon runs.

Uses SQLite's online backup API (pages copied under a read lock, so a
commit in flight is either wholly in the copy or not at all). ``FILE.tar``
holds the database as ``history.sqlite3`` plus every blob it names under
``blobs/`` (restore: unpack into the data dir); any other suffix is the
database alone. A shop database (PostgreSQL) is backed up with ``pg_dump``
(see the README): its files are in the database.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tarfile
import tempfile
from pathlib import Path

from core.errors import InputError
from core.io.atomic import atomic_path
from station.cli import add_config_option
from station.config import config_from_args
from station.errors import HistoryError
from station.history import History


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("backup", help="copy the SQLite history safely while the station runs",
                       description="SQLite's online backup of the history database; FILE.tar also "
                                   "holds every blob. For a shop database use pg_dump.")
    add_config_option(p)
    p.add_argument("-o", "--output", required=True, help="backup file (.sqlite3, or .tar with the blobs)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    output = Path(args.output)
    if output.is_dir():
        raise InputError("is a directory: name the backup file", output)
    if not output.parent.is_dir():
        raise InputError(f"folder {output.parent} does not exist", output)
    if not config.db_url.startswith("sqlite:///"):
        raise HistoryError("the history is in a shop database: back it up with pg_dump "
                           "(README, \"Backing up the shop database\")")
    with History.from_config(config) as history:
        files = {f.cache_path for _, f in history.all_files()}
        database = Path(config.db_url.removeprefix("sqlite:///"))
        if output.suffix.lower() == ".tar":
            with tempfile.TemporaryDirectory(dir=output.parent) as scratch:
                copy = Path(scratch) / "history.sqlite3"
                _online_backup(database, copy)
                with atomic_path(output) as tmp, tarfile.open(tmp, "w") as tar:
                    tar.add(copy, arcname="history.sqlite3")
                    for path in sorted(files):
                        tar.add(path, arcname=str(Path("blobs") / path.relative_to(history.blobs.root)))
            what = f"the database and {len(files)} blobs"
        else:
            with atomic_path(output) as tmp:
                _online_backup(database, tmp)
            what = (f"the database (its {len(files)} blobs stay in {history.blobs.root}: back that "
                    "folder up too, or use -o FILE.tar)")
    print(f"wrote {output}: {what}", file=sys.stderr)
    return 0


def _online_backup(database: Path, target: Path) -> None:
    source = sqlite3.connect(database)
    try:
        dest = sqlite3.connect(target)
        try:
            source.backup(dest)
            check = dest.execute("PRAGMA integrity_check").fetchone()[0]
            dest.execute("PRAGMA journal_mode = DELETE")  # one self-contained file
        finally:
            dest.close()
    finally:
        source.close()
    if check != "ok":
        raise HistoryError(f"{target}: the backup copy fails its integrity check: {check}")
