"""Mesh reflection: known carves and additions are carried into the model, watertight.

Every case makes the true modified object with the simulated workpiece,
scans it on the simulated turntable (0.1 mm noise, a small range image so
the test stays fast), and checks the reflected model against the truth.
Change detection gets the true pose, so these tests measure reflection,
not registration (test_reflect_cli.py runs the whole chain).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.changes.detect import detect_changes
from core.errors import InputError, RegistrationError
from core.mesh.checks import MeshChecks, mesh_checks
from core.points.sampling import sample_mesh
from core.reflect.field import ModelField
from core.reflect.mesh import reflect_mesh
from core.reflect.patch import SurfacePatch, footprint_weight
from core.reflect.regions import RIM_UNSEEN_WARN, apply_regions
from core.types import Geometry, PointCloud
from simulators.physics import SensorGeometry, simulate_scan
from simulators.workpiece import Workpiece

#: Targets from issue 5, in mm (the workpieces are in mm).
MEAN_DISTANCE_MM = 0.2
VOLUME_CHANGE_REL = 0.10


def blob_mesh() -> trimesh.Trimesh:
    """A smooth organic shape, 30 x 20 x 16 mm."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    vertices = sphere.vertices * [15.0, 10.0, 8.0]
    vertices[:, 2] += 0.6 * np.sin(0.4 * vertices[:, 0])
    return trimesh.Trimesh(vertices, sphere.faces, process=False)


