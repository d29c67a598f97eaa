"""The watchdog is fed by real progress of each stage, not for as long as a scan may take.

:class:`station.progress.ProgressMonitor` with an injected clock and CPU
meter; then the daemon itself, with its notifier pointed at a datagram
socket as systemd's would be: WATCHDOG=1 keeps coming while idle and while
a geometry step computes, and stops while a capture waits on a silent
scanner or a step blocks without using the CPU.
"""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path
from typing import Any

from test_daemon import BenchScanner, Running, block  # noqa: F401  (fixture)

from drivers.triggers.base import TriggerEvent
from station.config import config_from_dict
from station.daemon import Daemon, Ticket
from station.notify import Notifier
from station.pipeline import PipelineSteps
from station.progress import ProgressMonitor

WINDOW_S = 10.0


class Fake:
    def __init__(self) -> None:
        self.now_s = 0.0
        self.cpu_s = 0.0

    def clock(self) -> float:
        return self.now_s

    def cpu(self) -> float:
        return self.cpu_s


def stalled(monitor: ProgressMonitor) -> str | None:
    return monitor.stalled(window_s=WINDOW_S, idle_window_s=WINDOW_S, stage_limit_s=100.0)


def test_progress_by_stage() -> None:
    fake = Fake()
    monitor = ProgressMonitor(clock=fake.clock, cpu=fake.cpu)
    fake.now_s = 5.0
    assert stalled(monitor) is None
    fake.now_s = 11.0  # the idle loop stopped beating
    assert stalled(monitor) == "main loop silent for 11 s"
    monitor.stage("capturing")
    for _ in range(5):  # a view every 8 s: progress
        fake.now_s += 8.0
        monitor.advance()
        assert stalled(monitor) is None
    fake.now_s += 11.0  # the scanner went silent
    assert stalled(monitor) == "capturing: no step done for 11 s"
    monitor.stage("registering")
    for _ in range(10):  # computing: 0.9 CPU-seconds a second, no callbacks
        fake.now_s += 5.0
        fake.cpu_s += 4.5
        assert stalled(monitor) is None
    for _ in range(2):  # blocked: no CPU
        fake.now_s += 5.0
        fake.cpu_s += 0.001
    assert stalled(monitor) == "registering: no CPU used for 10 s"
    monitor.stage("reflecting")
    for _ in range(25):  # busy for ever: the stage limit ends it
        fake.now_s += 5.0
        fake.cpu_s += 5.0
    assert stalled(monitor) == "reflecting has run for 125 s (limit 100 s)"


class Listener:
    """systemd's end of NOTIFY_SOCKET: when each WATCHDOG=1 came."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.path = path
        self.watchdogs: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            if b"WATCHDOG=1" in data:
                self.watchdogs.append(time.monotonic())

    def between(self, start_s: float, end_s: float) -> int:
        return sum(1 for t in self.watchdogs if start_s <= t <= end_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()


def test_daemon_withholds_the_watchdog_only_without_progress(tmp_path: Path, block: Path) -> None:  # noqa: F811
    """Interval 0.2 s (window 0.4 s): a 1.5 s silence between views, a 1.5 s sleep in a step stop it."""
    listener = Listener(tmp_path / "notify.sock")
    phases: dict[str, tuple[float, float]] = {}
    core = PipelineSteps().resolved()

    def blocked_register(*args: Any, **kw: Any) -> Any:
        start = time.monotonic()
        time.sleep(1.5)  # waiting on a lock, a file, a device: no CPU
        phases["blocked"] = (start + 0.6, time.monotonic())
        return core.register(*args, **kw)

    def computing_detect(*args: Any, **kw: Any) -> Any:
        start = time.monotonic()
        while time.monotonic() - start < 1.5:  # numeric work: CPU
            sum(i * i for i in range(10_000))
        phases["computing"] = (start + 0.6, time.monotonic())
        return core.detect(*args, **kw)

    raw: dict[str, Any] = {"station": {"data_dir": str(tmp_path / "data"), "watchdog_s": 0.2},
                           "control": {"socket": str(tmp_path / "control.sock")}, "model": {"path": str(block)}}
    scanner = BenchScanner(block, seed=9, view_s=1.5, points=1500)
    daemon = Daemon(config_from_dict(raw, tmp_path / "station.toml"), scanner_factory=lambda: scanner,
                    notifier=Notifier({"NOTIFY_SOCKET": str(listener.path)}),
                    steps=PipelineSteps(register=blocked_register, detect=computing_detect,
                                        reflect_mesh=core.reflect_mesh))
    running = Running(daemon)
    try:
        time.sleep(1.5)
        idle = (time.monotonic() - 1.2, time.monotonic())
        ticket = daemon.accept(TriggerEvent("test"))
        assert isinstance(ticket, Ticket)
        running.wait_event("scan:progress", timeout_s=30)  # view 1 of 4 done; view 2 takes 1.5 s
        view_gap = (time.monotonic() + 0.6, time.monotonic() + 1.3)
        assert ticket.done.wait(180) and ticket.error is None, ticket.error
        time.sleep(0.1)
    finally:
        running.close()
        listener.close()
    assert listener.between(*idle) >= 3, listener.watchdogs
    assert listener.between(*view_gap) == 0, "fed while the scanner was silent"
    assert listener.between(*phases["blocked"]) == 0, "fed while a step was blocked"
    assert listener.between(*phases["computing"]) >= 2, "not fed while a step computed"
