"""Several stations, one history: daemons sharing a database (SQLite file or a real PostgreSQL).

In-process daemons (``test_daemon.py``'s bench scanner, each station its
own control socket; on PostgreSQL its own data dir too, the database their
only link; on SQLite, one machine's stations, the data dir beside the
database file) run on both engines: a part scanned at one station, carved, scanned at the other;
both scanning at once; a check-out during a scan. The out-of-process test
runs two ``station run`` daemons against two ``station simulate
nextengine`` scanners on PostgreSQL and SIGKILLs one mid-commit.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from test_crash import wait_state
from test_daemon import BenchScanner, Running, gouge
from test_daemon_integration import (
    STATION,
    DaemonProcess,
    Simulator,
    dump_toml,
    knight_file,
    station,
)

from core.io.files import read_mesh
from drivers.triggers.base import TriggerEvent
from station.cli import main
from station.config import load_config
from station.control import request
from station.daemon import Daemon, Ticket
from station.history import History

pytestmark = pytest.mark.slow


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'shop.sqlite3'}"
    return request.getfixturevalue("pg_url")


def bench_config(tmp_path: Path, name: str, url: str, **station: Any) -> Path:
    """A station's TOML: its own data dir and socket, the shared database."""
    path = tmp_path / f"{name}.toml"
    path.write_text(dump_toml({
        "station": {"data_dir": str(station_data(tmp_path, url, name)), "database_url": url, "name": name,
                    "scanner_retry_s": 0.2, **station},
        "control": {"socket": str(tmp_path / f"{name}.sock")}}))
    return path


def gouge_center(work: Any) -> np.ndarray:
    """Where :func:`test_daemon.gouge` puts its sphere's centre (the model's frame)."""
    mesh = work.mesh
    bounds = mesh.bounds
    aim = np.array([bounds[1][0], bounds[:, 1].mean() - 8.0, bounds[:, 2].mean()])
    point, _, face = trimesh.proximity.closest_point(mesh, aim[None])
    return point[0] + mesh.face_normals[face[0]] * 5.0


def station_data(tmp_path: Path, url: str, name: str) -> Path:
    # SQLite keeps the files beside the database: its stations (one machine) share the data dir.
    return tmp_path / ("data" if url.startswith("sqlite") else f"data-{name}")


def bench(config: Path, workpiece: Path, seed: int, view_s: float = 0.0) -> Running:
    scanner = BenchScanner(workpiece, seed=seed, view_s=view_s)
    return Running(Daemon(load_config(config), scanner_factory=lambda: scanner))


def accept(running: Running) -> Ticket:
    ticket = running.daemon.accept(TriggerEvent("test"))
    assert isinstance(ticket, Ticket), ticket
    return ticket


def finished(ticket: Ticket) -> Ticket:
    assert ticket.done.wait(180), "scan did not finish"
    assert ticket.error is None, ticket.error
    return ticket


