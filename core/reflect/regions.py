"""Labelled scan regions applied to a watertight mesh: one delta solid per change, one boolean each.

:func:`apply_regions` reads like the method: the scan made ready (normals,
spacing, lines of sight), the model in the forms the booleans take (its
field, a sample of its surface, a manifold3d solid), each region's points
(grown by the unlabelled points that carry it on), the regions grouped
into changes (pieces of one carve make one delta), and per group the
delta (:mod:`core.reflect.footprint`, :mod:`core.reflect.delta`) subtracted
or united. Every step hands the next a frozen dataclass; a region that
cannot be applied is skipped with its reason, never half-applied.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import manifold3d
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from core.errors import NotManifoldError, ReflectionError
from core.mesh.shells import drop_stray_shells, separate_touching
from core.mesh.solid import from_manifold, to_manifold
from core.points.freespace import LinesOfSight
from core.points.normals import estimate_normals
from core.points.sampling import point_spacing, sample_mesh
from core.reflect.delta import apply_delta, delta_solid
from core.reflect.field import ModelField
from core.reflect.footprint import delta_inputs, rim_unseen
from core.reflect.patch import FIELD_NEIGHBOURS, MIN_PATCH_POINTS, grow_region

logger = logging.getLogger(__name__)

#: A region's area must hold this many independent field neighbourhoods
#: (each averages FIELD_NEIGHBOURS points, about that many spacings squared);
#: smaller ones are below what the patch resolves, and are usually noise.
MIN_REGION_NEIGHBOURHOODS = 4.0
#: Unlabelled changed points this many spacings from a region join it.
GROW_RADIUS_SPACINGS = 3.0
#: Vertices of the result that only touch (same position, separate sheets)
#: are drawn apart by this many spacings, far below the scan's noise.
TOUCH_SEPARATION_SPACINGS = 0.002
#: At most this many samples of the old surface for the rim check.
MAX_SURFACE_SAMPLES = 400_000
#: A region whose surrounding ring is unscanned over more than this share
#: gets a warning: the scan may not show all of the change.
RIM_UNSEEN_WARN = 1.0 / 3.0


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
    points = np.asarray(points, dtype=np.float64)
    labels = np.asarray(labels)
    if labels.shape != (len(points),):
        raise ValueError(f"labels must be ({len(points)},), got {labels.shape}")
    scan = _prepare_scan(points, normals, spacing, sensors, views)
    model, solid = _prepare_model(mesh, scan.spacing)
    masks = _region_masks(scan, model.field, labels, kinds, grow_threshold)
    region_area = {i: float((areas or {}).get(i, float("nan"))) for i in masks}
    actions: list[RegionAction] = []
    for group in _groups(scan, masks, kinds, model.field, region_area):
        outcome = _apply_group(group, scan, model, solid)
        solid = outcome.solid
        actions += _actions(group, outcome, masks, region_area)
    actions.sort(key=lambda a: a.id)
    if all(a.action == "skipped" for a in actions):
        return mesh, actions
    return _final_mesh(solid, mesh, scan.spacing), actions


@dataclass(frozen=True)
class _Scan:
    """The scan as the booleans use it: per scan point, in the model's frame."""

    points: np.ndarray  # (n, 3) float64
    normals: np.ndarray  # (n, 3) float64, unit (zero where not finite)
    finite: np.ndarray  # (n,) bool
    spacing: float
    sight: LinesOfSight | None  # None when the scan does not say where the sensor was
    tree: cKDTree  # over the finite points


@dataclass(frozen=True)
class _Model:
    """The old model in the forms the booleans take (its solid changes group by group)."""

    mesh: trimesh.Trimesh
    field: ModelField
    surface: np.ndarray  # (s, 3) samples of its surface, about as dense as the scan
    pieces: int  # solids it is made of: a boolean keeps as many


@dataclass(frozen=True)
class _Group:
    """Regions of one kind that are one tool's work (:func:`_nearby_groups`): one delta."""

    ids: tuple[int, ...]  # sorted; the group's change is reported on the first
    kind: str
    mask: np.ndarray  # (n,) bool, the points of all of them
    area: float  # the sum of their known areas, NaN when none is known

    @property
    def first(self) -> int:
        return self.ids[0]


