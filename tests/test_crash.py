"""SIGKILL the daemon at random points of scan cycles; the history must stay exact.

Half the cycles are killed during capture (a scanner scan through the
control socket), half during or right after the commit (a dropped scan
file, whose cycle is short). After every kill the history is opened
directly: integrity_check ok, every blob a row names present with its hash,
every earlier version unchanged, at most one new version, and every version
the daemon logged as committed present. Finally a restarted daemon removes
the orphans and the next scans work. Kill points come from a seeded RNG.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
from test_daemon_integration import DaemonProcess, Simulator, knight_file, scan, station_config

from core.io.files import write_ply
from simulators.physics import random_rest_pose, simulate_scan
from station.control import request
from station.errors import DaemonError
from station.history import History

CYCLES = 6
DROP_POINTS = 4000

pytestmark = pytest.mark.slow


def wait_state(sock: Path, wanted: set[str], timeout_s: float = 120.0, head_after: int | None = -1) -> dict:
    """Poll the daemon until its state is one of ``wanted`` (or head moves past ``head_after``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = request(sock, {"op": "status"}, timeout_s=5.0)["state"]
        except DaemonError:
            time.sleep(0.05)
            continue
        if state["state"] in wanted:
            return state
        if head_after != -1 and state["head"] is not None and (head_after is None or state["head"] > head_after):
            return state
        time.sleep(0.01)
    raise AssertionError(f"daemon never reached {wanted}")


def snapshot(history: History) -> dict[int, dict[str, str]]:
    return {v.id: {role: f.sha256 for role, f in v.files.items()} for v in history.versions()}


def test_sigkill_during_capture_and_commit(tmp_path: Path, data_dir: Path) -> None:
    workpiece = tmp_path / "workpiece.stl"
    work = knight_file(data_dir, workpiece)
    scans_dir = tmp_path / "exports"
    scans_dir.mkdir()
    for i in range(CYCLES // 2 + 1):
        cloud, _ = simulate_scan(work.mesh, pose=random_rest_pose(work.mesh, np.random.default_rng(i)),
                                 views=2, seed=i)
        keep = np.sort(np.random.default_rng(i).choice(len(cloud), DROP_POINTS, replace=False))
        write_ply(scans_dir / f"export{i}.ply", cloud.points[keep], cloud.normals[keep])
    drop = tmp_path / "drop"
    drop.mkdir()
    sim = Simulator(workpiece, tmp_path / "sim.toml", seed=11)
    config = station_config(tmp_path, sim, workpiece,
                            trigger={"drop": {"type": "drop-folder", "path": str(drop), "settle_s": 0.3}})
    data_dir_station = Path(sim.config["station"]["data_dir"])
    sock = Path(sim.config["control"]["socket"])
    url = f"sqlite:///{data_dir_station / 'history.sqlite3'}"
    rng = np.random.default_rng(20261212)
    known: dict[int, dict[str, str]] = {}
    kinds = []
    try:
        for cycle in range(CYCLES):
            daemon = DaemonProcess(config, tag=str(cycle))
            try:
                daemon.wait_ready()
                head = request(sock, {"op": "status"})["state"]["head"]
                if cycle % 2 == 0:
                    assert request(sock, {"op": "scan"})["accepted"]
                    wait_state(sock, {"capturing"})
                    time.sleep(rng.uniform(0.0, 1.5))
                    kinds.append("capture")
                else:
                    (scans_dir / f"export{cycle // 2}.ply").rename(drop / f"export{cycle // 2}.ply")
                    wait_state(sock, {"reflecting", "committing"})
                    state = wait_state(sock, {"committing"}, head_after=head)
                    time.sleep(rng.uniform(0.0, 0.03))
                    kinds.append(f"commit ({state['state']})")
            finally:
                daemon.kill()
            logged = {int(n) for n in re.findall(r"committed version (\d+)", daemon.log.read_text())}
            with History(url, data_dir_station) as history:
                report = history.recover(remove_orphans=False)
                assert report.ok, (cycle, report)
                now = snapshot(history)
            assert {k: now[k] for k in known} == known, f"cycle {cycle}: an earlier version changed"
            assert len(set(now) - set(known)) <= 1
            assert logged <= set(now), f"cycle {cycle}: logged {logged}, history {sorted(now)}"
            known = now
        # A clean start: orphans of the interrupted commits go, the next scans work.
        daemon = DaemonProcess(config, tag="final")
        try:
            daemon.wait_ready()
            with History(url, data_dir_station) as history:
                referenced = {f.path for v in history.versions() for f in v.files.values()}
                assert set(history.blobs.iter_files()) == referenced
            remaining = sorted(scans_dir.glob("*.ply"))
            remaining[0].rename(drop / remaining[0].name)
            wait_state(sock, set(), head_after=max(known, default=None))
            version = scan(config)
            assert daemon.terminate() == 0
        finally:
            daemon.kill()
    finally:
        sim.stop()
    with History(url, data_dir_station) as history:
        assert history.recover(remove_orphans=False).ok
        assert history.integrity_check() == "ok"
        final = snapshot(history)
    assert version in final and len(final) == len(known) + 2
    assert {k: final[k] for k in known} == known
    assert len(kinds) == CYCLES
