"""The paper's Algorithm 1 on B-reps: trimmed, area-weighted, outward normals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.cad import parts
from core.cad.faces import describe_faces, exact_face_distance, face_list, signed_surface_distance
from core.cad.sampling import sample_brep


def _sphere(radius_mm: float):
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeSphere

    return BRepPrimAPI_MakeSphere(radius_mm).Shape()


def test_points_lie_on_their_faces_inside_the_trim() -> None:
    shape = parts.holder(hole_radius_mm=5.0)
    sample = sample_brep(shape, count=4000, seed=3)
    assert sample.points.shape == (4000, 3) and sample.face_index.shape == (4000,)
    infos = describe_faces(shape)
    for info in infos:
        on = sample.face_index == info.face_id
        assert np.abs(signed_surface_distance(info, sample.points[on])).max() < 1e-9
    # None of the pierced faces' points fall in the hole (the trim boundary holds).
    hole = next(i for i in infos if i.kind == "cylinder")
    axis = np.asarray(hole.params["axis_direction"])
    # The planes across the axis at the ends of the hole's own samples.
    along = (sample.points[sample.face_index == hole.face_id] - hole.params["axis_point"]) @ axis
    ends = np.asarray(hole.params["axis_point"]) @ axis + np.array([along.min(), along.max()])
    pierced = [i for i in infos if i.kind == "plane" and abs(float(np.dot(i.params["normal"], axis))) > 0.99
               and np.abs(np.asarray(i.params["point"]) @ axis - ends).min() < 0.5]
    assert len(pierced) == 2
    for face in pierced:
        rel = sample.points[sample.face_index == face.face_id] - np.asarray(hole.params["axis_point"])
        radial = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
        assert radial.min() >= hole.params["radius_mm"] - 1e-9
    top = pierced[0]
    # Spot-check against OCP's exact point-to-trimmed-face distance.
    faces = face_list(shape)
    idx = np.flatnonzero(sample.face_index == top.face_id)[:20]
    assert exact_face_distance(faces[top.face_id], sample.points[idx]).max() < 1e-7


def test_share_follows_area_and_normals_point_out() -> None:
    shape = parts.holder()
    sample = sample_brep(shape, density=2.0, seed=0)
    infos = describe_faces(shape)
    areas = np.array([i.area_mm2 for i in infos])
    counts = np.bincount(sample.face_index, minlength=len(infos))
    assert counts.sum() == round(2.0 * areas.sum())
    np.testing.assert_allclose(counts, 2.0 * areas, atol=1.0)
    # Outward: stepping a little along the normal leaves the solid.
    from OCP.BRepClass3d import BRepClass3d_SolidClassifier
    from OCP.gp import gp_Pnt
    from OCP.TopAbs import TopAbs_OUT

    classifier = BRepClass3d_SolidClassifier(shape)
    for p, n in zip(sample.points[::97], sample.normals[::97], strict=True):
        classifier.Perform(gp_Pnt(*(p + 0.01 * n)), 1e-7)
        assert classifier.State() == TopAbs_OUT


def test_uniform_in_space_not_in_uv_on_a_sphere() -> None:
    # Uniform (u, v) on a sphere piles points at the poles; area weighting must not.
    sample = sample_brep(_sphere(10.0), count=20000, seed=1)
    z = sample.points[:, 2] / 10.0
    # Archimedes: z is uniform on [-1, 1] for uniform points on a sphere.
    hist, _ = np.histogram(z, bins=10, range=(-1, 1))
    expected = len(z) / 10
    assert np.abs(hist - expected).max() < 5 * math.sqrt(expected)


def test_same_seed_same_points_and_bad_arguments() -> None:
    shape = parts.box(10, 10, 10)
    a = sample_brep(shape, count=300, seed=7)
    b = sample_brep(shape, count=300, seed=7)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, sample_brep(shape, count=300, seed=8).points)
    with pytest.raises(ValueError):
        sample_brep(shape)
    with pytest.raises(ValueError):
        sample_brep(shape, density=-1.0)
