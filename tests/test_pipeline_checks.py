"""The pipeline refuses a model that is no longer a closed volume once written."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from core.io.files import write_mesh
from station.errors import StationError
from station.pipeline import _check_written_model


def test_a_closed_model_passes(tmp_path: Path) -> None:
    _check_written_model(write_mesh(tmp_path / "box.stl", trimesh.creation.box((10, 10, 10))))


def test_two_boxes_sharing_an_edge_are_refused_as_stl(tmp_path: Path) -> None:
    # Each box is closed on its own; written as STL they share an edge used by four triangles.
    a = trimesh.creation.box((10, 10, 10))
    b = trimesh.creation.box((10, 10, 10))
    b.apply_translation((10, 10, 0))
    both = trimesh.util.concatenate([a, b])
    path = write_mesh(tmp_path / "pinched.stl", both)
    with pytest.raises(StationError, match=r"pinched\.stl: .*not a closed volume"):
        _check_written_model(path)
