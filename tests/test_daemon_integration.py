"""The daemon as its own process against ``station simulate nextengine`` (started by the test).

Scan → carve the workpiece file → scan finds the removed material; an
unchanged scan finds nothing; ``checkout`` then scan makes a branch; the
notify protocol over a datagram socket; degraded start and hot-plug;
SIGTERM mid-scan. The helpers here are shared with ``test_crash.py``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from simulators.workpiece import Workpiece

ROOT = Path(__file__).resolve().parents[1]
STATION = [sys.executable, "-m", "station.cli"]
VIEWS = 4
START_TIMEOUT_S = 90.0
SCAN_TIMEOUT_S = 300.0

pytestmark = pytest.mark.slow


def dump_toml(data: dict[str, Any]) -> str:
    """Tables of scalars, lists and sub-tables: all a station config holds."""
    lines: list[str] = []

    def table(prefix: str, values: dict[str, Any]) -> None:
        scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
        if scalars or not values:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {json.dumps(v)}" for k, v in scalars.items())
            lines.append("")
        for k, v in values.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for name, values in data.items():
        table(name, values)
    return "\n".join(lines)


def knight_file(data_dir: Path, path: Path) -> Workpiece:
    work = Workpiece.from_file(data_dir / "knight.stl")
    work.save(path)
    return work


def gouge(work: Workpiece, radius_mm: float = 8.0, outside_mm: float = 5.0) -> Workpiece:
    """A spherical gouge, 3 mm deep, into the knight's side, as with a rasp."""
    mesh = work.mesh
    bounds = mesh.bounds
    aim = np.array([bounds[1][0], bounds[:, 1].mean() - 8.0, bounds[:, 2].mean()])
    point, _, face = trimesh.proximity.closest_point(mesh, aim[None])
    return work.carve_sphere(point[0] + mesh.face_normals[face[0]] * outside_mm, radius_mm=radius_mm)


class Simulator:
    """``station simulate nextengine`` in the background."""

    def __init__(self, workpiece: Path, config: Path, *, seed: int = 0, socket_path: Path | None = None,
                 data_dir: Path | None = None) -> None:
        args = [*STATION, "simulate", "nextengine", "--workpiece", str(workpiece), "--write-config",
                str(config), "--seed", str(seed), "--views", str(VIEWS), "--exposure-s", "0.01"]
        if socket_path is not None:
            args += ["--socket", str(socket_path)]
        if data_dir is not None:
            args += ["--data-dir", str(data_dir)]
        config.unlink(missing_ok=True)
        self.log = config.with_suffix(".sim.log")
        with self.log.open("w") as log:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log,
                                         start_new_session=True)
        deadline = time.monotonic() + START_TIMEOUT_S
        while not (config.exists() and "[control]" in config.read_text()):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"simulator did not start: {self.log.read_text()[-2000:]}")
            time.sleep(0.2)
        self.config = tomllib.loads(config.read_text())

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class NotifyListener:
    """The datagram socket systemd would give the service, read continuously as systemd does."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[dict[str, str]] = []
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._closed.is_set():
            try:
                data = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append(dict(line.split("=", 1) for line in data.splitlines() if "=" in line))

    def wait_for(self, key: str, value: str | None = None, timeout_s: float = START_TIMEOUT_S) -> dict[str, str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in list(self.messages):
                if key in msg and (value is None or value in msg[key]):
                    return msg
            time.sleep(0.05)
        raise AssertionError(f"no {key}={value} notification; got {self.messages[-5:]}")

    def close(self) -> None:
        if not self._closed.is_set():
            self._closed.set()
            self._thread.join(timeout=2)
            self.sock.close()


class DaemonProcess:
    """``station run`` with a NOTIFY_SOCKET, its stderr kept in a log file."""

    def __init__(self, config: Path, *, watchdog_usec: int = 0, tag: str = "") -> None:
        self.config = config
        self.notify = NotifyListener(config.parent / f"notify{tag}.sock")
        env = {**os.environ, "NOTIFY_SOCKET": str(self.notify.path), "PYTHONUNBUFFERED": "1"}
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        self.log = config.parent / f"daemon{tag}.log"
        with self.log.open("w") as log:
            self.proc = subprocess.Popen([*STATION, "--config", str(config), "run"], cwd=ROOT, env=env,
                                         stdout=subprocess.DEVNULL, stderr=log, start_new_session=True)

    def wait_ready(self) -> dict[str, str]:
        try:
            return self.notify.wait_for("READY", "1")
        except AssertionError:
            raise AssertionError(f"daemon not ready: {self.log.read_text()[-3000:]}") from None

    def terminate(self, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            time.sleep(0.3)  # let the reader take the last datagrams
            self.notify.close()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.notify.close()


def station(config: Path, *args: str, check: bool = True, timeout_s: float = SCAN_TIMEOUT_S) -> subprocess.CompletedProcess:
    result = subprocess.run([*STATION, "--config", str(config), *args], cwd=ROOT, capture_output=True,
                            text=True, timeout=timeout_s)
    if check and result.returncode != 0:
        raise AssertionError(f"station {' '.join(args)} exited {result.returncode}: {result.stderr[-2000:]}")
    return result


def scan(config: Path) -> int:
    return int(station(config, "scan", "--wait").stdout.strip())


def history(config: Path) -> list[dict[str, Any]]:
    return json.loads(station(config, "history", "--json").stdout)


def station_config(tmp_path: Path, sim: Simulator, model: Path, **extra: dict[str, Any]) -> Path:
    """The simulator's config plus the initial model and test settings."""
    data = {k: dict(v) for k, v in sim.config.items()}
    data["station"] = {**data["station"], "scanner_retry_s": 0.5}
    data["model"] = {"path": str(model)}
    for name, values in extra.items():
        data[name] = {**data.get(name, {}), **values}
    path = tmp_path / "station.toml"
    path.write_text(dump_toml(data))
    return path


