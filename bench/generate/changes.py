"""Changes a user makes to a part, each from a seed, with their ground truth (mm).

Removed: a ball carve, a saw slot, a file stroke (a capsule swept along
the surface), a drilled hole, a rectangular pocket. Added: a glued block,
a glued blob, a glued handle (a staple-shaped bar with both feet on the
surface). The spot is drawn over the whole surface by area, so faces that
stood on the table get changed as often as any.

Ground truth: the changed volume is the boolean's volume difference
(``(old - new).volume()`` or ``(new - old).volume()``), the change's depth
the largest distance of the new surface from the old one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import manifold3d as mf
import numpy as np
import trimesh

from bench.generate import solids as s
from bench.generate.parts import Part
from bench.generate.solids import GenerationError
from bench.generate.surface import Surface, sample_surface

REMOVE_TOOLS = ("ball", "slot", "file", "drill", "pocket")
ADD_TOOLS = ("block", "blob", "handle")
#: Smallest changed volume drawn, mm³ (a smaller one is below any scanner's reach).
MIN_VOLUME_MM3 = 3.0
#: Largest changed volume, as a share of the part's.
MAX_VOLUME_SHARE = 0.2
#: New-surface vertices farther than this from the old surface are changed surface, mm.
CHANGED_SURFACE_MM = 1e-3


@dataclass(frozen=True, eq=False)
class Change:
    """One change of a part.

    Attributes
    ----------
    seed : int
    kind : str
        ``"removed"`` or ``"added"``.
    tool : str
        One of :data:`REMOVE_TOOLS` or :data:`ADD_TOOLS`.
    description : str
    where, normal : (3,) float64
        The spot on the old surface and its outward normal (model frame).
    old : Part
    solid : manifold3d.Manifold
        The changed part.
    mesh : trimesh.Trimesh
    volume_mm3 : float
        Volume removed or added (positive), from the boolean.
    depth_mm : float
        Largest distance of the new surface from the old one.
    """

    seed: int
    kind: str
    tool: str
    description: str
    where: np.ndarray = field(repr=False)
    normal: np.ndarray = field(repr=False)
    old: Part = field(repr=False)
    solid: mf.Manifold = field(repr=False)
    mesh: trimesh.Trimesh = field(repr=False)
    volume_mm3: float = 0.0
    depth_mm: float = 0.0

    @property
    def signed_volume_mm3(self) -> float:
        """New volume minus old."""
        return self.volume_mm3 if self.kind == "added" else -self.volume_mm3


def make_change(part: Part, seed: int, *, kind: str | None = None, tool: str | None = None,
                depth_mm: tuple[float, float] = (1.0, 3.0), attempts: int = 40) -> Change:
    """A change of ``part`` drawn from ``seed``: kind, tool, spot and sizes.

    ``depth_mm`` bounds the tool's nominal depth (or height, for additions);
    the true depth of the result is measured and stored.

    Raises
    ------
    GenerationError
        No valid change in ``attempts`` draws.
    """
    rng = np.random.default_rng([seed, 0xC4A9])
    if kind is None:
        kind = "removed" if rng.random() < 0.5 else "added"
    tools = REMOVE_TOOLS if kind == "removed" else ADD_TOOLS
    if tool is None:
        tool = str(rng.choice(tools))
    if tool not in tools:
        raise ValueError(f"tool {tool!r} does not make a {kind} change")
    surface = Surface(part.mesh)
    last: Exception | None = None
    for _ in range(attempts):
        points, normals = sample_surface(part.mesh, 1, rng)
        where, normal = points[0], normals[0] / np.linalg.norm(normals[0])
        depth = float(rng.uniform(*depth_mm))
        try:
            solid_tool, text = TOOLS[tool](rng, surface, where, normal, depth)
            new = s.checked(part.solid - solid_tool if kind == "removed" else part.solid + solid_tool, tool)
            # V(old) - V(old - T) is V(old ∩ T): the boolean's own volume difference.
            volume = abs(float(new.volume()) - part.volume)
            if not MIN_VOLUME_MM3 <= volume <= MAX_VOLUME_SHARE * part.volume:
                raise GenerationError(f"{tool}: changed volume {volume:.1f} mm³ out of range")
            mesh = s.mesh_of(new)
            true_depth = changed_depth(surface, mesh)
            if true_depth <= 0.0:
                raise GenerationError(f"{tool}: no surface moved")
        except GenerationError as exc:
            last = exc
            continue
        return Change(seed=seed, kind=kind, tool=tool, description=text, where=where, normal=normal,
                      old=part, solid=new, mesh=mesh, volume_mm3=volume, depth_mm=true_depth)
    raise GenerationError(f"seed {seed}: no valid {tool} on {part.name} in {attempts} draws ({last})")


def changed_depth(old: Surface, new_mesh: trimesh.Trimesh) -> float:
    """Largest distance of ``new_mesh``'s new vertices and their faces' centres from the old surface, mm.

    The booleans keep the old vertices bit for bit, so only vertices not
    among the old mesh's (and the faces they are on) can have moved.
    """
    vertices = np.ascontiguousarray(new_mesh.vertices, dtype=np.float64)
    kept = np.ascontiguousarray(old.mesh.vertices, dtype=np.float64)
    row = np.dtype((np.void, 24))
    fresh = ~np.isin(vertices.view(row).ravel(), kept.view(row).ravel())
    faces = np.asarray(new_mesh.faces)[fresh[np.asarray(new_mesh.faces)].any(axis=1)]
    probe = np.vstack([vertices[fresh], vertices[faces].mean(axis=1)])
    d = old.distance(probe)
    moved = d > CHANGED_SURFACE_MM
    return float(d[moved].max()) if moved.any() else 0.0


# -- tools: each returns (tool solid, description) ------------------------------------

def _tangent(rng: np.random.Generator, normal: np.ndarray) -> np.ndarray:
    return s.frame(normal, float(rng.uniform(0, 2 * math.pi)))[:, 0]


def _local_box(size: tuple[float, float, float], z0: float, where: np.ndarray, normal: np.ndarray,
               spin: float, corner_mm: float = 0.0) -> mf.Manifold:
    """A box centred on ``where`` in x, y of the normal's frame, from ``z0`` along the normal up."""
    a, b, h = size
    local = s.rounded_box([a, b, h], corner_mm) if corner_mm > 0 else s.box([a, b, h])
    return s.placed(local.translate([-a / 2, -b / 2, z0]), s.frame(normal, spin), where)


