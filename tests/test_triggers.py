"""Trigger inputs: pedal records through a FIFO, serial button on a pty, modem lines, drop folder."""

from __future__ import annotations

import os
import pty
import queue
import time
import tty
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from core.io.files import write_ply
from drivers.triggers.base import TriggerEvent
from drivers.triggers.dropfolder import DropFolderTrigger
from drivers.triggers.pedal import INPUT_EVENT, InputEventDecoder, PedalTrigger, PressDetector
from drivers.triggers.serial_button import MODEM_BITS, ModemLineWatcher, SerialButtonTrigger
from simulators.pedal import KEY_B, SimulatedPedal


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def events_from(pedal_records: bytes) -> list:
    return InputEventDecoder().feed(pedal_records)


def test_decoder_reassembles_split_records(tmp_path: Path) -> None:
    raw = INPUT_EVENT.pack(12, 500_000, 1, KEY_B, 1) + INPUT_EVENT.pack(12, 500_000, 0, 0, 0)
    decoder = InputEventDecoder()
    assert decoder.feed(raw[:7]) == []
    events = decoder.feed(raw[7:])
    assert [(e.type, e.code, e.value) for e in events] == [(1, KEY_B, 1), (0, 0, 0)]
    assert events[0].time_s == pytest.approx(12.5)


def simulated_presses(tmp_path: Path, **press) -> int:
    """Records from the simulated pedal through the decoder and detector; count presses."""
    clock = FakeClock()
    fifo = tmp_path / "pedal"
    with SimulatedPedal(fifo, clock=clock) as pedal:
        fd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
        pedal.press(**press)
        clock.t += 1.0
        pedal.press()
        data = os.read(fd, 1 << 16)
        os.close(fd)
    detector = PressDetector(KEY_B, debounce_s=0.05)
    return sum(detector.feed(e) for e in InputEventDecoder().feed(data))


def test_pedal_held_down_is_one_press(tmp_path: Path) -> None:
    assert simulated_presses(tmp_path, hold_s=2.0) == 2  # the held press plus the later one


def test_bouncing_pedal_is_one_press(tmp_path: Path) -> None:
    assert simulated_presses(tmp_path, bounces=3) == 2


def test_other_keys_are_ignored() -> None:
    records = INPUT_EVENT.pack(1, 0, 1, 30, 1) + INPUT_EVENT.pack(2, 0, 1, KEY_B, 1)
    detector = PressDetector(KEY_B)
    assert [detector.feed(e) for e in events_from(records)] == [False, True]


