"""Reflecting detected changes into a mesh model (the paper's step 5, printable).

The paper cut the changed faces out and ball-pivoted a patch in, which
leaves holes and seams. Here each changed region becomes a closed *delta*
solid (:mod:`core.reflect.delta`: the scanned surface of the region, closed
against the old surface) and is subtracted from (material removed) or
united with (material added) the model by manifold3d. So:

- unchanged areas keep the model's own triangles and sharp edges;
- the new surface meets the old one along an exact intersection curve;
- the result is a closed, consistently oriented, manifold volume;
- a region the scan did not see is never a region, so it stays untouched;
- no region at all returns the input mesh object itself.

Flow: repair the model (``core.mesh.repair``) → detect changes against it
(``core.changes.detect``, unless given) → one delta per region → booleans
(:mod:`core.reflect.regions`) → checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from core.changes.detect import ChangeResult, detect_changes
from core.changes.regions import Region
from core.errors import ReflectionError
from core.mesh import provenance as provenance_of
from core.mesh.checks import MeshChecks, mesh_checks
from core.mesh.repair import repair_mesh
from core.mesh.stored import as_stored
from core.reflect.placements import merge_placements
from core.reflect.regions import RegionAction, apply_regions
from core.types import Geometry, PointCloud


@dataclass(frozen=True)
class MeshReflection:
    """The updated model and how it came about.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        The updated model in the model's frame and units (the input object
        itself when nothing changed).
    changed : bool
        True when at least one region was applied.
    regions : tuple of RegionAction
    repairs : tuple of str
        Repair steps applied to the input model before the booleans.
    checks : MeshChecks
        :func:`core.mesh.checks.mesh_checks` of ``mesh``.
    changes : ChangeResult or None
        The change detection the reflection was based on.
    refinements : tuple of RegionAction
        What was done with each refinement (a difference from inferred
        surface, :mod:`core.mesh.provenance`): carried into the model like a
        region, reported apart.
    provenance : (f,) float or None
        Per face of ``mesh``, the uncertainty of its position, infinite
        where inferred (:func:`core.mesh.provenance.updated`).
    """

    mesh: trimesh.Trimesh
    changed: bool
    regions: tuple[RegionAction, ...]
    repairs: tuple[str, ...]
    checks: MeshChecks
    changes: ChangeResult | None = field(default=None, repr=False)
    refinements: tuple[RegionAction, ...] = ()
    provenance: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "changed": self.changed,
            "regions": [r.to_dict() for r in self.regions],
            "refinements": [r.to_dict() for r in self.refinements],
            "repairs": list(self.repairs),
            "checks": self.checks.to_dict(),
        }
        if self.changes is not None:
            out["transform"] = np.asarray(self.changes.transform).tolist()
            out["level_of_detection"] = float(self.changes.level_of_detection)
        return out


def reflect_mesh(model: trimesh.Trimesh, scan: PointCloud | Sequence[PointCloud], *,
                 changes: ChangeResult | None = None, seed: int = 0, tolerance: float | None = None,
                 provenance: np.ndarray | None = None) -> MeshReflection:
    """Carry the changes a scan shows into a mesh model.

    Parameters
    ----------
    model : trimesh.Trimesh
        The previous version's model (repaired first if it needs it).
    scan : PointCloud or sequence of PointCloud
        The modified object scanned in any pose; several scans are several
        placements (each aligned on its own, then merged: see
        :mod:`core.reflect.placements`), for surface one placement cannot see.
    changes : ChangeResult, optional
        Change detection already run against this model; computed when None.
    seed : int
        For the change detection's random choices.
    tolerance : float, optional
        Passed to change detection (smallest change to report, model units).
    provenance : (f,) float, optional
        Per face of ``model``, the uncertainty of its position
        (:mod:`core.mesh.provenance`, infinite where inferred); None: the model
        is exact. Differences within it are refinements; the result
        carries the values on, bettered by this scan.

    Returns
    -------
    MeshReflection

    Raises
    ------
    InputError
        The model cannot be repaired into a volume.
    RegistrationError
        The scan does not match the model (a different object).
    ReflectionError
        A region's boolean failed or the result is not a closed volume.
    """
    repaired = repair_mesh(model)
    scans = [scan] if isinstance(scan, PointCloud) else list(scan)
    if not scans:
        raise ValueError("reflect_mesh needs at least one scan")
    transform = None
    if len(scans) > 1:
        if changes is not None:
            raise ValueError("changes can only be given for a single scan")
        scan = merge_placements(Geometry(path=None, mesh=repaired.mesh), scans, seed=seed,
                                tolerance=tolerance).cloud
        transform = np.eye(4)
    else:
        scan = scans[0]
    measured = provenance
    if provenance is not None and repaired.mesh is not model:
        measured = provenance_of.transfer(model, provenance, repaired.mesh)
    if changes is None:
        changes = detect_changes(Geometry(path=None, mesh=repaired.mesh), scan,
                                 tolerance=tolerance, seed=seed, transform=transform,
                                 provenance=measured)
    points = np.asarray(changes.aligned_points)
    normals = np.asarray(changes.aligned_normals)
    reg_error = float(changes.noise.get("registration_error", 0.0) or 0.0)
    # Changes first, then refinements on the result: a refinement beside a
    # change of the same kind must not be merged into its delta.
    mesh, actions = _apply_labelled(repaired.mesh, scan, changes, changes.region, changes.regions)
    mesh, refined = _apply_labelled(mesh, scan, changes, changes.refinement, changes.refinements)
    applied = any(a.action != "skipped" for a in (*actions, *refined))
    if not applied:
        flags = provenance_of.updated(model, provenance, model, points, registration_error=reg_error,
                                      normals=normals)
        return MeshReflection(mesh=model, changed=False, regions=tuple(actions),
                              repairs=repaired.steps, checks=mesh_checks(model), changes=changes,
                              refinements=tuple(refined), provenance=flags)
    # Checked (and its provenance kept) as its file will hold it: STL and 3MF are single precision.
    mesh = as_stored(mesh)
    checks = mesh_checks(mesh)
    if not checks.closed_volume:
        raise ReflectionError(f"the updated model is not a closed volume ({checks.problem})")
    region = np.asarray(changes.region)
    done = [points[region == a.id] for a in actions if a.action != "skipped"]
    flags = provenance_of.updated(repaired.mesh, measured, mesh, points, registration_error=reg_error,
                                  normals=normals, changed=done)
    return MeshReflection(mesh=mesh, changed=True, regions=tuple(actions),
                          repairs=repaired.steps, checks=checks, changes=changes,
                          refinements=tuple(refined), provenance=flags)


def _apply_labelled(mesh: trimesh.Trimesh, scan: PointCloud, changes: ChangeResult,
                    labels: np.ndarray | None,
                    regions: Sequence[Region]) -> tuple[trimesh.Trimesh, list[RegionAction]]:
    """:func:`apply_regions` for one labelling of the change detection's points (regions or refinements)."""
    kinds = {int(r.id): str(r.kind) for r in regions}
    if labels is None or not kinds:
        return mesh, []
    areas = {int(r.id): float(r.area) for r in regions}
    lod = changes.level_of_detection
    grow = float(lod) if np.isfinite(lod) and lod > 0 else None
    sensors = scan.sensor_positions()
    if sensors is not None:
        pose = np.asarray(changes.transform, dtype=np.float64)
        sensors = sensors @ pose[:3, :3].T + pose[:3, 3]
    return apply_regions(mesh, np.asarray(changes.aligned_points), changes.aligned_normals,
                         np.asarray(labels), kinds,
                         areas=areas, grow_threshold=grow, sensors=sensors,
                         views=scan.fields.get("view"))