def turntable_pose(mesh: trimesh.Trimesh, angle_deg: float) -> np.ndarray:
    """Stand the mesh on z = 0 as it is (top up), turned about z."""
    a = np.radians(angle_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    pose[2, 3] = -float(mesh.bounds[0, 2])
    return pose


def scan_of(mesh: trimesh.Trimesh, *, angle_deg: float = 30.0, seed: int = 1,
            width_px: int = 200) -> tuple[PointCloud, np.ndarray]:
    """A small simulated turntable scan and its pose (model -> scan)."""
    pose = turntable_pose(mesh, angle_deg)
    placed = mesh.copy().apply_transform(pose)
    sensor = SensorGeometry.fitting(placed, width_px=width_px, height_px=width_px * 3 // 4)
    return simulate_scan(mesh, pose=pose, views=6, seed=seed, sensor=sensor)


def changes_for(model: trimesh.Trimesh, scan: PointCloud, pose: np.ndarray):
    return detect_changes(Geometry(path=None, mesh=model), scan, transform=np.linalg.inv(pose))


def surface_distances(result: trimesh.Trimesh, truth: trimesh.Trimesh, count: int = 20000) -> np.ndarray:
    """Unsigned distances both ways between two surfaces, sampled: ``(2 * count,)``."""
    a = sample_mesh(result, count=count, seed=5).points
    b = sample_mesh(truth, count=count, seed=6).points
    return np.concatenate([np.abs(ModelField(truth).signed_distance(a)),
                           np.abs(ModelField(result).signed_distance(b))])


def assert_closed_volume(mesh: trimesh.Trimesh) -> MeshChecks:
    checks = mesh_checks(mesh)
    assert checks.closed_volume, checks
    return checks


@pytest.fixture(scope="module")
def blob() -> Workpiece:
    return Workpiece.from_mesh(blob_mesh())


@pytest.fixture(scope="module")
def carved(blob: Workpiece):
    """The blob with a ball-end burr pressed 1.5 mm into its top."""
    top = blob.mesh.vertices[np.argmax(blob.mesh.vertices[:, 2])]
    after = blob.carve_sphere(top + np.array([0.0, 0.0, 4.5]), 6.0)
    scan, pose = scan_of(after.mesh)
    changes = changes_for(blob.mesh, scan, pose)
    return after, scan, changes, reflect_mesh(blob.mesh, scan, changes=changes)


def test_carve_is_removed_watertight_and_close_to_truth(blob: Workpiece, carved) -> None:
    after, _, _, result = carved
    assert result.changed
    # A dimple adds no handle: no tunnel the carve did not make.
    assert assert_closed_volume(result.mesh).genus == 0
    applied = [r for r in result.regions if r.action != "skipped"]
    assert [r.kind for r in applied] == ["removed"]
    true_change = after.volume - blob.volume
    assert true_change < 0
    measured = result.checks.volume - blob.volume
    assert abs(measured - true_change) <= VOLUME_CHANGE_REL * abs(true_change)
    assert abs(sum(r.volume_change for r in applied) - measured) < 1e-6 * blob.volume
    distance = surface_distances(result.mesh, after.mesh)
    assert distance.mean() <= MEAN_DISTANCE_MM
    # Where the scanner saw the carve the new surface follows it closely.
    assert np.percentile(distance, 99) <= 4 * MEAN_DISTANCE_MM


def test_unchanged_areas_keep_the_models_own_triangles(blob: Workpiece, carved) -> None:
    _, _, changes, result = carved
    region_points = changes.aligned_points[changes.region >= 0]
    centre = region_points.mean(axis=0)
    reach = np.linalg.norm(region_points - centre, axis=1).max()
    old = blob.mesh
    far = np.linalg.norm(old.triangles_center - centre, axis=1) > reach + 3.0
    # Compare triangles as sets of rounded vertex coordinates, corner order free.
    def keys(mesh: trimesh.Trimesh, faces: np.ndarray) -> set:
        tri = np.round(mesh.vertices[mesh.faces[faces]], 9)
        return {tuple(sorted(map(tuple, t))) for t in tri}

    kept = keys(old, np.flatnonzero(far))
    new = keys(result.mesh, np.arange(len(result.mesh.faces)))
    assert kept <= new


def test_added_material_is_united(blob: Workpiece) -> None:
    top = blob.mesh.vertices[np.argmax(blob.mesh.vertices[:, 2])]
    after = blob.add_sphere(top + np.array([4.0, 0.0, 1.0]), 3.0)
    scan, pose = scan_of(after.mesh, angle_deg=75.0, seed=2)
    result = reflect_mesh(blob.mesh, scan, changes=changes_for(blob.mesh, scan, pose))
    assert assert_closed_volume(result.mesh).genus == 0
    assert "added" in [r.kind for r in result.regions if r.action == "united"]
    true_change = after.volume - blob.volume
    measured = result.checks.volume - blob.volume
    assert abs(measured - true_change) <= VOLUME_CHANGE_REL * true_change
    assert surface_distances(result.mesh, after.mesh).mean() <= MEAN_DISTANCE_MM


def test_unchanged_scan_returns_the_model_itself(blob: Workpiece) -> None:
    scan, pose = scan_of(blob.mesh, angle_deg=10.0, seed=3)
    model = blob.mesh
    result = reflect_mesh(model, scan, changes=changes_for(model, scan, pose))
    assert not result.changed
    assert result.mesh is model
    assert all(r.action == "skipped" for r in result.regions)


def test_saw_cut_in_a_box_keeps_sharp_edges_with_ground_truth_labels() -> None:
    """A mechanical part: a 2 mm slot sawn into a block, labels from the truth."""
    block = Workpiece.from_mesh(trimesh.creation.box(extents=[30.0, 20.0, 10.0]))
    after = block.saw_cut(np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 1.0]),
                          width_mm=4.0, depth_mm=2.0, length_mm=12.0)
    sample = sample_mesh(after.mesh, count=60000, seed=4)
    rng = np.random.default_rng(4)
    points = sample.points + rng.normal(0.0, 0.1, (len(sample.points), 1)) * sample.normals
    depth = ModelField(block.mesh).signed_distance(points)
    labels = np.where(depth > 0.5, 0, -1)  # more than 0.5 mm inside the old block
    mesh, actions = apply_regions(block.mesh, points, sample.normals, labels, {0: "removed"})
    assert actions[0].action == "subtracted"
    assert_closed_volume(mesh)
    true_change = after.volume - block.volume  # -96 mm^3
    assert abs(actions[0].volume_change - true_change) <= VOLUME_CHANGE_REL * abs(true_change)
    assert surface_distances(mesh, after.mesh).mean() <= MEAN_DISTANCE_MM
    # The block's own corners and the untouched faces are still there exactly.
    assert {tuple(v) for v in block.mesh.vertices} <= {tuple(v) for v in mesh.vertices}


