"""The paper's experiment and its siblings: scan a changed part, offset the faces.

Every case scans the truly changed solid on the simulated bench (0.1 mm
noise), registers or takes a stated pose, and checks the updated B-rep
against the known change: the moved face within 0.05 mm, every other face
within 0.01 mm of where it was, the solid valid.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from core.cad import parts
from core.cad.faces import describe_faces
from core.cad.offset import match_faces, moved_info, offset_faces
from core.cad.reflect import reflect_step
from core.cad.step import brep_geometry, read_step_geometry, write_step
from core.errors import InputError
from core.types import Geometry
from simulators.physics import simulate_scan

#: Points kept from each simulated scan: enough for every visible face,
#: few enough for a test of seconds.
SCAN_POINTS = 12_000


@pytest.fixture(scope="module")
def holder() -> Geometry:
    return brep_geometry(parts.holder(hole_radius_mm=5.0))


def _face(geometry: Geometry, kind: str, **want: float) -> int:
    for info in describe_faces(geometry.brep):
        if info.kind != kind:
            continue
        p = info.params
        if all(abs((p["normal"][2] if k == "normal_z" else p[k]) - v) < 1e-9 for k, v in want.items()):
            return info.face_id
    raise AssertionError(f"no {kind} face with {want}")


def _scan(shape, *, seed: int, pose: np.ndarray | None = None, points: int = SCAN_POINTS):
    mesh = brep_geometry(shape).mesh
    cloud, pose = simulate_scan(mesh, pose=pose, seed=seed, profile="nextengine-macro")
    keep = np.sort(np.random.default_rng(seed).choice(len(cloud), min(points, len(cloud)), replace=False))
    return cloud.subset(keep), pose


def _standing(angle_deg: float) -> np.ndarray:
    """On its bottom face, turned about the vertical, lifted 0.5 mm."""
    a = math.radians(angle_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    pose[:3, 3] = [-15.0, -12.0, 0.5]
    return pose


def _check_result(result, model: Geometry, truth_offsets: dict[int, float], tmp_path: Path) -> None:
    """Moved faces within 0.05 mm, the rest within 0.01 mm, valid, written and re-read."""
    assert result.report["valid"]
    out = result.write(tmp_path / "updated.step")
    assert out.exists() and result.histograms and all(p.exists() for p in result.histograms)
    reread = read_step_geometry(out)
    before = describe_faces(model.brep)
    expected = [moved_info(info, truth_offsets.get(info.face_id, 0.0)) for info in before]
    matches, deviation = match_faces(expected, describe_faces(reread.brep), size_mm=60.0)
    assert len(matches) == len(before)
    for face_id, dev in deviation.items():
        limit = 0.05 if face_id in truth_offsets else 0.01
        assert dev < limit, f"face {face_id} is {dev:.4f} mm from the truth (limit {limit})"
    assert set(result.report["offsets"]) == {str(f) for f in truth_offsets}


def test_filed_hole_in_a_random_pose(holder: Geometry, tmp_path: Path) -> None:
    # The paper's experiment: the hole filed 2.3 mm wider, scanned in a random pose.
    filed = parts.holder(hole_radius_mm=7.3)
    scan, _ = _scan(filed, seed=3)
    result = reflect_step(holder, scan, seed=0)
    hole = _face(holder, "cylinder")
    _check_result(result, holder, {hole: -2.3}, tmp_path)
    entry = result.report["faces"][hole]
    assert entry["after"]["radius_mm"] == pytest.approx(7.3, abs=0.05)
    json.dumps(result.report)  # the --json output of ``station reflect``
    assert entry["peak_confidence"] > 0.9 and entry["points_used"] > 100
    assert not [u for u in result.report["unexplained"] if u["points"] > 0.01 * len(scan)]


def test_filed_hole_from_two_placements(holder: Geometry, tmp_path: Path) -> None:
    """Two scans of the filed holder in different poses, aligned one by one and reflected together."""
    from core.reflect.placements import merge_placements

    filed = parts.holder(hole_radius_mm=7.3)
    scans = [_scan(filed, seed=seed)[0] for seed in (3, 4)]
    merged = merge_placements(holder, scans)
    assert len(merged.cloud) == sum(len(s) for s in scans)
    result = reflect_step(holder, merged.cloud, seed=0)
    _check_result(result, holder, {_face(holder, "cylinder"): -2.3}, tmp_path)


def test_top_sanded_down(holder: Geometry, tmp_path: Path) -> None:
    top = _face(holder, "plane", normal_z=1.0, offset_mm=36.0)
    sanded = offset_faces(holder.brep, {top: -1.0}).shape
    scan, _ = _scan(sanded, seed=5, pose=_standing(35.0))
    result = reflect_step(holder, scan, seed=0)
    _check_result(result, holder, {top: -1.0}, tmp_path)


def test_large_face_built_up_while_standing_on_the_bottom(holder: Geometry, tmp_path: Path) -> None:
    # The base's top is most of what faces up: registration alone follows it,
    # the consensus of faces puts the change back on it.
    base_top = _face(holder, "plane", normal_z=1.0, offset_mm=8.0)
    built = offset_faces(holder.brep, {base_top: 0.8}).shape
    scan, _ = _scan(built, seed=7, pose=_standing(-50.0))
    result = reflect_step(holder, scan, seed=0)
    _check_result(result, holder, {base_top: 0.8}, tmp_path)


def test_free_form_dent_is_reported_not_forced(holder: Geometry, tmp_path: Path) -> None:
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeSphere
    from OCP.gp import gp_Pnt

    # A 2 mm deep spherical dent in the base's top face: no offset explains it.
    centre = (28.0, 14.0, 8.0 + 4.0 - 2.0)
    dented = parts.only_solid(BRepAlgoAPI_Cut(holder.brep, BRepPrimAPI_MakeSphere(gp_Pnt(*centre), 4.0).Shape()).Shape())
    # A dent 7 mm across covers ~40 of 12000 points, below the four averaging discs a region
    # needs; at 20000 points (still a fifth of the scan) it is a region of ~150 points.
    scan, pose = _scan(dented, seed=11, pose=_standing(20.0), points=20_000)
    result = reflect_step(holder, scan, transform=np.linalg.inv(pose))
    assert result.report["offsets"] == {}
    removed = [u for u in result.report["unexplained"] if u["kind"] == "removed"]
    assert removed, result.report["unexplained"]
    big = removed[0]
    assert np.linalg.norm(np.subtract(big["centroid"][:2], centre[:2])) < 2.0
    assert 1.0 < big["max_depth"] < 3.0
    # The written model is the original, untouched.
    out = result.write(tmp_path / "same.step")
    assert parts.volume_mm3(read_step_geometry(out).brep) == pytest.approx(parts.volume_mm3(holder.brep), rel=1e-9)


def test_glued_on_block_is_a_new_feature_not_an_offset(holder: Geometry) -> None:
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Fuse
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.gp import gp_Trsf, gp_Vec

    # A 6 x 8 x 3 mm block glued on the base's top: new faces, material added.
    move = gp_Trsf()
    move.SetTranslation(gp_Vec(24.0, 6.0, 8.0))
    block = BRepBuilderAPI_Transform(parts.box(6.0, 8.0, 3.0), move, True).Shape()
    glued = parts.only_solid(BRepAlgoAPI_Fuse(holder.brep, block).Shape())
    scan, pose = _scan(glued, seed=13, pose=_standing(10.0))
    result = reflect_step(holder, scan, transform=np.linalg.inv(pose))
    assert result.report["offsets"] == {}
    added = [u for u in result.report["unexplained"] if u["kind"] == "added"]
    assert added, result.report["unexplained"]
    centroid = np.asarray(added[0]["centroid"])
    assert np.all(centroid >= [24.0 - 1.0, 6.0 - 1.0, 8.0]) and np.all(centroid <= [30.0 + 1.0, 14.0 + 1.0, 11.5])


def test_a_mesh_is_refused(holder: Geometry) -> None:
    mesh_only = Geometry(path=Path("part.stl"), mesh=holder.mesh)
    cloud = holder.mesh.sample(500)
    from core.types import PointCloud

    with pytest.raises(InputError, match=r"part\.stl"):
        reflect_step(mesh_only, PointCloud(points=np.asarray(cloud)))


def test_write_step_round_trip_of_offset_shape(holder: Geometry, tmp_path: Path) -> None:
    hole = _face(holder, "cylinder")
    shape = offset_faces(holder.brep, {hole: -2.3}).shape
    again = read_step_geometry(write_step(tmp_path / "filed.step", shape))
    radius = next(i.params["radius_mm"] for i in describe_faces(again.brep) if i.kind == "cylinder")
    assert radius == pytest.approx(7.3, abs=1e-9)
