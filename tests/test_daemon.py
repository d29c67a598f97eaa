"""The daemon in-process: scan cycles, busy triggers, degraded start and hot-plug, drop folder.

The scanner here is a small bench device built on the simulated turntable
physics (:mod:`simulators.physics`), injected through the daemon's
``scanner_factory`` the way a transport is injected into a driver. The
out-of-process tests against ``station simulate nextengine`` are in
``test_daemon_integration.py``.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from core.io.files import read_mesh, write_ply
from drivers.base import DeviceIdentity, Scan
from drivers.errors import DeviceNotFoundError
from drivers.triggers.base import TriggerEvent
from simulators.physics import random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece
from station.config import config_from_dict
from station.control import request
from station.daemon import Daemon, Ticket
from station.history import History

POINTS = 6000
VIEWS = 4


class BenchScanner:
    """A scanner over a workpiece file: a new random pose per capture, ``missing_opens`` failed handshakes."""

    def __init__(self, workpiece: Path, *, seed: int = 0, view_s: float = 0.0, missing_opens: int = 0,
                 points: int = POINTS) -> None:
        self.workpiece = workpiece
        self.points = points
        self.rng = np.random.default_rng(seed)
        self.view_s = view_s
        self.missing_opens = missing_opens
        self.is_open = False
        self.closes = 0

    def open(self) -> None:
        if self.missing_opens > 0:
            self.missing_opens -= 1
            raise DeviceNotFoundError("bench scanner: no device on the bus")
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        self.closes += 1

    def identify(self) -> DeviceIdentity:
        return DeviceIdentity("bench", "bench-1", "B0001", "1.0", "macro", "cafe")

    def capture(self, views: int | None = None, progress: Any = None) -> Scan:
        views = views or VIEWS
        mesh = read_mesh(self.workpiece)
        started = time.time()
        for done in range(1, views + 1):
            time.sleep(self.view_s)
            if progress is not None:
                progress(done, views)
        seed = int(self.rng.integers(1 << 30))
        cloud, _pose = simulate_scan(mesh, pose=random_rest_pose(mesh, np.random.default_rng(seed)),
                                     views=views, seed=seed)
        keep = np.random.default_rng(seed).choice(len(cloud), size=min(self.points, len(cloud)), replace=False)
        return Scan(cloud=cloud.subset(np.sort(keep)), identity=self.identify(), mode="macro", views=views,
                    started_s=started, finished_s=time.time())

    def __enter__(self) -> BenchScanner:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture(scope="module")
def knight(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("model") / "knight.stl"
    Workpiece.from_file(data_dir / "knight.stl").save(path)
    return path


@pytest.fixture(scope="module")
def block(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small stepped block with a knob: a cheap part for tests about the loop, not the geometry."""
    path = tmp_path_factory.mktemp("model") / "block.stl"
    part = Workpiece.from_mesh(trimesh.creation.box([40, 25, 15]))
    part.add_box([12, 8, 10], [10, 8, 8]).add_sphere([-12, -6, 7], 5).save(path)
    return path


class Running:
    """A daemon serving in a thread, stopped and shut down on exit."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.events = daemon.bus.subscribe()
        daemon.start()
        self.thread = threading.Thread(target=daemon.loop, daemon=True)
        self.thread.start()

    def wait_event(self, name: str, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                state = self.events.get(timeout=0.2)
            except queue.Empty:
                continue
            if state["event"] == name:
                return state
        raise AssertionError(f"no {name} event within {timeout_s} s")

    def close(self) -> None:
        self.daemon.stop()
        self.thread.join(timeout=30)
        self.daemon.shutdown()


def make_daemon(tmp_path: Path, scanner: BenchScanner, model: Path | None, **station: Any) -> Daemon:
    raw: dict[str, Any] = {"station": {"data_dir": str(tmp_path / "data"), "scanner_retry_s": 0.2, **station},
                           "control": {"socket": str(tmp_path / "control.sock")}}
    if model is not None:
        raw["model"] = {"path": str(model)}
    raw["trigger"] = {"drop": {"type": "drop-folder", "path": str(tmp_path / "drop"), "settle_s": 0.2}}
    return Daemon(config_from_dict(raw, tmp_path / "station.toml"), scanner_factory=lambda: scanner)


def gouge(work: Workpiece, radius_mm: float = 8.0, outside_mm: float = 5.0) -> Workpiece:
    """A spherical gouge (3 mm deep) into the knight's side, as with a rasp."""
    mesh = work.mesh
    bounds = mesh.bounds
    aim = np.array([bounds[1][0], bounds[:, 1].mean() - 8.0, bounds[:, 2].mean()])
    point, _, face = trimesh.proximity.closest_point(mesh, aim[None])
    center = point[0] + mesh.face_normals[face[0]] * outside_mm
    return work.carve_sphere(center, radius_mm=radius_mm)


