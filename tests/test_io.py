"""Readers (every supported format) and the PLY writer's extra properties."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from core.errors import InputError, UnsupportedFormatError
from core.io.files import read_cloud, read_geometry, read_mesh, write_mesh, write_ply

RNG = np.random.default_rng(0)
POINTS = RNG.random((50, 3))
NORMALS = RNG.normal(size=(50, 3))
NORMALS /= np.linalg.norm(NORMALS, axis=1, keepdims=True)


def ascii_ply(path: Path, header_extra: str = "", body_extra: str = "", faces: str = "") -> Path:
    lines = ["ply", "format ascii 1.0", header_extra, f"element vertex {len(POINTS)}",
             "property float x", "property float y", "property float z"]
    if faces:
        lines += [f"element face {faces.count(chr(10))}", "property list uchar int vertex_indices"]
    lines = [line for line in lines if line]
    body = "\n".join(" ".join(f"{v:.7g}" for v in p) for p in POINTS)
    path.write_text("\n".join(lines) + "\nend_header\n" + body + "\n" + faces + body_extra)
    return path


# -- point clouds --------------------------------------------------------------------

@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_with_extra_properties(tmp_path: Path, binary: bool) -> None:
    distance = RNG.random(50)
    region = RNG.integers(0, 5, 50)
    path = write_ply(tmp_path / "c.ply", POINTS, NORMALS, {"distance": distance, "region": region},
                     binary=binary)
    cloud = read_cloud(path)
    assert np.allclose(cloud.points, POINTS, atol=1e-6)
    assert np.allclose(cloud.normals, NORMALS, atol=1e-6)
    assert np.allclose(cloud.fields["distance"], distance, atol=1e-6)
    assert np.array_equal(cloud.fields["region"], region)
    assert cloud.fields["region"].dtype.kind == "i"


def test_written_ply_opens_in_plyfile_and_open3d(tmp_path: Path) -> None:
    # CloudCompare and MeshLab read standard PLY scalar properties; plyfile and
    # Open3D stand in for them here.
    import open3d as o3d
    from plyfile import PlyData

    path = write_ply(tmp_path / "c.ply", POINTS, NORMALS, {"distance": np.arange(50.0)})
    vertex = PlyData.read(str(path))["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "nx", "ny", "nz", "distance"]
    assert np.allclose(vertex["distance"], np.arange(50.0))
    pcd = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(pcd.points), POINTS, atol=1e-6)
    assert pcd.has_normals()


def test_write_ply_is_atomic_and_checks_shapes(tmp_path: Path) -> None:
    path = tmp_path / "c.ply"
    write_ply(path, POINTS)
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]  # no temporary left behind
    with pytest.raises(ValueError, match="property 'd' has 3 values"):
        write_ply(path, POINTS, properties={"d": np.zeros(3)})
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        write_ply(path, np.zeros((4, 2)))


def test_range_image_ply_is_a_cloud(tmp_path: Path) -> None:
    # Stanford-style: obj_info is_mesh 0 and a range_grid element: a scan, not a mesh.
    grid = "\n".join(f"1 {i}" for i in range(len(POINTS))) + "\n"
    path = tmp_path / "scan.ply"
    lines = ["ply", "format ascii 1.0", "obj_info is_mesh 0", f"element vertex {len(POINTS)}",
             "property float x", "property float y", "property float z",
             f"element range_grid {len(POINTS)}", "property list uchar int vertex_indices", "end_header"]
    body = "\n".join(" ".join(f"{v:.7g}" for v in p) for p in POINTS)
    path.write_text("\n".join(lines) + "\n" + body + "\n" + grid)
    geometry = read_geometry(path)
    assert geometry.kind == "cloud"
    assert np.allclose(geometry.cloud.points, POINTS, atol=1e-6)


def test_stanford_scan_reads_as_cloud(data_dir: Path) -> None:
    geometry = read_geometry(data_dir / "bun000.ply")
    assert geometry.kind == "cloud"
    assert len(geometry.cloud) == 40256
    extent = np.ptp(geometry.cloud.points, axis=0)
    assert (extent < 0.2).all() and (extent > 0.05).all()  # metres


def test_ascii_ply_with_faces_is_a_mesh(tmp_path: Path) -> None:
    faces = "3 0 1 2\n4 3 4 5 6\n"  # a quad is split into two triangles
    mesh = read_mesh(ascii_ply(tmp_path / "m.ply", faces=faces))
    assert mesh.faces.tolist() == [[0, 1, 2], [3, 4, 5], [3, 5, 6]]


def test_pcd(tmp_path: Path) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS))
    pcd.normals = o3d.utility.Vector3dVector(NORMALS)
    path = tmp_path / "c.pcd"
    o3d.io.write_point_cloud(str(path), pcd, write_ascii=True)
    cloud = read_cloud(path)
    assert np.allclose(cloud.points, POINTS, atol=1e-6)
    assert np.allclose(cloud.normals, NORMALS, atol=1e-6)


@pytest.mark.parametrize(("suffix", "sep", "header"), [(".xyz", " ", ""), (".csv", ",", "x,y,z\n")])
def test_text_points(tmp_path: Path, suffix: str, sep: str, header: str) -> None:
    path = tmp_path / f"c{suffix}"
    path.write_text(header + "\n".join(sep.join(f"{v:.9g}" for v in p) for p in POINTS) + "\n")
    assert np.allclose(read_cloud(path).points, POINTS)


# -- meshes --------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".stl", ".obj", ".off", ".3mf", ".ply"])
def test_mesh_formats(tmp_path: Path, suffix: str) -> None:
    box = trimesh.creation.box([1.0, 2.0, 3.0])
    path = write_mesh(tmp_path / f"box{suffix}", box)
    mesh = read_mesh(path)
    assert read_geometry(path).kind == "mesh"
    assert mesh.area == pytest.approx(box.area, rel=1e-5)
    assert np.allclose(mesh.bounds, box.bounds, atol=1e-5)


def test_knight_stl_in_millimetres(data_dir: Path) -> None:
    mesh = read_mesh(data_dir / "knight.stl")
    assert len(mesh.faces) == 62500
    assert 25 < mesh.extents.max() < 70  # millimetres


# -- bad input: one line naming the file ----------------------------------------------

def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.ply: no such file"):
        read_geometry(tmp_path / "nope.ply")


def test_directory(tmp_path: Path) -> None:
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        read_geometry(tmp_path / "d.ply")


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "e.xyz").write_text("")
    with pytest.raises(InputError, match=r"e\.xyz: empty file"):
        read_geometry(tmp_path / "e.xyz")


def test_unknown_format(tmp_path: Path) -> None:
    (tmp_path / "c.foo").write_text("1 2 3\n")
    with pytest.raises(UnsupportedFormatError, match=r"c\.foo: unknown format '\.foo'"):
        read_geometry(tmp_path / "c.foo")


def test_non_finite_coordinates(tmp_path: Path) -> None:
    (tmp_path / "n.xyz").write_text("0 0 0\n1 nan 2\ninf 1 1\n")
    with pytest.raises(InputError, match="2 points have NaN or infinite"):
        read_geometry(tmp_path / "n.xyz")


def test_garbage_ply(tmp_path: Path) -> None:
    (tmp_path / "g.ply").write_bytes(b"this is not a ply file at all\n")
    with pytest.raises(InputError, match=r"g\.ply: unreadable PLY"):
        read_geometry(tmp_path / "g.ply")


def test_truncated_ascii_ply(tmp_path: Path) -> None:
    path = ascii_ply(tmp_path / "t.ply")
    path.write_text("\n".join(path.read_text().splitlines()[:-10]) + "\n")
    with pytest.raises(InputError, match=r"t\.ply: PLY vertex element is cut short"):
        read_geometry(path)


def test_text_with_words(tmp_path: Path) -> None:
    (tmp_path / "w.xyz").write_text("1 2 3\n4 five 6\n")
    with pytest.raises(InputError, match="line 2 is not numbers"):
        read_geometry(tmp_path / "w.xyz")


def test_cloud_is_not_a_mesh(tmp_path: Path) -> None:
    path = write_ply(tmp_path / "c.ply", POINTS)
    with pytest.raises(InputError, match="holds a point cloud, not a mesh"):
        read_mesh(path)


# -- bad files the readers name precisely (issue 16) ---------------------------------------

def _binary_stl(triangles: np.ndarray, declared: int | None = None, header: bytes = b"binary") -> bytes:
    tris = np.asarray(triangles, dtype="<f4").reshape(-1, 3, 3)
    record = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["v"] = tris
    count = len(tris) if declared is None else declared
    return header.ljust(80, b" ") + np.uint32(count).tobytes() + record.tobytes()


TETRA = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)[
    np.array([(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)])]


def test_binary_stl_whose_header_says_solid_still_reads(tmp_path: Path) -> None:
    # Some exporters start a binary header with "solid": the size decides.
    path = tmp_path / "solid_header.stl"
    path.write_bytes(_binary_stl(TETRA, header=b"solid exported by something"))
    assert len(read_mesh(path).faces) == 4


@pytest.mark.parametrize(("data", "problem"), [
    (_binary_stl(TETRA)[:84 + 50 + 7], "binary STL cut short: it declares 4 triangles, the file holds 1.14"),
    (_binary_stl(TETRA, declared=1000), "binary STL cut short: it declares 1000 triangles, the file holds 4"),
    (_binary_stl(np.concatenate([TETRA] * 3), declared=2), "binary STL triangle count is wrong: it declares 2"),
    (_binary_stl(TETRA)[:60], "less than its 84-byte header"),
    (_binary_stl(np.repeat(TETRA[:, :1], 3, axis=1)), "zero surface area (all 4 triangles degenerate)"),
    (_binary_stl(TETRA * 1e30), "beyond any physical size"),
])
def test_bad_stl_says_what_is_wrong(tmp_path: Path, data: bytes, problem: str) -> None:
    path = tmp_path / "bad.stl"
    path.write_bytes(data)
    with pytest.raises(InputError, match=r"bad\.stl: ") as info:
        read_geometry(path)
    assert problem in str(info.value)


def test_negative_and_impossible_ply_counts(tmp_path: Path) -> None:
    text = ascii_ply(tmp_path / "a.ply").read_text()
    (tmp_path / "neg.ply").write_text(text.replace(f"element vertex {len(POINTS)}", "element vertex -3"))
    with pytest.raises(InputError, match=r"neg\.ply: PLY header declares a negative count for element 'vertex'"):
        read_geometry(tmp_path / "neg.ply")
    write_ply(tmp_path / "b.ply", POINTS)
    data = (tmp_path / "b.ply").read_bytes()
    (tmp_path / "huge.ply").write_bytes(data.replace(f"element vertex {len(POINTS)}".encode(),
                                                     b"element vertex 99999999999"))
    with pytest.raises(InputError, match=r"huge\.ply: binary PLY cut short: .*99999999999 vertex"):
        read_geometry(tmp_path / "huge.ply")


def test_pcd_declaring_more_points_than_it_holds(tmp_path: Path) -> None:
    body = "".join(f"{x} {y} {z}\n" for x, y, z in POINTS.tolist())
    (tmp_path / "huge.pcd").write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 10000000000\nHEIGHT 1\n"
        "POINTS 10000000000\nDATA ascii\n" + body)
    with pytest.raises(InputError, match=r"huge\.pcd: PCD header declares 10000000000 points"):
        read_geometry(tmp_path / "huge.pcd")


def test_links_and_degenerate_clouds(tmp_path: Path) -> None:
    (tmp_path / "loop.ply").symlink_to("loop.ply")
    with pytest.raises(InputError, match=r"loop\.ply: symbolic link loop"):
        read_geometry(tmp_path / "loop.ply")
    (tmp_path / "dangling.ply").symlink_to(tmp_path / "nowhere.ply")
    with pytest.raises(InputError, match=r"dangling\.ply: no such file \(a symbolic link to nothing\)"):
        read_geometry(tmp_path / "dangling.ply")
    (tmp_path / "same.xyz").write_text("1 2 3\n" * 100)
    with pytest.raises(InputError, match=r"same\.xyz: all 100 points coincide"):
        read_geometry(tmp_path / "same.xyz")
    (tmp_path / "far.xyz").write_text("".join(f"{x} {y} {z}\n" for x, y, z in (POINTS * 1e7).tolist()))
    with pytest.raises(InputError, match=r"far\.xyz: coordinates up to .*beyond any physical size"):
        read_geometry(tmp_path / "far.xyz")


def test_garbage_3mf_is_unreadable_not_a_crash(tmp_path: Path) -> None:
    (tmp_path / "g.3mf").write_bytes(b"PK\x03\x04" + bytes(range(256)) * 4)
    with pytest.raises(InputError, match=r"g\.3mf: unreadable 3MF file"):
        read_geometry(tmp_path / "g.3mf")
