"""Change detection benchmark (issue 4): IoU, sign and false regions on simulated turntable scans.

Objects: an organic blob, the repaired chess knight, a mechanical bracket
with holes and sharp edges. For each, a ball-end carve (removed) and a
blob of filler (added) at random spots the old scan saw, plus the
unchanged object, at 0.1 mm and at 0.5 mm noise; each new version is
scanned in a random pose with the shared scanner model
(:func:`simulators.physics.simulate_scan`), and
compared both to the old scan (scan-to-scan) and to the old model
(model-to-scan), aligned by the registration core (no ground truth pose).

Ground truth, from the noise-free geometry: a scan point is truly changed
when its noise-free position (the closest point of the new model) lies
farther than the reported level of detection from the old model; its true
sign is the side of the old surface it lies on. Against a reference scan,
the score is taken over the *scored* scan points only: those whose true
old surface (the old model's closest point to the clean position) has a
reference-scan point within the reference's 12-neighbour radius. The same
rule leaves points out of the truth and out of the detections, so a
coverage gap counts neither as a miss nor as a false positive; detections
outside the scored set are counted in their own column (``det unseen``)
so that a method labelling what its reference never saw still shows.

Run ``.venv/bin/python -m bench.changes [--quick]``; writes the
``changes`` section of ``bench/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.results import machine, table, write_section
from core.changes import NEIGHBOURHOOD_POINTS, ChangeResult, detect_changes
from core.errors import RegistrationError
from core.mesh_distance import MeshDistance
from core.noise import neighbourhood_radius
from core.sampling import sample_mesh
from core.types import Geometry, PointCloud
from simulators.physics import random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece

logger = logging.getLogger("bench.changes")
DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def blob() -> Workpiece:
    """A smooth organic shape: an icosphere with low-frequency bumps, about 46 x 40 x 52 mm."""
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=20.0)
    v = np.asarray(mesh.vertices)
    # Bumps in all three coordinates, so no rotation maps the shape onto itself.
    bump = (1.0 + 0.15 * np.sin(3.0 * v[:, 0] / 20.0) * np.cos(2.0 * v[:, 1] / 20.0)
            + 0.08 * np.sin(2.5 * v[:, 2] / 20.0 + 0.7))
    mesh.vertices = v * bump[:, None] * np.array([1.0, 1.0, 1.3])
    return Workpiece.from_mesh(mesh)


def bracket() -> Workpiece:
    """A mechanical part: an L bracket with two through holes, a slot and sharp edges (mm)."""
    import manifold3d as mf

    base = mf.Manifold.cube((50.0, 30.0, 8.0))
    wall = mf.Manifold.cube((8.0, 30.0, 30.0))
    part = base + wall
    for x in (20.0, 38.0):
        part = part - mf.Manifold.cylinder(12.0, 4.0, 4.0, 64).translate((x, 15.0, -2.0))
    part = part - mf.Manifold.cube((12.0, 6.0, 12.0)).translate((-2.0, 12.0, 16.0))
    mesh = part.to_mesh()
    return Workpiece.from_mesh(trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3],
                                               np.asarray(mesh.tri_verts)))


def knight() -> Workpiece:
    return Workpiece.from_file(DATA / "knight.stl")


OBJECTS = {"blob": blob, "knight": knight, "bracket": bracket}


@dataclass
class Case:
    obj: str
    change: str
    profile: str
    reference: str
    alignment: str
    depth_mm: float
    scan_points: int
    reference_points: int
    iou: float
    sign: float
    regions: int
    truth_points: int
    unseen_points: int
    detected_unseen: int
    rot_err_deg: float
    lod: float
    volume_err_pct: float
    seconds: float


def spot(old: Workpiece, old_scan: PointCloud, old_pose: np.ndarray, rng: np.random.Generator):
    """A random surface point of the old model that the old scan saw, and its outward normal."""
    sample = sample_mesh(old.mesh, count=4000, seed=int(rng.integers(1 << 30)))
    seen_model = (old_scan.points - old_pose[:3, 3]) @ old_pose[:3, :3]
    d, _ = cKDTree(seen_model).query(sample.points)
    ok = np.flatnonzero(d < 0.5)
    pick = int(rng.choice(ok))
    return sample.points[pick], sample.normals[pick]


def modify(old: Workpiece, change: str, depth_mm: float, where, normal, radius_mm: float) -> Workpiece:
    """A ball of ``radius_mm`` carved (removed) or filled on (added) ``depth_mm`` deep at ``where``."""
    radius = radius_mm
    if change == "removed":
        return old.carve_sphere(where + normal * (radius - depth_mm), radius)
    if change == "added":
        return old.add_sphere(where - normal * (radius - depth_mm), radius)
    return old


def visible_pose(mesh: trimesh.Trimesh, where, normal, rng) -> np.ndarray:
    """A random rest pose in which the changed spot does not face the table."""
    for _ in range(50):
        pose = random_rest_pose(mesh, rng)
        if (pose[:3, :3] @ normal)[2] > -0.2:
            return pose
    return pose


def truth(result: ChangeResult, scan: PointCloud, pose_new: np.ndarray, new: MeshDistance,
          old: MeshDistance, seen: cKDTree | None, seen_radius: float):
    """(truly changed, true sign, scored) of every scan point.

    ``seen`` holds the reference scan's points in the model frame (None for a
    model reference, which covers everything): a point is *scored* when the
    old surface under its clean position has a reference point within
    ``seen_radius``. The others cannot be compared, by design (coverage is
    not change); :func:`score` leaves them out of truth and detection alike.
    """
    import open3d as o3d

    model_pts = scan.points @ np.linalg.inv(pose_new)[:3, :3].T + np.linalg.inv(pose_new)[:3, 3]
    clean = new.scene.compute_closest_points(
        o3d.core.Tensor(model_pts.astype(np.float32)))["points"].numpy().astype(np.float64)
    d_old, _, _ = old.signed(clean)
    unseen = np.zeros(len(scan), dtype=bool)
    if seen is not None:
        foot = old.scene.compute_closest_points(
            o3d.core.Tensor(clean.astype(np.float32)))["points"].numpy().astype(np.float64)
        gap, _ = seen.query(foot, workers=-1)
        unseen = gap > seen_radius
    changed = np.abs(d_old) > result.level_of_detection
    return changed, np.sign(d_old), ~unseen


def score(result: ChangeResult, changed_true: np.ndarray, sign_true: np.ndarray,
          scored: np.ndarray):
    """IoU and sign agreement over the scored points (truth and detection alike)."""
    det = (result.region >= 0) & scored
    changed_true = changed_true & scored
    union = int((det | changed_true).sum())
    iou = float((det & changed_true).sum() / union) if union else float("nan")
    both = det & changed_true
    sign = float(np.mean(np.sign(result.distance[both]) == sign_true[both])) if both.any() else float("nan")
    return iou, sign


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3] @ b[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def run_object(name: str, profile: str, depth_range_mm: tuple[float, float], seed: int,
               changes) -> list[Case]:
    """All cases of one object at one noise profile; depths and ball sizes drawn at random."""
    rng = np.random.default_rng(seed)
    old = OBJECTS[name]()
    old_scan, old_pose = simulate_scan(old.mesh, profile=profile, seed=int(rng.integers(1 << 30)))
    old_query = MeshDistance(old.mesh)
    # The old scan in the model frame, for what the reference saw.
    seen = cKDTree((old_scan.points - old_pose[:3, 3]) @ old_pose[:3, :3])
    seen_radius = neighbourhood_radius(old_scan.points, NEIGHBOURHOOD_POINTS)
    cases = []
    for change in changes:
        where, normal = spot(old, old_scan, old_pose, rng)
        depth = float(rng.uniform(*depth_range_mm)) if change != "unchanged" else 0.0
        new = modify(old, change, depth, where, normal, float(rng.uniform(1.5, 2.5)) * depth)
        true_volume = abs(new.volume - old.volume)
        pose_new = visible_pose(new.mesh, where, normal, rng)
        scan, _ = simulate_scan(new.mesh, pose=pose_new, profile=profile, seed=int(rng.integers(1 << 30)))
        new_query = MeshDistance(new.mesh)
        for ref_kind in ("scan", "model"):
            if ref_kind == "scan":
                reference = Geometry(path=None, cloud=old_scan)
                true_t = old_pose @ np.linalg.inv(pose_new)
            else:
                reference = Geometry(path=None, mesh=old.mesh, meta={"units": "mm"})
                true_t = np.linalg.inv(pose_new)
            alignment = "registered"
            started = time.perf_counter()
            try:
                result = detect_changes(reference, scan, seed=seed)
            except RegistrationError as exc:
                # Reported as such; the change detection itself is then
                # measured with the true pose so its figures are not lost.
                logger.warning("%s %s %s %s: %s", name, change, profile, ref_kind, exc)
                alignment = "registration failed; true pose"
                started = time.perf_counter()
                result = detect_changes(reference, scan, seed=seed, transform=true_t)
            seconds = time.perf_counter() - started
            changed_true, sign_true, scored = truth(
                result, scan, pose_new, new_query, old_query, seen if ref_kind == "scan" else None,
                seen_radius)
            if change == "unchanged":
                changed_true = np.zeros(len(scan), dtype=bool)
            iou, sign = score(result, changed_true, sign_true, scored)
            unseen = changed_true & ~scored
            detected_unseen = int(((result.region >= 0) & ~scored).sum())
            found = sum(r.volume for r in result.regions if r.kind == change)
            volume_err = 100.0 * (found - true_volume) / true_volume if true_volume > 0 else float("nan")
            ref_points = len(reference.cloud) if reference.cloud is not None else 0
            cases.append(Case(name, change, profile, ref_kind, alignment, depth, len(scan), ref_points,
                              iou, sign, len(result.regions), int((changed_true & scored).sum()),
                              int(unseen.sum()), detected_unseen,
                              rotation_error_deg(result.transform, true_t), result.level_of_detection,
                              volume_err, seconds))
            logger.info("%s", cases[-1])
    return cases


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="first object, 0.1 mm noise only")
    parser.add_argument("--objects", nargs="*", default=list(OBJECTS))
    parser.add_argument("--no-write", action="store_true", help="print, do not touch RESULTS.md")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    logging.getLogger("core").setLevel(logging.WARNING)
    objects = args.objects[:1] if args.quick else args.objects
    cases: list[Case] = []
    for i, name in enumerate(objects):
        cases += run_object(name, "nextengine-macro", (1.5, 3.0), seed=10 + i,
                            changes=("removed", "added", "unchanged"))
        if not args.quick:
            cases += run_object(name, "digitizer", (3.5, 5.0), seed=20 + i,
                                changes=("removed", "added", "unchanged"))
    rows = [[c.obj, c.change, c.profile, c.reference, c.alignment, c.depth_mm, c.scan_points,
             c.reference_points or "model", c.truth_points, c.unseen_points, c.detected_unseen, c.iou, c.sign, c.regions, c.rot_err_deg,
             c.lod, c.volume_err_pct, c.seconds] for c in cases]
    timed = [c for c in cases if c.alignment == "registered"]

    def median_s(ref: str) -> float:
        values = [c.seconds for c in timed if c.reference == ref]
        return float(np.median(values)) if values else float("nan")

    md = "\n".join([
        "## Change detection (`bench/changes.py`)",
        "",
        f"Machine: {machine()}.",
        "",
        "Simulated turntable scans (`simulate_scan`, 8 views; `nextengine-macro` = 0.1 mm range noise, "
        "`digitizer` = 0.5 mm with twice the grazing-angle growth, 0.3 % outliers), old and new version "
        "each in a random rest pose, aligned by `core.registration` (no ground-truth pose; when it "
        "refuses the pair the row says so and the detection is measured with the true pose). "
        "Objects: `blob` (organic), `knight` (the shared knight.stl), `bracket` (L bracket with two "
        "through holes, a slot and sharp edges). Changes: ball carved out (removed) or filled on (added) "
        "at a random spot the old scan saw, depth drawn from 1.5-3 mm at 0.1 mm noise and 3.5-5 mm at "
        "0.5 mm, ball radius 1.5-2.5 x depth. "
        "IoU of detected changed scan points against the truth from the noise-free geometry "
        "(|distance of the clean point to the old model| > reported LoD). Against a reference scan "
        "IoU is taken over the *scored* scan points only: those whose true old surface (the old "
        "model's closest point to the clean position) has a reference-scan point within the "
        "reference's 12-neighbour radius. The same rule applies to truth and detections, so a "
        "coverage gap counts neither as a miss nor as a false positive; *unseen* = truly changed "
        "points left out that way, *det unseen* = detected points left out that way (they should "
        "be few: the method must call them no data); true changed = truly changed scored points; "
        "sign = fraction of "
        "true detections with the right sign; regions = regions reported (must be 0 for unchanged); "
        "vol err = summed region volume of the change's kind against the true volume change.",
        "",
        f"Time per pair (`detect_changes`: registration, noise, normals, distances, refinement, regions), "
        f"median over the registered rows: scan-to-scan {median_s('scan'):.1f} s, model-to-scan "
        f"{median_s('model'):.1f} s for scans of the sizes listed (about 110k-180k points each), on a "
        "2-core machine shared with other jobs.",
        "",
        table(["object", "change", "noise", "reference", "alignment", "depth mm", "scan pts", "ref pts",
               "true changed", "unseen", "det unseen", "IoU", "sign", "regions", "rot err °", "LoD mm", "vol err %", "s"], rows),
    ])
    print(md)
    if not args.no_write:
        write_section("changes", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