def scan_and_wait(daemon: Daemon) -> Ticket:
    ticket = daemon.accept(TriggerEvent("test"))
    assert isinstance(ticket, Ticket), ticket
    assert ticket.done.wait(120)
    return ticket


def test_carve_then_scan_finds_the_removed_volume(tmp_path: Path, knight: Path) -> None:
    workpiece_path = tmp_path / "workpiece.stl"
    work = Workpiece.from_file(knight)
    work.save(workpiece_path)
    running = Running(make_daemon(tmp_path, BenchScanner(workpiece_path, seed=1), knight))
    try:
        first = scan_and_wait(running.daemon)
        assert first.error is None and first.version == 1
        carved = gouge(work)
        carved.save(workpiece_path)
        true_removed = work.volume - carved.volume
        second = scan_and_wait(running.daemon)
        assert second.error is None, second.error
        status = request(tmp_path / "control.sock", {"op": "status"})["state"]
        assert status["head"] == second.version and status["state"] == "idle"
    finally:
        running.close()
    with History(f"sqlite:///{tmp_path / 'data' / 'history.sqlite3'}", tmp_path / "data") as history:
        v2 = history.get(second.version)
        assert v2.parent == first.version
        removed = [r for r in v2.regions if r["kind"] == "removed"]
        assert removed, v2.regions
        biggest = max(removed, key=lambda r: r["volume"])
        # What the new model lost, through the region's boolean.
        assert -biggest["model_volume_change"] == pytest.approx(true_removed, rel=0.25)
        assert v2.summary["removed_volume"] == pytest.approx(true_removed, rel=0.25)
        # Change detection's own estimate, from a sparse 4-view scan (measured 0.82-0.95 of the
        # truth over poses since unseen gaps inside a footprint are filled); the boolean above is
        # what the model really lost.
        assert 0.5 * true_removed < biggest["volume"] < 1.25 * true_removed
        assert v2.file("model").exists() and v2.files["scan"].size_bytes > 0
        # The model file says no units; the scanner's millimetres label the change files.
        assert json.loads(v2.file("changes").read_text())["units"] == "mm"
        assert history.recover(remove_orphans=False).ok


def test_trigger_during_a_scan_is_queued_once_then_refused(tmp_path: Path, block: Path) -> None:
    running = Running(make_daemon(tmp_path, BenchScanner(block, seed=2, view_s=0.4), block))
    try:
        first = running.daemon.accept(TriggerEvent("pedal"))
        running.wait_event("scan:progress")
        second = running.daemon.accept(TriggerEvent("pedal"))
        third = running.daemon.accept(TriggerEvent("pedal"))
        assert isinstance(first, Ticket) and not first.queued
        assert isinstance(second, Ticket) and second.queued
        assert isinstance(third, str) and "busy" in third
        assert first.done.wait(120) and second.done.wait(120)
        assert (first.error, second.error) == (None, None)
        assert second.version == first.version + 1
    finally:
        running.close()
    with History.from_config(running.daemon.config) as history:
        assert [(v.id, v.parent) for v in history.versions()] == [(1, None), (2, 1)]


def test_refuse_policy_refuses_while_busy(tmp_path: Path, block: Path) -> None:
    running = Running(make_daemon(tmp_path, BenchScanner(block, seed=3, view_s=0.4), block,
                                  busy_policy="refuse"))
    try:
        first = running.daemon.accept(TriggerEvent("pedal"))
        running.wait_event("scan:progress")
        refused = running.daemon.accept(TriggerEvent("pedal"))
        assert isinstance(refused, str) and "busy" in refused
        assert running.daemon.bus.snapshot()["last_error"].startswith("trigger from pedal refused")
        assert isinstance(first, Ticket) and first.done.wait(120) and first.error is None
    finally:
        running.close()


