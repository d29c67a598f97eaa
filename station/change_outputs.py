"""The change outputs of a version (changes.json, labels, the two PNGs) and the worker that draws them.

The pipeline hands :func:`change_outputs` to :func:`render_worker`'s process
while the model is reflected (see :class:`station.pipeline.Pipeline`).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import Executor, Future, wait
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from core.changes.detect import ChangeResult
    from core.types import Geometry


def settle(outputs: Future[dict[str, Path]] | None) -> None:
    """Cancel the outputs, or wait until the worker is done with them (their result is not wanted)."""
    if outputs is not None and not outputs.cancel():
        wait([outputs])


def render_worker() -> Executor:
    """One worker process for the change outputs, its imports (the renderer, Pillow) made at once.

    A process, not a thread: drawing is Python holding the GIL, which would
    slow the reflection it runs beside. Spawned, not forked, so it does not
    inherit the daemon's threads and locks.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    executor = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_end_with_parent, initargs=(os.getpid(),))
    executor.submit(_warm_renderer)
    return executor


def _end_with_parent(parent_pid: int) -> None:
    """In the worker: exit once the daemon is gone (a SIGKILLed daemon cannot stop its pool).

    Polled from a thread rather than PR_SET_PDEATHSIG, which fires when the
    *thread* that started the worker ends, not the daemon.
    """
    import threading

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _warm_renderer() -> None:
    import core.changes.report  # noqa: F401
    from core.changes.canvas import font
    from core.changes.render import SMALL_PX, TEXT_PX

    for size in (TEXT_PX, SMALL_PX, TEXT_PX - 1):
        font(size), font(size, bold=True)


def change_outputs(changes: ChangeResult, work_dir: Path, reference: Geometry | None, title: str) -> dict[str, Path]:
    """changes.json, scan_labels.ply, deviation.png, histogram.png, by version file role."""
    from core.changes.report import write_change_outputs

    written = write_change_outputs(changes, work_dir / "changes", reference=reference, title=title)
    return {_ROLE_BY_STEM.get(Path(p).stem, Path(p).stem): Path(p) for p in written.values()}


#: File stems of :func:`core.changes.report.write_change_outputs` → version file roles.
_ROLE_BY_STEM = {"changes": "changes", "scan_labels": "labels", "deviation": "deviation",
                 "histogram": "histogram"}
