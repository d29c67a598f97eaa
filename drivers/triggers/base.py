"""Trigger event types, the common reader-thread skeleton, and the registry of trigger types.

A trigger type is a :class:`Trigger` subclass registered in
:data:`TRIGGER_CLASSES` by the ``type`` its ``[trigger.<name>]`` tables
give. It owns the other keys of such a table (:attr:`Trigger.SETTINGS`,
checked by :mod:`drivers.config`) and is built by :meth:`Trigger.from_config`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Self

from drivers.config import Section, Setting
from drivers.registry import Registry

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
    and may override :meth:`close` to release the device. A registered
    subclass declares :attr:`TYPE` and :attr:`SETTINGS` and implements
    :meth:`from_settings`.
    """

    #: The ``type`` of its ``[trigger.<name>]`` tables.
    TYPE: ClassVar[str] = ""
    #: The keys of its table besides ``type``.
    SETTINGS: ClassVar[tuple[Setting, ...]] = ()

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

    @classmethod
    def read_settings(cls, table: Mapping[str, Any], base_dir: Path | None = None) -> dict[str, Any]:
        """``table`` (without ``type``) checked against :attr:`SETTINGS`, defaults filled in.

        Relative paths are resolved against ``base_dir`` (the config file's folder).

        Raises
        ------
        DriverConfigError
            An unknown key, a missing required key, a wrong type or range (names the key).
        """
        return Section(table, owner=f"{cls.TYPE} trigger", base_dir=base_dir).read(cls.SETTINGS)

    @classmethod
    def from_config(cls, name: str, table: Mapping[str, Any]) -> Self:
        """Check ``table`` (:meth:`read_settings`) and build the trigger called ``name``."""
        return cls.from_settings(name, cls.read_settings(table))

    @classmethod
    def from_settings(cls, name: str, values: Mapping[str, Any]) -> Self:
        """Build from checked settings (every key of :attr:`SETTINGS` present)."""
        raise NotImplementedError(f"{cls.__name__} is not a configurable trigger")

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


#: trigger type -> "module:class"; each class owns the keys of its table (:attr:`Trigger.SETTINGS`).
TRIGGER_CLASSES: dict[str, str] = {
    "pedal": "drivers.triggers.pedal:PedalTrigger",
    "serial-button": "drivers.triggers.serial_button:SerialButtonTrigger",
    "drop-folder": "drivers.triggers.dropfolder:DropFolderTrigger",
}
#: The trigger types, imported when a config names one (as :data:`drivers.base.SCANNERS`).
TRIGGERS = Registry("trigger type", "type", TRIGGER_CLASSES)


def trigger_class(kind: str) -> type[Trigger]:
    """The class registered for ``type = kind``.

    Raises
    ------
    DriverConfigError
        ``kind`` is not a registered trigger type (key ``type``).
    """
    cls: type[Trigger] = TRIGGERS.load(kind)
    return cls


def trigger_settings(kind: str, table: Mapping[str, Any], base_dir: Path | None = None) -> dict[str, Any]:
    """A ``[trigger.<name>]`` table (without ``type``) checked by its trigger type, defaults filled in.

    Raises
    ------
    DriverConfigError
        Unknown type, unknown key, wrong type or range (names the key).
    """
    return trigger_class(kind).read_settings(table, base_dir)


def trigger_from_config(name: str, kind: str, settings: Mapping[str, Any]) -> Trigger:
    """Build a trigger from a ``[trigger.<name>]`` table (without ``type``).

    Raises
    ------
    DriverConfigError
        As :func:`trigger_settings`.
    """
    return trigger_class(kind).from_config(name, settings)
