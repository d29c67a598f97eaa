"""Stage durations and peak memory: recorded per version by the real daemon, shown by the CLI.

The daemon runs as its own process against ``station simulate nextengine``
(helpers shared with ``test_daemon_integration.py``); the clock and the
peak-memory reader are also checked on their own.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from test_daemon_integration import (
    DaemonProcess,
    Simulator,
    gouge,
    knight_file,
    station,
    station_config,
)

from simulators.workpiece import Workpiece
from station.timings import STAGES, StageClock


class FakeClock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def test_stage_clock_adds_each_stage_and_the_wall_time() -> None:
    tick = FakeClock()
    clock = StageClock(tick, cpu=lambda: tick.now_s / 2)  # half a core busy
    clock.enter("capturing")
    tick.now_s += 3.0
    clock.enter("registering")
    tick.now_s += 0.5
    live = clock.live()
    assert live is not None and live["stage"] == "register" and live["elapsed_s"] == pytest.approx(0.5)
    assert live["done_s"] == {"capture": pytest.approx(3.0)}
    clock.enter("idle")  # a pause that is no stage: counted in the wall time only
    tick.now_s += 1.0
    clock.enter("registering")
    tick.now_s += 0.25
    clock.enter("committing")
    tick.now_s += 0.125
    clock.stop()
    tick.now_s += 10.0  # after stop nothing more is counted
    assert clock.durations_s() == {"capture": 3.0, "register": 0.75, "commit": 0.125}
    assert clock.total_s() == pytest.approx(4.875)
    assert clock.cpu_s() == {"capture": 1.5, "register": 0.375, "commit": 0.0625}
    clock.reset()
    assert clock.live() is None and clock.total_s() == 0.0


#: Measured in a fresh interpreter: in the long-lived test process the kernel may
#: reclaim cold pages of earlier tests between the reset and the allocation, so
#: its resident size, and with it the high-water mark, says little of one block.
_PEAK_PROBE = """
import json, numpy as np
from station.timings import peak_memory_mb, reset_peak_memory
reset_peak_memory()
before_mb, source = peak_memory_mb()
block = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
during_mb, _ = peak_memory_mb()
del block
reset = source == "VmHWM" and reset_peak_memory()
after_mb = peak_memory_mb()[0] if reset else None
print(json.dumps([before_mb, during_mb, source, after_mb]))
"""


def test_peak_memory_follows_an_allocation_and_resets() -> None:
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _PEAK_PROBE], capture_output=True, text=True,
                         check=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    before_mb, during_mb, source, after_mb = json.loads(out.stdout)
    assert during_mb >= before_mb + 60, (before_mb, during_mb, source)
    if after_mb is not None:
        assert after_mb < during_mb - 50


def _poll_status(config: Path, seen: list[dict], stop: threading.Event) -> None:
    while not stop.is_set():
        result = station(config, "status", "--json", check=False, timeout_s=30)
        if result.returncode == 0:
            timings = json.loads(result.stdout).get("timings")
            if timings and timings.get("stage"):
                seen.append(timings)
        time.sleep(0.3)


@pytest.mark.slow
def test_committed_version_records_six_stage_times(tmp_path: Path, data_dir: Path) -> None:
    workpiece_path = tmp_path / "workpiece.stl"
    work: Workpiece = knight_file(data_dir, workpiece_path)
    model = tmp_path / "model.stl"
    work.save(model)
    gouge(work).save(workpiece_path)  # the first scan already differs from the model
    sim = Simulator(workpiece_path, tmp_path / "sim.toml", seed=11)
    daemon = None
    seen: list[dict] = []
    stop = threading.Event()
    try:
        config = station_config(tmp_path, sim, model)
        daemon = DaemonProcess(config)
        daemon.wait_ready()
        poller = threading.Thread(target=_poll_status, args=(config, seen, stop), daemon=True)
        poller.start()
        start_s = time.monotonic()
        version = int(station(config, "scan", "--wait").stdout.strip())
        wall_s = time.monotonic() - start_s
        stop.set()
        poller.join(timeout=60)
        status_text = station(config, "status").stdout
        assert daemon.terminate() == 0
    finally:
        stop.set()
        if daemon is not None:
            daemon.kill()
        sim.stop()
    shown = json.loads(station(config, "show", str(version), "--json").stdout)
    summary = shown["summary"]
    timings = summary["timings_s"]
    assert list(timings) == list(STAGES), timings
    assert all(seconds > 0 for seconds in timings.values()), timings
    assert sum(timings.values()) <= summary["cycle_s"] + 1e-3 <= wall_s + 1e-3, (timings, summary, wall_s)
    assert set(summary["cpu_s"]) == set(STAGES) and all(s >= 0 for s in summary["cpu_s"].values())
    assert summary["peak_memory_mb"] > 50 and summary["peak_memory_source"] in ("VmHWM", "ru_maxrss")
    listed = {v["id"]: v for v in json.loads(station(config, "history", "--json").stdout)}
    assert listed[version]["summary"]["timings_s"] == timings
    text = station(config, "show", str(version)).stdout
    assert "timings   capture" in text and "peak memory" in text
    # During the scan `status` named the stage and how long it had run, and the finished ones.
    assert seen, "status never showed a stage during the scan"
    assert {t["stage"] for t in seen} & {"capture", "register", "detect", "reflect"}
    later = [t for t in seen if t["done_s"]]
    assert later and all(v > 0 for t in later for v in t["done_s"].values())
    assert "stages:   capture" in status_text  # the last cycle's, once idle
