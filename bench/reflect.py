"""Benchmark: mesh reflection against the true modified object (issue 5).

Synthetic carve cases on three kinds of object (a smooth organic shape, the
repaired knight, a mechanical block), removed and added material, scanned
on the simulated turntable with the 0.1 mm ``nextengine-macro`` profile in a
new random rest pose (as ``bench/changes.py`` does); then a four-step carving sequence on the knight, each step
reflected into the previous result, the last one additive (a glued-on
handle). Per case: is the result a closed volume, mean and 99th-percentile
surface distance to the truth (both directions, sampled; over the whole
surface, and over the changed part alone, where the whole-surface mean is
diluted by the untouched triangles), and the error of the volume change. Targets: watertight every time, mean <= 0.2 mm, volume
change within 10 %.

Run: ``.venv/bin/python -m bench.reflect [--true-pose] [--quick]``; writes the
``reflect`` section of ``bench/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from bench.results import machine, table, write_section
from core.delta import ModelField
from core.reflect import MeshReflection, reflect_mesh
from core.repair import mesh_checks
from core.sampling import sample_mesh
from core.types import PointCloud
from simulators.physics import SensorGeometry, random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece

logger = logging.getLogger(__name__)

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
MEAN_TARGET_MM = 0.2
VOLUME_TARGET_REL = 0.10
DISTANCE_SAMPLES = 50_000
#: Samples farther than this from the starting model are on changed surface.
CHANGED_MM = 0.05
#: A changed place counts as seen with a scan point this close (3 sigma of the noise).
SEEN_MM = 0.3
#: A rest pose is redrawn while the changed spot's normal points this far
#: down (an operator does not put the modified face on the table).
FACING_TABLE_Z = -0.2
#: A second placement's scan uses the seed plus this.
PLACEMENT_SEED_STEP = 1000

#: A tool: the modified workpiece and the outward normal where it worked.
Tool = Callable[[Workpiece], tuple[Workpiece, np.ndarray]]


@dataclass(frozen=True)
class Outcome:
    case: str
    watertight: bool
    mean_mm: float
    p99_mm: float
    changed_mean_mm: float
    changed_p99_mm: float
    seen: float
    true_change_mm3: float
    measured_change_mm3: float
    regions: int
    seconds: float
    note: str = ""
    #: Genus of the result and of the true object (handles no carve made show as a difference).
    genus: str = ""

    @property
    def volume_error(self) -> float:
        return abs(self.measured_change_mm3 - self.true_change_mm3) / max(abs(self.true_change_mm3), 1e-12)

    @property
    def passed(self) -> bool:
        return (self.watertight and self.mean_mm <= MEAN_TARGET_MM
                and self.volume_error <= VOLUME_TARGET_REL)

    def row(self) -> list[object]:
        return [self.case, "yes" if self.watertight else "NO", self.mean_mm, self.p99_mm,
                self.changed_mean_mm, self.changed_p99_mm, f"{100 * self.seen:.0f} %",
                self.true_change_mm3, self.measured_change_mm3, f"{100 * self.volume_error:.1f} %",
                self.regions, self.genus, self.seconds, "pass" if self.passed else f"FAIL {self.note}".strip()]


# -- objects -------------------------------------------------------------------

def organic() -> Workpiece:
    """A smooth egg with a nose (no rotational symmetry), about 34 x 20 x 16 mm."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    body = Workpiece.from_mesh(trimesh.Trimesh(sphere.vertices * [15.0, 10.0, 8.0], sphere.faces,
                                               process=False))
    return body.add_sphere(np.array([11.0, 5.0, 2.0]), 4.0)


