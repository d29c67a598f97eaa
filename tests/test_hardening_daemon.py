"""No exception from a scan cycle ends the daemon; the ones that mean "stop" do, after telling the client.

Faults are injected through the daemon's real seams: the scanner it is
given (a bench scanner whose capture raises), the geometry steps it passes
to the pipeline (:class:`station.pipeline.PipelineSteps`, each the core's
own step wrapped to raise once), and its commit step. Every kind of
exception goes into some stage, and every stage gets one exception of each
branch the daemon's handler has (see :data:`MATRIX`); each time the cycle
must end as a failed cycle (``scan:failed`` event, status line, the
ticket's and the waiting socket client's error naming the stage and the
exception, the traceback in the log for errors not of our trees, nothing
committed) and the next scan must still commit.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

import manifold3d
import pytest
from test_daemon import BenchScanner, Running, block  # noqa: F401  (fixture)

from core.errors import RegistrationError
from drivers.triggers.base import TriggerEvent
from station.config import config_from_dict
from station.control import stream
from station.daemon import Daemon, Ticket
from station.history import History, NewVersion
from station.pipeline import PipelineSteps

STAGES = ("capturing", "registering", "detecting", "reflecting", "committing")


class Cancelled(BaseException):
    """A library's BaseException that is not a request to stop (as trio's or gevent's are)."""


def library_error() -> BaseException:
    return manifold3d.ManifoldError("the library refused the mesh")


#: (label, factory, is ours (no traceback expected)).
FAULTS: list[tuple[str, Any, bool]] = [
    ("ValueError", lambda: ValueError("bad value deep inside"), False),
    ("RuntimeError", lambda: RuntimeError("it broke"), False),
    ("MemoryError", lambda: MemoryError("cannot allocate 37 GiB"), False),
    ("RecursionError", lambda: RecursionError("maximum recursion depth exceeded"), False),
    ("ManifoldError", library_error, False),
    ("Cancelled", lambda: Cancelled("cancelled by a library"), False),
    ("RegistrationError", lambda: RegistrationError("no trustworthy alignment"), True),
]


#: The exceptions that take a branch of their own in ``Daemon._run_ticket`` and its stages: ours
#: (``EXPECTED``: no traceback), a builtin Exception, a library's Exception (named with its module),
#: a BaseException that is no stop request (past every ``except Exception``). Each goes into every stage.
BRANCHES = ("RegistrationError", "ValueError", "ManifoldError", "Cancelled")
#: The other builtin Exceptions take ValueError's branch in every stage (the handler, ``_describe`` and
#: the reflecting stage's clean-up do not look at which builtin it is): each goes into one stage.
SAME_BRANCH_AS_VALUEERROR = {"RuntimeError": "registering", "MemoryError": "reflecting",
                             "RecursionError": "capturing"}
#: (stage, fault label): 5 stages x 4 branches + 3, where all 7 x 5 (35 full scan cycles) ran before.
MATRIX = ([(stage, label) for stage in STAGES for label in BRANCHES]
          + [(stage, label) for label, stage in SAME_BRANCH_AS_VALUEERROR.items()])