def _slot_scan(drop) -> tuple[Workpiece, Workpiece, np.ndarray, np.ndarray, np.ndarray]:
    """A 4 x 2 x 12 mm slot (y from -2 to 2, floor at z = 3) sampled with 0.1 mm noise, minus ``drop``."""
    block = Workpiece.from_mesh(trimesh.creation.box(extents=[30.0, 20.0, 10.0]))
    after = block.saw_cut(np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 1.0]),
                          width_mm=4.0, depth_mm=2.0, length_mm=12.0)
    sample = sample_mesh(after.mesh, count=60000, seed=4)
    keep = ~drop(sample.points)
    rng = np.random.default_rng(4)
    points = (sample.points + rng.normal(0.0, 0.1, (len(sample.points), 1)) * sample.normals)[keep]
    depth = ModelField(block.mesh).signed_distance(points)
    return block, after, points, sample.normals[keep], np.where(depth > 0.5, 0, -1)


def _shadowed_wall(p: np.ndarray) -> np.ndarray:
    """The wall at y = -2 and the 1 mm of floor beside it, as a wall's shadow hides them."""
    return (np.abs(p[:, 0]) < 6.0) & (p[:, 1] < -1.0) & (p[:, 1] > -2.05) & (p[:, 2] < 4.95)


def test_a_slot_wall_no_view_saw_is_still_carved() -> None:
    """The unscanned strip between the slot's floor and the scanned top face is gone material."""
    block, after, points, normals, labels = _slot_scan(_shadowed_wall)
    mesh, actions = apply_regions(block.mesh, points, normals, labels, {0: "removed"})
    assert actions[0].action == "subtracted"
    # The shadowed strip lies inside the region's footprint: the ring round it was scanned.
    assert actions[0].rim_unseen < 0.1
    assert assert_closed_volume(mesh).genus == 0  # a slot is no tunnel
    true_change = after.volume - block.volume  # -96 mm^3
    assert abs(actions[0].volume_change - true_change) <= VOLUME_CHANGE_REL * abs(true_change)
    assert surface_distances(mesh, after.mesh).mean() <= MEAN_DISTANCE_MM


def test_an_unscanned_strip_opening_onto_unscanned_surface_is_left_alone() -> None:
    """Same shadow, but the top face beyond the wall is unscanned too: nothing says it is gone."""
    def hidden(p: np.ndarray) -> np.ndarray:
        beyond = (np.abs(p[:, 0]) < 9.0) & (p[:, 1] < -1.0) & (p[:, 1] > -9.0) & (p[:, 2] > 4.95)
        return _shadowed_wall(p) | beyond

    block, after, points, normals, labels = _slot_scan(hidden)
    mesh, actions = apply_regions(block.mesh, points, normals, labels, {0: "removed"})
    assert_closed_volume(mesh)
    true_change = after.volume - block.volume
    # Only what was seen is carved: less than the truth, and the top face
    # past the wall (never scanned) keeps its height, to well under the noise.
    assert true_change < actions[0].volume_change < 0.0
    # ...and says so: much of the surface round the region went unscanned.
    assert actions[0].rim_unseen > RIM_UNSEEN_WARN
    xs, ys = np.meshgrid(np.linspace(-9.0, 9.0, 37), np.linspace(-8.0, -3.0, 11))
    top = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 5.0)])
    assert np.abs(ModelField(mesh).signed_distance(top)).max() < 0.05


@pytest.fixture(scope="module")
def bar_over_a_ledge():
    """A 4 x 4 mm bar glued 8 mm out of a wall, 4 mm above a ledge: its underside faces the table.

    The turntable's camera looks down at 20 degrees, so no view sees the
    underside; lines of sight to the ledge pass under the bar's outer part.
    """
    plate = trimesh.creation.box(extents=[30.0, 20.0, 4.0]).apply_translation([0.0, 0.0, 2.0])
    wall = trimesh.creation.box(extents=[6.0, 20.0, 14.0]).apply_translation([-12.0, 0.0, 7.0])
    before = Workpiece.from_mesh(plate).glue(wall)
    after = before.add_box(np.array([-6.0, 0.0, 10.0]), np.array([10.0, 4.0, 4.0]))
    scan, pose = scan_of(after.mesh, angle_deg=30.0, seed=3)
    return before, after, scan, pose