def test_degraded_start_then_hot_plug(tmp_path: Path, block: Path) -> None:
    scanner = BenchScanner(block, missing_opens=3)
    daemon = make_daemon(tmp_path, scanner, block)
    running = Running(daemon)
    try:
        state = daemon.bus.snapshot()
        assert state["state"] == "scanner-missing"
        assert state["status"].startswith("scanner missing: bench scanner: no device")
        # History and status are served while degraded.
        reply = request(tmp_path / "control.sock", {"op": "status"})
        assert reply["state"]["scanner"]["connected"] is False
        refused = daemon.accept(TriggerEvent("pedal"))
        assert isinstance(refused, str) and refused.startswith("scanner missing")
        running.wait_event("scanner:connected", timeout_s=10)
        assert scanner.is_open and daemon.bus.snapshot()["state"] == "idle"
    finally:
        running.close()
    assert not scanner.is_open


def test_dropped_scan_file_becomes_a_version(tmp_path: Path, block: Path) -> None:
    daemon = make_daemon(tmp_path, BenchScanner(block, missing_opens=10**6), block, scanner_retry_s=30.0)
    running = Running(daemon)
    try:
        scan = BenchScanner(block, seed=4).capture()
        exported = tmp_path / "export.ply"
        write_ply(exported, scan.cloud.points, scan.cloud.normals)
        exported.rename(tmp_path / "drop" / "scan1.ply")
        committed = running.wait_event("scan:committed", timeout_s=120)
    finally:
        running.close()
    with History.from_config(daemon.config) as history:
        version = history.get(committed["last_version"])
    assert version.trigger == "drop" and version.device["driver"] == "drop-folder"
    assert version.points == len(scan.cloud)
    assert (tmp_path / "drop" / "ingested" / "scan1.ply").exists()


def test_bench_display_served_from_the_daemon(tmp_path: Path, block: Path) -> None:
    import urllib.error
    import urllib.request

    raw = {"station": {"data_dir": str(tmp_path / "data"), "serve_web": True},
           "control": {"socket": str(tmp_path / "control.sock")}, "web": {"port": 0}}
    daemon = Daemon(config_from_dict(raw, tmp_path / "station.toml"),
                    scanner_factory=lambda: BenchScanner(block))
    running = Running(daemon)
    try:
        token = (tmp_path / "web-token").read_text().strip()  # beside the control socket, 0640
        with pytest.raises(urllib.error.HTTPError, match="401"):
            urllib.request.urlopen(daemon.web.url + "api/state", timeout=10)
        asked = urllib.request.Request(daemon.web.url + "api/state", headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(asked, timeout=10) as reply:
            state = json.loads(reply.read())
        assert state["scanner"]["connected"] is True
    finally:
        running.close()


def test_a_step_model_stays_a_step_model(tmp_path: Path) -> None:
    from core.cad import parts
    from core.cad.faces import describe_faces
    from core.cad.step import brep_geometry, read_step_geometry, write_step
    from core.io.files import write_mesh

    model = write_step(tmp_path / "holder.step", parts.holder(hole_radius_mm=5.0))
    workpiece = write_mesh(tmp_path / "filed.stl", brep_geometry(parts.holder(hole_radius_mm=7.3)).mesh)
    running = Running(make_daemon(tmp_path, BenchScanner(workpiece, seed=3, points=12_000), model))
    try:
        ticket = scan_and_wait(running.daemon)
        assert ticket.error is None, ticket.error
        version = running.daemon.history.get(ticket.version)
    finally:
        running.close()
    assert version.model_format == "step" and version.file("model").suffix == ".step"
    holes = [f for f in describe_faces(read_step_geometry(version.file("model")).brep) if f.kind == "cylinder"]
    # The paper's experiment: the hole filed 2.3 mm wider is carried into the STEP model.
    assert [round(h.params["radius_mm"], 1) for h in holes] == [pytest.approx(7.3, abs=0.1)]
    assert all(r["action"] == "face offsets" for r in version.regions)
