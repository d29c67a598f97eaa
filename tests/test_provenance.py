"""Provenance: what a model measured and what it inferred, and refinement told from change.

The headline case of issue 15: the station with no ``[model] path``
reconstructs version 1 from the first scan, whose face on the turntable
Poisson only guessed. The next scan, the part carved and laid upside
down, sees that face: the difference there is a *refinement* (carried
into the model, reported apart), the carve is the one region, and the
scan after that, of the untouched part in yet another pose, finds no
region at all. The part's size, its bore and boss, the carve and the
poses come from a seed drawn fresh on each run (printed on failure).
"""

from __future__ import annotations

import json
from pathlib import Path

import manifold3d as mf
import numpy as np
import pytest
import trimesh
from conftest import run_seed
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from core.io.files import read_mesh
from core.mesh import provenance
from simulators.physics import SensorGeometry, simulate_scan
from simulators.workpiece import Workpiece
from station.history import History
from station.pipeline import CapturedScan, Pipeline

#: Detected volume within this share of the truth (the issue's daemon-loop bar).
VOLUME_TOLERANCE = 0.20
SEED = run_seed()  # fresh each run, the same in every xdist worker (collection must agree)


def bored_block(rng: np.random.Generator) -> Workpiece:
    """A block with a through bore, a corner notch and a boss on top, sizes drawn from ``rng`` (mm)."""
    sx, sy, sz = rng.uniform(28, 42), rng.uniform(20, 32), rng.uniform(12, 20)
    box = mf.Manifold.cube((sx, sy, sz), center=True)
    bore = mf.Manifold.cylinder(2 * sz, rng.uniform(2.5, 4.0), quality=64).translate(
        (sx * rng.uniform(0.15, 0.3), sy * rng.uniform(-0.15, 0.15), -sz))
    boss = mf.Manifold.cylinder(rng.uniform(3, 5), rng.uniform(3, 4.5), quality=64).translate(
        (-sx * rng.uniform(0.2, 0.3), sy * rng.uniform(-0.15, 0.15), sz / 2))
    # A corner notch, so that no turn of the block looks like another.
    notch = mf.Manifold.cube((0.25 * sx, 0.3 * sy, 2 * sz)).translate((0.25 * sx, 0.2 * sy, -sz))
    mesh = (box - bore - notch + boss).to_mesh()
    return Workpiece.from_mesh(trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3],
                                               np.asarray(mesh.tri_verts)))