def test_lines_of_sight_keep_an_unseen_underside_from_bulging(bar_over_a_ledge) -> None:
    before, after, scan, pose = bar_over_a_ledge
    assert scan.sensor_positions() is not None
    blind = PointCloud(points=scan.points, normals=scan.normals, fields={"view": scan.fields["view"]})
    true_change = after.volume - before.volume
    # Under the bar's outer end, where lines of sight to the ledge passed.
    under_end = np.array([[-1.5, 0.0, 7.0], [-1.2, 0.0, 7.5], [-1.5, -1.0, 7.3]])
    mean = {}
    for name, cloud in (("sight", scan), ("blind", blind)):
        result = reflect_mesh(before.mesh, cloud, changes=changes_for(before.mesh, cloud, pose))
        assert_closed_volume(result.mesh)
        mean[name] = surface_distances(result.mesh, after.mesh).mean()
        depth = ModelField(result.mesh).signed_distance(under_end)
        if name == "sight":
            change = result.checks.volume - before.volume
            assert abs(change - true_change) <= VOLUME_CHANGE_REL * true_change
            assert (depth < 0.0).all()
        else:
            # The scan points alone carry the bar's sides on below it.
            assert (depth > 0.0).any()
    assert mean["sight"] < mean["blind"] <= MEAN_DISTANCE_MM


def test_a_carve_hidden_on_the_table_is_reflected_from_a_second_placement(blob: Workpiece) -> None:
    """Carved into the underside: the upright scan cannot see it, the scan laid upside down can."""
    bottom = blob.mesh.vertices[np.argmin(blob.mesh.vertices[:, 2])]
    after = blob.carve_sphere(bottom - np.array([0.0, 0.0, 4.5]), 6.0)
    upright, _ = scan_of(after.mesh, seed=1)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    upside_down, _ = scan_of(after.mesh.copy().apply_transform(flip), angle_deg=60.0, seed=2)
    true_change = after.volume - blob.volume  # about -30 mm^3

    alone = reflect_mesh(blob.mesh, upright)
    alone_change = alone.checks.volume - blob.volume
    assert abs(alone_change) < 0.2 * abs(true_change)

    both = reflect_mesh(blob.mesh, [upright, upside_down])
    assert_closed_volume(both.mesh)
    measured = both.checks.volume - blob.volume
    assert abs(measured - true_change) <= VOLUME_CHANGE_REL * abs(true_change)
    assert surface_distances(both.mesh, after.mesh).mean() <= MEAN_DISTANCE_MM


def test_regions_without_enough_points_are_skipped(blob: Workpiece) -> None:
    points = blob.mesh.vertices[:200] * 1.0
    labels = np.full(len(points), -1)
    labels[:5] = 3
    mesh, actions = apply_regions(blob.mesh, points, blob.mesh.vertex_normals[:200], labels,
                                  {3: "removed"})
    assert mesh is blob.mesh
    assert actions[0].action == "skipped" and "5 scan points" in actions[0].reason


def test_a_different_object_is_refused(blob: Workpiece) -> None:
    other = Workpiece.from_mesh(trimesh.creation.box(extents=[12.0, 30.0, 6.0]))
    scan, _ = scan_of(other.mesh, seed=5)
    with pytest.raises(RegistrationError):
        reflect_mesh(blob.mesh, scan)


def test_knight_repair_steps_are_reported(data_dir) -> None:
    from core.io.files import read_mesh

    knight = read_mesh(data_dir / "knight.stl")
    repaired = Workpiece.from_mesh(knight).mesh
    scan, pose = scan_of(repaired, seed=6, width_px=120)
    result = reflect_mesh(knight, scan, changes=changes_for(repaired, scan, pose))
    # As shipped the knight is not a closed volume; what made it one is said.
    assert any(step.startswith("merged") for step in result.repairs), result.repairs
    assert any("holes" in step or "non-manifold" in step for step in result.repairs), result.repairs
    assert result.to_dict()["repairs"] == list(result.repairs)


def test_an_unrepairable_model_is_refused() -> None:
    # A flat square: closing its outline encloses no volume.
    square = trimesh.Trimesh([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]],
                             [[0, 1, 2], [0, 2, 3]], process=False)
    scan = PointCloud(points=np.random.default_rng(0).uniform(0, 10, (500, 3)))
    with pytest.raises(InputError, match="cannot be repaired"):
        reflect_mesh(square, scan)


