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
(``core.changes.detect``, unless given) → one delta per region → booleans →
checks.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from core.errors import NotManifoldError, ReflectionError
from core.mesh import provenance as provenance_of
from core.mesh.checks import MeshChecks
from core.mesh.shells import drop_stray_shells, separate_touching
from core.points.freespace import LinesOfSight
from core.points.sampling import point_spacing, sample_mesh
from core.reflect.delta import MAX_GRID_POINTS, DeltaSpec, ModelField, apply_delta, delta_solid
from core.reflect.patch import (
    FIELD_NEIGHBOURS,
    MIN_PATCH_POINTS,
    SurfacePatch,
    grow_region,
    orient_like_model,
    refit_normals,
)
from core.types import Geometry, PointCloud

logger = logging.getLogger(__name__)

#: Footprint weight is 1 within this many scan spacings of a region's foot points...
FULL_RADIUS_SPACINGS = 2.5
#: ...and falls to 0 over this many more.
BAND_SPACINGS = 3.0
#: The delta may reach this many spacings deeper than the region's deepest point.
REACH_SPACINGS = 4.0
#: A region's area must hold this many independent field neighbourhoods
#: (each averages FIELD_NEIGHBOURS points, about that many spacings squared);
#: smaller ones are below what the patch resolves, and are usually noise.
MIN_REGION_NEIGHBOURHOODS = 4.0
#: Unlabelled changed points this many spacings from a region join it.
GROW_RADIUS_SPACINGS = 3.0
#: A place on the old surface with no scan point this many spacings away
#: is unseen; near a region (within its depth) it takes the scan's shape.
EMPTY_SPACINGS = 3.0
#: Vertices of the result that only touch (same position, separate sheets)
#: are drawn apart by this many spacings, far below the scan's noise.
TOUCH_SEPARATION_SPACINGS = 0.002
#: Grid cell of a delta solid, in scan spacings: overlapping views make
#: scans denser than their noise lets a surface be resolved.
CELL_SPACINGS = 2.0
#: Unchanged scan points within this many spacings of the box are patch rim.
RIM_SPACINGS = 4.0
#: At most this many samples of the old surface for the rim check.
MAX_SURFACE_SAMPLES = 400_000
#: A region whose surrounding ring is unscanned over more than this share
#: gets a warning: the scan may not show all of the change.
RIM_UNSEEN_WARN = 1.0 / 3.0
#: The ring round a region's footprint, in footprint radii (full + band).
RIM_RING_RADII = 1.0
#: Lines of sight count as free space from this many spacings short of
#: their points (range noise, a surface's blur; see :mod:`core.points.freespace`).
SIGHT_MARGIN_SPACINGS = 3.0


@dataclass(frozen=True)
class RegionAction:
    """What was done with one changed region.

    Attributes
    ----------
    id : int
    kind : str
        ``"removed"`` or ``"added"``.
    points : int
        Scan points in the region.
    area : float
        Region area (model units squared), as change detection measured it.
    volume_change : float
        Model volume after minus before this region's boolean (units cubed).
    action : str
        ``"subtracted"``, ``"united"`` or ``"skipped"``.
    reason : str
        Why it was skipped (empty otherwise).
    rim_unseen : float
        Share of the old surface in a ring round the region that no scan
        point covers (NaN when not measured). A large share means the
        change may go on where the scanner did not look: a second
        placement would show it (see :data:`RIM_UNSEEN_WARN`).
    """

    id: int
    kind: str
    points: int
    area: float
    volume_change: float
    action: str
    reason: str = ""
    rim_unseen: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "kind": self.kind, "points": self.points, "area": self.area,
                "volume_change": self.volume_change, "action": self.action, "reason": self.reason,
                "rim_unseen": None if not np.isfinite(self.rim_unseen) else self.rim_unseen}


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
    changes: Any = field(default=None, repr=False)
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
        if self.changes is not None and hasattr(self.changes, "transform"):
            out["transform"] = np.asarray(self.changes.transform).tolist()
            lod = getattr(self.changes, "level_of_detection", None)
            out["level_of_detection"] = None if lod is None else float(lod)
        return out