@dataclass(frozen=True)
class _Outcome:
    """What one group's boolean did."""

    solid: manifold3d.Manifold  # the model after it (the one before when skipped)
    action: str  # "subtracted", "united" or "skipped"
    change: float = 0.0  # volume after minus before
    reason: str = ""  # why it was skipped
    rim_unseen: float = float("nan")


def _prepare_scan(points: np.ndarray, normals: np.ndarray | None, spacing: float | None,
                  sensors: np.ndarray | None, views: np.ndarray | None) -> _Scan:
    """Normals (estimated when None), the spacing (measured when None) and the lines of sight."""
    finite = np.isfinite(points).all(axis=1)
    if normals is None:
        normals = _estimate_normals(points, finite)
    normals = np.asarray(normals, dtype=np.float64)
    spacing = float(spacing) if spacing else point_spacing(points[finite])
    if not spacing > 0:
        raise ReflectionError("scan points have no spacing (all coincide)")
    sight = LinesOfSight.of(points, sensors, views)
    return _Scan(points=points, normals=normals, finite=finite, spacing=spacing, sight=sight,
                 tree=cKDTree(points[finite]))


def _prepare_model(mesh: trimesh.Trimesh, spacing: float) -> tuple[_Model, manifold3d.Manifold]:
    """The model's field and surface sample, and the manifold3d solid the booleans start from."""
    # The old surface, sampled about as densely as the scan.
    surface = sample_mesh(mesh, count=int(min(max(mesh.area / spacing**2, 1000), MAX_SURFACE_SAMPLES)),
                          seed=0).points
    field = ModelField(mesh)
    try:
        solid = to_manifold(mesh)
    except NotManifoldError as exc:
        raise ReflectionError(f"the model is not a closed volume manifold3d takes ({exc.problem})") from exc
    return _Model(mesh=mesh, field=field, surface=surface, pieces=len(solid.decompose())), solid


def _region_masks(scan: _Scan, field: ModelField, labels: np.ndarray, kinds: Mapping[int, str],
                  grow_threshold: float | None) -> dict[int, np.ndarray]:
    """``(n,)`` bool points of each region: its label, grown when ``grow_threshold`` is given."""
    points, finite = scan.points, scan.finite
    depth = np.full(len(points), np.nan)
    if grow_threshold is not None:
        depth[finite] = _local_mean(points[finite], field.signed_distance(points[finite]))
    masks: dict[int, np.ndarray] = {}
    for region_id, kind in sorted(kinds.items()):
        mask = (labels == region_id) & finite
        if grow_threshold is not None and mask.any():
            mask = grow_region(points, depth, labels, region_id, kind, threshold=grow_threshold,
                               radius=GROW_RADIUS_SPACINGS * scan.spacing) & finite
        masks[region_id] = mask
    return masks


def _groups(scan: _Scan, masks: Mapping[int, np.ndarray], kinds: Mapping[int, str], field: ModelField,
            region_area: Mapping[int, float]) -> list[_Group]:
    """The regions as changes: each group's kind, points and area."""
    groups = []
    for ids in _nearby_groups(scan.points, masks, kinds, field):
        known = [region_area[i] for i in ids if np.isfinite(region_area[i])]
        groups.append(_Group(ids=tuple(ids), kind=kinds[ids[0]],
                             mask=np.logical_or.reduce([masks[i] for i in ids]),
                             area=float(sum(known)) if known else float("nan")))
    return groups


