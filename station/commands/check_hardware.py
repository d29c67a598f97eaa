"""``station check-hardware``: the self-test a user runs after plugging the scanner in.

Connects, reports the firmware, turns the table a full revolution in steps
and back to zero (checking the position the device reports), switches each
laser on and off, reads the light sensors where the board has them, grabs a
camera frame when a camera is given, and for the NextEngine-style unit runs
one view. Prints a table, or with ``--json`` exactly one object
``{"ok": bool, "firmware": str, "checks": [{"name", "ok", "detail"}]}``.
Exit 0 only when every check passed; a check that fails names the port and
the step. A board that fails to connect or stops answering ends the run.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from core.errors import InputError
from station.cli import add_config_option
from station.output import print_json

if TYPE_CHECKING:
    from drivers.ciclop.board import CiclopBoard
    from drivers.digitizer.board import DigitizerBoard
    from drivers.digitizer.camera import Camera

    #: The serial boards this command checks (the same calls, two protocols).
    Board = CiclopBoard | DigitizerBoard

DRIVERS = ("ciclop", "digitizer", "nextengine")
#: Table steps of one revolution.
TURN_STEPS = 8


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str


@dataclass
class Report:
    firmware: str = ""
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)

    def as_json(self) -> dict[str, Any]:
        return {"ok": self.ok, "firmware": self.firmware, "checks": [asdict(c) for c in self.checks]}


@dataclass(frozen=True)
class Target:
    """What to check: the driver, where it is, and its settings."""

    driver: str
    where: str
    camera: str | None
    settings: dict[str, Any]


class _Stop(Exception):
    """The device is gone: later checks cannot run."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-hardware", help="self-test the scanner: firmware, table, lasers, sensors, camera",
                       description="Connect to the scanner, report its firmware, turn the table a revolution "
                                   "and back, switch each laser, read the light sensors, grab a camera frame. "
                                   "Exit 0 only when every check passed.")
    add_config_option(p)
    p.add_argument("--driver", choices=DRIVERS, help="scanner driver (default: the config's [scanner] driver)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--port", help="serial port of a ciclop or digitizer board (/dev/ttyUSB0, /dev/serial/by-id/...)")
    where.add_argument("--url", help="NextEngine-style unit: usb:0xVID:0xPID[:SERIAL] or sim:///socket")
    p.add_argument("--camera", help="camera device (/dev/video0, /dev/v4l/by-id/...) or sim:///socket")
    p.add_argument("--timeout-s", type=float, default=2.0, help="reply timeout per command (a move adds its time)")
    p.add_argument("--boot-timeout-s", type=float, default=None,
                   help="wait this long for the banner after the port opens (default: the config's, else 4)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    target = _target(args)
    report = check(target, timeout_s=args.timeout_s)
    if args.json:
        print_json(sys.stdout, report.as_json())
    else:
        _print_table(target, report)
    return 0 if report.ok else 1


def _target(args: argparse.Namespace) -> Target:
    for name in ("timeout_s", "boot_timeout_s"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise InputError(f"--{name.replace('_', '-')} must be positive, got {value}")
    settings: dict[str, Any] = {}
    driver = args.driver
    if getattr(args, "config", None) is not None:
        from station.config import load_config

        settings = dict(load_config(args.config).scanner)
        configured = settings.pop("driver", None)
        if driver is not None and configured is not None and driver != configured:
            raise InputError(f"--driver {driver} but {args.config} says driver = {configured!r}")
        driver = driver or configured
    if driver not in DRIVERS:
        raise InputError("no scanner driver: pass --driver ciclop|digitizer|nextengine, or --config with a "
                         "[scanner] driver" if driver is None else f"driver {driver!r} has no hardware check")
    if driver == "nextengine":
        if args.port:
            raise InputError("--port is for a serial board; the nextengine driver takes --url")
        where = args.url or settings.get("url")
        if not where:
            raise InputError("the nextengine driver needs --url (usb:0xVID:0xPID or sim:///socket)")
    else:
        if args.url:
            raise InputError(f"--url is for the nextengine driver; the {driver} board takes --port")
        where = args.port or settings.get("port")
        if not where:
            raise InputError(f"the {driver} driver needs --port (e.g. /dev/ttyUSB0)")
    camera = args.camera or settings.get("camera")
    if args.boot_timeout_s is not None:
        settings["boot_timeout_s"] = args.boot_timeout_s
    return Target(driver=driver, where=str(where), camera=camera, settings=settings)


# -- running the checks ---------------------------------------------------------------------------

def check(target: Target, *, timeout_s: float = 2.0) -> Report:
    """Run every check that applies to ``target``; never raises for a device's fault."""
    report = Report()
    with contextlib.suppress(_Stop):
        if target.driver == "nextengine":
            _check_nextengine(target, report, timeout_s)
        else:
            _check_board(target, report, timeout_s)
    if target.camera and target.driver != "nextengine":
        with contextlib.suppress(_Stop):
            _step(report, "camera", target.camera, lambda: _grab(target))
    return report


def _step(report: Report, name: str, where: str, action: Callable[[], str], *, fatal: bool = False) -> bool:
    from drivers.errors import DeviceError

    try:
        detail = action()
    except DeviceError as exc:
        report.checks.append(Check(name, False, f"{name} failed on {where}: {exc}"))
        if fatal:
            raise _Stop from exc
        return False
    except InputError as exc:
        report.checks.append(Check(name, False, f"{name}: {exc}"))
        return False
    report.checks.append(Check(name, True, detail))
    return True


def _make_board(target: Target, timeout_s: float) -> Board:
    s = target.settings
    boot_s = float(s.get("boot_timeout_s", 4.0))
    speed = float(s.get("speed_deg_s", 90.0))
    if target.driver == "ciclop":
        from drivers.ciclop.board import CiclopBoard

        return CiclopBoard(target.where, timeout_s=timeout_s, boot_timeout_s=boot_s, speed_deg_s=speed,
                           acceleration_deg_s2=float(s.get("acceleration_deg_s2", 0.0)) or None)
    from drivers.digitizer.board import DigitizerBoard

    return DigitizerBoard(target.where, timeout_s=timeout_s, boot_timeout_s=boot_s, speed_deg_s=speed,
                          line_numbers=bool(s.get("line_numbers", True)))


def _reported_deg(board: Board) -> float:
    status = board.status()
    return float(getattr(status, "machine_deg", getattr(status, "angle_deg", float("nan"))))


def _check_board(target: Target, report: Report, timeout_s: float) -> None:
    board = _make_board(target, timeout_s)
    port = target.where

    def connect() -> str:
        board.open()
        banner = board.banner
        if banner is None:  # open() sets it or raises
            return _fail(f"no firmware banner after opening {port}")
        report.firmware = f"{banner.name} {banner.version_text}"
        return f"{report.firmware} on {port}, {board.steps_per_rev} steps per revolution"

    _step(report, "connect", port, connect, fatal=True)
    try:
        _step(report, "turn", port, lambda: _turn(board), fatal=True)
        for laser in (1, 2):
            _step(report, f"laser {laser}", port, functools.partial(_laser, board, laser), fatal=True)
        sensors = (0, 1) if target.driver == "ciclop" else (1, 2)
        for sensor in sensors:
            _step(report, f"light sensor {sensor}", port, functools.partial(_light, board, sensor),
                  fatal=True)
        _step(report, "link", port, lambda: _link(board))
    finally:
        board.close()


def _turn(board: Board) -> str:
    step_deg = 360.0 / board.steps_per_rev
    worst = 0.0
    for k in range(1, TURN_STEPS + 1):
        asked = 360.0 * k / TURN_STEPS
        reached = board.move_to(asked)
        reported = _reported_deg(board)
        worst = max(worst, abs(reported - asked))
        if abs(reported - asked) > step_deg / 2 + 1e-3 or abs(reported - reached) > 1e-3:
            return _fail(f"asked for {asked:g} deg, the board reports {reported:.3f} deg")
    board.move_to(0.0)
    back = _reported_deg(board)
    if abs(back) > step_deg / 2 + 1e-3:
        return _fail(f"asked back to 0 deg, the board reports {back:.3f} deg")
    return (f"{TURN_STEPS} steps of {360 / TURN_STEPS:g} deg to 360 and back to 0; reported positions within "
            f"{worst:.3f} deg (one step {step_deg:.4f} deg)")


def _fail(detail: str) -> str:
    from drivers.errors import ProtocolError

    raise ProtocolError(detail)


def _laser(board: Board, laser: int) -> str:
    board.set_laser(laser, True)
    lasers = getattr(board.status(), "lasers", None)   # the DGZ board reports its lasers; Horus does not
    board.set_laser(laser, False)
    if lasers is not None and not lasers[laser - 1]:
        return _fail(f"laser {laser} switched on, but the board reports it off")
    after = getattr(board.status(), "lasers", None)
    if after is not None and after[laser - 1]:
        return _fail(f"laser {laser} switched off, but the board reports it on")
    return "switched on and off" + (" (the board confirms both)" if lasers is not None else "")


def _light(board: Board, sensor: int) -> str:
    return f"reads {board.read_light(sensor)}"


def _link(board: Board) -> str:
    if board.noise_lines:
        return _fail(f"{board.noise_lines} garbled line(s) from the board (wrong baud rate, a bad cable or hub?)")
    return "no garbled lines"


def _grab(target: Target) -> str:
    from drivers.digitizer.camera import camera_from_url

    s = target.settings
    camera = camera_from_url(target.camera or "", width=s.get("camera_width"), height=s.get("camera_height"),
                             exposure=s.get("exposure") or None)
    with _opened(camera):
        frame = camera.grab(float(s.get("frame_timeout_s", 5.0)))
    return f"{frame.shape[1]}x{frame.shape[0]} frame, mean level {frame.mean():.0f}"


@contextlib.contextmanager
def _opened(device: Camera) -> Iterator[Camera]:
    device.open()
    try:
        yield device
    finally:
        device.close()


def _check_nextengine(target: Target, report: Report, timeout_s: float) -> None:
    from drivers.nextengine.scanner import NextEngineScanner

    settings = {k: v for k, v in target.settings.items() if k != "views"}
    settings.update(url=target.where, views=1, timeout_ms=int(max(timeout_s, 0.01) * 1000))
    scanner = NextEngineScanner.from_config(settings)

    def connect() -> str:
        scanner.open()
        identity = scanner.identify()
        report.firmware = identity.firmware
        return f"{identity.model} serial {identity.serial}, firmware {identity.firmware}"

    _step(report, "identify", target.where, connect, fatal=True)
    try:
        def turn() -> str:
            for k in range(1, TURN_STEPS + 1):
                asked = (360.0 * k / TURN_STEPS) % 360.0
                got = scanner.move_turntable(asked)
                if min(abs(got - asked) % 360.0, 360.0 - abs(got - asked) % 360.0) > 0.05:
                    return _fail(f"asked for {asked:g} deg, the unit reports {got:.3f} deg")
            back = scanner.move_turntable(0.0)
            return f"{TURN_STEPS} steps of {360 / TURN_STEPS:g} deg and back to {back:.3f} deg"

        _step(report, "turn", target.where, turn, fatal=True)
        _step(report, "view", target.where, lambda: f"{len(scanner.capture(views=1).cloud)} points in one view")
    finally:
        scanner.close()


def _print_table(target: Target, report: Report) -> None:
    out = sys.stdout
    out.write(f"check-hardware: {target.driver} at {target.where}\n")
    width = max((len(c.name) for c in report.checks), default=4)
    for c in report.checks:
        out.write(f"  {'ok  ' if c.ok else 'FAIL'}  {c.name:<{width}}  {c.detail}\n")
    failed = [c for c in report.checks if not c.ok]
    if failed:
        out.write(f"FAILED: {failed[0].detail}\n")
    else:
        out.write(f"all {len(report.checks)} checks passed ({report.firmware})\n")
    out.flush()