def face_down(mesh: trimesh.Trimesh, down: np.ndarray, turn_deg: float) -> np.ndarray:
    """Model -> turntable pose resting on the face whose outward normal is ``down``."""
    rotation = Rotation.from_euler("z", turn_deg, degrees=True) * \
        Rotation.align_vectors([[0.0, 0.0, -1.0]], [down])[0]
    pose = np.eye(4)
    pose[:3, :3] = rotation.as_matrix()
    placed = np.asarray(mesh.vertices) @ pose[:3, :3].T
    lo, hi = placed.min(axis=0), placed.max(axis=0)
    pose[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    return pose


def captured(part: Workpiece, pose: np.ndarray, seed: int) -> CapturedScan:
    placed = part.mesh.copy().apply_transform(pose)
    sensor = SensorGeometry.fitting(placed, width_px=200, height_px=150)
    cloud, _ = simulate_scan(part.mesh, pose=pose, views=8, seed=seed, sensor=sensor)
    return CapturedScan(cloud=cloud, identity={"driver": "simulator"}, units="mm", trigger="test")


def _block_scanned_face_down() -> tuple[Workpiece, trimesh.Trimesh, np.ndarray]:
    """A bored block scanned standing on its base; its model subdivided, and the provenance of that."""
    rng = np.random.default_rng(SEED)
    part = bored_block(rng)
    pose = face_down(part.mesh, np.array([0.0, 0.0, -1.0]), rng.uniform(0, 360))
    scan = captured(part, pose, SEED).cloud.transformed(np.linalg.inv(pose))
    dense = part.mesh.subdivide_to_size(1.0)
    values = provenance.measured_faces(dense, scan.points)
    return part, dense, values


def test_faces_a_scan_lies_on_are_measured_and_the_rest_inferred() -> None:
    part, dense, values = _block_scanned_face_down()
    centres, normals = dense.triangles_center, dense.face_normals
    bottom = (normals[:, 2] < -0.99) & (centres[:, 2] < part.mesh.bounds[0, 2] + 1e-6)
    # The block's top face (below the boss's top): in view, but for what the
    # boss shades from the laser and the bore's rim.
    lo, hi = part.mesh.bounds
    top = (normals[:, 2] > 0.99) & (centres[:, 2] > lo[2] + 1.0) & (centres[:, 2] < hi[2] - 1.0)
    # (A stray noisy point at the rim may vouch for a sliver of it.)
    assert np.isinf(values[bottom]).mean() > 0.99, f"seed {SEED}: the face on the table is inferred"
    area = dense.area_faces
    share = area[top & np.isfinite(values)].sum() / area[top].sum()
    assert share > 0.75, f"seed {SEED}: {share:.2f} of the top face is measured"
    # The uncertainty is a level of detection: a fraction of the noise sigma.
    assert 0.0 < np.median(values[top]) < 0.2
    # Carried over to a copy with its faces split, the values stay where they were.
    carried = provenance.transfer(dense, values, dense.subdivide())
    split = dense.subdivide()
    split_bottom = (split.face_normals[:, 2] < -0.99) & (split.triangles_center[:, 2] < lo[2] + 1e-6)
    assert np.isinf(carried[split_bottom]).mean() > 0.99


def test_measured_surface_keeps_the_measured_faces_alone() -> None:
    _, dense, values = _block_scanned_face_down()
    measured = provenance.measured_surface(dense, values)
    assert measured is not None
    # Its area is exactly the measured faces' (same coordinates: a pose on it is a pose on the model).
    assert np.isclose(measured.area, dense.area_faces[np.isfinite(values)].sum())
    assert measured.bounds[0, 2] > dense.bounds[0, 2] - 1e-9
    # Measured everywhere (a CAD model), or too little measured to hold a pose: the whole model.
    assert provenance.measured_surface(dense, np.zeros(len(dense.faces))) is None
    assert provenance.measured_surface(dense, None) is None
    few = np.full(len(dense.faces), np.inf)
    few[: len(few) // 10] = 0.05
    assert provenance.measured_surface(dense, few) is None


def test_a_point_inside_is_judged_by_the_face_its_line_of_sight_leaves_through() -> None:
    """A point inside the old model contradicts the face between it and the sensor, not the closest."""
    rng = np.random.default_rng(SEED)
    size = rng.uniform(8.0, 20.0, 3)
    box = trimesh.creation.box(extents=size).subdivide().subdivide()
    box.apply_translation(size / 2)  # [0, size]
    # The top inferred (a reconstruction's guess), the rest measured.
    values = np.where(box.face_normals[:, 2] > 0.99, np.inf, 0.05)
    wall = rng.uniform(0.2, min(0.2 * size[0], size[2] / 6.0))  # closest to the measured side x = 0
    point = np.array([[wall, size[1] / 2, size[2] - 2.0 * wall - 1.0]])
    inside = np.array([-1.0])
    up = np.array([0.0, 0.0, 100.0])
    above = point + up
    beside = point - np.array([100.0, 0.0, 0.0])
    assert provenance.uncertainty_at(box, values, point)[0] == 0.05
    assert np.isinf(provenance.uncertainty_seen(box, values, point, inside, above))[0]
    assert provenance.uncertainty_seen(box, values, point, inside, beside)[0] == 0.05
    # In front of the old surface, or seen from nowhere known: the closest face.
    outside = point - np.array([wall + 1.0, 0.0, 0.0])
    assert provenance.uncertainty_seen(box, values, outside, -inside, outside + up)[0] == 0.05
    assert provenance.uncertainty_seen(box, values, point, inside, None)[0] == 0.05
    assert provenance.uncertainty_seen(box, values, point, inside, np.full((1, 3), np.nan))[0] == 0.05


def test_unseen_surface_beside_a_change_is_no_longer_known() -> None:
    """A change may go on where the scan did not look: old surface near it that this scan missed turns inferred."""
    rng = np.random.default_rng(SEED)
    size = rng.uniform(20.0, 40.0, 3)
    box = trimesh.creation.box(extents=size).subdivide_to_size(1.0)
    box.apply_translation(size / 2)
    old = np.full(len(box.faces), 0.05)
    top = size[2]
    # The new scan saw the top face for x < half; a change region on it, ending at the edge of what was seen.
    half = size[0] / 2
    grid = np.stack(np.meshgrid(np.arange(0.25, half, 0.5), np.arange(0.25, size[1], 0.5)), -1).reshape(-1, 2)
    seen = np.column_stack([grid, top + rng.normal(0.0, 0.05, len(grid))])  # a scan's noise
    length = rng.uniform(3.0, 0.8 * half)
    region = seen[(seen[:, 0] > half - length) & (np.abs(seen[:, 1] - size[1] / 2) < 1.5)]
    normals = np.tile([0.0, 0.0, 1.0], (len(seen), 1))
    values = provenance.updated(box, old, box, seen, normals=normals, changed=[region])
    unchanged = provenance.updated(box, old, box, seen, normals=normals)
    centres, up = box.triangles_center, box.face_normals[:, 2] > 0.99
    reach = provenance.stale_reach(region)
    gap, _ = cKDTree(region).query(centres)
    beyond = up & (centres[:, 0] > half + 1.0)
    # Unseen old surface near the change: inferred; far from it, and all the scan saw: as without the change.
    assert np.isinf(values[beyond & (gap < 0.8 * reach)]).all()
    stale = values != unchanged
    assert stale.any() and (gap[stale] < reach + 1.0).all() and (unchanged[stale] == 0.05).all()
    far = beyond & (gap > 1.2 * reach)
    assert far.any() and (values[far] == 0.05).all()
    assert (values[up & (centres[:, 0] < half - 1.0)] == unchanged[up & (centres[:, 0] < half - 1.0)]).all()


@pytest.mark.parametrize("seed", [SEED])
def test_reconstructed_model_refined_where_first_seen_and_the_carve_a_change(tmp_path: Path,
                                                                                 seed: int) -> None:
    rng = np.random.default_rng(seed)
    part = bored_block(rng)
    # A ball carve into a side wall (seen in every pose below), clear of the bore.
    lo, hi = part.mesh.bounds
    height = part.mesh.bounds[1, 2] - part.mesh.bounds[0, 2]
    centre = np.array([rng.uniform(-0.1, 0.1) * (hi[0] - lo[0]), lo[1] - 3.0,
                       rng.uniform(-0.1, 0.1) * height])
    carved = part.carve_sphere(centre, 4.6)
    truth = part.volume - carved.volume
    z_down, z_up, x_down = (np.array(v, dtype=float) for v in ([0, 0, -1], [0, 0, 1], [-1, 0, 0]))
    with History(f"sqlite:///{tmp_path / 'h.sqlite3'}", tmp_path / "data") as history:
        pipeline = Pipeline(history, seed=0)

        def cycle(workpiece: Workpiece, down: np.ndarray, step: int):
            pose = face_down(workpiece.mesh, down, rng.uniform(0, 360))
            new = pipeline.process(captured(workpiece, pose, seed + step), tmp_path / f"w{step}",
                                   lambda _: None)
            return new, history.commit(new)

        _, v1 = cycle(part, z_down, 1)
        values = np.load(v1.file("provenance"))
        assert len(values) == len(read_mesh(v1.file("model")).faces)
        assert np.isinf(values).any() and np.isfinite(values).any()

        # Carved, then laid upside down: the face Poisson closed is seen now.
        # (The block is centred at z = 0, so the carve is on the wall's middle.)
        new, v2 = cycle(carved, z_up, 2)
        where = f"seed {seed}: regions {new.regions}, refinements {new.summary['refinements']}"
        assert [r["kind"] for r in new.regions] == ["removed"], where
        assert abs(new.regions[0]["volume"] - truth) <= VOLUME_TOLERANCE * truth, where
        assert new.summary["refinements"], where
        assert all(r["action"] in ("united", "subtracted", "skipped") for r in new.summary["refinements"])
        changes = json.loads(v2.file("changes").read_text())
        assert changes["refinements"] and len(changes["regions"]) == 1
        assert "provenance" in v2.files

        # The untouched part in a third pose: nothing changed.
        new, _ = cycle(carved, x_down, 3)
        assert new.regions == [], f"seed {seed}: {new.regions}"


@pytest.mark.parametrize("seed", [SEED])
def test_two_placements_of_the_untouched_part_against_a_reconstruction(tmp_path: Path, seed: int) -> None:
    """[station] placements = 2 with no model: both scans register on the measured faces; nothing changed."""
    rng = np.random.default_rng(seed)
    part = bored_block(rng)
    z_down, z_up, x_down = (np.array(v, dtype=float) for v in ([0, 0, -1], [0, 0, 1], [-1, 0, 0]))
    with History(f"sqlite:///{tmp_path / 'h.sqlite3'}", tmp_path / "data") as history:
        pipeline = Pipeline(history, seed=0)
        first = captured(part, face_down(part.mesh, z_down, rng.uniform(0, 360)), seed + 1)
        history.commit(pipeline.process(first, tmp_path / "w1", lambda _: None))
        scans = [captured(part, face_down(part.mesh, down, rng.uniform(0, 360)), seed + k)
                 for k, down in ((2, z_up), (3, x_down))]
        new = pipeline.process(scans, tmp_path / "w2", lambda _: None)
        assert new.regions == [], f"seed {seed}: {new.regions}"
        version = history.commit(new)
        assert "scan_2" in version.files
