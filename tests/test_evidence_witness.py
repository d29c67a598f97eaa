"""An added region proven only where the reference looked (core.changes.evidence, issue 15).

Synthetic height fields as in ``test_evidence.py``: a bump glued on a
plane the reference scan saw only on one side. Its lines of sight prove the
near flank; of the rest of the region, no reference line came near, so
those points are no evidence either way and must not outvote the proof
(a block glued low on a blob, its flanks facing the table, was dropped
with 19 % proven: changes-benchmark case 842315927). A region padded with
unchanged surface the reference measured stays dropped: there the
reference could have vouched and did not.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_evidence import bump, evidence, flat, scan_of

from core.changes.evidence import KEEP_SHARE, WITNESS_MIN_PROVEN
from core.changes.regions import Region


def _region(kind: str) -> Region:
    return Region(id=0, kind=kind, points=0, area=0.0, volume=0.0, max_depth=0.0,
                  centroid=(0.0, 0.0, 0.0), bbox={}, mean_distance=0.0)


@pytest.fixture(params=range(3))
def half_seen(request: pytest.FixtureRequest):
    """Evidence of a bump (1.5 mm, r 3 mm) over a plane the reference saw only where x < -1 mm."""
    seed = int(request.param)
    old = scan_of(flat, seed=2 * seed + 1, extent_mm=16.0)
    old = tuple(a[old[0][:, 0] < -1.0] for a in old)
    new = scan_of(bump, seed=2 * seed + 2, extent_mm=16.0)
    return new, evidence(old, new)


def test_unproven_points_no_reference_line_passed_do_not_outvote_the_proof(half_seen) -> None:
    new, ev = half_seen
    x = new[0][:, 0]
    height = bump(x, new[0][:, 1])
    # The bump and, beyond it, surface the reference never saw (x > 4 mm).
    region = (height > 0.2) | (x > 4.0)
    assert ev.added[region].sum() >= WITNESS_MIN_PROVEN
    assert ev.added[region].mean() < KEEP_SHARE  # the old rule would drop it
    could = ev.witnessed(region)
    assert could is not None
    assert could[x[region] > 5.0].mean() < 0.02  # no reference line came near the far side
    labels = np.where(region, 0, -1)
    kept_labels, kept = ev.keep(labels, (_region("added"),))
    assert len(kept) == 1
    assert np.array_equal(kept_labels == 0, region)


def test_a_region_padded_with_measured_unchanged_surface_is_still_dropped(half_seen) -> None:
    new, ev = half_seen
    x = new[0][:, 0]
    height = bump(x, new[0][:, 1])
    # The proven points plus unchanged surface the reference measured (x < -3 mm).
    region = ev.added | ((x < -3.0) & (height < 0.01))
    assert ev.added[region].sum() >= WITNESS_MIN_PROVEN
    assert ev.added[region].mean() < KEEP_SHARE
    could = ev.witnessed(region)
    assert could is not None and could[~ev.added[region]].mean() > 0.95
    _, kept = ev.keep(np.where(region, 0, -1), (_region("added"),))
    assert kept == ()


def test_a_removed_region_keeps_the_plain_share() -> None:
    # Removal is proven along the new scan's own lines, which always exist: no second look.
    new = scan_of(bump, seed=21)
    ev = evidence(scan_of(flat, seed=22), new)
    region = bump(new[0][:, 0], new[0][:, 1]) > 0.2
    _, kept = ev.keep(np.where(region, 0, -1), (_region("removed"),))
    assert kept == ()


def test_a_removal_grows_over_its_unmeasured_walls_but_not_over_unseen_surface_beyond() -> None:
    # The reference saw the plane only where x < -2. The new scan has a pit at
    # x = -3 (proven by its lines) and, for x > 0, surface falling away
    # (z = -0.4 x): first seen now, behind the old plane's last points,
    # unmeasured. Joined to the pit through its unmeasured far side, it must not
    # become part of the removal (a carve on a blob spread over its unseen
    # underside: 156 mm3 became 881).
    from test_evidence import RADIUS_MM, SIGMA_MM, pit

    from core.changes.evidence import GROW_REMOVED_RADII, sight_evidence

    def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return pit(x + 3.0, y) + np.where(x > 0.0, -0.4 * x, 0.0)

    old = scan_of(flat, seed=31, extent_mm=16.0)
    old = tuple(a[old[0][:, 0] < -2.0] for a in old)
    points, normals, sensors = scan_of(surface, seed=32, extent_mm=16.0)
    carved = -pit(points[:, 0] + 3.0, points[:, 1])
    unmeasured = (points[:, 0] > -2.0) | (carved > 0.3)
    ev = sight_evidence(points, normals, sensors, *old, radius=RADIUS_MM, max_depth=6.0,
                        sigma_scan=SIGMA_MM, sigma_reference=SIGMA_MM, unmeasured=unmeasured)
    assert ev.removed[carved > 0.5].mean() > 0.5  # the pit is proven
    beyond = points[:, 0] > GROW_REMOVED_RADII * RADIUS_MM
    assert not ev.removed[beyond].any(), int(ev.removed[beyond].sum())