def test_part_moves_between_stations_and_both_scan_at_once(url: str, tmp_path: Path, data_dir: Path) -> None:
    workpiece = tmp_path / "workpiece.stl"
    work = knight_file(data_dir, workpiece)
    model = tmp_path / "knight-model.stl"
    work.save(model)
    config_a, config_b = bench_config(tmp_path, "A", url), bench_config(tmp_path, "B", url)
    assert main(["--config", str(config_a), "part", "new", "knight", "--model", str(model)]) == 0
    for config in (config_a, config_b):
        assert main(["--config", str(config), "part", "use", "knight"]) == 0
    a, b = bench(config_a, workpiece, seed=1), bench(config_b, workpiece, seed=2)
    try:
        v_a = finished(accept(a)).version
        carved = gouge(work)
        carved.save(workpiece)  # carved at the bench, then laid on station B
        true_removed = work.volume - carved.volume
        v_b = finished(accept(b)).version
        head_before = v_b
        both = [accept(a), accept(b)]  # both stations scan the part at once
        for ticket in both:
            finished(ticket)
    finally:
        a.close()
        b.close()
    with History(url, station_data(tmp_path, url, "B"), station="B") as history:
        versions = {v.id: v for v in history.versions("knight")}
        mine = versions[v_b]
        assert versions[v_a].parent is None and versions[v_a].station == "A"
        assert mine.parent == v_a and mine.station == "B" and mine.part == "knight"
        removed = max((r for r in mine.regions if r["kind"] == "removed"), key=lambda r: r["volume"])
        assert -removed["model_volume_change"] == pytest.approx(true_removed, rel=0.25)
        # B reads A's model (from the database on PostgreSQL): the uncarved knight.
        assert read_mesh(versions[v_a].file("model")).volume == pytest.approx(work.volume, rel=0.02)
        concurrent = [versions[t.version] for t in both]
        assert len({v.id for v in concurrent}) == 2
        assert {v.parent for v in concurrent} == {head_before}, "both were compared with the same head"
        branch = [t for t in both if t.branch]
        assert len(branch) == 1 and "branch" in branch[0].branch
        assert history.head_id("knight") == next(t.version for t in both if not t.branch)
        assert history.recover(remove_orphans=False, deep=True).ok
    with History(url, station_data(tmp_path, url, "A"), station="A") as other:
        assert [v.id for v in other.versions("knight")] == sorted(versions)


