"""Version history: commit order, tree and head, recovery, schema from migrations.

The ``history`` fixture runs each test on SQLite and on a real PostgreSQL
(``tests/pg.py``); the shop's own behaviour (parts, compare-and-set head,
files in the database, migrations) is in ``test_history_shop.py``.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import inspect

from drivers.base import DeviceIdentity
from station.errors import UnknownVersionError
from station.history import History, NewVersion, sha256_file
from station.history.models import Base


def make_files(tmp_path: Path, tag: str) -> dict[str, Path]:
    scan = tmp_path / f"scan-{tag}.ply"
    scan.write_bytes(f"scan {tag}".encode())
    model = tmp_path / f"model-{tag}.stl"
    model.write_bytes(f"model {tag}".encode())
    return {"scan": scan, "model": model}


def commit(history: History, tmp_path: Path, tag: str, parent: int | None) -> int:
    transform = np.eye(4)
    transform[:3, 3] = [1.0, 2.0, 3.0]
    new = NewVersion(parent=parent, trigger="cli", files=make_files(tmp_path, tag),
                     identity=DeviceIdentity("nextengine", "HD", "SN1", "1.2"), points=10,
                     transform=transform, rmse=0.05, fitness=0.99, model_format="stl",
                     regions=[{"id": 1, "kind": "removed", "volume": np.float64(12.5)}])
    return history.commit(new).id


@pytest.fixture(params=["sqlite", "postgresql"])
def history_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'db' / 'h.sqlite3'}"
    return request.getfixturevalue("pg_url")


@pytest.fixture
def sqlite_history(tmp_path: Path) -> History:
    with History(f"sqlite:///{tmp_path / 'db' / 'h.sqlite3'}", tmp_path / "data") as h:
        yield h


@pytest.fixture
def history(history_url: str, tmp_path: Path) -> History:
    with History(history_url, tmp_path / "data", station="bench-1") as h:
        yield h


def test_commit_round_trips_and_moves_head(history: History, tmp_path: Path) -> None:
    assert history.head() is None
    v1 = commit(history, tmp_path, "a", None)
    v2 = commit(history, tmp_path, "b", v1)
    version = history.get("head")
    assert version.id == v2 and version.parent == v1
    assert version.device["serial"] == "SN1"
    assert version.transform[0][3] == 1.0 and version.transform[2][3] == 3.0
    assert version.regions == [{"id": 1, "kind": "removed", "volume": 12.5}]
    assert version.file("scan").read_bytes() == b"scan b"
    assert version.files["scan"].sha256 == sha256_file(tmp_path / "scan-b.ply")
    assert version.file("scan").name.startswith(version.files["scan"].sha256)
    d = version.to_dict()
    for key in ("id", "parent", "created", "rmse", "regions"):
        assert key in d


def test_checkout_then_commit_makes_a_branch(history: History, tmp_path: Path) -> None:
    v1 = commit(history, tmp_path, "a", None)
    v2 = commit(history, tmp_path, "b", v1)
    history.checkout("v1")
    assert history.head_id() == v1
    v3 = commit(history, tmp_path, "c", history.head_id())
    parents = {v.id: v.parent for v in history.versions()}
    assert parents == {v1: None, v2: v1, v3: v1}


def test_unknown_versions_are_refused(history: History, tmp_path: Path) -> None:
    with pytest.raises(UnknownVersionError):
        history.get("head")
    with pytest.raises(UnknownVersionError):
        history.get("7")
    with pytest.raises(UnknownVersionError):
        history.get("seven")
    with pytest.raises(UnknownVersionError):
        commit(history, tmp_path, "x", 42)
    # The refused commit's blobs are orphans until recovery removes them.
    if not history.shared:
        assert history.recover().orphans_removed


def test_recovery_finds_missing_corrupt_and_removes_orphans(sqlite_history: History, tmp_path: Path) -> None:
    # Files on disk are SQLite's; the database-held files' recovery is in test_history_shop.py.
    history = sqlite_history
    v1 = commit(history, tmp_path, "a", None)
    orphan = history.blobs.root / "ab" / ("ab" * 32 + ".ply")
    orphan.parent.mkdir(parents=True, exist_ok=True)
    orphan.write_bytes(b"interrupted")
    temp = history.blobs.root / "ab" / ".x.tmp.ply"
    temp.write_bytes(b"partial")
    report = history.recover()
    assert report.ok and report.versions == 1
    assert sorted(report.orphans_removed) == sorted([orphan, temp])
    assert not orphan.exists()
    version = history.get(v1)
    version.file("model").write_bytes(b"tampered")
    version.file("scan").unlink()
    report = history.recover()
    assert not report.ok
    assert len(report.missing) == 1 and "scan" in report.missing[0]
    assert len(report.corrupt) == 1 and "model" in report.corrupt[0]


def test_wal_mode_and_concurrent_reader(sqlite_history: History, tmp_path: Path) -> None:
    history = sqlite_history
    commit(history, tmp_path, "a", None)
    db = tmp_path / "db" / "h.sqlite3"
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with History(history.url, history.data_dir) as reader:
        assert [v.id for v in reader.versions()] == [1]
        assert reader.integrity_check() == "ok"


def test_migrations_create_the_models_schema(history: History) -> None:
    inspector = inspect(history.engine)
    for table in Base.metadata.sorted_tables:
        db_columns = {c["name"] for c in inspector.get_columns(table.name)}
        assert db_columns == {c.name for c in table.columns}, table.name
    assert "alembic_version" in history.schema_tables()
