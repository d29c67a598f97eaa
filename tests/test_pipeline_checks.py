"""The pipeline refuses a model that is no longer a closed volume once written."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from core.io.files import write_mesh
from station.errors import StationError
from station.pipeline import _check_written_model


def _two_boxes(gap_mm: float) -> trimesh.Trimesh:
    """Two 10 mm cubes side by side along the diagonal of x and y, ``gap_mm`` apart (0: sharing an edge)."""
    a = trimesh.creation.box((10, 10, 10))
    b = trimesh.creation.box((10, 10, 10))
    b.apply_translation((10 + gap_mm, 10 + gap_mm, 0))
    return trimesh.util.concatenate([a, b])


@pytest.mark.parametrize("name", ["box.stl", "box.ply"])
def test_a_closed_model_passes(tmp_path: Path, name: str) -> None:
    path = write_mesh(tmp_path / name, trimesh.creation.box((10, 10, 10)))
    written = path.read_bytes()
    assert _check_written_model(path) is None  # no StationError: the version may be committed
    assert path.read_bytes() == written  # the check only reads the file, it never repairs it


def test_two_closed_bodies_apart_pass(tmp_path: Path) -> None:
    # The control for the pinched pair below: the same two cubes 0.5 mm apart are two closed
    # volumes, so what the check refuses there is the shared edge, not the second body.
    path = write_mesh(tmp_path / "apart.stl", _two_boxes(0.5))
    assert _check_written_model(path) is None
    merged = trimesh.load(str(path), force="mesh")  # vertices joined by position, as a slicer does
    assert merged.body_count == 2 and merged.volume == pytest.approx(2000.0, rel=1e-9)


def test_two_boxes_sharing_an_edge_are_refused_as_stl(tmp_path: Path) -> None:
    # Each box is closed on its own; written as STL they share an edge used by four triangles.
    path = write_mesh(tmp_path / "pinched.stl", _two_boxes(0.0))
    with pytest.raises(StationError, match=r"pinched\.stl: .*not a closed volume"):
        _check_written_model(path)
