"""A corpus of bad input files, generated (seeded) into a folder.

Each entry is a file (or directory, or symlink) no file command may accept:
:func:`write_corpus` returns ``{name: path}``. The classes: empty files,
wrong magic, random bytes under every suffix, truncated or miscounted
binary STL and PLY, PLY headers that lie (negative or huge counts), NaN and
infinite coordinates, non-UTF-8 text, directories and symlink loops named
like files, STEP files without a solid, meshes whose faces all have zero
area, coincident, collinear and planar clouds, coordinates of 1e30 or past
any physical size.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

SUFFIXES = (".stl", ".ply", ".obj", ".off", ".3mf", ".step", ".xyz", ".pcd", ".csv")


def _binary_stl(triangles: np.ndarray, declared: int | None = None) -> bytes:
    """Binary STL bytes of ``(n, 3, 3)`` triangles, with ``declared`` as its count."""
    tris = np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3)
    count = len(tris) if declared is None else declared
    record = np.zeros(len(tris), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["v"] = tris
    return b"fuzz".ljust(80, b" ") + struct.pack("<I", count) + record.tobytes()


def _tetra(scale: float = 10.0) -> np.ndarray:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) * scale
    faces = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]
    return v[np.array(faces)]


def _ascii_ply(points: np.ndarray, vertex_count: str | None = None, faces: str = "") -> bytes:
    n = vertex_count if vertex_count is not None else str(len(points))
    header = f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
    if faces:
        header += f"element face {faces.count(chr(10))}\nproperty list uchar int vertex_indices\n"
    body = "".join(f"{x} {y} {z}\n" for x, y, z in np.asarray(points).tolist())
    return (header + "end_header\n" + body + faces).encode()


def _binary_ply(points: np.ndarray, vertex_count: int | None = None, cut: int = 0) -> bytes:
    n = len(points) if vertex_count is None else vertex_count
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    body = np.asarray(points, dtype="<f4").tobytes()
    return header + (body[:-cut] if cut else body)


def _xyz(points: np.ndarray) -> bytes:
    return "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(points, dtype=np.float64).tolist()).encode()


def _pcd(points: np.ndarray, declared: int | None = None) -> bytes:
    n = len(points) if declared is None else declared
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA ascii\n")
    return header.encode() + _xyz(points)


_STEP_HEAD = ("ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION((''),'2;1');\nFILE_NAME('f','2026-01-01',(''),(''),'','','');\n"
              "FILE_SCHEMA(('AUTOMOTIVE_DESIGN'));\nENDSEC;\nDATA;\n")


def _generators(rng: np.random.Generator) -> dict[str, Callable[[Path], None]]:
    good = rng.random((200, 3)) * [40.0, 20.0, 10.0]
    line = np.outer(np.linspace(0.0, 50.0, 300), [1.0, 2.0, 0.5])
    plane = np.column_stack([rng.random(400) * 50, rng.random(400) * 30, np.zeros(400)]) @ \
        np.array([[1, 0, 0], [0, 0.6, 0.8], [0, -0.8, 0.6]])
    zero_area = np.repeat(rng.random((30, 1, 3)) * 10, 3, axis=1)  # all three corners equal
    sliver = np.stack([rng.random((30, 3)) * 10] * 2 + [np.zeros((30, 3))], axis=1)
    sliver[:, 2] = 0.5 * (sliver[:, 0] + sliver[:, 1])  # collinear corners: zero area too
    gens: dict[str, Callable[[Path], None]] = {}

    def put(name: str, data: bytes) -> None:
        gens[name] = lambda p, data=data: p.write_bytes(data)

    for suffix in SUFFIXES:
        put(f"empty{suffix}", b"")
        put(f"garbage{suffix}", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    put("whitespace.xyz", b"   \n\n\t\n")
    put("nonutf8.xyz", b"\xff\xfe\xfa 1 2 3\n\xc3\x28 4 5 6\n")
    put("nonutf8.obj", b"v \xff\xfe 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    put("nonutf8.ply", b"ply\nformat ascii 1.0\ncomment \xff\xfe\nelement vertex 1\n\xc3\x28\nend_header\n1 2 3\n")
    put("wrong_magic.ply", b"plx\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n2\n3\n")
    put("wrong_magic.pcd", b"NOT A PCD\n" + _xyz(good))
    put("wrong_magic.step", b"ISO-10303-99;\nthis is not step\n")
    put("header_only.stl", _binary_stl(np.zeros((0, 3, 3)))[:80])
    put("no_triangles.stl", _binary_stl(np.zeros((0, 3, 3))))
    put("truncated.stl", _binary_stl(_tetra())[:84 + 50 * 2 + 7])
    put("count_too_big.stl", _binary_stl(_tetra(), declared=1000))
    put("count_too_small.stl", _binary_stl(np.concatenate([_tetra()] * 5), declared=3))
    put("ascii_empty_solid.stl", b"solid x\nendsolid x\n")
    put("ascii_cut.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0")
    put("zero_area.stl", _binary_stl(zero_area))
    put("sliver.stl", _binary_stl(sliver))
    put("zero_area.obj", "".join(f"v {x} {y} {z}\n" for x, y, z in zero_area.reshape(-1, 3)).encode()
        + "".join(f"f {3 * i + 1} {3 * i + 2} {3 * i + 3}\n" for i in range(len(zero_area))).encode())
    put("zero_area.ply", _ascii_ply(zero_area.reshape(-1, 3),
                                    faces="".join(f"3 {3 * i} {3 * i + 1} {3 * i + 2}\n" for i in range(30))))
    put("huge_coords.stl", _binary_stl(_tetra(1e30)))
    put("beyond_physical.stl", _binary_stl(_tetra(1e9)))
    put("nan.stl", _binary_stl(np.where(_tetra() > 5, np.nan, _tetra())))
    put("obj_bad_index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    put("obj_no_faces.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    put("off_bad.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n")
    put("ply_negative_count.ply", _ascii_ply(good, vertex_count="-5"))
    put("ply_negative_count_bin.ply", _binary_ply(good, vertex_count=-5))
    put("ply_huge_count.ply", _ascii_ply(good, vertex_count="1000000000000"))
    put("ply_huge_count_bin.ply", _binary_ply(good, vertex_count=10**12))
    put("ply_truncated_bin.ply", _binary_ply(good, cut=13))
    put("ply_no_end_header.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n1\n")
    put("ply_no_vertex.ply", b"ply\nformat ascii 1.0\nelement thing 1\nproperty float a\nend_header\n1\n")
    put("ply_no_z.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        b"end_header\n1 2\n")
    put("ply_face_out_of_range.ply", _ascii_ply(good[:3], faces="3 0 1 7\n"))
    put("ply_nan.ply", _binary_ply(np.where(good > 30, np.nan, good)))
    put("ply_inf.ply", _ascii_ply(np.where(good > 30, np.inf, good)))
    put("ply_huge_coords.ply", _binary_ply(good * 1e30))
    put("ply_coincident.ply", _binary_ply(np.repeat(good[:1], 500, axis=0)))
    put("ply_bad_format.ply", b"ply\nformat weird 9.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    put("nan.xyz", _xyz(np.where(good > 35, np.nan, good)))
    put("inf.xyz", _xyz(np.where(good > 35, np.inf, good)))
    put("huge_coords.xyz", _xyz(good * 1e30))
    put("beyond_physical.xyz", _xyz(good + 5e6))
    put("overflow.xyz", b"1e400 2 3\n" * 50)
    put("coincident.xyz", _xyz(np.repeat([[1.0, 2.0, 3.0]], 500, axis=0)))
    put("duplicated.csv", b"x,y,z\n" + _xyz(np.repeat(good[:2], 300, axis=0)).replace(b" ", b","))
    put("collinear.xyz", _xyz(line))
    put("planar.xyz", _xyz(plane))
    put("two_columns.xyz", b"1 2\n3 4\n5 6\n")
    put("text.xyz", b"hello world\nthis is text\n1 2 3\nfoo bar baz\n")
    put("huge_count.pcd", _pcd(good, declared=10**10))
    put("nan.pcd", _pcd(np.where(good > 35, np.nan, good)))
    put("coincident.pcd", _pcd(np.repeat(good[:1], 300, axis=0)))
    put("step_no_solid.step", (_STEP_HEAD + "#1=CARTESIAN_POINT('',(0.,0.,0.));\nENDSEC;\nEND-ISO-10303-21;\n").encode())
    put("step_header_only.step", (_STEP_HEAD + "ENDSEC;\nEND-ISO-10303-21;\n").encode())
    put("step_cut.step", (_STEP_HEAD + "#1=CARTESIAN_POINT('',(0.,0.").encode())
    put("not_zip.3mf", b"PK\x03\x04" + rng.integers(0, 256, 500, dtype=np.uint8).tobytes())
    gens["directory.ply"] = lambda p: p.mkdir()
    gens["directory.stl"] = lambda p: p.mkdir()
    gens["directory.step"] = lambda p: p.mkdir()
    gens["symlink_loop.ply"] = lambda p: p.symlink_to(p.name)
    gens["dangling_link.stl"] = lambda p: p.symlink_to(p.parent / "nowhere.stl")
    return gens


def write_corpus(folder: Path, seed: int = 16) -> dict[str, Path]:
    """Write every bad file into ``folder``; ``{name: path}``."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = {}
    for name, make in _generators(rng).items():
        path = folder / name
        make(path)
        paths[name] = path
    return paths


CORPUS_NAMES = tuple(_generators(np.random.default_rng(0)))
