"""Lines of sight as free-space evidence: which grid cells they prove empty."""

from __future__ import annotations

import numpy as np
import pytest

from core.io.files import read_cloud, write_ply
from core.points.freespace import LinesOfSight
from core.types import SENSOR_FIELDS, PointCloud

CELL_MM = 0.5


def grid_axes() -> list[np.ndarray]:
    """A 10 x 10 x 10 mm grid over x, y in [-5, 5], z in [-5, 5]."""
    return [np.arange(-5.0, 5.0 + 1e-9, CELL_MM)] * 3


def plane_lines(sensors: list[tuple[float, float, float]]) -> LinesOfSight:
    """Points on the plane z = 0 (x, y in [-3, 3]), each seen from every sensor, one view each."""
    xs, ys = np.meshgrid(np.linspace(-3.0, 3.0, 25), np.linspace(-3.0, 3.0, 25))
    plane = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    points = np.vstack([plane] * len(sensors))
    where = np.repeat(np.array(sensors, dtype=np.float64), len(plane), axis=0)
    views = np.repeat(np.arange(len(sensors)), len(plane))
    lines = LinesOfSight.of(points, where, views)
    assert lines is not None
    return lines


def cell_at(axes: list[np.ndarray], point: tuple[float, float, float]) -> tuple[int, int, int]:
    return tuple(int(np.argmin(np.abs(a - c))) for a, c in zip(axes, point, strict=True))


def test_space_in_front_of_a_seen_plane_is_empty_and_behind_it_is_not() -> None:
    axes = grid_axes()
    crossed = plane_lines([(100.0, 0.0, 100.0), (-100.0, 0.0, 100.0)]).crossed(axes, margin=1.0)
    # Above the plane's middle both views looked through: empty.
    assert crossed[cell_at(axes, (0.0, 0.0, 3.0))]
    assert crossed[cell_at(axes, (0.0, 0.0, 1.5))]
    # Behind the points nothing is known; within the margin neither.
    assert not crossed[:, :, axes[2] < 0].any()
    assert not crossed[cell_at(axes, (0.0, 0.0, 0.0))]
    # Far to the side of the plane only one view's lines pass.
    assert not crossed[cell_at(axes, (4.5, 4.5, 0.5))]


def test_lines_from_one_view_prove_nothing() -> None:
    axes = grid_axes()
    crossed = plane_lines([(100.0, 0.0, 100.0)]).crossed(axes, margin=1.0)
    assert not crossed.any()


def test_without_view_numbers_each_sensor_position_is_a_view() -> None:
    xs, ys = np.meshgrid(np.linspace(-3.0, 3.0, 25), np.linspace(-3.0, 3.0, 25))
    plane = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)])
    sensors = np.vstack([np.tile([100.0, 0.0, 100.0], (len(plane), 1)),
                         np.tile([-100.0, 0.0, 100.0], (len(plane), 1))])
    lines = LinesOfSight.of(np.vstack([plane, plane]), sensors, None)
    assert lines is not None
    assert lines.crossed(grid_axes(), margin=1.0)[cell_at(grid_axes(), (0.0, 0.0, 3.0))]


def test_no_sensor_positions_means_no_evidence_and_bad_shapes_are_refused() -> None:
    assert LinesOfSight.of(np.zeros((4, 3)), None, None) is None
    with pytest.raises(ValueError, match="must be"):
        LinesOfSight(points=np.zeros((4, 3)), sensors=np.zeros((3, 3)), views=np.zeros(4, dtype=np.int64))


def test_sensor_positions_move_with_the_cloud_and_survive_a_ply_file(tmp_path) -> None:
    points = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    sensors = np.array([[0.0, 0.0, 100.0]] * 3)
    cloud = PointCloud(points=points, fields={n: sensors[:, i] for i, n in enumerate(SENSOR_FIELDS)})
    turn = np.eye(4)
    turn[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    turn[:3, 3] = [10.0, 0.0, 0.0]
    moved = cloud.transformed(turn)
    np.testing.assert_allclose(moved.sensor_positions(), [[10.0, 0.0, 100.0]] * 3)
    path = write_ply(tmp_path / "scan.ply", moved.points, None, dict(moved.fields))
    again = read_cloud(path)
    np.testing.assert_allclose(again.sensor_positions(), moved.sensor_positions(), atol=1e-4)
    assert PointCloud(points=points).sensor_positions() is None
