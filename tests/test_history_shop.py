"""The shop's history: parts, stations, compare-and-set head, files in the database, migrations.

Each test that makes sense on both runs on SQLite and on a real PostgreSQL
(``tests/pg.py``, never skipped); a few are PostgreSQL's own (files in the
database, advisory-locked migrations).
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import tarfile
import threading
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from station.cli import main
from station.errors import HistoryError
from station.history import History, NewVersion, sha256_file
from station.history.dbblobs import CHUNK_BYTES
from station.history.schema import HEAD_REVISION, SchemaTooNewError


def files(tmp_path: Path, tag: str, size: int = 0) -> dict[str, Path]:
    scan = tmp_path / f"scan-{tag}.ply"
    scan.write_bytes(f"scan {tag} ".encode() + os.urandom(size))
    model = tmp_path / f"model-{tag}.stl"
    model.write_bytes(f"model {tag}".encode())
    return {"scan": scan, "model": model}


def new(tmp_path: Path, tag: str, parent: int | None, part: str | None = None, size: int = 0) -> NewVersion:
    return NewVersion(parent=parent, trigger="test", files=files(tmp_path, tag, size), part=part, points=1)


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'shop.sqlite3'}"
    return request.getfixturevalue("pg_url")


def station(url: str, tmp_path: Path, name: str) -> History:
    """A station of the shop: its own data dir, the shared database."""
    return History(url, tmp_path / f"data-{name}", station=name)


def test_parts_have_their_own_trees_and_heads(url: str, tmp_path: Path) -> None:
    with station(url, tmp_path, "bench-1") as h:
        assert [p.name for p in h.parts()] == ["default"] and h.current_part_name() == "default"
        model = tmp_path / "bracket.stl"
        model.write_bytes(b"solid bracket")
        bracket = h.new_part("bracket", model)
        assert bracket.model is not None and bracket.model.sha256 == sha256_file(model)
        assert bracket.model.path.read_bytes() == b"solid bracket"
        d1 = h.commit(new(tmp_path, "d1", None)).id
        h.use_part("bracket")
        assert h.current_part_name() == "bracket" and h.head_id() is None
        b1 = h.commit(new(tmp_path, "b1", None)).id
        b2 = h.commit(new(tmp_path, "b2", b1)).id
        assert h.head_id() == b2 and h.head_id("default") == d1
        assert [v.id for v in h.versions("bracket")] == [b1, b2]
        assert [v.id for v in h.versions()] == [d1, b1, b2]
        assert {v.part for v in h.versions("bracket")} == {"bracket"}
        assert {v.station for v in h.versions()} == {"bench-1"}
        assert h.get("head").id == b2 and h.get("head", "default").id == d1
        with pytest.raises(HistoryError, match="another part"):
            h.commit(new(tmp_path, "x", d1))  # the current part is bracket; d1 is default's
        with pytest.raises(HistoryError, match="exists already"):
            h.new_part("bracket")
        with pytest.raises(HistoryError, match="not a part name"):
            h.new_part("../etc")
        listed = {p.name: p for p in h.parts()}
        assert listed["bracket"].versions == 2 and listed["bracket"].head == b2
    with station(url, tmp_path, "bench-2") as other:
        assert other.current_part_name() == "default"  # the current part is per station
        assert other.head_id("bracket") == b2


def test_head_moves_by_compare_and_set(url: str, tmp_path: Path) -> None:
    with station(url, tmp_path, "a") as h:
        v1 = h.commit(new(tmp_path, "1", None)).id
        v2 = h.commit(new(tmp_path, "2", v1)).id
        h.checkout(v1)
        # A scan compared with v2 (head when it started) commits after head moved back to v1.
        late = h.commit_version(new(tmp_path, "3", v2))
        assert not late.moved_head and late.head == v1 and h.head_id() == v1
        assert late.version.parent == v2
        assert "branch" in late.branch_note and str(v1) in late.branch_note
        on_time = h.commit_version(new(tmp_path, "4", v1))
        assert on_time.moved_head and on_time.branch_note == "" and h.head_id() == on_time.version.id


def test_two_stations_committing_at_once_both_commit(url: str, tmp_path: Path) -> None:
    """Each round both stations commit a child of the same head: one moves head, one is a branch."""
    rounds = 4
    with station(url, tmp_path, "a") as a, station(url, tmp_path, "b") as b:
        base = a.commit(new(tmp_path, "base", None)).id
        for r in range(rounds):
            parent = a.head_id()
            start = threading.Barrier(2)
            results = {}

            def scan(h: History, tag: str, parent: int = parent, start: threading.Barrier = start,
                     results: dict = results) -> None:
                version = new(tmp_path, tag, parent)
                start.wait()
                results[tag] = h.commit_version(version)

            threads = [threading.Thread(target=scan, args=(h, f"{h.station}{r}")) for h in (a, b)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=60)
            assert len(results) == 2
            moved = [c for c in results.values() if c.moved_head]
            assert len(moved) == 1, results
            assert {c.version.parent for c in results.values()} == {parent}
            assert a.head_id() == moved[0].version.id
        ids = [v.id for v in b.versions()]
        assert len(ids) == len(set(ids)) == 1 + 2 * rounds and base in ids
        assert {v.station for v in a.versions()} == {"a", "b"}


def test_migrating_a_single_part_history_keeps_it_as_part_default(url: str, tmp_path: Path) -> None:
    """A database made by the schema before parts (revision 0001) upgrades in place."""
    from alembic import command
    from alembic.config import Config

    from station.history.schema import MIGRATIONS_DIR, make_engine

    engine = make_engine(url)
    with engine.begin() as conn:
        config = Config()
        config.set_main_option("script_location", str(MIGRATIONS_DIR))
        config.attributes["connection"] = conn
        command.upgrade(config, "0001")
        blob = files(tmp_path, "old")["scan"]
        sha = sha256_file(blob)
        for vid, parent in ((1, None), (2, 1), (3, 1)):
            conn.execute(text(
                "INSERT INTO versions (id, parent_id, created, trigger, trigger_detail, device_driver, "
                "device_model, device_serial, device_firmware, device_profile, device_calibration_hash, "
                "scan_units, scan_points, ambiguous, regions, model_format, summary) VALUES (:id, :p, "
                "'2026-12-01 10:00:00+00:00', 'pedal', '{}', 'sim', '', '', '', '', '', 'mm', 5, false, "
                "'[]', 'stl', '{}')"), {"id": vid, "p": parent})
            conn.execute(text("INSERT INTO version_files (version_id, role, sha256, suffix, size_bytes) "
                              "VALUES (:v, 'scan', :s, '.ply', :n)"), {"v": vid, "s": sha, "n": blob.stat().st_size})
        conn.execute(text("INSERT INTO refs (name, version_id) VALUES ('head', 3)"))
    engine.dispose()
    with station(url, tmp_path, "bench-1") as h:
        assert [(v.id, v.parent, v.part) for v in h.versions()] == [(1, None, "default"), (2, 1, "default"),
                                                                     (3, 1, "default")]
        assert h.head_id() == 3 and h.parts()[0].versions == 3
        v4 = h.commit(new(tmp_path, "4", 3))
        assert v4.id == 4 and v4.part == "default" and h.head_id() == 4
        with h.engine.connect() as conn:
            assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == HEAD_REVISION


def test_a_newer_schema_is_refused_in_one_line(url: str, tmp_path: Path) -> None:
    with station(url, tmp_path, "new"):
        pass
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    engine.dispose()
    with pytest.raises(SchemaTooNewError) as caught:
        station(url, tmp_path, "old")
    message = str(caught.value)
    assert "\n" not in message and "0099" in message and "upgrade scan-station" in message


def test_a_station_on_older_code_refuses_to_start_in_one_line(url: str, tmp_path: Path) -> None:
    """``station run`` (and every command) on a database a newer station migrated: one line, exit 1."""
    config = write_config(tmp_path, tmp_path / "d", url if url.startswith("postgresql") else "")
    db_url = url if url.startswith("postgresql") else f"sqlite:///{tmp_path / 'd' / 'history.sqlite3'}"
    with station(db_url, tmp_path, "new"):
        pass
    engine = create_engine(db_url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    engine.dispose()
    for command in (["run"], ["history"]):
        result = subprocess.run([sys.executable, "-m", "station.cli", "--config", str(config), *command],
                                capture_output=True, text=True, timeout=120, check=False)
        assert result.returncode == 1, (command, result.stderr)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert lines[-1].startswith("station: error:") and "newer than this station's code" in lines[-1]
        assert "Traceback" not in result.stderr, result.stderr


def test_files_live_in_the_database_and_stream(pg_url: str, tmp_path: Path) -> None:
    size = int(2.5 * CHUNK_BYTES)
    with station(pg_url, tmp_path, "a") as a:
        version = a.commit(new(tmp_path, "big", None, size=size))
        sha = version.files["scan"].sha256
        with a.engine.connect() as conn:
            chunks = conn.execute(text("SELECT count(*), max(length(data)) FROM blob_chunks WHERE sha256 = :s"),
                                  {"s": sha}).one()
        assert chunks == (3, CHUNK_BYTES)
        assert not any((tmp_path / "data-a").rglob("*.ply"))  # nothing on this station's disk
    with station(pg_url, tmp_path, "b") as b:  # another station, sharing only the URL
        theirs = b.get(version.id)
        assert not theirs.files["scan"].cache_path.exists()
        path = theirs.file("scan")
        assert path.is_relative_to(tmp_path / "data-b") and sha256_file(path) == sha
        assert path.stat().st_size == (tmp_path / "scan-big.ply").stat().st_size
        # The same content again: stored once.
        again = b.commit(NewVersion(parent=version.id, trigger="test", files={"scan": tmp_path / "scan-big.ply"}))
        assert again.files["scan"].sha256 == sha
        with b.engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM blobs WHERE sha256 = :s"), {"s": sha}).scalar() == 1


def test_database_recovery_finds_damage_and_old_orphans(pg_url: str, tmp_path: Path) -> None:
    with station(pg_url, tmp_path, "a") as h:
        v1 = h.commit(new(tmp_path, "1", None))
        assert h.recover(deep=True).ok and h.integrity_check() == "ok"
        # An interrupted commit: blobs stored, no version row. Young ones stay (another station may be
        # committing), old ones go.
        young = h.put_file(files(tmp_path, "young")["scan"])[0]
        old = h.put_file(files(tmp_path, "old")["scan"])[0]
        with h.engine.begin() as conn:
            conn.execute(text("UPDATE blobs SET created = created - interval '2 hours' WHERE sha256 = :s"),
                         {"s": old})
        h.recover(remove_orphans=True)
        assert h.db_blobs is not None and h.db_blobs.present([young, old]) == {young}
        with h.engine.begin() as conn:
            conn.execute(text("UPDATE blob_chunks SET data = :d WHERE sha256 = :s"),
                         {"d": b"tampered", "s": v1.files["model"].sha256})
        report = h.recover(remove_orphans=False, deep=True)
        assert not report.ok and len(report.corrupt) == 1 and "model" in report.corrupt[0]
        assert "chunks do not add up" in h.integrity_check()


def test_stations_migrating_at_once_wait_for_each_other(pg_url: str, tmp_path: Path) -> None:
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def open_station(i: int) -> None:
        start.wait()
        try:
            work = tmp_path / f"s{i}"
            work.mkdir()
            with station(pg_url, tmp_path, f"s{i}") as h:
                h.commit(new(work, "1", None))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_station, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    with station(pg_url, tmp_path, "check") as h:
        assert len(h.versions()) == 4 and [p.name for p in h.parts()] == ["default"]


def write_config(tmp_path: Path, data: Path, url: str = "", name: str = "bench-1") -> Path:
    config = tmp_path / f"{name}.toml"
    db = f'database_url = "{url}"\n' if url else ""
    config.write_text(f'[station]\ndata_dir = "{data}"\nname = "{name}"\n{db}'
                      f'[control]\nsocket = "{tmp_path / (name + ".sock")}"\n')
    return config


def test_migrate_to_the_shop_database_verifies_every_hash(pg_url: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "station"
    config = write_config(tmp_path, data)
    with History(f"sqlite:///{data / 'history.sqlite3'}", data, station="bench-1") as h:
        d1 = h.commit(new(tmp_path, "d1", None)).id
        d2 = h.commit(new(tmp_path, "d2", d1)).id
        model = tmp_path / "bracket.stl"
        model.write_bytes(b"solid bracket")
        h.new_part("bracket", model)
        b1 = h.commit(new(tmp_path, "b1", None, part="bracket")).id
        h.checkout(d1)
        source = {v.id: v for v in h.versions()}
    with History(pg_url, tmp_path / "other", station="bench-0") as shop:  # the shop has versions already
        shop.new_part("gear")
        g1 = shop.commit(new(tmp_path, "g1", None, part="gear")).id
    capsys.readouterr()
    assert main(["--config", str(config), "migrate", "--to", pg_url, "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["verified"] == report["files"] == 6 and "hashes verified" in err
    ids = {int(k): v for k, v in report["ids"].items()}
    assert set(ids) == {d1, d2, b1} and g1 not in ids.values()
    with History(pg_url, tmp_path / "fresh", station="bench-2") as shop:
        copied = {v.id: v for v in shop.versions()}
        for old_id, new_id in ids.items():
            a, b = source[old_id], copied[new_id]
            assert b.part == a.part and b.station == "bench-1" and b.created == a.created
            assert b.parent == (None if a.parent is None else ids[a.parent])
            assert {r: f.sha256 for r, f in b.files.items()} == {r: f.sha256 for r, f in a.files.items()}
            assert sha256_file(b.file("scan")) == a.files["scan"].sha256
        assert shop.head_id("default") == ids[d1] and shop.head_id("bracket") == ids[b1]
        assert shop.part("bracket").model is not None
    # Again: the shop's default part has versions now, so it must be renamed.
    assert main(["--config", str(config), "migrate", "--to", pg_url]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rename default=NEW" in err
    assert main(["--config", str(config), "migrate", "--to", pg_url, "--rename", "default=bench1-default",
                 "--rename", "bracket=bracket-2"]) == 0
    with History(pg_url, tmp_path / "fresh", station="bench-2") as shop:
        assert shop.part("bench1-default").versions == 2 and len(shop.versions()) == 7


def test_backup_is_a_consistent_copy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "station"
    config = write_config(tmp_path, data)
    with History(f"sqlite:///{data / 'history.sqlite3'}", data, station="bench-1") as h:
        v1 = h.commit(new(tmp_path, "1", None)).id
        h.commit(new(tmp_path, "2", v1))
        blobs = {f.sha256 for v in h.versions() for f in v.files.values()}
        # A reader holds the database open, as the daemon would.
        assert main(["--config", str(config), "backup", "-o", str(tmp_path / "b.sqlite3")]) == 0
        assert main(["--config", str(config), "backup", "-o", str(tmp_path / "b.tar")]) == 0
    with sqlite3.connect(tmp_path / "b.sqlite3") as conn:
        assert conn.execute("SELECT count(*) FROM versions").fetchone() == (2,)
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    restored = tmp_path / "restored"
    with tarfile.open(tmp_path / "b.tar") as tar:
        tar.extractall(restored, filter="data")
    with History(f"sqlite:///{restored / 'history.sqlite3'}", restored) as back:
        assert len(back.versions()) == 2 and back.recover(remove_orphans=False).ok
        assert {f.sha256 for v in back.versions() for f in v.files.values()} == blobs
    capsys.readouterr()
    assert main(["--config", str(config), "backup", "-o", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_backup_of_a_shop_database_points_to_pg_dump(pg_url: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, tmp_path / "d", pg_url)
    assert main(["--config", str(config), "backup", "-o", str(tmp_path / "x.sqlite3")]) == 1
    assert "pg_dump" in capsys.readouterr().err and not (tmp_path / "x.sqlite3").exists()


def test_part_commands_and_history_entries(url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, tmp_path / "d", url if url.startswith("postgresql") else "")
    model = tmp_path / "cube.stl"
    import trimesh

    trimesh.creation.box((10, 10, 10)).export(model)
    assert main(["--config", str(config), "part", "new", "cube", "--model", str(model)]) == 0
    assert main(["--config", str(config), "part", "new", "cube"]) == 1
    bad = tmp_path / "cloud.xyz"
    bad.write_text("0 0 0\n1 0 0\n0 1 0\n")
    assert main(["--config", str(config), "part", "new", "c2", "--model", str(bad)]) == 2
    assert main(["--config", str(config), "part", "use", "cube"]) == 0
    assert main(["--config", str(config), "part", "use", "nope"]) == 1
    capsys.readouterr()
    assert main(["--config", str(config), "part", "list", "--json"]) == 0
    parts = {p["name"]: p for p in json.loads(capsys.readouterr().out)}
    assert parts["cube"]["current"] and parts["cube"]["model"]["suffix"] == ".stl"
    assert not parts["default"]["current"] and "c2" not in parts
    db_url = url if url.startswith("postgresql") else f"sqlite:///{tmp_path / 'd' / 'history.sqlite3'}"
    with History(db_url, tmp_path / "d", station="bench-1") as h:
        v1 = h.commit(new(tmp_path, "1", None)).id
        h.commit(new(tmp_path, "d", None, part="default"))
    capsys.readouterr()
    assert main(["--config", str(config), "history", "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)
    assert [(e["id"], e["part"], e["station"], e["head"]) for e in entries] == [(v1, "cube", "bench-1", True)]
    assert main(["--config", str(config), "history", "--part", "default", "--json"]) == 0
    assert [e["part"] for e in json.loads(capsys.readouterr().out)] == ["default"]
    assert main(["--config", str(config), "history", "--all", "--station", "bench-1", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2
    assert main(["--config", str(config), "history", "--part", "nope"]) == 1
    assert main(["--config", str(config), "show", "head", "--part", "default", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["part"] == "default"
    out = tmp_path / "v1.ply"
    assert main(["--config", str(config), "export", "head", "--scan", "-o", str(out)]) == 0
    assert out.read_bytes().startswith(b"scan 1")
