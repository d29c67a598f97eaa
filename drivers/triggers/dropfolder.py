"""A drop folder: scans exported by vendor software, ingested once fully written.

ScanStudio and similar tools write PLY/OBJ/STL files into a folder. A file
is *complete* when its size and modification time have not changed for
``settle_s`` (watchdog reports the writes; a periodic sweep covers files
present at start-up or missed events). A complete file is then checked by
reading it (:func:`core.io.files.read_geometry`):

* readable → moved to ``<folder>/ingested/`` and emitted as a ``"file"``
  event with its new path, so it is ingested exactly once;
* unreadable or empty (a partial or corrupt export) → moved to
  ``<folder>/rejected/`` with a ``.reason.txt`` beside it and logged.

Nothing is ever deleted.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

from drivers.config import Setting
from drivers.triggers.base import Trigger, TriggerEvent

if TYPE_CHECKING:
    from watchdog.observers.api import BaseObserver

logger = logging.getLogger(__name__)

INGESTED, REJECTED = "ingested", "rejected"


class DropFolderTrigger(Trigger):
    """Watch ``folder`` for new scan files."""

    TYPE = "drop-folder"
    SETTINGS = (
        Setting("path", str, doc="folder vendor software exports scans into", path=True),
        Setting("settle_s", float, 1.0, "a file is complete once its size is stable this long", above=0),
        Setting("suffixes", list, [".ply", ".obj", ".stl", ".xyz", ".pcd"], "file types ingested"),
    )

    @classmethod
    def from_settings(cls, name: str, values: Mapping[str, Any]) -> Self:
        return cls(name, folder=Path(values["path"]), settle_s=values["settle_s"],
                   suffixes=tuple(values["suffixes"]))

    def __init__(self, name: str, *, folder: Path, settle_s: float = 1.0,
                 suffixes: tuple[str, ...] = (".ply", ".obj", ".stl", ".xyz", ".pcd")) -> None:
        super().__init__(name)
        self.folder = Path(folder)
        self.settle_s = settle_s
        self.suffixes = tuple(s.lower() for s in suffixes)
        self._seen: dict[Path, tuple[int, int, float]] = {}  # path -> (size, mtime_ns, stable since)
        self._wake = threading.Event()
        self._observer: BaseObserver | None = None

    def describe(self) -> str:
        return f"waiting for files in {self.folder}"

    def run(self) -> None:
        from watchdog.events import FileSystemEventHandler
        from watchdog.observers import Observer

        self.folder.mkdir(parents=True, exist_ok=True)
        wake = self._wake

        class _Handler(FileSystemEventHandler):
            def on_any_event(self, event: object) -> None:
                wake.set()

        observer = Observer()
        observer.schedule(_Handler(), str(self.folder), recursive=False)
        observer.start()
        self._observer = observer
        try:
            while not self.stopping.is_set():
                self.sweep()
                # Poll at a fraction of settle_s: watchdog only tells us something moved.
                self._wake.wait(min(self.settle_s / 4, 0.5))
                self._wake.clear()
        finally:
            observer.stop()
            observer.join(timeout=2.0)

    def sweep(self, now_s: float | None = None) -> list[Path]:
        """Check every candidate once; returns the files ingested in this sweep."""
        now_s = time.monotonic() if now_s is None else now_s
        ingested = []
        present = set()
        for path in sorted(self.folder.iterdir()):
            if not path.is_file() or path.name.startswith(".") or path.suffix.lower() not in self.suffixes:
                continue
            present.add(path)
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            key = (st.st_size, st.st_mtime_ns)
            seen = self._seen.get(path)
            if seen is None or seen[:2] != key:
                self._seen[path] = (*key, now_s)
                continue
            if now_s - seen[2] < self.settle_s:
                continue
            del self._seen[path]
            target = self._settled(path)
            if target is not None:
                ingested.append(target)
        for gone in set(self._seen) - present:
            del self._seen[gone]
        return ingested

    def _settled(self, path: Path) -> Path | None:
        from core.errors import CoreError
        from core.io.files import read_geometry

        try:
            geometry = read_geometry(path)
            if geometry.kind == "cloud" and geometry.cloud is not None and len(geometry.cloud) == 0:
                raise ValueError("no points")
        except (CoreError, ValueError, OSError) as exc:
            self._reject(path, str(exc))
            return None
        target = _move_unique(path, self.folder / INGESTED)
        logger.info("drop folder %s: ingesting %s", self.folder, target.name)
        self.emit(TriggerEvent(self.name, "file", path=target, detail={"original": str(path)}))
        return target

    def _reject(self, path: Path, reason: str) -> None:
        target = _move_unique(path, self.folder / REJECTED)
        reason_path = target.with_name(target.name + ".reason.txt")
        reason_path.write_text(reason + "\n", encoding="utf-8")
        logger.error("drop folder: rejected %s: %s (moved to %s)", path.name, reason, target)

    def close(self) -> None:
        self._wake.set()


def _move_unique(path: Path, folder: Path) -> Path:
    """Move ``path`` into ``folder`` without overwriting an earlier file of that name."""
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / path.name
    n = 1
    while target.exists():
        target = folder / f"{path.stem}.{n}{path.suffix}"
        n += 1
    os.replace(path, target)
    return target
