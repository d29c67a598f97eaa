"""The station daemon: one thread owns the state machine, everything else hands it work.

::

    trigger threads ─┐                     ┌─> StateBus subscribers (web page, status)
    control socket ──┼─> accept() ─> jobs ─┤
                     │   (queue once /     └─> sd_notify STATUS= / WATCHDOG=1
                     │    refuse)
                     └── main thread: idle → capturing → registering → detecting
                                     → reflecting → committing → idle
                                     (+ error, scanner-missing)

* :meth:`Daemon.accept` is the only way in. It takes a trigger while no
  scan is outstanding; one more is queued while busy (``busy_policy =
  "queue"``) and any further one is refused with a ``trigger:refused``
  event and a log line, never dropped silently. Only the main thread
  scans, so two scans can never overlap.
* Scanner missing or failing its handshake at start-up: the daemon still
  starts (READY=1), reports why, serves status and history, and retries
  every ``scanner_retry_s`` — only while idle, never mid-scan.
* SIGTERM/SIGINT only set the stop flag (``Daemon._stop``, a
  :class:`threading.Event`); nothing is raised from the signal handler.
  The cycle looks at the flag at its boundaries: capture is abandoned at the
  next view (the progress callback) and the driver closed (motor and lasers
  off); a geometry stage runs to its end and the pipeline stops at the next
  stage boundary (:func:`station.steps.check_cancelled`); the flag is
  checked once more before the commit, and a commit in progress finishes
  first, so nothing is half-written. Either way the waiting client is told
  ``abandoned: the station is stopping``.
* A scan cycle that fails for any reason (our errors, a library's, a
  MemoryError, even a stray BaseException) ends as a failed cycle: a
  ``scan:failed`` event, the status line, the waiting client told why, the
  traceback in the journal. Only SIGTERM/SIGINT (seen as :class:`ScanAbandoned`
  at a boundary), SystemExit and KeyboardInterrupt end the daemon, and they too tell the
  waiting client first.
* WATCHDOG=1 is sent by a helper thread only while the main loop shows
  progress (:mod:`station.progress`): idle, a fresh heartbeat of the loop;
  scanning, a view captured within the watchdog window; in a geometry stage,
  the process using CPU; and no stage longer than :data:`BUSY_STALL_S`.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor
from typing import TYPE_CHECKING, Any

from drivers.base import Scanner
from drivers.triggers.base import Trigger, TriggerEvent, trigger_from_config
from station.config import StationConfig, check_scanner
from station.control import ControlServer
from station.cycle import ScanCycle, Ticket
from station.history import Committed, History, NewVersion, Version
from station.notify import Notifier
from station.pipeline import CapturedScan, Pipeline, PipelineSteps, render_worker
from station.progress import ProgressMonitor
from station.state import StateBus
from station.timings import StageClock

if TYPE_CHECKING:  # imported when [station] serve_web starts it
    from station.web.server import WebServerHandle

logger = logging.getLogger(__name__)

#: The loop counts as stalled when idle and silent for this long...
IDLE_STALL_S = 10.0
#: ...or in one stage for this long, whatever progress it shows (a runaway loop).
BUSY_STALL_S = 600.0
class Daemon(ScanCycle):
    """The running station (its scan cycle and scanner connection: :class:`station.cycle.ScanCycle`).

    Parameters
    ----------
    config : StationConfig
    scanner_factory : callable, optional
        Builds the (unopened) scanner; default :func:`station.config.check_scanner`.
    notifier : Notifier, optional
    bus : StateBus, optional
        Pass one to watch the state from the same process (the web page).
    steps : PipelineSteps, optional
        The geometry steps (default: the core's), passed to the pipeline.
    commit : callable, optional
        ``commit(history, new_version) -> Committed`` (or a Version); default
        ``history.commit_version(new_version)``: head moves by compare-and-set.
    """

    def __init__(self, config: StationConfig, *, scanner_factory: Callable[[], Scanner] | None = None,
                 notifier: Notifier | None = None, bus: StateBus | None = None,
                 steps: PipelineSteps | None = None,
                 commit: Callable[[History, NewVersion], Committed | Version] | None = None) -> None:
        self.config = config
        self.bus = bus or StateBus()
        self._steps = steps
        self._commit = commit or (lambda history, new: history.commit_version(new))
        self._committed: Committed | None = None
        self.progress = ProgressMonitor()
        self.clock = StageClock()  # the cycle's stage times, recorded in each version's summary
        self._renderer: Executor | None = None
        self._stage = "idle"
        self.notifier = notifier or Notifier()
        self._scanner_factory = scanner_factory or (lambda: check_scanner(config))
        self.scanner: Scanner | None = None
        self.history: History | None = None
        self.triggers: list[Trigger] = []
        self.control: ControlServer | None = None
        self.web: WebServerHandle | None = None  # the bench display, when [station] serve_web
        self._jobs: queue.Queue[Ticket] = queue.Queue()
        self._lock = threading.Lock()
        self._outstanding = 0
        self._tickets = 0
        self._stop = threading.Event()
        self._next_scanner_try_s = 0.0
        # Placements captured for the next version ([station] placements > 1).
        self._placements: list[CapturedScan] = []

    # -- life cycle ---------------------------------------------------------

    def run(self) -> int:
        """Start, serve until stopped, shut down cleanly. Returns an exit code."""
        self._install_signals()
        try:
            self.start()
            self.loop()
        finally:
            self.shutdown()
        return 0

    def start(self) -> None:
        """Open the history (with its recovery check), the control socket, the triggers, the scanner."""
        config = self.config
        config.data_dir.mkdir(parents=True, exist_ok=True)
        self.history = History.from_config(config)
        report = self.history.recover(remove_orphans=True)
        shutil.rmtree(self._work_root(), ignore_errors=True)  # scratch of an interrupted cycle
        if not report.ok:
            problem = "; ".join([report.integrity, *report.missing, *report.corrupt][:3])
            self.bus.update("station:recovery", last_error=f"history check failed: {problem}")
        self._renderer = render_worker()  # draws a version's pictures while its model is reflected
        self.pipeline = Pipeline(self.history, initial_model=config.model_path,
                                 tolerance=config.tolerance, seed=config.seed, steps=self._steps,
                                 renderer=self._renderer)
        self.control = ControlServer(config.control_socket, self.handle, mode=config.control_mode,
                                     group=config.control_group, timeout_s=config.control_timeout_s,
                                     workers=config.control_workers)
        self.control.start()
        for trig in config.triggers:
            trigger = trigger_from_config(trig.name, trig.type, trig.settings)
            trigger.start(self._triggered)
            self.triggers.append(trigger)
        self._connect_scanner()
        if config.serve_web:
            self._start_web()
        self.bus.update("station:started", head=self.history.head_id())
        self.notifier.ready(self.bus.snapshot()["status"])
        threading.Thread(target=self._watchdog, name="watchdog", daemon=True).start()

    def _start_web(self) -> None:
        from station.web.server import start_web_server

        assert self.history is not None  # opened by start() first
        try:
            self.web = start_web_server(self.config, self.history, self.bus, self.handle,
                                        triggers=self.triggers)
        except OSError as exc:  # the station still scans without its page
            logger.error("bench display not started: %s", exc)
            self.bus.update("web:failed", last_error=f"bench display not started: {exc}")
            return
        logger.info("bench display at %s", self.web.url)

    def stop(self) -> None:
        """Ask the loop to end (safe from any thread or a signal handler)."""
        self._stop.set()

    def shutdown(self) -> None:
        self._stop.set()
        self.notifier.stopping()
        self._publish("station:stopping", state="stopping", status="stopping")
        for trigger in self.triggers:
            trigger.stop()
        if self.web is not None:
            self.web.stop()
        self._close_scanner()
        if self.control is not None:
            self.control.stop()
        while True:  # nobody will run what is still queued: say so to whoever waits
            try:
                self._jobs.get_nowait().finish(error="station stopped before this scan")
            except queue.Empty:
                break
        if self._renderer is not None:
            self._renderer.shutdown(wait=True, cancel_futures=True)
        if self.history is not None:
            self.history.close()
        self.notifier.close()
        logger.info("station stopped")

    def _install_signals(self) -> None:
        def on_signal(signum: int, _frame: object) -> None:
            # Only the flag: the cycle sees it at its next boundary (see the module docstring).
            logger.warning("%s: stopping", signal.Signals(signum).name)
            self._stop.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, on_signal)

    # -- the state-machine thread ---------------------------------------------

    def loop(self) -> None:
        while not self._stop.is_set():
            self.progress.stage("idle")  # the loop's heartbeat
            if self.scanner is None and time.monotonic() >= self._next_scanner_try_s:
                self._connect_scanner()
            self._refresh_idle_status()
            try:
                ticket = self._jobs.get(timeout=0.25)
            except queue.Empty:
                continue
            self._run_ticket(ticket)

    # -- ways in ------------------------------------------------------------------

    def accept(self, event: TriggerEvent) -> Ticket | str:
        """Take a trigger from any thread: a :class:`Ticket`, or why it was refused."""
        if event.kind == "press" and self.scanner is None:
            reason = f"scanner missing: {self.bus.snapshot()['scanner']['problem']}"
            return self._refuse(event, reason)
        with self._lock:
            if self._stop.is_set():
                return self._refuse(event, "the station is stopping")
            busy = self._outstanding > 0
            if busy and (self.config.busy_policy == "refuse" or self._outstanding >= 2):
                return self._refuse(event, "busy: a scan is running" +
                                    ("" if self.config.busy_policy == "refuse" else " and one is queued"))
            self._outstanding += 1
            self._tickets += 1
            ticket = Ticket(event, self._tickets, queued=busy)
            self._jobs.put(ticket)
        logger.info("trigger from %s %s", event.source, "queued" if busy else "accepted")
        self.bus.update("trigger:queued" if busy else "trigger:received", queued=int(busy))
        return ticket

    def _triggered(self, event: TriggerEvent) -> None:
        """A trigger's callback: :meth:`accept`, whose answer only a client waits for."""
        self.accept(event)

    def _refuse(self, event: TriggerEvent, reason: str) -> str:
        logger.warning("trigger from %s refused: %s", event.source, reason)
        self.bus.update("trigger:refused", last_error=f"trigger from {event.source} refused: {reason}")
        return reason

    def handle(self, request: dict[str, Any], send: Callable[[dict[str, Any]], None]) -> None:
        """Answer one control-socket request (protocol in :mod:`station.control`)."""
        op = request.get("op")
        if op == "ping":
            send({"ok": True, "pid": os.getpid()})
        elif op == "status":
            send({"ok": True, "state": self.bus.snapshot()})
        elif op == "scan":
            result = self.accept(TriggerEvent("cli", "press", detail={"pid": request.get("pid")}))
            if isinstance(result, str):
                send({"ok": False, "refused": True, "error": result})
                return
            send({"ok": True, "accepted": True, "queued": result.queued, "ticket": result.number})
            if request.get("wait"):
                result.done.wait()
                if result.error is None and result.placement is not None:
                    done, total = result.placement
                    send({"ok": True, "event": "placement", "placement": done, "placements": total})
                elif result.error is None:
                    send({"ok": True, "event": "committed", "version": result.version,
                          "branch": result.branch})
                else:
                    send({"ok": False, "event": "failed", "error": result.error})
        else:
            send({"ok": False, "error": f"unknown op {op!r} (ping, status, scan)"})

    # -- helpers ------------------------------------------------------------------

    def _refresh_idle_status(self) -> None:
        # Triggers come and go (a pedal unplugged): keep "waiting for ..." true while idle.
        # A lost race's branch notice stays the status until the next scan: the user
        # must read that head moved under the scan, not a generic "waiting" a beat later.
        snap = self.bus.snapshot()
        if snap["state"] == "idle" and self.scanner is not None and not snap.get("branch"):
            status = self._idle_status()
            if status != snap["status"]:
                self._publish("state:changed", status=status)

    def _watchdog(self) -> None:
        interval_s = self.notifier.watchdog_interval_s(self.config.watchdog_s)
        if interval_s <= 0:
            return
        # systemd's WatchdogSec is twice the interval: progress must show within that window.
        window_s = 2.0 * interval_s
        while not self._stop.wait(interval_s):
            problem = self.progress.stalled(window_s=window_s, idle_window_s=max(IDLE_STALL_S, window_s),
                                            stage_limit_s=BUSY_STALL_S)
            if problem is None:
                self.notifier.watchdog()
            else:
                logger.error("%s: withholding WATCHDOG=1", problem)
