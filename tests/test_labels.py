"""core.changes.labels: scan_labels.ply written with the names CloudCompare and MeshLab show, old files still read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.changes.labels import label_arrays, label_properties
from core.io.files import read_cloud, write_ply
from station.web.render import read_labels


def _labels(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(200, 3))
    normals = points / np.linalg.norm(points, axis=1)[:, None]
    distance = rng.normal(scale=0.5, size=200)
    distance[rng.random(200) < 0.1] = np.nan
    region = np.where(np.isnan(distance) | (np.abs(distance) < 0.3), -1, (distance > 0).astype(int))
    return points, normals, distance, region


def test_written_names_and_values(tmp_path: Path) -> None:
    from plyfile import PlyData

    points, normals, distance, region = _labels(1)
    path = write_ply(tmp_path / "scan_labels.ply", points, normals, label_properties(distance, region))
    vertex = PlyData.read(str(path))["vertex"].data
    assert {"scalar_distance", "scalar_region", "quality"} <= set(vertex.dtype.names)
    np.testing.assert_allclose(vertex["scalar_distance"], distance, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(vertex["quality"], distance, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(vertex["scalar_region"], region)
    labels = read_labels(path)
    np.testing.assert_allclose(labels.distance, distance, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(labels.region, region)
    np.testing.assert_array_equal(labels.no_data, np.isnan(distance))


def test_older_files_still_read(tmp_path: Path) -> None:
    points, normals, distance, region = _labels(2)
    path = write_ply(tmp_path / "old.ply", points, normals,
                     {"distance": distance.astype(np.float32), "region": region.astype(np.int32)})
    labels = read_labels(path)
    np.testing.assert_allclose(labels.distance, distance, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(labels.region, region)
    cloud = read_cloud(path)
    d, r = label_arrays(cloud.fields, len(cloud))
    np.testing.assert_allclose(d, distance, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(r, region)


def test_missing_labels_read_as_no_change() -> None:
    d, r = label_arrays({}, 4)
    assert d.tolist() == [0.0] * 4 and r.tolist() == [-1] * 4


def test_mismatched_lengths_refused() -> None:
    with pytest.raises(ValueError, match="3 distances for 4"):
        label_properties(np.zeros(3), np.zeros(4, int))
