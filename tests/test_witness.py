"""An addition where the last scan saw empty space is a change, even on surface the model only inferred.

The daemon with no model: version 1 is reconstructed from a scan of a bored
block standing on its base, so the base is inferred (Poisson closed it). A
block is then glued on the base and the part scanned upside down. Without
the first scan's testimony the block is a refinement of the guessed base;
that space was the table's while the first scan ran, so it is an addition
(:mod:`core.changes.witness`), and the rest of the base, first seen now, is
still a refinement.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import run_seed
from test_provenance import bored_block, captured, face_down

from core.changes.witness import EarlierScan
from core.io.files import read_cloud, read_mesh
from core.types import PointCloud
from simulators.workpiece import Workpiece
from station.history import History
from station.pipeline import Pipeline

SEED = run_seed()
#: As in test_provenance. The truth is what the block adds to version 1's model: the region is
#: measured from the base Poisson guessed, which lies a fraction of a millimetre off the true one.
VOLUME_TOLERANCE = 0.20


def test_a_block_glued_on_the_face_that_stood_on_the_table_is_an_addition(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED)
    part = bored_block(rng)
    lo, hi = part.mesh.bounds
    size = np.array([rng.uniform(6, 9), rng.uniform(6, 9), rng.uniform(2.0, 3.5)])
    # Under the base, towards the -x half (the bore and the notch are in the +x half).
    centre = np.array([lo[0] + size[0] / 2 + rng.uniform(2, 4), rng.uniform(-2, 2), lo[2] - size[2] / 2 + 0.5])
    glued = part.add_box(centre, size)
    z_down, z_up = np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])
    with History(f"sqlite:///{tmp_path / 'h.sqlite3'}", tmp_path / "data") as history:
        pipeline = Pipeline(history, seed=0)
        pose = face_down(part.mesh, z_down, rng.uniform(0, 360))
        first = pipeline.process(captured(part, pose, SEED + 1), tmp_path / "w1", lambda _: None)
        v1 = history.commit(first)
        model = Workpiece.from_mesh(read_mesh(v1.file("model")))  # in the first scan's frame
        truth = model.add_box(pose[:3, :3] @ centre + pose[:3, 3], size, rotation=pose[:3, :3]).volume - model.volume
        new = pipeline.process(captured(glued, face_down(glued.mesh, z_up, rng.uniform(0, 360)), SEED + 2),
                               tmp_path / "w2", lambda _: None)
        where = f"seed {SEED}: regions {new.regions}, refinements {new.summary['refinements']}"
        added = [r for r in new.regions if r["kind"] == "added"]
        assert len(added) == 1 and len(new.regions) == 1, where
        assert abs(added[0]["volume"] - truth) <= VOLUME_TOLERANCE * truth, f"{where}; truth {truth:.1f} mm³"
        assert new.summary["refinements"], where
        # What the first scan says of the space under its table (the model is in its frame).
        witness = EarlierScan.of(read_cloud(v1.file("scan")), np.eye(4))
        assert witness is not None
        below = centre + np.array([0.0, 0.0, -size[2] / 2 + 0.2])  # the block's far face
        inside = np.array([-0.3 * (hi[0] - lo[0]), 0.0, 0.0])  # the block's middle, solid then
        probes = np.vstack([below, inside]) @ pose[:3, :3].T + pose[:3, 3]
        empty = witness.empty_at(probes, margin=0.3, noise=0.3)
        assert empty[0] and not empty[1], f"seed {SEED}: {empty}"


def test_an_earlier_scan_without_sensors_says_nothing() -> None:
    cloud = PointCloud(points=np.zeros((10, 3)), normals=np.tile([0.0, 0.0, 1.0], (10, 1)))
    assert EarlierScan.of(cloud, np.eye(4)) is None
