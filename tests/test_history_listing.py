"""``station history`` reads through the database's own driver: the same versions, the same bytes.

:mod:`station.history.listing` reads the rows without SQLAlchemy; these
tests hold it to :class:`History` (the ORM read) on SQLite and on a real
PostgreSQL (``tests/pg.py``, never skipped): the same records, and the same
``--json`` output byte for byte, on a store with two parts, two stations, a
branch, change regions, non-ASCII text and a NaN the station stores as null.
"""

from __future__ import annotations

import io
import json
import math
import sqlite3
from contextlib import closing
from pathlib import Path

import pytest

from station.cli import main
from station.history import History, NewVersion
from station.history.listing import PAGE_ROWS, open_listing, page_sql
from station.history.models import Base, VersionFileRow, VersionRow
from station.history.records import FILE_COLUMNS, VERSION_COLUMNS, UnknownPartError
from station.output import print_json


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'data' / 'history.sqlite3'}"
    return request.getfixturevalue("pg_url")


def files(tmp_path: Path, tag: str) -> dict[str, Path]:
    out = {}
    for role, suffix in (("scan", ".ply"), ("model", ".stl"), ("changes", ".json")):
        path = tmp_path / f"{role}-{tag}{suffix}"
        path.write_bytes(f"{role} {tag}".encode())
        out[role] = path
    return out


