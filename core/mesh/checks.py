"""Whether a mesh is a closed volume: one set of facts and one rule for every caller.

:func:`mesh_checks` measures a mesh; :attr:`MeshChecks.closed_volume` is the
rule (watertight, consistently wound, accepted by manifold3d, enclosing
positive volume) that repair, reconstruction, reflection, the workpiece
simulator and the station's read-back check all apply.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import trimesh

from core.mesh.edges import HalfEdges, row_groups, signed_volume, used_vertices
from core.mesh.solid import manifold_refusal


@dataclass(frozen=True)
class MeshChecks:
    """Facts about a mesh that say whether it can be printed and used in booleans.

    Attributes
    ----------
    watertight : bool
        Every edge has exactly two faces.
    winding_consistent : bool
        Watertight and every edge is used once in each direction.
    manifold : bool
        manifold3d accepts it as a solid.
    volume : float
        Signed enclosed volume, in the mesh's units cubed (positive when the
        faces face outward).
    genus : int or None
        Summed over pieces; None when not watertight.
    euler_number : int
    faces : int
    """

    watertight: bool
    winding_consistent: bool
    manifold: bool
    volume: float
    genus: int | None
    euler_number: int
    faces: int

    @property
    def closed_volume(self) -> bool:
        """A solid a slicer and manifold3d take: watertight, consistently wound, manifold, positive volume."""
        return self.watertight and self.winding_consistent and self.manifold and self.volume > 0

    @property
    def problem(self) -> str | None:
        """What keeps it from being a closed volume, for a message (None when it is one).

        ``"watertight=False, winding consistent=False, manifold=True"`` when
        open or not manifold, ``"encloses no volume (signed volume -1000:
        faces turned inward?)"`` when only the volume fails.
        """
        if self.closed_volume:
            return None
        if not (self.watertight and self.winding_consistent and self.manifold):
            return (f"watertight={self.watertight}, winding consistent={self.winding_consistent}, "
                    f"manifold={self.manifold}")
        return f"encloses no volume (signed volume {self.volume:.6g}: faces turned inward?)"

    def to_dict(self) -> dict[str, bool | int | float | None]:
        """The facts as JSON values, in attribute order (a report's ``checks``)."""
        return dataclasses.asdict(self)


def mesh_checks(mesh: trimesh.Trimesh) -> MeshChecks:
    """Measure ``mesh``: see :class:`MeshChecks`."""
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    half = HalfEdges.of(faces)
    watertight = bool(len(faces)) and bool((half.counts == 2).all())
    _, directed_counts = row_groups(half.directed)
    winding = watertight and bool((directed_counts == 1).all())
    used = used_vertices(faces, len(mesh.vertices))
    euler = int(len(used) - len(half.counts) + len(faces))
    pieces = half.components()[0] if len(faces) else 0
    return MeshChecks(
        watertight=watertight,
        winding_consistent=winding,
        manifold=manifold_refusal(mesh) is None,
        volume=signed_volume(np.asarray(mesh.vertices, dtype=np.float64), faces),
        genus=int(pieces - euler // 2) if watertight else None,
        euler_number=euler,
        faces=len(faces),
    )
