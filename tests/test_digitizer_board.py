"""The DGZ board driver: a contract suite run against the pty simulator and,
with ``--hw-url /dev/serial/by-id/...``, against a real board; then each of
the simulator's fault knobs."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from drivers.digitizer.board import DigitizerBoard
from drivers.digitizer.constants import MIN_FIRMWARE_VERSION, STEPS_PER_REV_CHOICES
from drivers.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    FirmwareError,
    ProtocolError,
)
from simulators.digitizer.firmware import FirmwareFaults, PtyBoard

FAST = {"timeout_s": 0.3, "boot_timeout_s": 1.0, "speed_deg_s": 720.0}


@pytest.fixture(params=["simulator", pytest.param("hardware", marks=pytest.mark.hardware)])
def board(request: pytest.FixtureRequest, hw_url: str | None) -> Iterator[DigitizerBoard]:
    if request.param == "simulator":
        with PtyBoard(reset_delay_s=0.05) as sim:
            with DigitizerBoard(sim.path, **FAST) as b:
                yield b
    else:
        assert hw_url is not None
        # A real board resets on open (~2 s) and moves at its own pace.
        with DigitizerBoard(hw_url, timeout_s=2.0, boot_timeout_s=5.0, speed_deg_s=90.0) as b:
            yield b


# -- contract -------------------------------------------------------------------------------

def test_banner_and_settings(board: DigitizerBoard) -> None:
    assert board.banner is not None and board.banner.version >= MIN_FIRMWARE_VERSION
    assert board.steps_per_rev in STEPS_PER_REV_CHOICES
    assert board.settings()[0] == board.steps_per_rev


def test_moves_are_absolute_and_tracked(board: DigitizerBoard) -> None:
    step = 360.0 / board.steps_per_rev
    reached = board.move_to(10.0)
    assert abs(reached - 10.0) <= step / 2
    assert board.status().angle_deg == pytest.approx(reached, abs=1e-3)
    reached = board.move_to(-5.05)
    assert abs(reached + 5.05) <= step / 2
    assert board.status().angle_deg == pytest.approx(reached, abs=1e-3)
    board.set_origin()
    assert board.status().angle_deg == 0.0 and board.angle_deg == 0.0


def test_lasers_and_motor_are_tracked(board: DigitizerBoard) -> None:
    board.set_laser(1, True)
    assert board.status().lasers == (True, False)
    board.set_laser(2, True)
    board.set_laser(1, False)
    assert board.status().lasers == (False, True) and board.lasers == {1: False, 2: True}
    board.set_motor(True)
    assert board.status().motor_on
    board.safe_off()
    status = board.status()
    assert status.lasers == (False, False) and not status.motor_on


def test_board_errors_are_reported_not_retried(board: DigitizerBoard) -> None:
    board.set_motor(False)
    for _ in range(4):  # more than the failure limit: refusals are not "the device is gone"
        with pytest.raises(ProtocolError, match="error:4"):
            board.command("G1 X10")
    assert board.status().angle_deg == 0.0


def test_steps_per_revolution_setting(board: DigitizerBoard) -> None:
    original = board.steps_per_rev
    other = 6400 if original == 3200 else 3200
    board.set_steps_per_rev(other)
    try:
        assert board.settings()[0] == other
        reached = board.move_to(0.1)
        assert abs(reached - 0.1) <= 360.0 / other / 2
    finally:
        board.set_steps_per_rev(original)


def test_light_sensor(board: DigitizerBoard) -> None:
    dark = board.read_light(1)
    assert 0 <= dark <= 1023


# -- simulator life cycle and faults ----------------------------------------------------------

def test_port_open_resets_the_board() -> None:
    with PtyBoard(reset_delay_s=0.3) as sim:
        for expected_opens in (1, 2):
            started = time.monotonic()
            with DigitizerBoard(sim.path, **FAST) as b:
                assert time.monotonic() - started >= 0.3   # waited for the board to boot
                b.set_laser(1, True)
            assert sim.opens == expected_opens
            state = sim.firmware.snapshot()
            assert not state.lasers[1] and not state.motor_on    # close() switched everything off
            time.sleep(0.1)  # the simulator notices a close by polling the pty every 20 ms


def test_close_is_idempotent_and_missing_port_is_not_found() -> None:
    with PtyBoard() as sim:
        b = DigitizerBoard(sim.path, **FAST)
        b.open()
        b.close()
        b.close()
    with pytest.raises(DeviceNotFoundError, match="/dev/does-not-exist"):
        DigitizerBoard("/dev/does-not-exist").open()


def test_no_banner_is_refused() -> None:
    with PtyBoard(FirmwareFaults(no_banner=True)) as sim:
        with pytest.raises(FirmwareError, match="no firmware banner"):
            DigitizerBoard(sim.path, timeout_s=0.2, boot_timeout_s=0.3).open()


@pytest.mark.parametrize(("banner", "match"), [
    ("Grbl 1.1.0 ['$' for help]", "unknown firmware 'Grbl'"),
    ("DGZ 1.0.4 ['$' for help]", "too old"),
])
def test_wrong_firmware_is_refused(banner: str, match: str) -> None:
    with PtyBoard(FirmwareFaults(banner=banner)) as sim:
        with pytest.raises(FirmwareError, match=match):
            DigitizerBoard(sim.path, **FAST).open()


def test_stop_answering_means_gone_after_three_failures() -> None:
    with PtyBoard(FirmwareFaults(stop_answering_after=5)) as sim:
        b = DigitizerBoard(sim.path, timeout_s=0.2, boot_timeout_s=1.0, speed_deg_s=720.0)
        b.open()                                     # $$ and G1 F: commands 1-2
        b.set_laser(1, True)
        started = time.monotonic()
        with pytest.raises(DeviceDisconnectedError, match="3 consecutive failures"):
            for _ in range(5):
                b.move_to(b.angle_deg + 10)
        assert time.monotonic() - started < 3.0
        started = time.monotonic()
        b.close()                                    # must not hang or raise on a dead board
        assert time.monotonic() - started < 0.5


def test_dropped_connection_mid_use() -> None:
    with PtyBoard(FirmwareFaults(drop_after=4)) as sim:
        b = DigitizerBoard(sim.path, **FAST)
        b.open()
        with pytest.raises(DeviceDisconnectedError):
            for _ in range(10):
                b.move_to(b.angle_deg + 10)
        b.close()


def test_garbage_bytes_are_skipped() -> None:
    with PtyBoard(FirmwareFaults(garbage_at=3)) as sim, DigitizerBoard(sim.path, **FAST) as b:
        b.set_laser(2, True)
        assert sim.firmware.snapshot().lasers[2]
        assert b.status().lasers == (False, True)


def test_checksum_error_is_resent() -> None:
    with PtyBoard(FirmwareFaults(checksum_error_at=3)) as sim, DigitizerBoard(sim.path, **FAST) as b:
        assert b.move_to(45.0) == 45.0
        assert b.resends == 1 and sim.firmware.resends_requested == 1
        assert b.status().angle_deg == 45.0


def test_a_long_move_waits_for_its_completion() -> None:
    # The per-command timeout (0.1 s) is far shorter than the move (180 deg at 360 deg/s = 0.5 s).
    with PtyBoard() as sim, DigitizerBoard(sim.path, timeout_s=0.1, boot_timeout_s=1.0, speed_deg_s=360.0) as b:
        started = time.monotonic()
        assert b.move_to(180.0) == 180.0
        assert time.monotonic() - started >= 0.5
        assert sim.firmware.snapshot().angle_deg == 180.0


def test_simulator_does_not_use_the_driver_codec() -> None:
    import ast
    from pathlib import Path

    import simulators.digitizer as package

    for path in Path(package.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                assert not any(n.startswith(("drivers.digitizer.protocol", "drivers.digitizer.board"))
                               for n in names), f"{path.name} imports {node.module}"


def test_without_line_numbers() -> None:
    with PtyBoard() as sim, DigitizerBoard(sim.path, line_numbers=False, **FAST) as b:
        # 30 deg is 266.67 of 3200 steps: the board goes to step 267.
        assert b.move_to(30.0) == pytest.approx(267 * 360 / 3200)
        assert b.status().angle_deg == pytest.approx(30.038, abs=1e-3)
