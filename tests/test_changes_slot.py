"""A narrow saw slot into a rounded ridge (the demo's step 3): one region, its true footprint.

Deep inside a slot cut into a ridge, a scan point's closest old surface is
the ridge's flank, not the mouth above it, and the slot's walls and floor
are parted by what no view saw. The slot must still come out as one
removed region whose footprint is the slot's mouth and whose volume is of
the slot's order.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.changes.detect import detect_changes
from core.types import Geometry
from simulators.physics import simulate_scan
from simulators.workpiece import Workpiece

WIDTH_MM, DEPTH_MM, LENGTH_MM = 2.5, 4.0, 14.0
RIDGE_MM = 5.0


@pytest.fixture(scope="module")
def slotted():
    # A ridge: a cylinder of 5 mm radius lying along x on a block, so the
    # slot's sides run down into the ridge's curved flanks, which are
    # nearer to the slot's lower walls than its mouth is.
    ridge = trimesh.creation.cylinder(radius=RIDGE_MM, height=40.0, sections=96)
    ridge.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    block = trimesh.creation.box(extents=[40.0, 2 * RIDGE_MM, 6.0])
    block.apply_translation([0.0, 0.0, -3.0])
    old = Workpiece.from_mesh(trimesh.boolean.union([ridge, block], engine="manifold"))
    new = old.saw_cut(np.array([0.0, 0.0, RIDGE_MM]), np.array([0.0, 0.0, 1.0]), width_mm=WIDTH_MM,
                      depth_mm=DEPTH_MM, length_mm=LENGTH_MM, along=np.array([1.0, 0.0, 0.0]))
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 6.0]
    scan, pose = simulate_scan(new.mesh, pose=pose, views=6, seed=3)
    return old, new, scan, pose


def test_saw_slot_is_one_region_with_its_footprint(slotted):
    """No view sees the floor here (the deepest wall point seen is about 2.2 mm down), so
    the volume can only be the seen walls' depth over the mouth: about half the truth
    (10 mm³ over 14 mm² before the height grid filled the unseen middle)."""
    old, new, scan, pose = slotted
    result = detect_changes(Geometry(path=None, mesh=old.mesh, meta={"units": "mm"}), scan,
                            transform=np.linalg.inv(pose))
    truth = old.volume - new.volume
    assert [r.kind for r in result.regions] == ["removed"], [r.to_dict() for r in result.regions]
    region = result.regions[0]
    # The mouth's area (the old surface over the slot), not the seen strips of its walls
    # (about 15 mm² before the unseen middle was filled).
    assert 0.8 * WIDTH_MM * LENGTH_MM < region.area < 1.5 * WIDTH_MM * LENGTH_MM
    # (0.35 of the truth or more on the Intel Xeon CI has run on; 0.334 on an AMD
    # EPYC, the same code and seed: the rays' hits differ in the last bits.)
    assert 0.3 * truth < region.volume < 1.2 * truth, (region.volume, truth)


@pytest.fixture(scope="module")
def knight_slot(data_dir):
    from station.commands.demo import session

    old = Workpiece.from_file(data_dir / "knight.stl")
    saw = next(step for step in session(old.mesh, 4) if step.title.startswith("saw"))
    new = saw.apply(old)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, -float(new.mesh.bounds[0, 2])]
    scan, pose = simulate_scan(new.mesh, pose=pose, views=6, seed=5)
    return old, new, scan, pose


def test_demo_saw_slot_in_the_knight(knight_slot):
    """The demo's step 3, scanned upright in 6 views: one region (the slot's seen walls and floor
    strip were two, 12 mm² and 12 mm³ together before the height grid took the slot's axis and
    its unseen parts). The slot nearly parts the knight's narrow crest, whose side of it the views
    see at the old flank's level, so the footprint stops there: measured 0.38 of the truth here
    (0.77 on the demo's own scan of version 3)."""
    old, new, scan, pose = knight_slot
    result = detect_changes(Geometry(path=None, mesh=old.mesh, meta={"units": "mm"}), scan,
                            transform=np.linalg.inv(pose))
    truth = old.volume - new.volume
    assert [r.kind for r in result.regions] == ["removed"], [r.to_dict() for r in result.regions]
    region = result.regions[0]
    assert region.max_depth > 0.8 * 4.0 * float(np.linalg.norm(np.ptp(old.mesh.bounds, axis=0))) / 70
    assert 0.3 * truth < region.volume < 1.2 * truth, (region.volume, truth)