class Faults:
    """One armed fault: the next time ``stage`` runs it raises."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._armed: tuple[str, BaseException] | None = None

    def arm(self, stage: str, exc: BaseException) -> None:
        with self._lock:
            self._armed = (stage, exc)

    def check(self, stage: str) -> None:
        with self._lock:
            armed, self._armed = self._armed, (None if self._armed and self._armed[0] == stage
                                               else self._armed)
        if armed is not None and armed[0] == stage:
            raise armed[1]


class FaultyScanner(BenchScanner):
    def __init__(self, workpiece: Path, faults: Faults, **kw: Any) -> None:
        super().__init__(workpiece, **kw)
        self.faults = faults

    def capture(self, views: int | None = None, progress: Any = None) -> Any:
        scan = super().capture(views, progress)
        self.faults.check("capturing")
        return scan


def faulty_steps(faults: Faults) -> PipelineSteps:
    core = PipelineSteps().resolved()

    def wrap(stage: str, step: Any) -> Any:
        def run(*args: Any, **kw: Any) -> Any:
            faults.check(stage)
            return step(*args, **kw)
        return run

    return PipelineSteps(register=wrap("registering", core.register), detect=wrap("detecting", core.detect),
                         reflect_mesh=wrap("reflecting", core.reflect_mesh))


def faulty_daemon(tmp_path: Path, block: Path, faults: Faults) -> Daemon:  # noqa: F811
    raw: dict[str, Any] = {"station": {"data_dir": str(tmp_path / "data"), "scanner_retry_s": 0.2},
                           "control": {"socket": str(tmp_path / "control.sock")},
                           "model": {"path": str(block)}}

    def commit(history: History, new: NewVersion) -> Any:
        faults.check("committing")
        return history.commit(new)

    return Daemon(config_from_dict(raw, tmp_path / "station.toml"),
                  scanner_factory=lambda: FaultyScanner(block, faults, seed=5, points=800),
                  steps=faulty_steps(faults), commit=commit)


def scan_over_socket(sock: Path) -> dict[str, Any]:
    """``station scan --wait`` as the CLI sends it: the last reply line."""
    replies = list(stream(sock, {"op": "scan", "wait": True}, timeout_s=120.0))
    assert replies[0]["accepted"], replies
    return replies[-1]


def test_every_exception_in_every_stage_is_one_failed_scan(tmp_path: Path, block: Path,  # noqa: F811
                                                           caplog: pytest.LogCaptureFixture) -> None:
    faults = Faults()
    daemon = faulty_daemon(tmp_path, block, faults)
    running = Running(daemon)
    sock = tmp_path / "control.sock"
    try:
        first = running.daemon.accept(TriggerEvent("test"))
        assert isinstance(first, Ticket) and first.done.wait(120) and first.error is None, first.error
        faults_by_label = {label: (make, ours) for label, make, ours in FAULTS}
        assert {label for _, label in MATRIX} == set(faults_by_label)  # every kind goes in somewhere
        for stage, label in MATRIX:
            make, ours = faults_by_label[label]
            caplog.clear()
            exc = make()
            faults.arm(stage, exc)
            reply = scan_over_socket(sock)
            assert reply["ok"] is False and reply["event"] == "failed", reply
            assert reply["error"].startswith(f"{stage}: "), reply
            assert label in reply["error"] and str(exc) in reply["error"], reply
            state = daemon.bus.snapshot()
            assert state["last_error"] == reply["error"] and state["state"] == "idle", state
            assert running.thread.is_alive(), f"{label} in {stage} ended the daemon"
            tracebacks = [r for r in caplog.records if r.exc_info and r.levelno >= logging.ERROR]
            assert bool(tracebacks) is not ours, (stage, label, [r.getMessage() for r in caplog.records])
        with History.from_config(daemon.config) as history:
            assert [v.id for v in history.versions()] == [1], "a failed cycle committed something"
        # And the station still works.
        last = scan_over_socket(sock)
        assert (last["ok"], last["event"], last["version"]) == (True, "committed", 2), last
    finally:
        running.close()


# Both kinds take the one ``except STOPPING`` branch of the daemon's handler; the two stages differ
# (the reflecting stage settles the render worker's job first): each kind in one of them covers both.
@pytest.mark.parametrize(("stage", "kind"), [("capturing", SystemExit), ("reflecting", KeyboardInterrupt)])
def test_stop_requests_end_the_daemon_after_telling_the_client(tmp_path: Path, block: Path,  # noqa: F811
                                                               stage: str, kind: type) -> None:
    faults = Faults()
    daemon = faulty_daemon(tmp_path, block, faults)
    daemon.start()
    ended: list[BaseException] = []

    def loop() -> None:
        try:
            daemon.loop()
        except BaseException as exc:  # the thread ends the way the daemon's run() would
            ended.append(exc)

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        faults.arm(stage, kind("asked to stop"))
        reply = scan_over_socket(tmp_path / "control.sock")
        assert reply["event"] == "failed" and reply["error"].startswith(f"{stage}: {kind.__name__}"), reply
        thread.join(timeout=30)
        assert not thread.is_alive() and len(ended) == 1 and isinstance(ended[0], kind)
    finally:
        daemon.stop()
        thread.join(timeout=30)
        daemon.shutdown()


def test_station_scan_wait_prints_the_real_reason(tmp_path: Path, block: Path,  # noqa: F811
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from station.cli import main

    faults = Faults()
    daemon = faulty_daemon(tmp_path, block, faults)
    (tmp_path / "station.toml").write_text(
        f'[station]\ndata_dir = "{tmp_path / "data"}"\n[control]\nsocket = "{tmp_path / "control.sock"}"\n')
    running = Running(daemon)
    try:
        faults.arm("registering", library_error())
        assert main(["--config", str(tmp_path / "station.toml"), "scan", "--wait"]) == 1
        err = capsys.readouterr().err.strip()
        assert err == ("station: scan failed: registering: manifold3d.ManifoldError: the library refused "
                       "the mesh"), err
    finally:
        running.close()
