"""The scan cycle: one accepted trigger captured, processed and committed, or failed.

:class:`ScanCycle` holds what the daemon's main thread does with a :class:`Ticket`
(capture, the pipeline, the commit, the failure paths) and the scanner connection it
drives; :class:`station.daemon.Daemon` adds the service around it (start-up, the loop,
signals, the ways in, the watchdog). The rules the cycle keeps (stop flag at its
boundaries, one failed scan never ends the daemon) are in :mod:`station.daemon`'s docstring.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Unpack

from core.errors import CoreError
from core.io.jsonable import jsonable
from drivers.base import Scanner
from drivers.errors import DeviceError
from drivers.triggers.base import Trigger, TriggerEvent
from station.config import StationConfig
from station.errors import StationError
from station.history import Committed, History, NewVersion, Version
from station.notify import Notifier
from station.pipeline import CapturedScan, Pipeline, scan_from_file
from station.progress import ProgressMonitor
from station.state import StateBus, StateChanges, TriggerState
from station.steps import ScanAbandoned, check_cancelled
from station.timings import StageClock, cycle_summary, reset_peak_memory

logger = logging.getLogger(__name__)

#: Exceptions that end the daemon rather than one scan: the process is asked to stop.
STOPPING = (SystemExit, KeyboardInterrupt)
#: Our own error trees: the message is enough, no traceback in the journal.
EXPECTED = (CoreError, StationError, OSError)


@dataclass
class Ticket:
    """One accepted trigger; ``done`` is set when its scan committed or failed."""

    event: TriggerEvent
    number: int
    queued: bool = False
    done: threading.Event = field(default_factory=threading.Event)
    version: int | None = None
    error: str | None = None
    #: ``(k, n)`` when the scan was kept as placement k of n, no version yet.
    placement: tuple[int, int] | None = None
    #: Set when the version committed as a branch (head moved while it was scanned).
    branch: str | None = None

    def finish(self, version: int | None = None, error: str | None = None,
               placement: tuple[int, int] | None = None, branch: str | None = None) -> None:
        self.version, self.error, self.placement, self.branch = version, error, placement, branch
        self.done.set()


class ScanCycle:
    """The daemon's scan cycle and scanner connection (a base of :class:`station.daemon.Daemon`).

    The attributes below are set by ``Daemon.__init__`` and ``Daemon.start``.
    """

    config: StationConfig
    bus: StateBus
    notifier: Notifier
    progress: ProgressMonitor
    clock: StageClock
    scanner: Scanner | None
    history: History | None
    pipeline: Pipeline
    triggers: list[Trigger]
    _scanner_factory: Callable[[], Scanner]
    _commit: Callable[[History, NewVersion], Committed | Version]
    _committed: Committed | None
    _stage: str
    _jobs: queue.Queue[Ticket]
    _lock: threading.Lock
    _outstanding: int
    _stop: threading.Event
    _next_scanner_try_s: float
    _placements: list[CapturedScan]

    # -- one ticket -------------------------------------------------------------

    def _run_ticket(self, ticket: Ticket) -> None:
        work = self._work_root() / uuid.uuid4().hex
        self._stage = "capturing"
        self.clock.reset()
        reset_peak_memory()  # the version's peak memory is this cycle's
        try:
            version = self._cycle(ticket, work)
        except ScanAbandoned:
            ticket.finish(error="abandoned: the station is stopping")
            logger.warning("scan abandoned: the station is stopping")
        except DeviceError as exc:
            self._close_scanner()
            self._fail(ticket, f"scanner: {exc}")
            self._scanner_missing(str(exc))
        except EXPECTED as exc:
            self._fail(ticket, f"{self._stage}: {type(exc).__name__}: {exc}")
        except STOPPING as exc:
            # The process is asked to end: the waiting client still hears why, then we stop.
            logger.error("scan ended by %s while %s: stopping", type(exc).__name__, self._stage)
            self._fail(ticket, f"{self._stage}: {type(exc).__name__}: the station is stopping")
            self._stop.set()
            raise
        except BaseException as exc:  # any library's error, MemoryError, ...: one scan, not the daemon
            logger.error("scan failed while %s", self._stage, exc_info=exc)
            self._fail(ticket, f"{self._stage}: {_describe(exc)}")
        else:
            if version is None:
                done, total = len(self._placements), self.config.placements
                ticket.finish(placement=(done, total))
                self._publish("scan:placement", state="idle", status=self._idle_status(), progress=None,
                              placements={"done": done, "total": total}, last_error=None, trigger=None)
            else:
                committed, self._committed = self._committed, None
                branch = committed.branch_note if committed is not None and committed.branch_note else None
                ticket.finish(version=version, branch=branch)
                # A lost compare-and-set race: head stays where the other station (or checkout) put it.
                self._publish("scan:committed", state="idle", status=branch or self._idle_status(),
                              progress=None, last_version=version,
                              head=committed.head if committed is not None else version,
                              last_error=None, trigger=None, placements=None, branch=branch,
                              part=committed.version.part if committed is not None else None)
        finally:
            self._stage = "idle"
            self.progress.stage("idle")
            shutil.rmtree(work, ignore_errors=True)
            with self._lock:
                self._outstanding -= 1
                queued = max(self._outstanding - 1, 0)
            self.bus.update("state:queue", queued=queued)

    def _cycle(self, ticket: Ticket, work: Path) -> int | None:
        """Capture and process one trigger: the new version's id, or None for a kept placement."""
        event = ticket.event
        trigger: TriggerState = {"source": event.source, "detail": _plain(event.detail)}
        if event.kind == "file":
            assert event.path is not None
            self._enter("reading")
            # A new scan: the last one's branch notice has been read.
            self._publish("state:changed", state="capturing", status=f"reading {event.path.name}",
                          trigger=trigger, progress=None, branch=None)
            scan = scan_from_file(event.path, event.source, dict(event.detail))
        else:
            scan = self._capture(event, trigger)
        assert self.history is not None
        if len(self._placements) + 1 < self.config.placements:
            self._placements.append(scan)
            logger.info("placement %d of %d captured", len(self._placements), self.config.placements)
            return None
        scans, self._placements = [*self._placements, scan], []

        def stage(name: str) -> None:
            self._enter(name)
            self._publish("state:changed", state=name, status=name)

        self._enter("registering")  # reading the reference and writing the scan count as registering
        new = self.pipeline.process(scans, work, stage, cancel=self._stop)
        check_cancelled(self._stop)  # the last boundary: from here the commit finishes
        self._enter("committing")
        self._publish("state:changed", state="committing", status="committing")
        done = self._commit(self.history, new)
        self.clock.stop()
        self._committed = done if isinstance(done, Committed) else None
        version_id = int(done.version.id if isinstance(done, Committed) else done.id)
        self._record_timings(version_id)
        return version_id

    def _record_timings(self, version_id: int) -> None:
        """Stage times and peak memory into the committed version's summary (see station.timings)."""
        assert self.history is not None
        try:
            self.history.update_summary(version_id, cycle_summary(self.clock))
        except Exception as exc:  # a database error here must not fail a committed version's cycle
            logger.warning("version %d: stage timings not recorded: %s", version_id, exc)

    def _enter(self, stage: str) -> None:
        self._stage = stage
        self.progress.stage(stage)
        self.clock.enter(stage)

    def _capture(self, event: TriggerEvent, trigger: TriggerState) -> CapturedScan:
        if self.scanner is None:
            raise DeviceError(f"scanner missing: {self.bus.snapshot()['scanner']['problem']}")
        self._enter("capturing")
        self._publish("state:changed", state="capturing", status="scanning", trigger=trigger,
                      progress=None, branch=None)

        def progress(done: int, total: int) -> None:
            self.progress.advance()
            check_cancelled(self._stop)  # between views: the driver stops capturing
            self._publish("scan:progress", status=f"scanning {done}/{total}",
                          progress={"done": int(done), "total": int(total)})

        try:
            scan = self.scanner.capture(progress=progress)
        except ScanAbandoned:
            self._close_scanner()  # the driver's close turns motor and lasers off
            raise
        identity = scan.identity
        return CapturedScan(cloud=scan.cloud, identity=identity, units=scan.units,
                            trigger=event.source, trigger_detail={"kind": event.kind, **_plain(event.detail)},
                            meta=dict(scan.meta))

    def _fail(self, ticket: Ticket, message: str) -> None:
        logger.error("scan failed: %s", message)
        self._publish("scan:failed", state="error", status=f"scan failed: {message}", last_error=message,
                      progress=None)
        self._publish("state:changed", state="idle" if self.scanner is not None else "scanner-missing",
                      status=self._idle_status(), trigger=None)
        ticket.finish(error=message)  # last: whoever waits sees the station ready again

    # -- scanner --------------------------------------------------------------

    def _connect_scanner(self) -> None:
        self._next_scanner_try_s = time.monotonic() + self.config.scanner_retry_s
        scanner = None
        try:
            scanner = self._scanner_factory()
            scanner.open()
            identity = scanner.identify()
        except Exception as exc:  # a driver's stray library error must not end the daemon either
            if not isinstance(exc, DeviceError):
                logger.error("scanner open failed", exc_info=exc)
            if scanner is not None:
                with contextlib.suppress(Exception):
                    scanner.close()
            self._scanner_missing(str(exc) if isinstance(exc, DeviceError) else _describe(exc))
            return
        self.scanner = scanner
        logger.info("scanner connected: %s", identity)
        self._publish("scanner:connected", state="idle",
                      scanner={"connected": True, "identity": _plain(identity), "problem": None})
        self._publish("state:changed", status=self._idle_status())

    def _scanner_missing(self, problem: str) -> None:
        was = self.bus.snapshot()["scanner"]["problem"]
        if was != problem:
            logger.warning("scanner missing: %s (retrying every %g s)", problem, self.config.scanner_retry_s)
        self._publish("scanner:missing", state="scanner-missing", status=f"scanner missing: {problem}",
                      scanner={"connected": False, "identity": None, "problem": problem})

    def _close_scanner(self) -> None:
        scanner, self.scanner = self.scanner, None
        if scanner is not None:
            try:
                scanner.close()
            except Exception as exc:  # closing a vanished device must not stop the shutdown
                logger.warning("closing the scanner: %s", exc)

    # -- status ---------------------------------------------------------------------

    def _publish(self, event: str, **changes: Unpack[StateChanges]) -> None:
        changes.setdefault("timings", self.clock.live())
        snap = self.bus.update(event, **changes)
        self.notifier.status(snap["status"])

    def _idle_status(self) -> str:
        if self.scanner is None:
            return self.bus.snapshot()["status"]
        waiting = [t.describe() for t in self.triggers] or ["waiting for `station scan`"]
        if self._placements:
            return (f"placement {len(self._placements)} of {self.config.placements} scanned: lay the part "
                    f"another way; " + "; ".join(waiting))
        return "; ".join(waiting)

    def _work_root(self) -> Path:
        return self.config.data_dir / "work"


def _describe(exc: BaseException) -> str:
    """``Type: message`` naming a library's module, so the reader knows whose error it is."""
    kind = type(exc)
    name = kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else "(no message)"
    return f"{name}: {text}"


def _plain(value: object) -> dict[str, Any]:
    """A trigger's detail or a scanner's identity (a mapping or a dataclass) as a JSON object."""
    plain = jsonable(value)
    return plain if isinstance(plain, dict) else {}
