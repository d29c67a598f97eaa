"""Small manifold3d helpers the part and change generators build with (mm).

Every solid the generators hand out passes :func:`checked`: a valid
manifold, not empty, positive volume, one piece. A draw that breaks one of
those is redrawn by the caller, never repaired.
"""

from __future__ import annotations

import math

import manifold3d as mf
import numpy as np
import trimesh

from core.mesh.solid import from_manifold, to_manifold

#: Largest chord error of a round tool or feature, mm (sets polygon counts).
CHORD_MM = 0.02


class GenerationError(ValueError):
    """A drawn solid is not a usable part or change (the caller redraws)."""


def segments(radius_mm: float, lo: int = 24, hi: int = 160) -> int:
    """Polygon count that keeps the chord error of a circle under :data:`CHORD_MM`."""
    ratio = min(CHORD_MM / max(radius_mm, 1e-9), 1.0)
    n = math.pi / math.acos(1.0 - ratio) if ratio < 1.0 else lo
    return int(min(max(math.ceil(n), lo), hi))


def mesh_of(solid: mf.Manifold) -> trimesh.Trimesh:
    """The solid as a trimesh, vertices and faces exactly as manifold3d made them."""
    return from_manifold(solid)


def solid_of(mesh: trimesh.Trimesh) -> mf.Manifold:
    """A manifold3d solid of a closed mesh (raises core's NotManifoldError if it is not one)."""
    return to_manifold(mesh)


def checked(solid: mf.Manifold, what: str) -> mf.Manifold:
    """``solid`` if it is a valid, non-empty, single-piece solid; else GenerationError."""
    if solid.status() != mf.Error.NoError:
        raise GenerationError(f"{what}: manifold3d status {solid.status().name}")
    if solid.is_empty() or solid.volume() <= 0.0:
        raise GenerationError(f"{what}: empty solid")
    pieces = solid.decompose()
    if len(pieces) != 1:
        raise GenerationError(f"{what}: {len(pieces)} pieces")
    return solid


def frame(z_axis: np.ndarray, spin_rad: float = 0.0) -> np.ndarray:
    """A rotation (3, 3) whose third column is ``z_axis``, turned ``spin_rad`` about it."""
    z = np.asarray(z_axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(spin_rad), math.sin(spin_rad)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def placed(solid: mf.Manifold, rotation: np.ndarray, origin: np.ndarray) -> mf.Manifold:
    """``solid`` rotated by ``rotation`` (3, 3), then moved to ``origin`` (3,)."""
    return solid.transform(np.column_stack([np.asarray(rotation, float), np.asarray(origin, float)]))


def ball(center: np.ndarray, radius_mm: float) -> mf.Manifold:
    """A polygonal ball scaled to the true ball's volume."""
    n = segments(radius_mm, hi=96)
    solid = mf.Manifold.sphere(radius_mm, n)
    scale = (4.0 / 3.0 * math.pi * radius_mm**3 / solid.volume()) ** (1.0 / 3.0)
    return solid.scale([scale] * 3).translate(list(map(float, center)))


def cylinder_z(radius_mm: float, height_mm: float, *, z0: float = 0.0, x: float = 0.0,
               y: float = 0.0, radius_top_mm: float | None = None) -> mf.Manifold:
    """A cylinder (or frustum) on the z axis from ``z0`` up ``height_mm``, centred at (x, y)."""
    top = radius_mm if radius_top_mm is None else radius_top_mm
    n = segments(max(radius_mm, top))
    return mf.Manifold.cylinder(height_mm, radius_mm, top, n).translate([x, y, z0])


def cylinder_along(start: np.ndarray, axis: np.ndarray, radius_mm: float,
                   length_mm: float) -> mf.Manifold:
    """A cylinder of ``radius_mm`` from ``start`` ``length_mm`` along ``axis``."""
    return placed(cylinder_z(radius_mm, length_mm), frame(axis), start)


def box(size: np.ndarray, corner: np.ndarray = (0.0, 0.0, 0.0)) -> mf.Manifold:
    """An axis-aligned box of ``size`` (3,) with its lowest corner at ``corner``."""
    return mf.Manifold.cube(list(map(float, size))).translate(list(map(float, corner)))


def rounded_box(size: np.ndarray, radius_mm: float) -> mf.Manifold:
    """A box with its four vertical edges filleted (the hull of four cylinders), corner at 0."""
    w, d, h = map(float, size)
    r = min(radius_mm, 0.49 * min(w, d))
    posts = [cylinder_z(r, h, x=x, y=y) for x in (r, w - r) for y in (r, d - r)]
    return mf.Manifold.batch_hull(posts)


def chamfered_box(size: np.ndarray, chamfer_mm: float) -> mf.Manifold:
    """A box whose top edges are chamfered by ``chamfer_mm`` (a hull of two slabs), corner at 0."""
    w, d, h = map(float, size)
    c = min(chamfer_mm, 0.45 * min(w, d, h))
    lower = box([w, d, h - c])
    top = box([w - 2 * c, d - 2 * c, c], [c, c, h - c])
    return mf.Manifold.batch_hull([lower, top])


def capsule_chain(points: np.ndarray, radius_mm: float) -> mf.Manifold:
    """The union of capsules (hulls of two balls) along ``points`` (k, 3)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    balls = [ball(p, radius_mm) for p in pts]
    if len(balls) == 1:
        return balls[0]
    hulls = [mf.Manifold.batch_hull([balls[i], balls[i + 1]]) for i in range(len(balls) - 1)]
    return mf.Manifold.batch_boolean(hulls, mf.OpType.Add)


def revolve_profile(radius_mm: np.ndarray, z_mm: np.ndarray) -> mf.Manifold:
    """A solid of revolution about z from a profile: radii ``(k,)`` > 0 at heights ``(k,)``.

    The profile is closed along the axis at both ends (z ascending).
    """
    r = np.asarray(radius_mm, dtype=np.float64)
    z = np.asarray(z_mm, dtype=np.float64)
    outline = [(0.0, float(z[0]))] + [(float(a), float(b)) for a, b in zip(r, z, strict=True)] \
        + [(0.0, float(z[-1]))]
    section = mf.CrossSection([outline])
    n = segments(float(r.max()), lo=48, hi=128)
    return mf.Manifold.revolve(section, n)