def _apply_group(group: _Group, scan: _Scan, model: _Model, solid: manifold3d.Manifold) -> _Outcome:
    """One group's delta built and its boolean run on ``solid``; skipped when it cannot be."""
    count = int(group.mask.sum())
    if count < MIN_PATCH_POINTS:
        return _Outcome(solid, "skipped", reason=f"only {count} scan points")
    min_area = MIN_REGION_NEIGHBOURHOODS * FIELD_NEIGHBOURS * scan.spacing**2
    if np.isfinite(group.area) and group.area < min_area:
        return _Outcome(solid, "skipped",
                        reason=f"area {group.area:.3g} is below the patch resolution ({min_area:.3g})")
    spec, patch, region_patch = delta_inputs(group.kind, group.mask, scan.points, scan.normals, scan.finite,
                                             model.field, scan.spacing)
    unseen = rim_unseen(spec, model.surface, scan.tree)
    if unseen > RIM_UNSEEN_WARN:
        logger.warning("region %d: %.0f %% of the surface round it was not scanned; the change may "
                       "go on where the scanner did not look (scan it again in another placement)",
                       group.first, 100.0 * unseen)
    delta = delta_solid(spec, patch, model.field, region_patch, scan.sight)
    before = solid.volume()
    updated = apply_delta(solid, delta, group.kind)
    if updated.status().name != "NoError":
        raise ReflectionError(f"boolean for region {group.first} failed ({updated.status().name})")
    updated = _keep_pieces(updated, model.pieces)
    change = updated.volume() - before
    if delta.is_empty() or abs(change) <= 0.0:
        return _Outcome(solid, "skipped", reason="delta solid does not reach the model", rim_unseen=unseen)
    verb = "subtracted" if group.kind == "removed" else "united"
    logger.info("regions %s (%s): %s, volume change %.4g", list(group.ids), group.kind, verb, change)
    return _Outcome(updated, verb, float(change), rim_unseen=unseen)


def _actions(group: _Group, outcome: _Outcome, masks: Mapping[int, np.ndarray],
             region_area: Mapping[int, float]) -> list[RegionAction]:
    """One action per region of the group; the group's change is reported on its first region."""
    actions = []
    for i in group.ids:
        why = outcome.reason or ("" if i == group.first else f"one delta with region {group.first}")
        actions.append(RegionAction(i, group.kind, int(masks[i].sum()), region_area[i],
                                    outcome.change if i == group.first else 0.0, outcome.action, why,
                                    outcome.rim_unseen))
    return actions


def _final_mesh(solid: manifold3d.Manifold, like: trimesh.Trimesh, spacing: float) -> trimesh.Trimesh:
    """The updated solid as a mesh: the model's shell count, touching sheets drawn apart."""
    # As many shells as the model had: no bubbles inside the material, no specks.
    updated, _ = drop_stray_shells(from_manifold(solid), like=like)
    # Own, writable copies: manifold3d hands out read-only arrays, which
    # manifold3d itself then refuses to take back as an operand.
    vertices = separate_touching(np.array(updated.vertices), np.array(updated.faces),
                                 TOUCH_SEPARATION_SPACINGS * spacing)
    return trimesh.Trimesh(vertices, np.array(updated.faces), process=False)


def _nearby_groups(points: np.ndarray, masks: Mapping[int, np.ndarray], kinds: Mapping[int, str],
                   model: ModelField) -> list[list[int]]:
    """Region ids grouped so that pieces of one change make one delta.

    Change detection splits a carve wherever part of it was not scanned
    (the far side of a dimple, a shadowed floor). Regions of the same kind
    closer than twice the deeper one's depth are one tool's work: their
    delta is built from all their points, so the unscanned gap between
    them is enclosed (:func:`core.reflect.field.unseen_inside`) and filled.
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
            gap, _ = trees[a].query(trees[b].data, k=1, distance_upper_bound=max(reach[a], reach[b]),
                                    workers=-1)
            if np.isfinite(gap).any():
                parent[root(b)] = root(a)
    groups: dict[int, list[int]] = {}
    for i in ids:
        groups.setdefault(root(i), []).append(i)
    return sorted(groups.values())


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
    _, index = cKDTree(points).query(points, k=int(min(k, len(points))), workers=-1)
    return values[index.reshape(len(points), -1)].mean(axis=1)


def _estimate_normals(points: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """``(n, 3)`` unit normals of the finite points (zero for the others)."""
    normals = np.zeros_like(points)
    normals[finite] = estimate_normals(points[finite])
    return normals