def test_patch_field_recovers_a_noisy_plane_offset() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-5, 5, (4000, 2))
    points = np.column_stack([xy, rng.normal(0.0, 0.1, len(xy))])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    patch = SurfacePatch(points=points, normals=normals, spacing=0.1)
    # The zero set, where the level set is taken, sits on the plane: the
    # 0.1 mm noise averages over about k / 2 = 8 points, to ~0.035 mm.
    z = np.linspace(-0.5, 0.5, 201)
    found = []
    for x, y in rng.uniform(-4, 4, (20, 2)):
        field = patch.signed_distance(np.column_stack([np.full_like(z, x), np.full_like(z, y), z]))
        assert field[0] > 0.3 and field[-1] < -0.3  # positive inside (below the plane)
        crossings = z[np.flatnonzero(np.diff(np.sign(field)))]
        assert len(crossings) == 1
        found.append(crossings[0])
    assert np.sqrt(np.mean(np.square(found))) < 0.05 and np.max(np.abs(found)) < 0.12
    far = np.array([[0.0, 0.0, -2.0], [2.0, 1.0, 3.0]])
    assert np.all(np.sign(patch.signed_distance(far)) == [1.0, -1.0])


def test_sphere_field_carries_a_cavity_on_past_its_points() -> None:
    """Half of a 3 mm ball's cavity scanned: the fitted spheres continue it where it was not."""
    rng = np.random.default_rng(1)
    direction = rng.normal(size=(6000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    seen = direction[direction[:, 0] > 0.0]  # one side of the cavity only
    points = 3.0 * seen + rng.normal(0.0, 0.02, (len(seen), 1)) * seen
    # A cavity: the material is outside the ball, its normals face the centre.
    patch = SurfacePatch(points=points, normals=-seen, spacing=0.12)
    unseen = np.array([[-2.0, 0.0, 0.0], [-1.5, 1.5, 0.0], [-1.0, 0.0, -2.0], [-3.5, 0.0, 0.0]])
    truth = np.linalg.norm(unseen, axis=1) - 3.0  # positive in the material
    np.testing.assert_allclose(patch.signed_distance(unseen), truth, atol=0.1)
    # The tangent planes at the seen side's edge carry it on straight: far off.
    plane_error = np.abs(patch.plane_distance(unseen) - truth)
    sphere_error = np.abs(patch.signed_distance(unseen) - truth)
    assert plane_error.max() > 1.0 and np.all(sphere_error < plane_error)
    # A flat patch is a plane to the fit.
    xy = rng.uniform(-3.0, 3.0, (3000, 2))
    flat = SurfacePatch(points=np.column_stack([xy, np.zeros(len(xy))]),
                        normals=np.tile([0.0, 0.0, 1.0], (len(xy), 1)), spacing=0.1)
    np.testing.assert_allclose(flat.signed_distance(np.array([[0.0, 0.0, -1.0], [5.0, 0.0, 0.5]])),
                               [1.0, -0.5], atol=1e-6)


def test_footprint_weight_is_one_inside_and_zero_outside() -> None:
    region = np.column_stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)])
    query = np.array([[0.5, 0.0, 0.0], [0.5, 0.35, 0.0], [0.5, 2.0, 0.0]])
    weight = footprint_weight(query, region, full_radius=0.2, band=0.3)
    assert weight[0] == 1.0 and 0.0 < weight[1] < 1.0 and weight[2] == 0.0


def test_a_model_manifold3d_refuses_is_a_reflection_error_not_a_library_one() -> None:
    """A face given twice (three faces on each of its edges): manifold3d 4.0 raises its own
    ManifoldError from the constructor; the core maps it to ReflectionError."""
    from core.errors import ReflectionError

    box = trimesh.creation.box((10.0, 10.0, 10.0))
    broken = trimesh.Trimesh(box.vertices, np.vstack([box.faces, box.faces[:1]]), process=False)
    rng = np.random.default_rng()
    points = rng.uniform(-5.0, 5.0, (400, 3))
    points[:, 2] = 5.0 + 0.5  # a sheet above the top face: "added"
    labels = np.zeros(len(points), dtype=np.int64)
    with pytest.raises(ReflectionError, match="manifold3d"):
        apply_regions(broken, points, np.tile([0.0, 0.0, 1.0], (len(points), 1)), labels, {0: "added"})
