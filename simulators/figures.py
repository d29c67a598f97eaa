"""The demo's workpiece, made here: a chess knight modelled from primitives.

``./scripts/demo`` needs a part to carve that a bare clone can build by
itself, so the knight is generated rather than shipped: a turned Staunton
foot and collar, a neck leaning forward, a head with its muzzle, mane and
ears (mirror-symmetric across ``y`` like a real knight, with no rotational
symmetry, so registration has one right answer). Every call gives the same
closed, manifold solid.
"""

from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

from core.mesh.solid import from_manifold

#: Height of the knight as made (mm); a foam knight on a hobby scanner's table.
KNIGHT_HEIGHT_MM = 60.0
#: Polygons round the foot and round each ellipsoid (fine enough that the
#: scanner's 0.1 mm noise, not the facets, is what change detection sees).
SEGMENTS = 96


def _ellipsoid(center: list[float], radii: list[float], tilt_deg: float = 0.0) -> manifold3d.Manifold:
    """An ellipsoid with semi-axes ``radii`` (mm), tilted about ``y`` and placed at ``center``."""
    ball = manifold3d.Manifold.sphere(1.0, SEGMENTS).scale(radii)
    return ball.rotate([0.0, tilt_deg, 0.0]).translate(center)


def _foot() -> manifold3d.Manifold:
    """The turned foot, collar and waist: a profile revolved about ``z``."""
    radius_z = [(15.0, 0.0), (15.0, 2.0), (13.5, 4.5), (11.0, 5.5), (11.5, 7.5), (9.0, 9.0),
                (8.0, 14.0), (7.5, 20.0)]
    outline = [(0.0, 0.0), *radius_z, (0.0, 20.0)]
    return manifold3d.Manifold.revolve(manifold3d.CrossSection([outline]), SEGMENTS)


def chess_knight() -> trimesh.Trimesh:
    """The demo's knight, ``KNIGHT_HEIGHT_MM`` tall, standing on ``z = 0``, muzzle towards ``+x``.

    Returns
    -------
    trimesh.Trimesh
        A closed, outward-facing, manifold mesh in millimetres.
    """
    body = _foot()
    body += _ellipsoid([1.5, 0.0, 27.0], [7.5, 6.5, 11.0], tilt_deg=18.0)  # neck
    body += _ellipsoid([7.0, 0.0, 38.5], [11.5, 5.6, 6.0], tilt_deg=28.0)  # head and muzzle
    body += _ellipsoid([-4.5, 0.0, 33.0], [3.2, 3.8, 12.0], tilt_deg=12.0)  # mane
    for side in (-1.0, 1.0):
        body += _ellipsoid([-1.0, 2.6 * side, 45.5], [1.6, 1.4, 4.5], tilt_deg=-10.0)  # ears
        body -= _ellipsoid([4.0, 5.4 * side, 40.5], [1.4, 1.0, 1.4])  # eyes
    body -= _ellipsoid([16.5, 0.0, 33.0], [2.2, 1.2, 1.6], tilt_deg=28.0)  # mouth
    lo, hi = np.asarray(body.bounding_box()[:3]), np.asarray(body.bounding_box()[3:])
    body = body.translate([0.0, 0.0, -float(lo[2])])
    body = body.scale([KNIGHT_HEIGHT_MM / float(hi[2] - lo[2])] * 3)
    return from_manifold(body)
