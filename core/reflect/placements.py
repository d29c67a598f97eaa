"""Several scans of one object, each in its own placement, as one scan.

A turntable scanner cannot see what faces the table, nor the inside of a
crevice its camera's elevation does not reach; the usual remedy is to
scan again with the object laid another way. Each placement is aligned
to the reference on its own (its change detection refines the pose on the
unchanged part), and the aligned points are merged in the reference's
frame: views are renumbered so each placement's stay distinct, and sensor
positions (:data:`core.types.SENSOR_FIELDS`) move with their points.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from core.changes.detect import detect_changes
from core.errors import RegistrationError
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MergedScan:
    """Placements merged in the reference's frame.

    Attributes
    ----------
    cloud : PointCloud
        All points in the reference frame; field ``placement`` (n,) int32
        says which scan each came from.
    transforms : tuple of (4, 4) float64
        Scan ``i``'s frame to the reference frame.
    registrations : tuple
        The registration core's result for each scan's initial alignment.
    """

    cloud: PointCloud
    transforms: tuple[np.ndarray, ...]
    registrations: tuple[Any, ...] = ()


def merge_placements(reference: Geometry, scans: Sequence[PointCloud], *, seed: int = 0,
                     tolerance: float | None = None, initial: Sequence[Any] | None = None,
                     provenance: np.ndarray | None = None) -> MergedScan:
    """Align each scan to ``reference`` and merge them.

    Parameters
    ----------
    reference : Geometry
    scans : sequence of PointCloud
    seed, tolerance
        As for :func:`core.changes.detect.detect_changes`.
    initial : sequence of Registration, optional
        Each scan's initial alignment, made by the caller (on a
        reconstruction's measured faces only, say); by default each
        placement's change detection registers its scan on ``reference``.
    provenance : (f,) float, optional
        The reference mesh's per-face uncertainty (NaN: measured), for the
        choice between near-symmetric poses.

    Raises
    ------
    RegistrationError
        A scan does not match the reference (names the scan's file when known).
    """
    if not scans:
        raise ValueError("merge_placements needs at least one scan")
    if initial is not None and len(initial) != len(scans):
        raise ValueError(f"{len(initial)} registrations for {len(scans)} scans")
    transforms: list[np.ndarray] = []
    registrations: list[Any] = []
    moved: list[PointCloud] = []
    for i, scan in enumerate(scans):
        try:
            changes = detect_changes(reference, scan, tolerance=tolerance, seed=seed,
                                     registration=None if initial is None else initial[i],
                                     provenance=provenance)
        except RegistrationError as exc:
            where = scan.source if scan.source is not None else f"scan {i + 1}"
            raise RegistrationError(f"{where}: {exc}") from exc
        pose = np.asarray(changes.transform, dtype=np.float64)
        transforms.append(pose)
        registrations.append(changes.registration)
        moved.append(scan.transformed(pose))
        logger.info("placement %d: %d points aligned (rmse %.3g)", i + 1, len(scan), changes.rmse)
    return MergedScan(cloud=merge_clouds(moved), transforms=tuple(transforms),
                      registrations=tuple(registrations))


def merge_clouds(clouds: Sequence[PointCloud]) -> PointCloud:
    """Clouds already in one frame as one cloud.

    Normals are kept when every cloud has them, fields every cloud has are
    concatenated, views are renumbered so each cloud's stay distinct, and
    field ``placement`` (n,) int32 says which cloud a point came from.
    """
    if not clouds:
        raise ValueError("merge_clouds needs at least one cloud")
    points = np.vstack([c.points for c in clouds])
    given = [c.normals for c in clouds if c.normals is not None]
    normals = np.vstack(given) if len(given) == len(clouds) else None
    shared = set.intersection(*(set(c.fields) for c in clouds)) - {"view"}
    fields = {name: np.concatenate([np.asarray(c.fields[name]) for c in clouds]) for name in sorted(shared)}
    views: list[np.ndarray] = []
    next_view = 0
    for c in clouds:
        view = np.asarray(c.fields.get("view", np.zeros(len(c), dtype=np.int64)), dtype=np.int64)
        _, local = np.unique(view, return_inverse=True)
        views.append(local.reshape(-1) + next_view)
        next_view += int(local.max()) + 1 if len(local) else 0
    fields["view"] = np.concatenate(views).astype(np.int32)
    fields["placement"] = np.concatenate([np.full(len(c), i, dtype=np.int32) for i, c in enumerate(clouds)])
    return PointCloud(points=points, normals=normals, fields=fields)