@pytest.fixture
def knight(data_dir: Path, tmp_path: Path) -> tuple[Path, Workpiece]:
    path = tmp_path / "workpiece.stl"
    return path, knight_file(data_dir, path)


def test_carve_unchanged_and_branch(tmp_path: Path, knight: tuple[Path, Workpiece]) -> None:
    workpiece_path, work = knight
    model = tmp_path / "model.stl"
    work.save(model)
    sim = Simulator(workpiece_path, tmp_path / "sim.toml", seed=5)
    daemon = None
    try:
        config = station_config(tmp_path, sim, model)
        daemon = DaemonProcess(config)
        daemon.wait_ready()
        v1 = scan(config)
        carved = gouge(work)
        carved.save(workpiece_path)
        true_removed = work.volume - carved.volume
        v2 = scan(config)
        v3 = scan(config)  # nothing changed since v2
        station(config, "checkout", str(v2))
        v4 = scan(config)
        assert daemon.terminate() == 0
    finally:
        if daemon is not None:
            daemon.kill()
        sim.stop()
    versions = {v["id"]: v for v in history(config)}
    assert [versions[v]["parent"] for v in (v1, v2, v3, v4)] == [None, v1, v2, v2]
    for v in versions.values():
        assert {"id", "parent", "created", "rmse", "regions"} <= set(v)
    removed = [r for r in versions[v2]["regions"] if r["kind"] == "removed"]
    assert removed, versions[v2]["regions"]
    biggest = max(removed, key=lambda r: r["volume"])
    assert -biggest["model_volume_change"] == pytest.approx(true_removed, rel=0.25)
    assert versions[v3]["regions"] == [], versions[v3]["regions"]
    shown = json.loads(station(config, "show", str(v2), "--json").stdout)
    assert shown["device"]["driver"] == "nextengine"
    out = tmp_path / "v2.stl"
    station(config, "export", str(v2), "-o", str(out))
    assert trimesh.load(out).volume == pytest.approx(carved.volume, rel=0.02)