def populate(url: str, tmp_path: Path) -> dict[str, int]:
    """Two stations committing to two parts, one branch; the version ids by name."""
    ids = {}
    with History(url, tmp_path / "data", station="bench-1") as one, \
            History(url, tmp_path / "data-2", station="bench-2") as two:
        one.new_part("bracket")
        two.use_part("bracket")
        ids["d1"] = one.commit(NewVersion(parent=None, trigger="pedal", files=files(tmp_path, "d1"),
                                          identity={"driver": "nextengine", "serial": "SN1"}, points=20)).id
        ids["b1"] = two.commit(NewVersion(parent=None, trigger="drop-folder", files=files(tmp_path, "b1"),
                                          part="bracket", trigger_detail={"file": "scan-ü.ply"})).id
        ids["b2"] = two.commit(NewVersion(
            parent=ids["b1"], trigger="serial-button", files=files(tmp_path, "b2"), part="bracket",
            transform=[[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], rmse=0.0123456789,
            fitness=math.nan, ambiguous=True, level_of_detection=0.21,
            regions=[{"id": 1, "kind": "removed", "volume": 12.5, "centroid": (1.0, -2.0, 3.25)}],
            summary={"removed_volume": 12.5, "timings_s": {"capture": 3.1, "register": 0.8}, "note": "Gehäuse"},
        )).id
        one.update_summary(ids["b2"], {"cycle_s": 9.5, "peak_memory_mb": 812.0})
        one.checkout(ids["b1"], part="bracket")
        ids["b3"] = one.commit(NewVersion(parent=ids["b1"], trigger="pedal", files=files(tmp_path, "b3"),
                                          part="bracket")).id  # a branch beside b2
        one.checkout(ids["b2"], part="bracket")
        ids["d2"] = two.commit(NewVersion(parent=ids["d1"], trigger="pedal", files=files(tmp_path, "d2"),
                                          part="default")).id
    return ids


def write_config(tmp_path: Path, url: str) -> Path:
    config = tmp_path / "station.toml"
    database = f'database_url = "{url}"\n' if url.startswith("postgresql") else ""
    config.write_text(f'[station]\ndata_dir = "{tmp_path / "data"}"\nname = "bench-2"\n{database}'
                      f'[control]\nsocket = "{tmp_path / "c.sock"}"\n')
    return config


def orm_json(history: History, part: str | None, station: str | None = None) -> str:
    """What ``history --json`` printed when it read through :class:`History`."""
    heads = {p.name: p.head for p in history.parts()}
    out = io.StringIO()
    print_json(out, [{**v.to_dict(), "head": v.id == heads.get(v.part)}
                     for v in history.versions(part, station=station)])
    return out.getvalue()


def test_the_listing_reads_every_column_of_the_models() -> None:
    assert VERSION_COLUMNS == tuple(c.name for c in VersionRow.__table__.columns)
    assert ("version_id", *FILE_COLUMNS) == tuple(c.name for c in VersionFileRow.__table__.columns
                                                  if c.name != "id")
    assert {"parts", "refs", "stations", "versions", "version_files"} <= set(Base.metadata.tables)


def test_the_listing_gives_the_same_versions_as_the_history(url: str, tmp_path: Path) -> None:
    populate(url, tmp_path)
    with History(url, tmp_path / "data", station="bench-2") as history:
        listing = open_listing(url, tmp_path / "data", "bench-2")
        assert listing is not None, "the listing fell back to SQLAlchemy on a plain database"
        with listing:
            assert listing.current_part_name() == history.current_part_name() == "bracket"
            assert listing.heads() == {p.name: p.head for p in history.parts()}
            for part in (None, "default", "bracket"):
                for station in (None, "bench-1", "bench-2", "nobody"):
                    expected = history.versions(part, station=station)
                    assert list(listing.versions(part, station=station)) == expected, (part, station)
                    assert list(listing.versions(part, station=station, page_rows=1)) == expected
            with pytest.raises(UnknownPartError, match="no part nope"):
                listing.versions("nope")
        b2 = history.versions("bracket")[1]
        assert b2.fitness is None and b2.summary["cycle_s"] == 9.5 and b2.regions[0]["centroid"] == [1.0, -2.0, 3.25]


def test_history_json_is_unchanged_byte_for_byte(url: str, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    ids = populate(url, tmp_path)
    config = write_config(tmp_path, url)
    with History(url, tmp_path / "data", station="bench-2") as history:
        cases = {(): orm_json(history, "bracket"), ("--part", "default"): orm_json(history, "default"),
                 ("--all",): orm_json(history, None),
                 ("--all", "--station", "bench-1"): orm_json(history, None, "bench-1")}
    for extra, expected in cases.items():
        capsys.readouterr()
        assert main(["--config", str(config), "history", *extra, "--json"]) == 0
        assert capsys.readouterr().out == expected, extra
    entries = json.loads(cases[("--all",)])
    assert [e["id"] for e in entries] == sorted(ids.values())
    fields = {"id", "parent", "part", "station", "created", "trigger", "trigger_detail", "device", "units",
              "points", "registration", "rmse", "fitness", "level_of_detection", "regions", "model_format",
              "summary", "files", "head"}
    assert all(set(e) == fields for e in entries)
    by_id = {e["id"]: e for e in entries}
    assert by_id[ids["b2"]]["head"] and not by_id[ids["b3"]]["head"] and by_id[ids["b3"]]["parent"] == ids["b1"]
    assert (by_id[ids["b1"]]["part"], by_id[ids["b1"]]["station"]) == ("bracket", "bench-2")
    assert set(by_id[ids["d1"]]["files"]) == {"changes", "model", "scan"}
    capsys.readouterr()
    assert main(["--config", str(config), "history", "--part", "nope", "--json"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and "no part nope" in captured.err


def test_the_listing_leaves_what_it_cannot_read_plainly_to_the_history(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "data" / "history.sqlite3"
    assert open_listing(f"sqlite:///{missing}", tmp_path / "data", "s") is None  # History creates it
    assert open_listing("sqlite:///:memory:", tmp_path, "s") is None
    assert open_listing(f"sqlite:///{missing}?mode=ro", tmp_path, "s") is None
    assert open_listing("mysql+pymysql://u@localhost/db", tmp_path, "s") is None
    missing.parent.mkdir()
    sqlite3.connect(missing).close()  # an empty file: not migrated yet
    assert open_listing(f"sqlite:///{missing}", tmp_path / "data", "s") is None
    config = write_config(tmp_path, "")
    assert main(["--config", str(config), "history", "--json"]) == 0  # History migrates it
    assert capsys.readouterr().out == "[]\n"
    assert open_listing(f"sqlite:///{missing}", tmp_path / "data", "s") is not None
    with closing(sqlite3.connect(missing)) as db, db:
        db.execute("UPDATE alembic_version SET version_num = '9999'")
    assert open_listing(f"sqlite:///{missing}", tmp_path / "data", "s") is None
    assert main(["--config", str(config), "history", "--json"]) == 1  # and History refuses it in one line
    assert "newer than this station's code knows" in capsys.readouterr().err


def test_a_page_of_one_part_is_read_by_its_index(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'data' / 'history.sqlite3'}"
    populate(url, tmp_path)
    with closing(sqlite3.connect(tmp_path / "data" / "history.sqlite3")) as db:
        plan = " ".join(row[-1] for row in db.execute(f"EXPLAIN QUERY PLAN {page_sql(['part_id = ?'])}", (2, 0)))
    assert "USING INDEX ix_versions_part_id_id" in plan and "TEMP B-TREE" not in plan, plan
    assert f"LIMIT {PAGE_ROWS}" in page_sql([])


def test_a_file_of_a_shop_database_is_fetched_from_it(pg_url: str, tmp_path: Path) -> None:
    ids = populate(pg_url, tmp_path)
    listing = open_listing(pg_url, tmp_path / "elsewhere", "bench-3")  # a station without the files
    assert listing is not None
    with listing:
        version = next(v for v in listing.versions("default") if v.id == ids["d1"])
        assert not version.files["scan"].cache_path.exists()
        assert version.file("scan").read_bytes() == b"scan d1"