def reflect_mesh(model: trimesh.Trimesh, scan: PointCloud | Sequence[PointCloud], *, changes: Any = None,
                 seed: int = 0, tolerance: float | None = None,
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
    from core.mesh.checks import mesh_checks
    from core.mesh.repair import repair_mesh

    repaired = repair_mesh(model)
    scans = [scan] if isinstance(scan, PointCloud) else list(scan)
    if not scans:
        raise ValueError("reflect_mesh needs at least one scan")
    transform = None
    if len(scans) > 1:
        if changes is not None:
            raise ValueError("changes can only be given for a single scan")
        from core.reflect.placements import merge_placements

        scan = merge_placements(Geometry(path=None, mesh=repaired.mesh), scans, seed=seed,
                                tolerance=tolerance).cloud
        transform = np.eye(4)
    else:
        scan = scans[0]
    measured = provenance
    if provenance is not None and repaired.mesh is not model:
        measured = provenance_of.transfer(model, provenance, repaired.mesh)
    if changes is None:
        from core.changes.detect import detect_changes

        changes = detect_changes(Geometry(path=None, mesh=repaired.mesh), scan,
                                 tolerance=tolerance, seed=seed, transform=transform,
                                 provenance=measured)
    points = np.asarray(changes.aligned_points)
    reg_error = float(getattr(changes, "noise", {}).get("registration_error", 0.0) or 0.0)
    # Changes first, then refinements on the result: a refinement beside a
    # change of the same kind must not be merged into its delta.
    mesh, actions = _apply_labelled(repaired.mesh, scan, changes, changes.region, changes.regions)
    refinement = getattr(changes, "refinement", None)
    mesh, refined = _apply_labelled(mesh, scan, changes, refinement, getattr(changes, "refinements", ()))
    applied = any(a.action != "skipped" for a in (*actions, *refined))
    if not applied:
        flags = provenance_of.updated(model, provenance, model, points, registration_error=reg_error)
        return MeshReflection(mesh=model, changed=False, regions=tuple(actions),
                              repairs=repaired.steps, checks=mesh_checks(model), changes=changes,
                              refinements=tuple(refined), provenance=flags)
    checks = mesh_checks(mesh)
    if not checks.closed_volume:
        raise ReflectionError(f"the updated model is not a closed volume ({checks.problem})")
    flags = provenance_of.updated(repaired.mesh, measured, mesh, points, registration_error=reg_error)
    return MeshReflection(mesh=mesh, changed=True, regions=tuple(actions),
                          repairs=repaired.steps, checks=checks, changes=changes,
                          refinements=tuple(refined), provenance=flags)


def _apply_labelled(mesh: trimesh.Trimesh, scan: PointCloud, changes: Any, labels: np.ndarray | None,
                    regions: Sequence[Any]) -> tuple[trimesh.Trimesh, list[RegionAction]]:
    """:func:`apply_regions` for one labelling of the change detection's points (regions or refinements)."""
    kinds = {int(r.id): str(r.kind) for r in regions}
    if labels is None or not kinds:
        return mesh, []
    areas = {int(r.id): float(r.area) for r in regions}
    normals = getattr(changes, "aligned_normals", None)
    lod = getattr(changes, "level_of_detection", None)
    grow = float(lod) if lod is not None and np.isfinite(lod) and lod > 0 else None
    sensors = scan.sensor_positions()
    if sensors is not None:
        pose = np.asarray(changes.transform, dtype=np.float64)
        sensors = sensors @ pose[:3, :3].T + pose[:3, 3]
    return apply_regions(mesh, np.asarray(changes.aligned_points), normals, np.asarray(labels), kinds,
                         areas=areas, grow_threshold=grow, sensors=sensors,
                         views=scan.fields.get("view"))


def apply_regions(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray | None,
                  labels: np.ndarray, kinds: Mapping[int, str], *,
                  areas: Mapping[int, float] | None = None, spacing: float | None = None,
                  grow_threshold: float | None = None, sensors: np.ndarray | None = None,
                  views: np.ndarray | None = None) -> tuple[trimesh.Trimesh, list[RegionAction]]:
    """Apply labelled scan regions to a watertight mesh with manifold3d booleans.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Watertight, outward-facing, manifold (as :func:`core.mesh.repair.repair_mesh` returns).
    points : (n, 3) float
        The whole scan, aligned into the model's frame.
    normals : (n, 3) float or None
        Unit normals of the scan points (estimated when None); their global
        sign is fixed per region against the model.
    labels : (n,) int
        Region id of each scan point, -1 for none.
    kinds : mapping of int to str
        ``"removed"`` or ``"added"`` per region id.
    areas : mapping of int to float, optional
        Region areas to report.
    spacing : float, optional
        Scan point spacing; measured when None.
    grow_threshold : float, optional
        When given, each region also takes the unlabelled scan points joined
        to it that lie this far (or more) off the old surface the same way
        (:func:`core.reflect.patch.grow_region`); change detection's level of
        detection is the natural value.
    sensors : (n, 3) float, optional
        Where the sensor saw each point from, in the model's frame: the
        lines of sight then say where there is no material
        (:mod:`core.points.freespace`).
    views : (n,) int, optional
        View of each point (lines from one view are one piece of evidence).

    Returns
    -------
    mesh : trimesh.Trimesh
        The updated model (the input object when every region was skipped).
    actions : list of RegionAction
    """
    from core.mesh.solid import from_manifold, to_manifold

    points = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise ValueError(f"labels must be ({len(points)},), got {labels.shape}")
    finite = np.isfinite(points).all(axis=1)
    if normals is None:
        normals = _estimate_normals(points, finite)
    normals = np.asarray(normals, dtype=np.float64)
    spacing = float(spacing) if spacing else point_spacing(points[finite])
    if not spacing > 0:
        raise ReflectionError("scan points have no spacing (all coincide)")
    sight = LinesOfSight.of(points, sensors, views)
    scanned = cKDTree(points[finite])
    # The old surface, sampled about as densely as the scan.
    surface = sample_mesh(mesh, count=int(min(max(mesh.area / spacing**2, 1000), MAX_SURFACE_SAMPLES)),
                          seed=0).points
    model = ModelField(mesh)
    try:
        solid = to_manifold(mesh)
    except NotManifoldError as exc:
        raise ReflectionError(f"the model is not a closed volume manifold3d takes ({exc.problem})") from exc
    pieces = len(solid.decompose())
    depth = np.full(len(points), np.nan)
    if grow_threshold is not None:
        depth[finite] = _local_mean(points[finite], model.signed_distance(points[finite]))
    actions: list[RegionAction] = []
    masks: dict[int, np.ndarray] = {}
    for region_id, kind in sorted(kinds.items()):
        mask = (labels == region_id) & finite
        if grow_threshold is not None and mask.any():
            mask = grow_region(points, depth, labels, region_id, kind, threshold=grow_threshold,
                               radius=GROW_RADIUS_SPACINGS * spacing) & finite
        masks[region_id] = mask
    region_area = {i: float((areas or {}).get(i, float("nan"))) for i in masks}
    for group in _nearby_groups(points, masks, kinds, model):
        first, kind = group[0], kinds[group[0]]
        mask = np.logical_or.reduce([masks[i] for i in group])
        count = int(mask.sum())
        group_areas = [region_area[i] for i in group if np.isfinite(region_area[i])]
        area = float(sum(group_areas)) if group_areas else float("nan")

        def record(change: float, action: str, reason: str = "", rim_unseen: float = float("nan"),
                   group=group, first=first, kind=kind) -> None:
            # The group's change is reported on its first region.
            for i in group:
                why = reason or ("" if i == first else f"one delta with region {first}")
                actions.append(RegionAction(i, kind, int(masks[i].sum()), region_area[i],
                                            change if i == first else 0.0, action, why, rim_unseen))

        if count < MIN_PATCH_POINTS:
            record(0.0, "skipped", f"only {count} scan points")
            continue
        min_area = MIN_REGION_NEIGHBOURHOODS * FIELD_NEIGHBOURS * spacing**2
        if np.isfinite(area) and area < min_area:
            record(0.0, "skipped", f"area {area:.3g} is below the patch resolution ({min_area:.3g})")
            continue
        spec, patch, region_patch = _region_delta_inputs(kind, mask, points, normals, finite, model,
                                                         spacing)
        rim_unseen = _rim_unseen(spec, surface, scanned)
        if rim_unseen > RIM_UNSEEN_WARN:
            logger.warning("region %d: %.0f %% of the surface round it was not scanned; the change may "
                           "go on where the scanner did not look (scan it again in another placement)",
                           first, 100.0 * rim_unseen)
        delta = delta_solid(spec, patch, model, region_patch, sight)
        before = solid.volume()
        updated = apply_delta(solid, delta, kind)
        if updated.status().name != "NoError":
            raise ReflectionError(f"boolean for region {first} failed ({updated.status().name})")
        updated = _keep_pieces(updated, pieces)
        change = updated.volume() - before
        if delta.is_empty() or abs(change) <= 0.0:
            record(0.0, "skipped", "delta solid does not reach the model", rim_unseen)
            continue
        solid = updated
        verb = "subtracted" if kind == "removed" else "united"
        logger.info("regions %s (%s): %s, volume change %.4g", group, kind, verb, change)
        record(float(change), verb, rim_unseen=rim_unseen)
    actions.sort(key=lambda a: a.id)
    if all(a.action == "skipped" for a in actions):
        return mesh, actions
    # As many shells as the model had: no bubbles inside the material, no specks.
    updated, _ = drop_stray_shells(from_manifold(solid), like=mesh)
    # Own, writable copies: manifold3d hands out read-only arrays, which
    # manifold3d itself then refuses to take back as an operand.
    vertices = separate_touching(np.array(updated.vertices), np.array(updated.faces),
                                 TOUCH_SEPARATION_SPACINGS * spacing)
    return trimesh.Trimesh(vertices, np.array(updated.faces), process=False), actions


def _nearby_groups(points: np.ndarray, masks: Mapping[int, np.ndarray], kinds: Mapping[int, str],
                   model: ModelField) -> list[list[int]]:
    """Region ids grouped so that pieces of one change make one delta.

    Change detection splits a carve wherever part of it was not scanned
    (the far side of a dimple, a shadowed floor). Regions of the same kind
    closer than twice the deeper one's depth are one tool's work: their
    delta is built from all their points, so the unscanned gap between
    them is enclosed (:func:`core.reflect.delta._unseen_inside`) and filled.
    """
    ids = sorted(masks)
    reach: dict[int, float] = {}
    trees: dict[int, cKDTree] = {}
    for i in ids:
        if masks[i].any():
            region = points[masks[i]]
            reach[i] = 2.0 * float(np.abs(model.signed_distance(region)).max())
            trees[i] = cKDTree(region)
    parent = {i: i for i in ids}

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for a_pos, a in enumerate(ids):
        for b in ids[a_pos + 1:]:
            if kinds[a] != kinds[b] or a not in trees or b not in trees:
                continue
            gap, _ = trees[a].query(trees[b].data, k=1, distance_upper_bound=max(reach[a], reach[b]))
            if np.isfinite(gap).any():
                parent[root(b)] = root(a)
    groups: dict[int, list[int]] = {}
    for i in ids:
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values())


