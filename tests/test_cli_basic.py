"""The ``station`` command's basic sub-commands: register and sample, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from stanford_poses import relative_pose

from core.changes.mesh_distance import MeshDistance
from core.io.files import read_cloud, write_mesh, write_ply
from core.registration.align import MIN_POINTS
from core.registration.icp import rotation_angle_deg
from station.cli import main


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got: {err!r}"
    return lines[0]


@pytest.fixture(scope="module")
def part(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A sampled asymmetric part (mm) and the same part turned upside down and moved."""
    folder = tmp_path_factory.mktemp("part")
    mesh = trimesh.creation.box([40.0, 20.0, 10.0]).union(
        trimesh.creation.cylinder(radius=4.0, height=30.0).apply_translation([14.0, 5.0, 10.0]))
    write_mesh(folder / "part.stl", mesh)
    points, _ = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    turned = np.asarray(points) @ np.diag([1.0, -1.0, -1.0]) + [3.0, 1.0, -2.0]
    write_ply(folder / "scan.ply", turned)
    return folder / "scan.ply", folder / "part.stl"


def test_register_json_is_one_object(part: tuple[Path, Path], capfd: pytest.CaptureFixture[str]) -> None:
    scan, model = part
    assert main(["register", str(scan), str(model), "--json", "--seed", "1"]) == 0
    out, _ = capfd.readouterr()
    assert out.count("\n") == 1 and out.endswith("\n")
    result = json.loads(out)
    transform = np.asarray(result["transform"])
    assert transform.shape == (4, 4)
    # The scan was turned 180° about x: the answer undoes it.
    assert np.allclose(transform[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=5e-3)
    for key in ("rmse", "fitness", "seconds", "candidate", "ambiguous", "ambiguity"):
        assert key in result


def test_register_real_scans_json(data_dir: Path, capfd: pytest.CaptureFixture[str]) -> None:
    # Real scans, where Open3D would warn on stdout if left alone.
    code = main(["register", str(data_dir / "bun090.ply"), str(data_dir / "bun045.ply"), "--json"])
    out, _ = capfd.readouterr()
    assert code == 0
    assert len(out.strip().splitlines()) == 1
    result = json.loads(out)
    assert result["fitness"] > 0.5
    # The published bun.conf poses give the true bun090 -> bun045 transform (metres); they
    # carry ~0.1° / 0.3 mm of residual themselves (measured here: 0.07°, 0.08 mm).
    estimate, truth = np.asarray(result["transform"]), relative_pose(data_dir, "bun090.ply", "bun045.ply")
    assert rotation_angle_deg(estimate, truth) < 0.3
    assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.001  # 1 mm on a 0.24 m scan
    centre = read_cloud(data_dir / "bun090.ply").points.mean(axis=0)
    assert np.linalg.norm((estimate - truth)[:3, :3] @ centre + (estimate - truth)[:3, 3]) < 0.001


def test_register_writes_the_aligned_source(part: tuple[Path, Path], tmp_path: Path,
                                            capfd: pytest.CaptureFixture[str]) -> None:
    scan, model = part
    aligned = tmp_path / "aligned.ply"
    assert main(["register", str(scan), str(model), "-o", str(aligned)]) == 0
    out, err = capfd.readouterr()
    assert "transform (source -> target)" in out and "fitness" in out
    assert "wrote the aligned source" in err
    mesh = trimesh.load(str(model), force="mesh")
    # Open3D's closest points (trimesh.proximity would need the optional rtree).
    distance, _, _ = MeshDistance(mesh).signed(read_cloud(aligned).points[::10])
    assert np.median(np.abs(distance)) < 0.05  # mm, on a 46 mm part


def test_sample_command(part: tuple[Path, Path], tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    out_path = tmp_path / "s.ply"
    assert main(["sample", str(part[1]), "--count", "700", "-o", str(out_path)]) == 0
    cloud = read_cloud(out_path)
    assert len(cloud) == 700 and cloud.normals is not None and "face_id" in cloud.fields
    assert "wrote 700 points" in capfd.readouterr().err


def test_different_object_fails_with_exit_1(part: tuple[Path, Path], tmp_path: Path,
                                            capfd: pytest.CaptureFixture[str]) -> None:
    ball = tmp_path / "ball.stl"
    write_mesh(ball, trimesh.creation.icosphere(3, radius=20.0))
    assert main(["register", str(part[0]), str(ball), "--json"]) == 1
    out, err = capfd.readouterr()
    assert out == ""
    assert one_line(err).startswith("station: registration failed: ")


def _bad_inputs(folder: Path) -> dict[str, tuple[Path, str]]:
    (folder / "empty.xyz").write_text("")
    (folder / "nan.xyz").write_text("0 0 0\n" * 40 + "1 nan 2\n")
    (folder / "few.xyz").write_text("".join(f"{i} {i * i} {i % 3}\n" for i in range(MIN_POINTS - 1)))
    (folder / "cloud.foo").write_text("1 2 3\n")
    (folder / "garbage.ply").write_bytes(b"\x00\x01 definitely not a ply\n")
    (folder / "folder.ply").mkdir()
    return {
        "missing": (folder / "missing.ply", "no such file"),
        "directory": (folder / "folder.ply", "is a directory"),
        "unknown format": (folder / "cloud.foo", "unknown format"),
        "empty": (folder / "empty.xyz", "empty file"),
        "nan": (folder / "nan.xyz", "NaN or infinite"),
        "too few points": (folder / "few.xyz", "registration needs at least"),
        "unreadable": (folder / "garbage.ply", "unreadable PLY"),
    }


@pytest.mark.parametrize("case", ["missing", "directory", "unknown format", "empty", "nan",
                                  "too few points", "unreadable"])
@pytest.mark.parametrize("json_flag", [False, True])
def test_bad_input_is_one_line_exit_2(part: tuple[Path, Path], tmp_path: Path, case: str,
                                      json_flag: bool, capfd: pytest.CaptureFixture[str]) -> None:
    bad, problem = _bad_inputs(tmp_path)[case]
    argv = ["register", str(bad), str(part[1])] + (["--json"] if json_flag else [])
    assert main(argv) == 2
    out, err = capfd.readouterr()
    assert out == ""
    line = one_line(err)
    assert line.startswith("station: error: ") and str(bad) in line and problem in line


def test_bad_target_is_named(part: tuple[Path, Path], tmp_path: Path,
                             capfd: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere.pcd"
    assert main(["register", str(part[0]), str(missing)]) == 2
    assert str(missing) in one_line(capfd.readouterr().err)


def test_no_command_is_usage_error(capfd: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage" in capfd.readouterr().err


def test_a_command_imports_only_what_it_needs() -> None:
    # `station status` must answer fast: the geometry stack is not imported for it.
    code = ("import sys\nfrom station.cli import main\n"
            "try:\n    main(['--config', '/nonexistent.toml', 'status'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('open3d', 'trimesh', 'scipy') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stderr
    # Every command is still listed by --help.
    listed = subprocess.run([sys.executable, "-m", "station.cli", "--help"], capture_output=True, text=True,
                            timeout=120, cwd=Path(__file__).resolve().parents[1]).stdout
    assert all(name in listed for name in ("register", "diff", "reflect", "run", "demo", "scan-once", "web"))


def test_register_onto_noise_is_refused(data_dir: Path, tmp_path: Path,
                                        capfd: pytest.CaptureFixture[str]) -> None:
    # Issue 16: the knight's points onto random points filling its bounding box
    # once exited 0 with fitness 1.0 (every point has noise nearby).
    knight = trimesh.load(str(data_dir / "knight.stl"), force="mesh")
    points, _ = trimesh.sample.sample_surface(knight, 3000, seed=5)
    write_ply(tmp_path / "knight3k.ply", np.asarray(points))
    lo, hi = knight.bounds
    write_ply(tmp_path / "noise.ply", lo + np.random.default_rng(6).random((200_000, 3)) * (hi - lo))
    code = main(["register", str(tmp_path / "knight3k.ply"), str(tmp_path / "noise.ply"), "--json",
                 "-o", str(tmp_path / "aligned.ply")])
    out, err = capfd.readouterr()
    assert code == 1 and out == ""
    line = one_line(err)
    assert line.startswith(f"station: registration failed: {tmp_path / 'noise.ply'}: ")
    assert "target mostly noise" in line
    assert not (tmp_path / "aligned.ply").exists()
