"""The per-point properties of a change detection's ``scan_labels.ply``.

Written so the programs a workshop has show them without a dialog:
CloudCompare loads a PLY vertex property ``scalar_<name>`` as the scalar
field ``<name>``, and MeshLab takes ``quality`` as the vertex scalar (the
signed distance here). Files written before these names carry ``distance``
and ``region``; :func:`label_arrays` reads either.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: Property names written, for each label; the first a reader finds wins.
DISTANCE_NAMES = ("scalar_distance", "distance", "quality")
REGION_NAMES = ("scalar_region", "region")
#: MeshLab's vertex scalar.
QUALITY_NAME = "quality"


def label_properties(distance: np.ndarray, region: np.ndarray) -> dict[str, np.ndarray]:
    """The vertex properties to write for these labels.

    Parameters
    ----------
    distance : (n,) float
        Signed distance to the reference, NaN where there was nothing to compare with.
    region : (n,) int
        Region id, -1 for none.

    Returns
    -------
    dict of str to (n,) array
        ``scalar_distance`` (float32), ``scalar_region`` (int32), ``quality`` (float32, the distance).
    """
    distance = np.asarray(distance, dtype=np.float32).reshape(-1)
    region = np.asarray(region).reshape(-1).astype(np.int32)
    if len(distance) != len(region):
        raise ValueError(f"{len(distance)} distances for {len(region)} region ids")
    return {DISTANCE_NAMES[0]: distance, REGION_NAMES[0]: region, QUALITY_NAME: distance.copy()}


def label_arrays(fields: Mapping[str, np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """Distance and region per point from a labels file's fields, new names or old.

    Parameters
    ----------
    fields : mapping of property name to (n,) array
    n : int
        Points in the file: what to fill with when a label is missing.

    Returns
    -------
    distance : (n,) float64
        NaN where there was no data (also where a ``no_data`` field says so); zeros if absent.
    region : (n,) int64
        -1 if absent.
    """
    distance = _first(fields, DISTANCE_NAMES)
    distance = np.zeros(n) if distance is None else np.asarray(distance, dtype=np.float64).copy()
    if "no_data" in fields:
        distance[np.asarray(fields["no_data"]).astype(bool)] = np.nan
    region = _first(fields, REGION_NAMES)
    region = np.full(n, -1, dtype=np.int64) if region is None else np.asarray(region).astype(np.int64)
    return distance, region


def _first(fields: Mapping[str, np.ndarray], names: tuple[str, ...]) -> np.ndarray | None:
    for name in names:
        if name in fields:
            return np.asarray(fields[name])
    return None
