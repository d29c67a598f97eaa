"""Writing a change detection's output directory.

``changes.json`` (:meth:`core.changes.detect.ChangeResult.to_dict`),
``scan_labels.ply`` (the scan in input order, aligned into the reference's
frame, with float ``scalar_distance``, NaN where no data, int
``scalar_region``, -1 for none, and ``quality`` = the distance: the names
CloudCompare and MeshLab show, :mod:`core.changes.labels`), ``deviation.png`` and ``histogram.png``. Every file is written
under a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from core.changes.detect import ChangeResult
from core.changes.labels import label_properties
from core.changes.render import render_deviation, render_histogram
from core.io.atomic import atomic_write_bytes
from core.io.files import write_ply
from core.io.jsonable import jsonable
from core.types import Geometry

logger = logging.getLogger(__name__)

OUTPUT_NAMES = ("changes.json", "scan_labels.ply", "deviation.png", "histogram.png")


def changes_json(result: ChangeResult) -> str:
    """The text of ``changes.json``: one JSON object, no NaN."""
    return json.dumps(jsonable(result.to_dict()), indent=2, allow_nan=False)


def write_change_outputs(result: ChangeResult, out_dir: str | Path, *,
                         reference: Geometry | None = None, title: str | None = None) -> dict[str, Path]:
    """Write the four outputs of a change detection into ``out_dir``.

    Parameters
    ----------
    result : ChangeResult
    out_dir : Path
        Created if missing.
    reference : Geometry, optional
        Names the reference in the pictures' titles.
    title : str, optional
        Overrides that title.

    Returns
    -------
    dict
        ``{"changes.json": path, "scan_labels.ply": ..., "deviation.png": ...,
        "histogram.png": ...}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if title is None:
        name = reference.path.name if reference is not None and reference.path else "reference"
        title = f"scan vs {name} ({result.reference_kind})"
    paths = {name: out / name for name in OUTPUT_NAMES}
    atomic_write_bytes(paths["changes.json"], (changes_json(result) + "\n").encode())
    write_ply(paths["scan_labels.ply"], result.aligned_points, result.aligned_normals,
              label_properties(result.distance, result.region))
    render_deviation(paths["deviation.png"], result.aligned_points, result.aligned_normals,
                     result.distance, result.region, level_of_detection=result.level_of_detection,
                     regions=result.regions, units=result.units, title=title,
                     refinement=result.refinement, refinements=result.refinements)
    render_histogram(paths["histogram.png"], result.distance,
                     level_of_detection=result.level_of_detection, units=result.units, title=title)
    logger.info("wrote %s", ", ".join(str(p) for p in paths.values()))
    return paths
