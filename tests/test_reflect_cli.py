"""``station reflect``: the whole chain from files, JSON output, formats, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh

from core.io.files import read_geometry, read_mesh, write_mesh, write_ply
from core.mesh.checks import mesh_checks
from simulators.physics import SensorGeometry, simulate_scan
from simulators.workpiece import Workpiece
from station.cli import main


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got: {err!r}"
    return lines[0]


def scan_file(mesh: trimesh.Trimesh, path: Path, *, angle_deg: float, seed: int) -> Path:
    """Scan ``mesh`` standing upright, turned by ``angle_deg`` and moved: a new pose."""
    a = np.radians(angle_deg)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [7.0, -3.0, -float(mesh.bounds[0, 2])]
    sensor = SensorGeometry.fitting(mesh.copy().apply_transform(pose), width_px=200, height_px=150)
    cloud, _ = simulate_scan(mesh, pose=pose, views=6, seed=seed, sensor=sensor)
    write_ply(path, cloud.points, cloud.normals)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A smooth part with a nose (no rotational symmetry), its carved scan and an unchanged scan."""
    folder = tmp_path_factory.mktemp("reflect")
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    body = Workpiece.from_mesh(trimesh.Trimesh(sphere.vertices * [15.0, 10.0, 8.0], sphere.faces,
                                               process=False))
    part = body.add_sphere(np.array([11.0, 5.0, 2.0]), 4.0)
    top = part.mesh.vertices[np.argmax(part.mesh.vertices[:, 2])]
    carved = part.carve_sphere(top + np.array([-2.0, 0.0, 4.5]), 6.0)
    write_mesh(folder / "model.stl", part.mesh)
    return {
        "model": folder / "model.stl",
        "carved": scan_file(carved.mesh, folder / "carved.ply", angle_deg=140.0, seed=1),
        "same": scan_file(part.mesh, folder / "same.ply", angle_deg=-60.0, seed=2),
        "carved_again": scan_file(carved.mesh, folder / "carved_again.ply", angle_deg=30.0, seed=3),
        "dir": folder,
        "true_change": carved.volume - part.volume,
    }


def test_reflect_json_reports_regions_repairs_and_checks(files, capfd) -> None:
    out_path = files["dir"] / "updated.obj"
    assert main(["reflect", str(files["model"]), str(files["carved"]), "-o", str(out_path),
                 "--json", "--seed", "0"]) == 0
    out, _ = capfd.readouterr()
    assert out.count("\n") == 1
    report = json.loads(out)
    assert report["changed"] is True
    applied = [r for r in report["regions"] if r["action"] != "skipped"]
    assert applied and applied[0]["kind"] == "removed"
    assert {"kind", "area", "volume_change", "rim_unseen"} <= set(applied[0])
    assert 0.0 <= applied[0]["rim_unseen"] <= 1.0
    assert isinstance(report["repairs"], list)
    checks = report["checks"]
    assert checks["watertight"] and checks["genus"] == 0
    # The file is an OBJ (its suffix), a closed volume, in the model's frame.
    updated = read_mesh(out_path)
    assert mesh_checks(updated).watertight
    model = read_mesh(files["model"])
    assert np.allclose(updated.bounds, model.bounds, atol=0.5)
    true_change = files["true_change"]
    assert abs(checks["volume"] - mesh_checks(model).volume - true_change) <= 0.1 * abs(true_change)


def test_two_placements_are_merged_and_listed(files, capfd) -> None:
    out_path = files["dir"] / "updated_two.stl"
    assert main(["reflect", str(files["model"]), str(files["carved"]), str(files["carved_again"]),
                 "-o", str(out_path), "--json"]) == 0
    report = json.loads(capfd.readouterr()[0])
    assert report["scans"] == [str(files["carved"]), str(files["carved_again"])]
    assert report["scan"] == str(files["carved"])
    model = read_mesh(files["model"])
    change = report["checks"]["volume"] - mesh_checks(model).volume
    assert abs(change - files["true_change"]) <= 0.1 * abs(files["true_change"])


def test_a_missing_second_placement_is_one_line_exit_2(files, capfd) -> None:
    out_path = files["dir"] / "never.stl"
    missing = files["dir"] / "nope.ply"
    assert main(["reflect", str(files["model"]), str(files["carved"]), str(missing),
                 "-o", str(out_path)]) == 2
    assert "nope.ply" in one_line(capfd.readouterr()[1])
    assert not out_path.exists()


def test_unchanged_scan_writes_the_same_triangles(files, capfd) -> None:
    out_path = files["dir"] / "same.stl"
    assert main(["reflect", str(files["model"]), str(files["same"]), "-o", str(out_path),
                 "--json"]) == 0
    report = json.loads(capfd.readouterr()[0])
    assert report["changed"] is False
    before, after = read_mesh(files["model"]), read_mesh(out_path)
    assert np.array_equal(before.triangles, after.triangles)


@pytest.mark.parametrize("suffix", [".ply", ".3mf"])
def test_output_format_follows_the_suffix(files, suffix: str, capfd) -> None:
    out_path = files["dir"] / f"out{suffix}"
    assert main(["reflect", str(files["model"]), str(files["same"]), "-o", str(out_path)]) == 0
    capfd.readouterr()
    written = read_geometry(out_path)
    assert written.mesh is not None and len(written.mesh.faces) == len(read_mesh(files["model"]).faces)


def test_missing_model_is_one_line_exit_2(files, capfd) -> None:
    missing = files["dir"] / "nope.stl"
    assert main(["reflect", str(missing), str(files["same"]), "-o", str(files["dir"] / "x.stl")]) == 2
    line = one_line(capfd.readouterr()[1])
    assert "nope.stl" in line and "no such file" in line


def test_a_point_cloud_is_not_a_model(files, capfd) -> None:
    assert main(["reflect", str(files["same"]), str(files["same"]), "-o",
                 str(files["dir"] / "x.stl")]) == 2
    assert "point cloud" in one_line(capfd.readouterr()[1])


def test_unknown_output_format_is_bad_input(files, capfd) -> None:
    assert main(["reflect", str(files["model"]), str(files["same"]), "-o",
                 str(files["dir"] / "x.xyz")]) == 2
    assert "x.xyz" in one_line(capfd.readouterr()[1])


def test_bad_tolerance_is_bad_input(files, capfd) -> None:
    assert main(["reflect", str(files["model"]), str(files["same"]), "-o",
                 str(files["dir"] / "x.stl"), "--tolerance", "-1"]) == 2
    assert "--tolerance" in one_line(capfd.readouterr()[1])