def knight() -> Workpiece:
    """The repaired knight, stood upright (its height is the file's y axis)."""
    piece = Workpiece.from_file(DATA / "knight.stl")
    upright = np.eye(4)
    upright[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    return Workpiece.from_mesh(piece.mesh.copy().apply_transform(upright))


def block() -> Workpiece:
    """A mechanical part: a 40 x 24 x 12 mm block with a boss, sharp edges."""
    base = trimesh.creation.box(extents=[40.0, 24.0, 12.0])
    boss = trimesh.creation.cylinder(radius=5.0, height=8.0, sections=64).apply_translation([12.0, 5.0, 8.0])
    return Workpiece.from_mesh(base).glue(boss)


# -- where a tool can reach: a visible surface point ----------------------------

def surface_point(mesh: trimesh.Trimesh, azimuth_deg: float, height_frac: float,
                  elevation_deg: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """The first surface point a ray from outside hits, and the outward normal there."""
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    target = np.array([centre[0], centre[1], lo[2] + height_frac * (hi[2] - lo[2])])
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = -np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    origin = target - 3.0 * float(np.linalg.norm(hi - lo)) * direction
    # Open3D's ray caster (trimesh's needs the optional rtree package).
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    ray = np.hstack([origin, direction]).astype(np.float32)[None, :]
    hit = scene.cast_rays(o3d.core.Tensor(ray))
    t_hit = float(hit["t_hit"].numpy()[0])
    if not np.isfinite(t_hit):
        raise RuntimeError(f"no surface at azimuth {azimuth_deg}, height {height_frac}")
    face = int(hit["primitive_ids"].numpy()[0])
    return origin + t_hit * direction, mesh.face_normals[face]


def carve(depth_mm: float, radius_mm: float, azimuth: float, height: float,
          elevation: float = 20.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.carve_sphere(point + normal * (radius_mm - depth_mm), radius_mm), normal
    return tool


def blob_on(height_mm: float, radius_mm: float, azimuth: float, height: float,
            elevation: float = 20.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.add_sphere(point + normal * (height_mm - radius_mm), radius_mm), normal
    return tool


def slot(width_mm: float, depth_mm: float, length_mm: float, azimuth: float,
         height: float, elevation: float = 60.0) -> Tool:
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, elevation)
        return piece.saw_cut(point, normal, width_mm=width_mm, depth_mm=depth_mm,
                             length_mm=length_mm), normal
    return tool


def handle(azimuth: float, height: float) -> Tool:
    """A glued-on handle: a 4 x 4 x 12 mm bar standing out of the surface."""
    def tool(piece: Workpiece) -> tuple[Workpiece, np.ndarray]:
        point, normal = surface_point(piece.mesh, azimuth, height, 0.0)
        axis = normal / np.linalg.norm(normal)
        frame = np.column_stack([np.cross([0.0, 0.0, 1.0], axis), [0.0, 0.0, 1.0], axis])
        frame[:, 0] /= np.linalg.norm(frame[:, 0])
        frame[:, 1] = np.cross(axis, frame[:, 0])
        return piece.add_box(point + axis * 4.0, np.array([4.0, 4.0, 12.0]), rotation=frame), axis
    return tool


# -- one reflection -------------------------------------------------------------

def scan(piece: Workpiece, spot_normal: np.ndarray, seed: int, quick: bool) -> tuple[PointCloud, np.ndarray]:
    """Scan ``piece`` in a random rest pose (any rotation) that does not hide the change.

    Returns the cloud (turntable frame) and the pose (model -> turntable).
    """
    rng = np.random.default_rng(seed)
    for _ in range(100):
        pose = random_rest_pose(piece.mesh, rng)
        if (pose[:3, :3] @ spot_normal)[2] > FACING_TABLE_Z:
            break
    placed = piece.mesh.copy().apply_transform(pose)
    size = {"width_px": 240, "height_px": 180} if quick else {}
    sensor = SensorGeometry.fitting(placed, **size)
    cloud, _ = simulate_scan(placed, pose=np.eye(4), views=8, seed=seed, sensor=sensor)
    return cloud, pose


def reflect_case(name: str, model: trimesh.Trimesh, model_volume: float, truth: Workpiece,
                 spot_normal: np.ndarray, seed: int, true_pose: bool,
                 quick: bool, placements: int = 1) -> tuple[Outcome, MeshReflection | None]:
    """Scan ``truth`` (in ``placements`` random rest poses) and reflect it into ``model``."""
    scans = [scan(truth, spot_normal, seed + PLACEMENT_SEED_STEP * k, quick) for k in range(placements)]
    cloud, pose = scans[0]
    started = time.perf_counter()
    changes = None
    if placements > 1:
        try:
            result = reflect_mesh(model, [c for c, _ in scans], seed=seed)
        except Exception as exc:  # a benchmark reports every failure and goes on
            logger.exception("%s failed", name)
            return Outcome(name, False, float("nan"), float("nan"), float("nan"), float("nan"),
                           seen_fraction(scans, truth.mesh, model), truth.volume - model_volume,
                           float("nan"), 0, time.perf_counter() - started,
                           f"{type(exc).__name__}: {exc}"[:80]), None
        return _outcome(name, result, model, model_volume, truth, scans,
                        time.perf_counter() - started), result
    try:
        if true_pose:
            from core.changes import detect_changes
            from core.types import Geometry

            changes = detect_changes(Geometry(path=None, mesh=model), cloud,
                                     transform=np.linalg.inv(pose), seed=seed)
        result = reflect_mesh(model, cloud, changes=changes, seed=seed)
    except Exception as exc:  # a benchmark reports every failure and goes on
        logger.exception("%s failed", name)
        return Outcome(name, False, float("nan"), float("nan"), float("nan"), float("nan"),
                       seen_fraction(scans, truth.mesh, model),
                       truth.volume - model_volume,
                       float("nan"), 0, time.perf_counter() - started,
                       f"{type(exc).__name__}: {exc}"[:80]), None
    return _outcome(name, result, model, model_volume, truth, scans,
                    time.perf_counter() - started), result


def _outcome(name: str, result: MeshReflection, model: trimesh.Trimesh, model_volume: float,
             truth: Workpiece, scans: list[tuple[PointCloud, np.ndarray]], seconds: float) -> Outcome:
    distance, changed = surface_distances(result.mesh, truth.mesh, model)
    checks = result.checks
    closed = bool(checks["watertight"] and checks["winding_consistent"] and checks["manifold"])
    applied = sum(1 for r in result.regions if r.action != "skipped")
    return Outcome(name, closed, float(distance.mean()), float(np.percentile(distance, 99)),
                   float(distance[changed].mean()), float(np.percentile(distance[changed], 99)),
                   seen_fraction(scans, truth.mesh, model),
                   truth.volume - model_volume, float(checks["volume"]) - model_volume,
                   applied, seconds, genus=f"{checks.get('genus')} / {mesh_checks(truth.mesh)['genus']}")


def surface_distances(mesh: trimesh.Trimesh, truth: trimesh.Trimesh,
                      before: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distances both ways, ``(2 * DISTANCE_SAMPLES,)``, and which lie on changed surface.

    A sample is on changed surface when it is more than
    :data:`CHANGED_MM` off ``before`` (the model the case started from):
    on the truth that is the real change, on the result what was reflected.
    """
    a = sample_mesh(mesh, count=DISTANCE_SAMPLES, seed=11).points
    b = sample_mesh(truth, count=DISTANCE_SAMPLES, seed=12).points
    old = ModelField(before)
    both = np.vstack([a, b])
    distance = np.concatenate([np.abs(ModelField(truth).signed_distance(a)),
                               np.abs(ModelField(mesh).signed_distance(b))])
    return distance, np.abs(old.signed_distance(both)) > CHANGED_MM


def seen_fraction(scans: list[tuple[PointCloud, np.ndarray]], truth: trimesh.Trimesh,
                  before: trimesh.Trimesh) -> float:
    """Share of the truly changed surface with a scan point within :data:`SEEN_MM`.

    What the scanner never saw no reflection can know: this says how much
    of a change the scans (clouds with their model -> turntable poses)
    could carry.
    """
    from scipy.spatial import cKDTree

    parts = []
    for cloud, pose in scans:
        inverse = np.linalg.inv(pose)
        parts.append(cloud.points @ inverse[:3, :3].T + inverse[:3, 3])
    points = np.vstack(parts)
    samples = sample_mesh(truth, count=DISTANCE_SAMPLES, seed=13).points
    changed = samples[np.abs(ModelField(before).signed_distance(samples)) > CHANGED_MM]
    if len(changed) == 0:
        return float("nan")
    gap, _ = cKDTree(points).query(changed, k=1)
    return float(np.mean(gap <= SEEN_MM))


def single_cases() -> list[tuple[str, Callable[[], Workpiece], Tool]]:
    return [
        ("organic: ball carved 1.5 mm", organic, carve(1.5, 6.0, 200.0, 0.8, 50.0)),
        ("organic: blob added 2 mm", organic, blob_on(2.0, 3.0, 250.0, 0.6)),
        ("knight: ball carved 1.2 mm", knight, carve(1.2, 4.0, 0.0, 0.45)),
        ("knight: blob added 1.5 mm", knight, blob_on(1.5, 3.0, 180.0, 0.3)),
        ("block: slot 4 x 2 x 14 mm", block, slot(4.0, 2.0, 14.0, 200.0, 0.4)),
        ("block: ball carved 2 mm", block, carve(2.0, 5.0, 250.0, 0.6, 60.0)),
        ("block: blob added 2 mm", block, blob_on(2.0, 4.0, 90.0, 0.3, 0.0)),
    ]


def sequence_steps() -> list[tuple[str, Tool]]:
    return [
        ("knight step 1: carve", carve(1.5, 5.0, 30.0, 0.5)),
        ("knight step 2: carve", carve(1.0, 3.0, 150.0, 0.7)),
        ("knight step 3: carve", carve(1.2, 4.0, 270.0, 0.35)),
        ("knight step 4: glued handle", handle(90.0, 0.3)),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--true-pose", action="store_true",
                        help="give change detection the true pose (measures reflection alone)")
    parser.add_argument("--quick", action="store_true", help="smaller range images")
    parser.add_argument("--no-write", action="store_true", help="print, do not update RESULTS.md")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rows: list[Outcome] = []
    for seed, (name, make, tool) in enumerate(single_cases(), start=1):
        before = make()
        after, normal = tool(before)
        outcome, _ = reflect_case(name, before.mesh, before.volume, after, normal, seed,
                                  args.true_pose, args.quick)
        logger.warning("%s", outcome)
        rows.append(outcome)
    for placements in (1, 2):
        piece = knight()
        model, model_volume = piece.mesh, piece.volume
        for seed, (name, tool) in enumerate(sequence_steps(), start=101):
            piece, normal = tool(piece)
            label = name if placements == 1 else f"{name}, {placements} placements"
            outcome, result = reflect_case(label, model, model_volume, piece, normal, seed,
                                           args.true_pose, args.quick, placements=placements)
            logger.warning("%s", outcome)
            rows.append(outcome)
            if result is None:
                break
            model, model_volume = result.mesh, float(result.checks["volume"])
    headers = ["case", "watertight", "mean mm", "p99 mm", "changed mean mm", "changed p99 mm", "seen", "true ΔV mm³", "reflected ΔV mm³",
               "ΔV error", "regions", "genus (truth)", "s", "target"]
    pose = ("the true pose given to change detection" if args.true_pose
            else "registered by the registration core (no ground truth pose)")
    md = "\n".join([
        "## Mesh reflection (`bench/reflect.py`)",
        "",
        f"Machine: {machine()}",
        "",
        "Simulated turntable scans, `nextengine-macro` noise (0.1 mm), 8 views, each in a new random "
        f"rest pose (any rotation; the changed spot not facing the table), {pose}"
        f"{', small range images' if args.quick else ''}. Distances are unsigned, sampled "
        f"{DISTANCE_SAMPLES} points each way between the reflected model and the true object; "
        f"*changed* = only the samples more than {CHANGED_MM} mm off the case's starting model. "
        f"*seen* = share of the truly changed surface with a scan point within {SEEN_MM} mm "
        "(what the scanner never saw, no reflection can know). "
        "The knight sequence reflects each step into the previous step's result (errors accumulate); "
        "its second run scans every step in two random placements (the second with the seed + "
        f"{PLACEMENT_SEED_STEP}) and reflects both (`reflect_mesh(model, [scan1, scan2])`, "
        "`station reflect MODEL SCAN1 SCAN2`); *seen* is then over both. "
        "Scans carry each point's sensor position (lines of sight: `core.freespace`). "
        "*genus* is the result's against the true object's (extra handles are tunnels no carve made). "
        f"Targets: watertight, mean ≤ {MEAN_TARGET_MM} mm, ΔV within {100 * VOLUME_TARGET_REL:.0f} %.",
        "",
        table(headers, [r.row() for r in rows]),
        "",
        f"Passed {sum(r.passed for r in rows)} of {len(rows)}.",
    ])
    if args.no_write:
        print(md)
    else:
        write_section("reflect", md)
        print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
