"""``station diff``: the four outputs, ``--json`` alone on stdout, clean errors on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_changes import POSE_NEW, POSE_OLD, block, cap_carve, trimesh_of, turntable_scan

from core.io.files import write_mesh, write_ply
from station.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("diff")
    solid = block()
    carved, truth = cap_carve(solid, 16.0, depth=3.0, radius=8.0)
    old = trimesh_of(solid)
    paths = {"model": root / "old.stl", "old_scan": root / "old_scan.ply", "scan": root / "new_scan.ply"}
    write_mesh(paths["model"], old)
    write_ply(paths["old_scan"], turntable_scan(old, POSE_OLD, seed=0).points)
    write_ply(paths["scan"], turntable_scan(trimesh_of(carved), POSE_NEW, seed=1).points)
    paths["root"] = root
    paths["truth"] = truth  # type: ignore[assignment]
    return paths


@pytest.fixture(scope="module")
def json_run(files, tmp_path_factory):
    """One ``--json`` run against the model; stdout captured at the descriptor level."""
    import os
    import tempfile

    out_dir = files["root"] / "out"
    with tempfile.TemporaryFile(mode="w+") as capture:
        saved = os.dup(1)
        os.dup2(capture.fileno(), 1)
        try:
            code = main(["diff", str(files["model"]), str(files["scan"]), "--out", str(out_dir), "--json"])
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        capture.seek(0)
        stdout = capture.read()
    return code, stdout, out_dir


def test_json_is_the_only_stdout_and_matches_changes_json(json_run, files):
    code, stdout, out_dir = json_run
    assert code == 0
    assert stdout.count("\n") >= 1 and stdout.strip().startswith("{")
    data = json.loads(stdout)  # exactly one object: json.loads rejects trailing text
    assert data == json.loads((out_dir / "changes.json").read_text())
    assert np.asarray(data["transform"]).shape == (4, 4)
    assert data["level_of_detection"] > 0
    assert [r["kind"] for r in data["regions"]] == ["removed"]
    region = data["regions"][0]
    assert set(region) >= {"id", "kind", "points", "area", "volume", "max_depth", "centroid", "bbox"}
    assert region["volume"] == pytest.approx(files["truth"], rel=0.2)
    assert len(region["centroid"]) == 3 and set(region["bbox"]) == {"min", "max"}


def test_scan_labels_ply_has_the_documented_properties(json_run, files):
    import open3d as o3d
    from plyfile import PlyData

    _, stdout, out_dir = json_run
    data = json.loads(stdout)
    ply = PlyData.read(str(out_dir / "scan_labels.ply"))
    vertex = ply["vertex"].data
    names = vertex.dtype.names
    # CloudCompare shows scalar_<name> as the scalar field <name>; MeshLab shows quality.
    assert {"x", "y", "z", "scalar_distance", "scalar_region", "quality"} <= set(names)
    assert vertex.dtype["scalar_distance"].kind == "f" and vertex.dtype["scalar_region"].kind == "i"
    np.testing.assert_array_equal(vertex["quality"], vertex["scalar_distance"])
    scan = PlyData.read(str(files["scan"]))["vertex"].data
    assert len(vertex) == len(scan)
    # Input order, moved into the reference frame by the reported transform.
    transform = np.asarray(data["transform"])
    raw = np.column_stack([scan["x"], scan["y"], scan["z"]]).astype(np.float64)
    moved = raw @ transform[:3, :3].T + transform[:3, 3]
    got = np.column_stack([vertex["x"], vertex["y"], vertex["z"]])
    assert np.abs(got - moved).max() < 1e-3
    region = np.asarray(vertex["scalar_region"])
    distance = np.asarray(vertex["scalar_distance"])
    assert set(np.unique(region)) <= {-1, *range(len(data["regions"]))}
    assert (region[np.isnan(distance)] == -1).all()
    assert (distance[region == 0] < 0).all()
    assert len(o3d.io.read_point_cloud(str(out_dir / "scan_labels.ply")).points) == len(vertex)


def test_pictures_are_written(json_run):
    from PIL import Image

    _, _, out_dir = json_run
    for name in ("deviation.png", "histogram.png"):
        with Image.open(out_dir / name) as image:
            assert image.format == "PNG"
            assert min(image.size) > 300
            # Not blank: removed points are drawn in blue somewhere.
            rgb = np.asarray(image.convert("RGB"), dtype=np.int16)
            bluish = (rgb[..., 2] - rgb[..., 0] > 60).sum()
            assert bluish > 50


def test_scan_reference_without_json_prints_a_summary(files, capsys):
    out_dir = files["root"] / "out_scan"
    code = main(["diff", str(files["old_scan"]), str(files["scan"]), "--out", str(out_dir)])
    assert code == 0
    captured = capsys.readouterr()
    assert "region 0: removed" in captured.out
    assert all((out_dir / name).is_file() for name in
               ("changes.json", "scan_labels.ply", "deviation.png", "histogram.png"))
    assert not list(out_dir.glob(".*tmp*"))  # atomic writes leave no temporaries


def _bad(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("station: error:")
    return err


def test_missing_reference_names_the_file(files, capsys, tmp_path):
    missing = tmp_path / "nope.stl"
    err = _bad(capsys, ["diff", str(missing), str(files["scan"]), "--out", str(tmp_path / "o")])
    assert str(missing) in err and "no such file" in err


def test_garbage_scan_names_the_file(files, capsys, tmp_path):
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"this is not a ply file\n")
    err = _bad(capsys, ["diff", str(files["model"]), str(garbage), "--out", str(tmp_path / "o")])
    assert str(garbage) in err


def test_too_few_points_names_the_file(files, capsys, tmp_path):
    tiny = tmp_path / "tiny.xyz"
    tiny.write_text("\n".join(f"{i} {i % 3} {i % 5}" for i in range(6)) + "\n")
    err = _bad(capsys, ["diff", str(files["model"]), str(tiny), "--out", str(tmp_path / "o")])
    assert str(tiny) in err and "points" in err


def test_bad_tolerance(files, capsys, tmp_path):
    err = _bad(capsys, ["diff", str(files["model"]), str(files["scan"]), "--out", str(tmp_path / "o"),
                        "--tolerance", "-0.5"])
    assert "--tolerance" in err