def _region_delta_inputs(kind: str, mask: np.ndarray, points: np.ndarray, normals: np.ndarray,
                         finite: np.ndarray, model: ModelField,
                         spacing: float) -> tuple[DeltaSpec, SurfacePatch, SurfacePatch | None]:
    """The grid box, footprint, oriented patch points, and the region's own points as a patch."""
    region_points = points[mask]
    feet, _ = model.closest(region_points)
    depth = float(np.abs(model.signed_distance(region_points)).max())
    full_radius = FULL_RADIUS_SPACINGS * spacing
    band = BAND_SPACINGS * spacing
    both = np.vstack([region_points, feet])
    cell = CELL_SPACINGS * spacing
    margin = full_radius + band + 2.0 * cell
    lower, upper = both.min(axis=0) - margin, both.max(axis=0) + margin
    # Keep the grid bounded: big regions get a coarser cell. The grid has up to
    # (upper - lower) / cell + 4 points an axis (core.reflect.delta pads by a cell below
    # and two above), and a coarser cell widens the margin, so settle it in turns.
    for _ in range(8):
        cells = float(np.prod((upper - lower) / cell + 4.0))
        if cells <= MAX_GRID_POINTS:
            break
        cell *= (cells / (0.9 * MAX_GRID_POINTS)) ** (1.0 / 3.0)
        margin = full_radius + band + 2.0 * cell
        lower, upper = both.min(axis=0) - margin, both.max(axis=0) + margin
    rim = RIM_SPACINGS * spacing
    near = finite & np.all((points >= lower - rim) & (points <= upper + rim), axis=1)
    patch_points = points[near]
    patch_normals = refit_normals(patch_points, normals[near])
    # The rim's points lie on the old surface, so the model says which way is out.
    _, model_normals = model.closest(patch_points)
    unchanged = ~mask[near] & (np.abs(model.signed_distance(patch_points)) < 2.0 * spacing)
    patch_normals = orient_like_model(patch_points, patch_normals, model_normals, unchanged)
    patch = SurfacePatch(points=patch_points, normals=patch_normals, spacing=spacing)
    own = mask[near]
    region_patch = (SurfacePatch(points=patch_points[own], normals=patch_normals[own], spacing=spacing)
                    if own.sum() >= MIN_PATCH_POINTS else None)
    spec = DeltaSpec(kind=kind, region_feet=feet, lower=lower, upper=upper, cell=cell,
                     full_radius=full_radius, band=band, reach=depth + REACH_SPACINGS * spacing,
                     fill_radius=max(2.0 * depth, full_radius + band),
                     empty_radius=EMPTY_SPACINGS * spacing,
                     sight_margin=SIGHT_MARGIN_SPACINGS * spacing)
    return spec, patch, region_patch