def wait_for(q: queue.Queue, timeout_s: float = 3.0) -> TriggerEvent:
    return q.get(timeout=timeout_s)


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = 3.0) -> None:
    """Poll ``condition`` every 10 ms until it holds; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"not within {timeout_s} s: {what}")
        time.sleep(0.01)


def test_pedal_trigger_reads_fifo_and_rediscovers_after_unplug(tmp_path: Path) -> None:
    fifo = tmp_path / "pedal"
    got: queue.Queue[TriggerEvent] = queue.Queue()
    trigger = PedalTrigger("pedal", device=str(fifo), key="KEY_B", rediscover_s=0.05)
    trigger.start(got.put)
    try:
        pedal = SimulatedPedal(fifo)
        pedal.plug()
        wait_until(lambda: trigger.connected_path == str(fifo), "the trigger finds the FIFO")
        pedal.press()
        assert wait_for(got).source == "pedal"
        pedal.unplug()
        wait_until(lambda: trigger.connected_path is None, "the trigger sees the unplug")
        pedal.plug()
        wait_until(lambda: trigger.connected_path == str(fifo), "the trigger finds the FIFO again")
        pedal.press(bounces=2)
        assert wait_for(got).kind == "press"
        # Unplugged, the reader drains the FIFO to its end before it lets go of it: once it
        # has, every record of the bouncing press has been decoded, and made one event.
        pedal.unplug()
        wait_until(lambda: trigger.connected_path is None, "the trigger reads to the unplug")
        assert got.empty()
    finally:
        trigger.stop()


@pytest.mark.parametrize("mode", ["line", "byte"])
def test_serial_button_on_a_pty(mode: str) -> None:
    master, slave = pty.openpty()
    tty.setraw(slave)
    got: queue.Queue[TriggerEvent] = queue.Queue()
    trigger = SerialButtonTrigger("box", port=os.ttyname(slave), mode=mode,
                                  match="SCAN" if mode == "line" else "", debounce_s=0.0)
    trigger.start(got.put)
    try:
        # pyserial empties the input buffer as it opens the port: write once it is open.
        wait_until(lambda: trigger._serial is not None, "the trigger opens the pty")
        os.write(master, b"NOISE\nSCAN\n" if mode == "line" else b"x")
        event = wait_for(got)
        assert event.source == "box"
        if mode == "line":
            assert event.detail["text"] == "SCAN"
            # Nothing follows the SCAN line that could mark the end, so a stray second
            # event is given a bounded time to show up.
            with pytest.raises(queue.Empty):
                got.get(timeout=0.3)
        else:
            # One reader takes the bytes in order: by the time the next byte's event is
            # here, any second event from the first would have come before it.
            assert event.detail["text"] == "x"
            os.write(master, b"y")
            assert wait_for(got).detail["text"] == "y"
            assert got.empty()
    finally:
        trigger.stop()
        os.close(master)
        os.close(slave)


class ScriptedLines:
    """A port whose modem lines follow a script of (bits, time) changes."""

    def __init__(self, script: list[tuple[int, float]], clock: FakeClock) -> None:
        self.script = list(script)
        self.clock = clock
        self.now_bits = 0

    def wait_change(self, mask: int, timeout_s: float) -> bool:
        if not self.script:
            return False
        self.now_bits, self.clock.t = self.script.pop(0)
        return True

    def lines(self) -> int:
        return self.now_bits


def test_modem_line_presses_are_edges_and_debounced() -> None:
    cts = MODEM_BITS["cts"]
    clock = FakeClock()
    # press, bounce (off/on within 10 ms), release, second press a second later
    script = [(cts, 1.0), (0, 1.005), (cts, 1.010), (0, 1.3), (cts, 2.3), (cts | MODEM_BITS["dsr"], 2.4)]
    watcher = ModemLineWatcher(ScriptedLines(script, clock), "cts", debounce_s=0.05, clock=clock)
    presses = [watcher.poll() for _ in range(len(script))]
    assert presses == [True, False, False, False, True, False]
    assert watcher.poll() is False  # no change within the timeout


def write_cloud(path: Path, n: int = 200) -> None:
    rng = np.random.default_rng(0)
    write_ply(path, rng.normal(size=(n, 3)))


def test_drop_folder_ingests_complete_files_once_and_rejects_partial(tmp_path: Path) -> None:
    folder = tmp_path / "drop"
    folder.mkdir()
    got: list[TriggerEvent] = []
    trigger = DropFolderTrigger("drop", folder=folder, settle_s=1.0)
    trigger._emit = got.append
    good = tmp_path / "scan.ply"
    write_cloud(good)
    data = good.read_bytes()
    (folder / "scan.ply").write_bytes(data[: len(data) // 2])  # still being written
    (folder / "notes.txt").write_text("not a scan")
    assert trigger.sweep(now_s=0.0) == []
    (folder / "scan.ply").write_bytes(data)  # the writer finishes
    assert trigger.sweep(now_s=0.5) == []  # size changed: settle again
    assert trigger.sweep(now_s=1.0) == []
    ingested = trigger.sweep(now_s=2.0)
    assert [p.name for p in ingested] == ["scan.ply"]
    assert ingested[0].parent == folder / "ingested"
    assert [e.path for e in got] == ingested
    (folder / "broken.ply").write_bytes(data[:100])  # a truncated export that stopped growing
    trigger.sweep(now_s=3.0)
    trigger.sweep(now_s=5.0)
    assert len(got) == 1
    assert (folder / "rejected" / "broken.ply").read_bytes() == data[:100]
    assert (folder / "rejected" / "broken.ply.reason.txt").read_text().strip()
    assert (folder / "notes.txt").exists()


def test_drop_folder_thread_with_watchdog(tmp_path: Path) -> None:
    folder = tmp_path / "drop"
    got: queue.Queue[TriggerEvent] = queue.Queue()
    trigger = DropFolderTrigger("drop", folder=folder, settle_s=0.2)
    trigger.start(got.put)
    try:
        wait_until(folder.is_dir, "the trigger creates its folder")
        write_cloud(folder / "a.ply")
        event = wait_for(got)
        assert event.kind == "file" and event.path.name == "a.ply" and event.path.exists()
    finally:
        trigger.stop()


def test_a_path_that_is_no_input_device_is_a_problem_not_a_crash(tmp_path: Path) -> None:
    not_a_device = tmp_path / "pedal"
    not_a_device.write_bytes(b"")  # exists, but ioctl(EVIOCGID) fails on it (ENOTTY)
    got: queue.Queue[TriggerEvent] = queue.Queue()
    trigger = PedalTrigger("pedal", device=str(not_a_device), key="KEY_B", rediscover_s=0.05)
    trigger.start(got.put)
    try:
        wait_until(lambda: trigger.problem is not None, "the trigger reports a problem")
        assert "cannot open as an input device" in str(trigger.problem)
        # Replaced by a working device (a FIFO here), the same trigger picks it up.
        not_a_device.unlink()
        pedal = SimulatedPedal(not_a_device)
        pedal.plug()
        wait_until(lambda: trigger.connected_path == str(not_a_device), "the trigger finds the FIFO")
        pedal.press()
        assert wait_for(got).source == "pedal"
        pedal.unplug()
    finally:
        trigger.stop()
