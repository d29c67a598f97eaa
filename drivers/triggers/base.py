"""Trigger event types and the common reader-thread skeleton."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriggerEvent:
    """Something asked for a scan.

    Attributes
    ----------
    source : str
        The trigger's name (``[trigger.<name>]``, or ``"cli"``).
    kind : str
        ``"press"`` (scan with the scanner) or ``"file"`` (ingest ``path`` as the scan).
    time_s : float
        When it happened (seconds since the epoch, or the device's clock).
    path : Path or None
        For ``"file"`` events: the ingested scan file.
    detail : mapping
        Device-specific extras (key code, line text, modem line).
    """

    source: str
    kind: str = "press"
    time_s: float = field(default_factory=time.time)
    path: Path | None = None
    detail: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "kind": self.kind, "time_s": self.time_s,
                "path": None if self.path is None else str(self.path), "detail": dict(self.detail)}


Emit = Callable[[TriggerEvent], None]


class Debouncer:
    """Presses closer than ``debounce_s`` to the last accepted one are the same press."""

    def __init__(self, debounce_s: float) -> None:
        self.debounce_s = debounce_s
        self._last_s: float | None = None

    def accept(self, time_s: float) -> bool:
        if self._last_s is not None and 0 <= time_s - self._last_s < self.debounce_s:
            return False
        self._last_s = time_s
        return True


class Trigger:
    """A reader thread that calls ``emit`` for every trigger.

    Subclasses implement :meth:`run` (loop until ``self.stopping`` is set)
    and may override :meth:`close` to release the device.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self.stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._emit: Emit | None = None
        self.problem: str | None = None

    def start(self, emit: Emit) -> None:
        self._emit = emit
        self._thread = threading.Thread(target=self._main, name=f"trigger-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self.stopping.set()
        self.close()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def emit(self, event: TriggerEvent) -> None:
        assert self._emit is not None
        logger.info("trigger %s: %s", self.name, event.kind)
        self._emit(event)

    def describe(self) -> str:
        """What the daemon says while waiting (``"waiting for pedal"``)."""
        return f"waiting for {self.name}"

    def run(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release the device (idempotent; called from another thread on stop)."""

    def _main(self) -> None:
        try:
            self.run()
        except Exception as exc:  # a trigger dying must be reported, not silent
            self.problem = f"{type(exc).__name__}: {exc}"
            logger.exception("trigger %s stopped", self.name)


def trigger_from_config(name: str, kind: str, settings: Mapping[str, Any]) -> Trigger:
    """Build a trigger from a checked ``[trigger.<name>]`` table."""
    if kind == "pedal":
        from drivers.triggers.pedal import PedalTrigger

        return PedalTrigger(name, device=settings["device"], key=settings["key"], grab=settings["grab"],
                            debounce_s=settings["debounce_s"], rediscover_s=settings["rediscover_s"])
    if kind == "serial-button":
        from drivers.triggers.serial_button import SerialButtonTrigger

        return SerialButtonTrigger(name, port=settings["port"], mode=settings["mode"],
                                   baudrate=settings["baudrate"], match=settings["match"],
                                   debounce_s=settings["debounce_s"])
    if kind == "drop-folder":
        from drivers.triggers.dropfolder import DropFolderTrigger

        return DropFolderTrigger(name, folder=Path(settings["path"]), settle_s=settings["settle_s"],
                                 suffixes=tuple(settings["suffixes"]))
    raise ValueError(f"unknown trigger type {kind!r}")