def _rim_unseen(spec: DeltaSpec, surface: np.ndarray, scanned: cKDTree) -> float:
    """Share of the old surface just outside a region's footprint with no scan point near.

    Parameters
    ----------
    surface : (s, 3) float
        Samples of the old model's surface.
    scanned : cKDTree
        All scan points.
    """
    reach = spec.full_radius + spec.band
    box = np.all((surface >= spec.lower - reach) & (surface <= spec.upper + reach), axis=1)
    candidates = surface[box]
    if len(candidates) == 0:
        return float("nan")
    gap, _ = cKDTree(spec.region_feet).query(candidates, k=1)
    ring = candidates[(gap > reach) & (gap <= (1.0 + RIM_RING_RADII) * reach)]
    if len(ring) == 0:
        return float("nan")
    near, _ = scanned.query(ring, k=1, distance_upper_bound=spec.empty_radius)
    return float(np.mean(~np.isfinite(near)))


def _keep_pieces(solid: manifold3d.Manifold, count: int) -> manifold3d.Manifold:
    """Drop pieces a boolean created: specks and internal voids.

    A carve does not split a part and a glued part touches it, so a new
    floating speck (where noise made the scan field bulge) or a closed void
    inside the material (which no scanner could have seen) is an artefact.
    The ``count`` largest outward pieces are kept.
    """
    parts = solid.decompose()
    if len(parts) <= count:
        return solid
    parts.sort(key=lambda p: -p.volume())
    kept = [p for p in parts[:count] if p.volume() > 0]
    logger.debug("dropped %d artefact pieces", len(parts) - len(kept))
    return manifold3d.Manifold.batch_boolean(kept, manifold3d.OpType.Add)


def _local_mean(points: np.ndarray, values: np.ndarray, k: int = FIELD_NEIGHBOURS) -> np.ndarray:
    """``(n,)`` mean of ``values`` over each point's ``k`` nearest points.

    Region growing compares depths with the level of detection, which is
    a threshold for averaged distances: single noisy points pass it all
    over an unchanged surface, and would join a region through each other.
    """

    if len(points) == 0:
        return values
    _, index = cKDTree(points).query(points, k=int(min(k, len(points))))
    return values[index.reshape(len(points), -1)].mean(axis=1)


def _estimate_normals(points: np.ndarray, finite: np.ndarray) -> np.ndarray:
    from core.points.normals import estimate_normals

    normals = np.zeros_like(points)
    normals[finite] = estimate_normals(points[finite])
    return normals


def region_summary(actions: Sequence[RegionAction]) -> dict[str, float]:
    """Total volume removed and added over applied regions (units cubed)."""
    removed = sum(-a.volume_change for a in actions if a.action == "subtracted")
    added = sum(a.volume_change for a in actions if a.action == "united")
    return {"removed_volume": float(removed), "added_volume": float(added)}