def test_checkout_is_refused_during_a_scan_and_a_lost_race_is_a_branch(url: str, tmp_path: Path,
                                                                         data_dir: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    workpiece = tmp_path / "workpiece.stl"
    knight_file(data_dir, workpiece)
    config_a, config_b = bench_config(tmp_path, "A", url), bench_config(tmp_path, "B", url)
    a = bench(config_a, workpiece, seed=3, view_s=0.6)
    try:
        v1 = finished(accept(a)).version
        v2 = finished(accept(a)).version
        ticket = accept(a)
        wait_state(config_a.parent / "A.sock", {"capturing"})
        capsys.readouterr()
        assert main(["--config", str(config_a), "checkout", str(v1)]) == 1
        err = capsys.readouterr().err
        assert "checkout refused: a scan is running" in err and err.count("\n") == 1
        # Once the scan was compared with head (v2), another station (idle, so not refused) moves
        # head back under it.
        wait_state(config_a.parent / "A.sock", {"registering", "detecting", "reflecting"})
        assert main(["--config", str(config_b), "checkout", str(v1)]) == 0
        finished(ticket)
        assert ticket.branch is not None and f"head moved to {v1}" in ticket.branch
        status = request(config_a.parent / "A.sock", {"op": "status"})["state"]
        assert status["branch"] == ticket.branch and status["status"] == ticket.branch
        assert status["head"] == v1
    finally:
        a.close()
    with History(url, station_data(tmp_path, url, "A"), station="A") as history:
        assert history.head_id() == v1  # the check-out was not undone by the scan
        assert history.get(ticket.version).parent == v2


def test_two_station_daemons_on_postgres_and_a_sigkill_mid_commit(pg_url: str, tmp_path: Path,
                                                                  data_dir: Path) -> None:
    """``station run`` twice, each with its own ``station simulate nextengine``; one database."""
    workpiece = tmp_path / "workpiece.stl"
    work = knight_file(data_dir, workpiece)
    model = tmp_path / "knight-model.stl"
    work.save(model)
    sims, daemons, configs = [], [], []
    try:
        for name, seed in (("A", 21), ("B", 22)):
            sim = Simulator(workpiece, tmp_path / f"sim-{name}.toml", seed=seed,
                            socket_path=tmp_path / f"ne-{name}.sock", data_dir=tmp_path / f"data-{name}")
            sims.append(sim)
            data = {k: dict(v) for k, v in sim.config.items()}
            data["station"] |= {"scanner_retry_s": 0.5, "database_url": pg_url, "name": name}
            data["control"] = {"socket": str(tmp_path / f"{name}.sock")}
            config = tmp_path / f"{name}.toml"
            config.write_text(dump_toml(data))
            configs.append(config)
        config_a, config_b = configs
        station(config_a, "part", "new", "knight", "--model", str(model))
        for config in configs:
            station(config, "part", "use", "knight")
        for tag, config in zip("AB", configs, strict=True):
            daemons.append(DaemonProcess(config, tag=tag))
        for daemon in daemons:
            daemon.wait_ready()
        v_a = int(station(config_a, "scan", "--wait").stdout)
        carved = gouge(work)
        carved.save(workpiece)
        true_removed = work.volume - carved.volume
        v_b = int(station(config_b, "scan", "--wait").stdout)
        listed = [json.loads(station(c, "history", "--json").stdout) for c in configs]
        for entries in listed:  # the same versions and files; each station caches them in its own folder
            for entry in entries:
                entry["files"] = {role: f["sha256"] for role, f in entry["files"].items()}
        assert listed[0] == listed[1] and [v["id"] for v in listed[0]] == [v_a, v_b]
        by_id = {v["id"]: v for v in listed[0]}
        assert by_id[v_b]["parent"] == v_a and by_id[v_b]["station"] == "B" and by_id[v_a]["station"] == "A"
        removed = [r for r in by_id[v_b]["regions"] if r["kind"] == "removed"]
        # Found against A's model (whose frame is the part's model's): where the rasp went in...
        center = gouge_center(work)
        assert any(np.linalg.norm(np.asarray(r["centroid"]) - center) < 8.0 for r in removed), removed
        # ...and what B's model lost. A 4-view simulated scan sees part of the gouge's wall only: with this
        # simulator seed the model lost 0.56 of the true volume (the single-station integration test, seed 5,
        # is within 0.25), so the band here is the one test_daemon.py uses for a sparse scan.
        lost = -sum(r["model_volume_change"] or 0.0 for r in removed)
        assert 0.5 * true_removed < lost < 1.25 * true_removed, (lost, true_removed, removed)
        exported = tmp_path / "a-model.stl"
        station(config_b, "export", str(v_a), "-o", str(exported))  # A's file, read by B from the database
        assert trimesh.load(exported).volume == pytest.approx(work.volume, rel=0.02)
        # SIGKILL station A while it commits (or just after: the window is short).
        sock_a = tmp_path / "A.sock"
        assert request(sock_a, {"op": "scan"})["accepted"]
        wait_state(sock_a, {"committing"}, timeout_s=300, head_after=v_b)
        daemons[0].kill()
        with History(pg_url, tmp_path / "check", station="check") as history:
            report = history.recover(remove_orphans=False, deep=True)
            assert report.ok, report
            after_kill = {v.id for v in history.versions()}
            assert {v_a, v_b} <= after_kill and len(after_kill) <= 3
            head = history.head_id("knight")
        v_next = int(station(config_b, "scan", "--wait").stdout)  # the other station carries on
        with History(pg_url, tmp_path / "check", station="check") as history:
            assert history.get(v_next).parent == head and history.head_id("knight") == v_next
            assert history.recover(remove_orphans=False, deep=True).ok
    finally:
        for daemon in daemons:
            daemon.kill()
        for sim in sims:
            sim.stop()


def test_checkout_cli_refusal_is_one_line_with_no_daemon_running(url: str, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """With no daemon on the socket checkout just moves head (nothing is in flight on this station)."""
    config = bench_config(tmp_path, "A", url)
    scan = tmp_path / "s.ply"
    scan.write_bytes(b"scan")
    with History(url, station_data(tmp_path, url, "A"), station="A") as history:
        from station.history import NewVersion

        v1 = history.commit(NewVersion(parent=None, trigger="t", files={"scan": scan})).id
        history.commit(NewVersion(parent=v1, trigger="t", files={"scan": scan}))
    capsys.readouterr()
    assert main(["--config", str(config), "checkout", str(v1)]) == 0
    assert "head of part default is version 1 (next scan branches beside 2)" in capsys.readouterr().err
    assert subprocess.run([*STATION, "--config", str(config), "checkout", "99"], capture_output=True,
                          text=True, timeout=120).stderr.count("\n") == 1
