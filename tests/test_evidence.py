"""Lines-of-sight evidence between two scans (core.changes.evidence): removed, added, no data, edges skimmed."""

from __future__ import annotations

import numpy as np

from core.changes.evidence import sight_evidence

SIGMA_MM = 0.05
SPACING_MM = 0.4
RADIUS_MM = 0.9
#: Two sensors above the plane, on either side (a turntable's views).
SENSORS = ((150.0, 0.0, 150.0), (-150.0, 0.0, 150.0))


def scan_of(height, *, extent_mm: float = 12.0, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A height field ``z = height(x, y)`` sampled on a jittered grid, seen from every sensor.

    Returns points, outward normals (from the height field's gradient) and
    each point's sensor position, every point once per sensor.
    """
    rng = np.random.default_rng(seed)
    axis = np.arange(-extent_mm / 2, extent_mm / 2, SPACING_MM)
    xs, ys = np.meshgrid(axis, axis)
    xs = xs.ravel() + rng.uniform(-0.1, 0.1, xs.size)
    ys = ys.ravel() + rng.uniform(-0.1, 0.1, ys.size)
    zs = height(xs, ys)
    eps = 1e-3
    gx = (height(xs + eps, ys) - height(xs - eps, ys)) / (2 * eps)
    gy = (height(xs, ys + eps) - height(xs, ys - eps)) / (2 * eps)
    normals = np.column_stack([-gx, -gy, np.ones_like(xs)])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = np.column_stack([xs, ys, zs]) + rng.normal(0.0, SIGMA_MM, (xs.size, 1)) * normals
    sensors = np.repeat(np.array(SENSORS), len(points), axis=0)
    return np.vstack([points] * len(SENSORS)), np.vstack([normals] * len(SENSORS)), sensors


def flat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.zeros_like(x)


def pit(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth pit 1.5 mm deep, radius 3 mm, at the origin."""
    return -1.5 * np.clip(1.0 - (x**2 + y**2) / 9.0, 0.0, None) ** 2


def bump(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return -pit(x, y)


def evidence(old, new):
    points, normals, sensors = new
    ref_points, ref_normals, ref_sensors = old
    return sight_evidence(points, normals, sensors, ref_points, ref_normals, ref_sensors,
                          radius=RADIUS_MM, max_depth=6.0, sigma_scan=SIGMA_MM,
                          sigma_reference=SIGMA_MM)


def test_unchanged_surface_has_no_evidence_of_change() -> None:
    ev = evidence(scan_of(flat, seed=1), scan_of(flat, seed=2))
    assert not ev.removed.any()
    assert not ev.added.any()


def test_a_pit_is_removed_where_the_new_lines_pass_the_old_surface() -> None:
    new = scan_of(pit, seed=4)
    ev = evidence(scan_of(flat, seed=3), new)
    depth = -pit(new[0][:, 0], new[0][:, 1])
    deep = depth > 0.5
    # Most of the pit deeper than 0.5 mm is proven removed, nothing outside it, nothing added.
    assert ev.removed[deep].mean() > 0.8, ev.removed[deep].mean()
    assert not ev.removed[depth < 0.05].any()
    assert not ev.added.any()
    # The depth is measured from the old surface, negative for removed material, within 0.3 mm.
    found = ev.removed & deep
    assert np.all(ev.depth[found] < 0)
    assert np.median(np.abs(-ev.depth[found] - depth[found])) < 0.3


def test_a_bump_is_added_where_the_old_lines_passed() -> None:
    new = scan_of(bump, seed=6)
    ev = evidence(scan_of(flat, seed=5), new)
    height = bump(new[0][:, 0], new[0][:, 1])
    assert ev.added[height > 0.5].mean() > 0.8, ev.added[height > 0.5].mean()
    assert not ev.added[height < 0.05].any()
    assert not ev.removed.any()
    assert np.all(ev.depth[ev.added] > 0)


def test_surface_the_reference_never_looked_at_is_no_data() -> None:
    # The reference saw only the half x < -1: no line of it passes over the
    # pit, and the new lines to the pit meet no old surface: no evidence.
    old = scan_of(flat, seed=7)
    seen = old[0][:, 0] < -4.0
    old = tuple(a[seen] for a in old)
    new = scan_of(pit, seed=8)
    ev = evidence(old, new)
    inside = -pit(new[0][:, 0], new[0][:, 1]) > 0.5
    assert not ev.removed[inside].any()
    assert not ev.added.any()


def test_a_line_skimming_an_edge_is_not_a_crossing() -> None:
    # A step 2 mm high along x = 0: the lines from the low side's points
    # to the sensor at (-150, 0, 150) pass just beside the step's top edge.
    def step(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.where(x > 0.0, 2.0, 0.0)

    def visible(scan: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        # A low point is hidden from the +x sensor where its line rises less
        # than the step's 2 mm by x = 0 (the scanner never sees it).
        points, _, sensors = scan
        rise = (0.0 - points[:, 0]) * (sensors[:, 2] - points[:, 2]) / (sensors[:, 0] - points[:, 0])
        hidden = (points[:, 0] < 0) & (sensors[:, 0] > 0) & (points[:, 2] + rise < 2.0)
        return tuple(a[~hidden] for a in scan)

    old = visible(scan_of(step, seed=9))
    new = visible(scan_of(step, seed=10))
    # The step's vertical face is missing from both (a height field); the
    # lines that just clear its top edge pass within the radius of it.
    skimming = (new[0][:, 0] < 0) & (new[2][:, 0] > 0)
    assert skimming.sum() > 50
    ev = evidence(old, new)
    assert not ev.removed.any()
    assert not ev.added.any()


def test_merge_fills_only_gaps_with_proof_and_keep_drops_unvouched_regions() -> None:
    from core.changes.regions import Region

    new = scan_of(bump, seed=12)
    ev = evidence(scan_of(flat, seed=11), new)
    n = len(new[0])
    distance = np.where(ev.added, np.nan, 0.0)
    distance[0] = np.nan  # a gap without proof stays a gap
    merged, changed, ref_normals = ev.merge(distance, np.zeros(n, bool), np.tile([0.0, 0.0, 1.0], (n, 1)),
                                            new[1])
    assert np.array_equal(changed, ev.added)
    assert np.allclose(merged[ev.added], ev.depth[ev.added])
    assert np.isnan(merged[0]) == (not ev.added[0])
    assert np.allclose(ref_normals[ev.added], [0.0, 0.0, 1.0], atol=0.05)  # the old plane's normal

    def region(i: int, kind: str) -> Region:
        return Region(id=i, kind=kind, points=0, area=0.0, volume=0.0, max_depth=0.0,
                      centroid=(0.0, 0.0, 0.0), bbox={}, mean_distance=0.0)

    labels = np.where(ev.added, 0, 1)  # region 0 on the bump (vouched), region 1 elsewhere (not)
    kept_labels, kept = ev.keep(labels, (region(0, "added"), region(1, "added")))
    assert [r.id for r in kept] == [0]
    assert np.array_equal(kept_labels == 0, ev.added)
    assert (kept_labels[~ev.added] == -1).all()


def _bottom(height, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A face ``z = height(x, y)`` seen from below (normals and sensors flipped): the face that stood on the table."""
    points, normals, sensors = scan_of(height, seed=seed)
    flip = np.array([1.0, 1.0, -1.0])
    return points * flip, normals * flip, sensors * flip


def test_the_table_vouches_for_what_stands_below_it_and_hides_the_face_on_it() -> None:
    top = scan_of(lambda x, y: np.full_like(x, 4.0), seed=5)
    old = top
    # The new scan sees the top again and, from a new pose, the bottom: flat
    # at the table (z = 0) with a bump 1.5 mm deep glued under it.
    bottom = _bottom(bump, seed=6)
    new = tuple(np.vstack([a, b]) for a, b in zip(top, bottom, strict=True))
    points, normals, sensors = new
    ev = sight_evidence(points, normals, sensors, *old, radius=RADIUS_MM, max_depth=6.0,
                        sigma_scan=SIGMA_MM, sigma_reference=SIGMA_MM, table=0.0)
    under = points[:, 2] < -0.5
    assert ev.added[under].mean() > 0.9, ev.added[under].mean()
    # Nothing above the evidence margin below the table (2 sigma of both scans: 0.14 mm).
    assert not ev.added[points[:, 2] > -0.1].any()
    assert np.median(np.abs(ev.depth[under & ev.added] + points[under & ev.added, 2])) < 0.3
    # The flat bottom round it lies on the table, facing it: no data for any distance.
    assert ev.on_table is not None
    flat_bottom = (np.abs(points[:, 2]) < 0.2) & (normals[:, 2] < -0.9)
    assert ev.on_table[flat_bottom].mean() > 0.9
    assert not ev.on_table[points[:, 2] > 3.0].any()
    # A reference that saw the bottom itself (placements merged) keeps its distances there.
    merged = tuple(np.vstack([a, b]) for a, b in zip(top, _bottom(flat, seed=7), strict=True))
    seen = sight_evidence(points, normals, sensors, *merged, radius=RADIUS_MM, max_depth=6.0,
                          sigma_scan=SIGMA_MM, sigma_reference=SIGMA_MM, table=0.0)
    assert seen.on_table is None