def test_two_placements_make_one_version(tmp_path: Path, knight: tuple[Path, Workpiece]) -> None:
    """[station] placements = 2: the first scan is kept, the second (part laid another way) commits."""
    workpiece_path, work = knight
    model = tmp_path / "model.stl"
    work.save(model)
    carved = gouge(work)
    carved.save(workpiece_path)
    true_removed = work.volume - carved.volume
    sim = Simulator(workpiece_path, tmp_path / "sim.toml", seed=7)
    daemon = None
    try:
        config = station_config(tmp_path, sim, model, station={"placements": 2})
        daemon = DaemonProcess(config)
        daemon.wait_ready()
        first = station(config, "scan", "--wait")
        assert first.stdout.strip() == "" and "placement 1 of 2 scanned" in first.stderr
        status = json.loads(station(config, "status", "--json").stdout)
        assert status["status"].startswith("placement 1 of 2") and status["placements"] == {"done": 1, "total": 2}
        assert history(config) == []
        # Laid another way: the simulator puts a changed file back on the table in a new pose.
        turned = carved.mesh.copy().apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        Workpiece.from_mesh(turned).save(workpiece_path)
        version = scan(config)
        assert daemon.terminate() == 0
    finally:
        if daemon is not None:
            daemon.kill()
        sim.stop()
    versions = history(config)
    assert [v["id"] for v in versions] == [version]
    shown = json.loads(station(config, "show", str(version), "--json").stdout)
    assert {"scan", "scan_2", "model"} <= set(shown["files"])
    removed = [r for r in versions[0]["regions"] if r["kind"] == "removed"]
    biggest = max(removed, key=lambda r: r["volume"])
    assert -biggest["model_volume_change"] == pytest.approx(true_removed, rel=0.25)


def test_notify_protocol_and_sigterm_mid_scan(tmp_path: Path, knight: tuple[Path, Workpiece]) -> None:
    workpiece_path, _ = knight
    sim = Simulator(workpiece_path, tmp_path / "sim.toml", seed=6)
    daemon = None
    try:
        config = station_config(tmp_path, sim, workpiece_path)
        daemon = DaemonProcess(config, watchdog_usec=1_000_000)
        ready = daemon.wait_ready()
        assert ready["STATUS"].startswith("waiting for")
        daemon.notify.wait_for("WATCHDOG", "1", timeout_s=10)
        reply = json.loads(station(config, "scan", "--json").stdout)
        assert reply["ok"] and reply["accepted"]
        daemon.notify.wait_for("STATUS", "scanning 1/", timeout_s=60)
        assert daemon.terminate() == 0
        assert any(m.get("STOPPING") == "1" for m in daemon.notify.messages)
    finally:
        if daemon is not None:
            daemon.kill()
        sim.stop()
    assert "scan abandoned" in daemon.log.read_text()
    assert history(config) == []
    data_dir = Path(sim.config["station"]["data_dir"])
    assert not (data_dir / "work").exists() or not any((data_dir / "work").iterdir())
    assert station(config, "status", check=False).returncode == 1  # no daemon answers


def test_degraded_start_then_hot_plug(tmp_path: Path, knight: tuple[Path, Workpiece]) -> None:
    workpiece_path, _ = knight
    sim_socket = tmp_path / "ne.sock"
    data_dir = tmp_path / "data"
    config = tmp_path / "station.toml"
    config.write_text(dump_toml({
        "station": {"data_dir": str(data_dir), "scanner_retry_s": 0.5},
        "scanner": {"driver": "nextengine", "url": f"sim://{sim_socket}", "views": VIEWS},
        "model": {"path": str(workpiece_path)},
        "control": {"socket": str(tmp_path / "control.sock")},
    }))
    daemon = DaemonProcess(config)
    sim = None
    try:
        ready = daemon.wait_ready()
        assert ready["STATUS"].startswith("scanner missing")
        status = json.loads(station(config, "status", "--json").stdout)
        assert status["state"] == "scanner-missing" and not status["scanner"]["connected"]
        assert history(config) == []
        refused = station(config, "scan", "--wait", check=False)
        assert refused.returncode == 1 and "scanner missing" in refused.stderr
        sim = Simulator(workpiece_path, tmp_path / "sim.toml", socket_path=sim_socket, data_dir=data_dir)
        daemon.notify.wait_for("STATUS", "waiting for", timeout_s=60)
        assert json.loads(station(config, "status", "--json").stdout)["scanner"]["connected"]
        assert daemon.terminate() == 0
    finally:
        daemon.kill()
        if sim is not None:
            sim.stop()
