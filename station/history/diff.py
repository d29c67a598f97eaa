"""Compare two versions of the history with the core's change detection.

``station diff REFERENCE SCAN`` compares files; this compares versions:
V1's model (or, without one, its scan) is the reference and V2's scan is
the scan, so the result says what was removed and added on the way from V1
to V2 — across branches too, since any two versions can be compared.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from station.history.store import History

logger = logging.getLogger(__name__)


def diff_versions(history: History, older: int | str, newer: int | str, out_dir: str | Path, *,
                  tolerance: float | None = None, seed: int = 0,
                  part: str | None = None) -> tuple[Any, dict[str, Path]]:
    """Detect the changes from version ``older`` to version ``newer``; write the outputs.

    Parameters
    ----------
    history : History
    older, newer : int or str
        Version ids (``3``, ``"v3"``, ``"head"``); ids are the shop's, so the two
        may belong to different parts.
    part : str, optional
        The part ``head`` means (default: the station's current part).
    out_dir : Path
        Receives ``changes.json``, ``scan_labels.ply``, ``deviation.png``,
        ``histogram.png`` (:func:`core.changes.report.write_change_outputs`).
    tolerance : float, optional
        Fixed change threshold in scan units (default: the level of detection).

    Returns
    -------
    result : core.changes.detect.ChangeResult
    paths : dict of str to Path

    Raises
    ------
    UnknownVersionError
        Either id is not in the history.
    InputError, RegistrationError
        From the core.
    """
    from core.changes.detect import detect_changes
    from core.changes.report import write_change_outputs
    from core.io.files import read_cloud, read_geometry

    v_old, v_new = history.get(older, part), history.get(newer, part)
    reference_path = v_old.files["model"].path if "model" in v_old.files else v_old.file("scan")
    reference = read_geometry(reference_path)
    scan = read_cloud(v_new.file("scan"))
    logger.info("diff: version %d (%s) -> version %d (scan)", v_old.id, reference.kind, v_new.id)
    result = detect_changes(reference, scan, tolerance=tolerance, seed=seed)
    paths = write_change_outputs(result, out_dir, reference=reference,
                                 title=f"version {v_new.id} scan vs version {v_old.id} {reference.kind}")
    return result, paths
