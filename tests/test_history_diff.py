"""``diff_versions`` / ``station vdiff``: what changed from one version to another."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.io.files import write_mesh, write_ply
from simulators.physics import random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece
from station.cli import main
from station.history import History, NewVersion
from station.history.diff import diff_versions

POINTS = 8000


def scan_file(mesh: trimesh.Trimesh, path: Path, seed: int) -> Path:
    cloud, _ = simulate_scan(mesh, pose=random_rest_pose(mesh, np.random.default_rng(seed)), views=4, seed=seed)
    keep = np.sort(np.random.default_rng(seed).choice(len(cloud), POINTS, replace=False))
    return write_ply(path, cloud.points[keep], cloud.normals[keep])


def test_diff_of_two_versions_finds_the_carve(tmp_path: Path, data_dir: Path) -> None:
    work = Workpiece.from_file(data_dir / "knight.stl")
    point, _, face = trimesh.proximity.closest_point(work.mesh, np.array([[30.0, 21.5, 15.0]]))
    center = point[0] + work.mesh.face_normals[face[0]] * 5.0
    carved = work.carve_sphere(center, radius_mm=8.0)
    data = tmp_path / "data"
    with History(f"sqlite:///{data / 'h.sqlite3'}", data) as history:
        v1 = history.commit(NewVersion(parent=None, trigger="test", files={
            "scan": scan_file(work.mesh, tmp_path / "s1.ply", 1),
            "model": write_mesh(tmp_path / "m1.stl", work.mesh)})).id
        v2 = history.commit(NewVersion(parent=v1, trigger="test", files={
            "scan": scan_file(carved.mesh, tmp_path / "s2.ply", 2),
            "model": write_mesh(tmp_path / "m2.stl", carved.mesh)})).id
        result, paths = diff_versions(history, v1, v2, tmp_path / "diff")
        biggest = max(result.regions, key=lambda r: r.volume)
        assert biggest.kind == "removed"
        # Found where the ball went in (V2's scan is mapped into V1's model frame).
        assert np.linalg.norm(np.asarray(biggest.centroid) - center) < 8.0
        assert set(paths) == {"changes.json", "scan_labels.ply", "deviation.png", "histogram.png"}
        same, _ = diff_versions(history, v2, v2, tmp_path / "same")
        assert same.regions == ()
    config = tmp_path / "station.toml"
    config.write_text(f'[station]\ndata_dir = "{data}"\ndatabase_url = "sqlite:///{data / "h.sqlite3"}"\n')
    assert main(["--config", str(config), "vdiff", "1", "v2", "--out", str(tmp_path / "cli")]) == 0
    written = json.loads((tmp_path / "cli" / "changes.json").read_text())
    assert max(written["regions"], key=lambda r: r["volume"])["kind"] == "removed"
    assert main(["--config", str(config), "vdiff", "1", "9", "--out", str(tmp_path / "x")]) == 1
    # The daemon issue's spelling: ``station diff V1 V2`` with version ids.
    assert main(["--config", str(config), "diff", "v1", "head", "--out", str(tmp_path / "by-diff")]) == 0
    again = json.loads((tmp_path / "by-diff" / "changes.json").read_text())
    assert [r["kind"] for r in again["regions"]] == [r["kind"] for r in written["regions"]]


@pytest.mark.parametrize("engine", ["sqlite", "postgresql"])
@pytest.mark.parametrize("ref", ["head", "v1"])
def test_refs_resolve(tmp_path: Path, ref: str, engine: str, request: pytest.FixtureRequest) -> None:
    (tmp_path / "a.ply").write_bytes(b"x")
    url = f"sqlite:///{tmp_path / 'h.sqlite3'}" if engine == "sqlite" else request.getfixturevalue("pg_url")
    with History(url, tmp_path) as history:
        history.commit(NewVersion(parent=None, trigger="t", files={"scan": tmp_path / "a.ply"}))
        assert history.resolve(ref) == 1
