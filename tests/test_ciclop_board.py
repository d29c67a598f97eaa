"""The Ciclop's Horus board driver: a contract suite run against the simulated board and, with
``pytest -m hardware --hw-url /dev/ttyUSB0 tests/test_ciclop_board.py``, against a real one;
then the simulator's life cycle and each of its fault knobs, and the exchange Horus's own host makes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import serial

from drivers.ciclop.board import CiclopBoard, move_time_s
from drivers.ciclop.constants import FIRMWARE_NAME, FIRMWARE_VERSION
from drivers.errors import (
    DeviceDisconnectedError,
    DeviceNotFoundError,
    FirmwareError,
    ProtocolError,
)
from simulators.ciclop.firmware import HorusFaults
from simulators.ciclop.pty import HorusPty

#: The simulated board turns fast; its acceleration is set as a user's config would ($120).
FAST = {"timeout_s": 0.5, "boot_timeout_s": 1.0, "speed_deg_s": 180.0, "acceleration_deg_s2": 3600.0}


@pytest.fixture(params=["simulator", pytest.param("hardware", marks=pytest.mark.hardware)])
def board(request: pytest.FixtureRequest, hw_url: str | None) -> Iterator[CiclopBoard]:
    if request.param == "simulator":
        with HorusPty(reset_delay_s=0.05) as sim, CiclopBoard(sim.path, **FAST) as b:
            yield b
    else:
        assert hw_url is not None
        # A real board resets on open (~1-2 s); its own acceleration is kept (no EEPROM write).
        with CiclopBoard(hw_url, timeout_s=2.0, boot_timeout_s=5.0, speed_deg_s=90.0) as b:
            yield b


# -- contract -------------------------------------------------------------------------------------

def test_banner_and_settings(board: CiclopBoard) -> None:
    assert board.banner is not None
    assert (board.banner.name, board.banner.version_text) == (FIRMWARE_NAME, FIRMWARE_VERSION)
    settings = board.settings()
    assert settings[100] == pytest.approx(board.steps_per_deg) and settings[100] > 0
    assert board.steps_per_rev == round(360 * settings[100])
    assert settings[110] > 0 and settings[120] > 0
    assert board.status().state == "Idle" and board.status().machine_deg == 0.0   # G50 at open


def test_moves_are_absolute_quantised_and_tracked(board: CiclopBoard) -> None:
    step = 1.0 / board.steps_per_deg
    for asked in (10.0, -5.05, 0.1, 360.0):
        reached = board.move_to(asked)
        assert abs(reached - asked) <= step / 2 + 1e-3
        assert board.status().machine_deg == pytest.approx(reached, abs=1e-3)
        assert board.angle_deg == reached
    board.set_origin()
    assert board.status().machine_deg == 0.0 and board.angle_deg == 0.0


def test_ok_comes_after_the_move(board: CiclopBoard) -> None:
    board.move_to(0.0)
    speed = min(board.speed_deg_s, board.max_rate_deg_s)
    planned = move_time_s(90.0, speed, board.board_acceleration_deg_s2)
    started = time.monotonic()
    board.move_to(90.0)
    assert time.monotonic() - started >= 0.95 * planned
    assert board.status().state == "Idle"
    board.move_to(0.0)


def test_lasers_motor_and_light_sensors(board: CiclopBoard) -> None:
    board.set_laser(1, True)
    board.set_laser(2, True)
    board.set_laser(1, False)
    assert board.lasers == {1: False, 2: True}
    board.set_motor(True)
    for sensor in (0, 1):
        assert 0 <= board.read_light(sensor) <= 1023
    board.safe_off()
    assert board.lasers == {1: False, 2: False} and not board.motor_on


def test_board_refusals_are_reported_not_retried(board: CiclopBoard) -> None:
    for _ in range(4):  # more than the failure limit: refusals are not "the device is gone"
        with pytest.raises(ProtocolError, match="Unsupported command"):
            board.command("G1X10Y5")
    with pytest.raises(ProtocolError, match="Invalid gcode ID:25"):
        board.command("G1X10X20")
    assert board.status().machine_deg == 0.0


# -- the simulator's life cycle and fault knobs ------------------------------------------------------

def test_port_open_resets_the_board() -> None:
    with HorusPty(reset_delay_s=0.3) as sim:
        for expected_opens in (1, 2):
            started = time.monotonic()
            with CiclopBoard(sim.path, **FAST) as b:
                assert time.monotonic() - started >= 0.3   # waited for the board to boot
                b.move_to(30.0)
                b.set_laser(1, True)
            assert sim.opens == expected_opens
            state = sim.firmware.snapshot()
            assert not state.lasers[1] and not state.motor_on     # close() switched everything off
            time.sleep(0.1)
        assert sim.firmware.settings["acceleration0"] == 3600.0    # $120 written once, kept in EEPROM


def test_read_light_follows_the_modal_laser_state() -> None:
    with HorusPty(reset_delay_s=0.05) as sim, CiclopBoard(sim.path, **FAST) as b:
        b.set_laser(1, True)
        b.read_light(2)                       # the firmware applies "laser on" to laser 2 as well
        assert b.lasers == {1: True, 2: True} == sim.firmware.snapshot().lasers


def test_close_is_idempotent_and_missing_port_is_not_found() -> None:
    with HorusPty() as sim:
        b = CiclopBoard(sim.path, **FAST)
        b.open()
        b.close()
        b.close()
    with pytest.raises(DeviceNotFoundError, match="/dev/does-not-exist"):
        CiclopBoard("/dev/does-not-exist").open()


@pytest.mark.parametrize(("faults", "match"), [
    (HorusFaults(no_banner=True), "no firmware banner within 0.3 s"),
    (HorusFaults(banner="Horus 0.1 ['$' for help]"), "Horus 0.1 is not 0.2"),
    (HorusFaults(banner="Grbl 0.9j ['$' for help]"), "unknown firmware 'Grbl'"),
])
def test_wrong_or_missing_firmware_is_refused(faults: HorusFaults, match: str) -> None:
    with HorusPty(faults) as sim, pytest.raises(FirmwareError, match=match):
        CiclopBoard(sim.path, timeout_s=0.2, boot_timeout_s=0.3).open()


def test_stall_mid_move_means_gone_and_names_the_move() -> None:
    with HorusPty(HorusFaults(stall_at_move=2), reset_delay_s=0.05) as sim:
        b = CiclopBoard(sim.path, **FAST)
        b.open()
        b.move_to(20.0)
        with pytest.raises(DeviceDisconnectedError, match=r"3 consecutive failures.*no reply to 'G1X40"):
            b.move_to(40.0)
        assert 0.0 < sim.firmware.snapshot().angle_deg < 40.0          # the table stopped part way
        with pytest.raises(DeviceDisconnectedError, match="board is gone"):
            b.set_laser(1, True)
        b.close()


def test_unplugged_board_is_disconnected() -> None:
    with HorusPty(HorusFaults(drop_after=6), reset_delay_s=0.05) as sim:
        b = CiclopBoard(sim.path, **FAST)
        b.open()                               # $$, $120=, G1F, G50: lines 1-4
        b.move_to(10.0)                        # M17, G1X: 5-6
        with pytest.raises(DeviceDisconnectedError):
            b.move_to(20.0)
        b.close()


def test_line_noise_is_discarded_and_counted() -> None:
    with HorusPty(HorusFaults(garbage_at=5), reset_delay_s=0.05) as sim, CiclopBoard(sim.path, **FAST) as b:
        assert b.move_to(10.0) == pytest.approx(10.0, abs=0.06)
        assert b.noise_lines == 1


def test_ctrl_x_mid_move_is_an_alarm_the_next_open_unlocks() -> None:
    with HorusPty(reset_delay_s=0.05) as sim:
        with CiclopBoard(sim.path, timeout_s=1.0, boot_timeout_s=1.0, speed_deg_s=30.0) as b:
            failures: list[BaseException] = []

            def move() -> None:
                try:
                    b.move_to(90.0)
                except DeviceDisconnectedError as exc:
                    failures.append(exc)

            mover = threading.Thread(target=move)
            mover.start()
            deadline = time.monotonic() + 5.0
            while sim.firmware.snapshot().angle_deg <= 0.0:  # until the table is turning
                assert time.monotonic() < deadline, "the move never started"
                time.sleep(0.01)
            sim.firmware.feed(b"\x18")            # a reset arrives mid-move (as a noisy USB hub can cause)
            mover.join(timeout=10)
            assert failures and "board reset during 'G1X90'" in str(failures[0])
            assert sim.firmware.alarm and 0.0 < sim.firmware.snapshot().angle_deg < 90.0
        with CiclopBoard(sim.path, **FAST) as b:  # the open resets the board: no alarm after power-up
            assert b.move_to(5.0) == pytest.approx(5.0, abs=0.06)


def test_horus_hosts_own_exchange() -> None:
    """The bytes Horus's host (engine/driver/board.py) sends on connect and scan, raw over pyserial."""
    with HorusPty(reset_delay_s=1.0) as sim:
        port = serial.Serial(sim.path, 115200, timeout=2)
        try:
            port.reset_input_buffer()
            port.write(b"\x18\r\n")           # sent while the bootloader still runs: lost, as on the board
            assert port.readline() == b"\r\n"
            assert b"Horus 0.2 ['$' for help]" in port.readline()
            port.timeout = 0.05

            def send(line: bytes, read_lines: bool = False) -> bytes:
                port.reset_input_buffer()
                port.write(line + b"\r\n")
                reply = b""
                while reply == b"":
                    reply = b"".join(port.readlines()) if read_lines else port.readline()
                return reply

            assert send(b"G1F1") == b"ok\r\n"
            assert send(b"G50") == b"ok\r\n"
            assert send(b"$120=200") == b"ok\r\n"
            assert send(b"M17") == b"ok\r\n"
            assert send(b"G1F200") == b"ok\r\n"
            assert send(b"M71T1") == b"ok\r\n" and send(b"M70T1") == b"ok\r\n"
            assert send(b"G1X0.45") == b"ok\r\n"
            value = send(b"M50T1", read_lines=True).split(b"\n")[0]
            assert 0 <= int(value) <= 1023
            assert send(b"M18") == b"ok\r\n"
            assert sim.firmware.snapshot().angle_deg == pytest.approx(0.45, abs=0.06)
        finally:
            port.close()