def ball_tool(rng, surface, where, normal, depth):
    r = depth * float(rng.uniform(1.2, 2.5))
    return s.ball(where + normal * (r - depth), r), f"ball carve r {r:.1f} mm, {depth:.1f} mm deep"


def slot_tool(rng, surface, where, normal, depth):
    width, length = float(rng.uniform(1.5, 5.0)), float(rng.uniform(6.0, 25.0))
    tool = _local_box((length, width, depth + width), -depth, where, normal, float(rng.uniform(0, 6.3)))
    return tool, f"slot {length:.0f} x {width:.1f} mm, {depth:.1f} mm deep"


def file_tool(rng, surface, where, normal, depth):
    r = float(rng.uniform(1.5, 4.0))
    depth = min(depth, 1.5 * r)
    span = float(rng.uniform(6.0, 20.0))
    along = _tangent(rng, normal)
    k = int(rng.integers(3, 5))
    guesses = where + np.outer(np.linspace(-span / 2, span / 2, k), along)
    feet, normals = surface.closest(guesses)
    path = feet + normals * (r - depth)
    return s.capsule_chain(path, r), f"file stroke {span:.0f} mm, r {r:.1f} mm, {depth:.1f} mm deep"


def drill_tool(rng, surface, where, normal, depth):
    r = float(rng.uniform(1.0, 4.0))
    length = depth * float(rng.uniform(1.5, 4.0))
    tool = s.cylinder_along(where + normal * r, -normal, r, length + r)
    return tool, f"drilled hole Ø{2 * r:.1f} x {length:.1f} mm"


def pocket_tool(rng, surface, where, normal, depth):
    a, b = float(rng.uniform(4.0, 16.0)), float(rng.uniform(4.0, 16.0))
    corner = float(rng.uniform(0.3, min(a, b) / 3))
    tool = _local_box((a, b, depth + 3.0), -depth, where, normal, float(rng.uniform(0, 6.3)), corner)
    return tool, f"pocket {a:.0f} x {b:.0f} mm, {depth:.1f} mm deep"


def block_tool(rng, surface, where, normal, height):
    a, b = float(rng.uniform(3.0, 14.0)), float(rng.uniform(3.0, 14.0))
    embed = float(rng.uniform(0.5, 2.0)) + 0.25 * max(a, b)  # reaches under a curved surface
    tool = _local_box((a, b, height + embed), -embed, where, normal, float(rng.uniform(0, 6.3)))
    return tool, f"glued block {a:.0f} x {b:.0f} mm, {height:.1f} mm high"


def blob_tool(rng, surface, where, normal, height):
    r = height * float(rng.uniform(1.2, 2.5))
    return s.ball(where - normal * (r - height), r), f"glued blob r {r:.1f} mm, {height:.1f} mm high"


def handle_tool(rng, surface, where, normal, height):
    rod = float(rng.uniform(1.2, 2.5))
    rise = max(height, 2.0 * rod + 1.0) + float(rng.uniform(2.0, 8.0))
    span = float(rng.uniform(6.0, 20.0))
    feet, normals = surface.closest(np.array([where, where + span * _tangent(rng, normal)]))
    up = normals.sum(axis=0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else normal
    path = np.array([feet[0] - normals[0] * rod, feet[0] + up * rise, feet[1] + up * rise,
                     feet[1] - normals[1] * rod])
    return s.capsule_chain(path, rod), f"glued handle {span:.0f} mm span, {rise:.0f} mm high, rod r {rod:.1f}"


TOOLS = {"ball": ball_tool, "slot": slot_tool, "file": file_tool, "drill": drill_tool,
         "pocket": pocket_tool, "block": block_tool, "blob": blob_tool, "handle": handle_tool}
