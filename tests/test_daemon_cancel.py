"""A stop is a flag the cycle checks at its boundaries, never an exception from a signal handler.

The real daemon (its own control socket, pipeline and history) scans through
the NextEngine driver from the simulator served on a socket in this process.
A real SIGTERM is delivered to this process while the registration runs (the
daemon's handler installed as ``station run`` installs it, the loop on the
main thread, where Python runs signal handlers): the registration must run
to its end, the next stage must never start, the waiting ``station scan
--wait`` client is told the scan was abandoned, nothing is committed and the
scratch directory is gone.
"""

from __future__ import annotations

import os
import queue
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from test_daemon import block  # noqa: F401  (fixture)

from simulators.nextengine.device import DeviceTiming, VirtualNextEngine
from simulators.nextengine.server import NextEngineServer
from simulators.workpiece import WorkpieceFile
from station.config import config_from_dict
from station.control import stream
from station.daemon import Daemon
from station.history import History
from station.pipeline import PipelineSteps


def test_sigterm_during_registration_stops_at_the_next_stage_boundary(
        tmp_path: Path, block: Path) -> None:  # noqa: F811
    core = PipelineSteps().resolved()
    assert core.register is not None and core.detect is not None
    register_calls: list[str] = []
    detect_calls: list[str] = []

    def register(*args: Any, **kw: Any) -> Any:
        register_calls.append("started")
        os.kill(os.getpid(), signal.SIGTERM)  # the handler runs on this (the main) thread...
        time.sleep(0.3)  # ...at the latest during this sleep
        result = core.register(*args, **kw)  # ...and the stage still runs to its end
        register_calls.append("finished")
        return result

    def detect(*args: Any, **kw: Any) -> Any:
        detect_calls.append("started")
        return core.detect(*args, **kw)

    device = VirtualNextEngine(WorkpieceFile(block), seed=11, timing=DeviceTiming(exposure_s=0.0))
    sim_socket = tmp_path / "ne.sock"
    raw: dict[str, Any] = {
        "station": {"data_dir": str(tmp_path / "data"), "scanner_retry_s": 0.5},
        "scanner": {"driver": "nextengine", "url": f"sim://{sim_socket}", "views": 4},
        "control": {"socket": str(tmp_path / "control.sock")},
        "model": {"path": str(block)},
    }
    config = config_from_dict(raw, tmp_path / "station.toml")
    replies: queue.Queue[list[dict[str, Any]]] = queue.Queue()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    with NextEngineServer([device], sim_socket):
        daemon = Daemon(config, steps=PipelineSteps(register=register, detect=detect))
        events = daemon.bus.subscribe()
        try:
            daemon._install_signals()  # what Daemon.run does before it starts
            daemon.start()
            assert daemon.scanner is not None, daemon.bus.snapshot()["scanner"]

            def client() -> None:  # `station scan --wait`, as the CLI sends it
                replies.put(list(stream(config.control_socket, {"op": "scan", "wait": True},
                                        timeout_s=120.0)))

            threading.Thread(target=client, daemon=True).start()
            daemon.loop()  # returns once the flag is set and the cycle has ended
        finally:
            daemon.shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    assert register_calls == ["started", "finished"]
    assert detect_calls == []
    answer = replies.get(timeout=30)
    assert answer[0]["accepted"] is True
    assert answer[-1] == {"ok": False, "event": "failed", "error": "abandoned: the station is stopping"}
    states = []
    while not events.empty():
        states.append(events.get_nowait()["state"])
    assert "registering" in states and "detecting" not in states and "committing" not in states
    assert states[-1] == "stopping"
    history = History.from_config(config)
    try:
        assert history.versions() == []
    finally:
        history.close()
    work = config.data_dir / "work"
    assert not work.exists() or not any(work.iterdir())


@pytest.fixture(autouse=True)
def _main_thread_only() -> None:
    # Python runs signal handlers on the main thread only; the test drives the loop there.
    assert threading.current_thread() is threading.main_thread()
