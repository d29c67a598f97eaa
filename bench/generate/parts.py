"""Procedural parts, each from a seed: prismatic, turned, organic and figures (mm).

``make_part(seed)`` draws a class and builds a part of it; the same seed
gives the same part, vertex for vertex. Sizes run from about 20 to 120 mm.

- *prismatic*: a plain, filleted, chamfered, L-shaped or thin-walled
  (channel) block with 2-5 of through bores, blind bores, counterbores,
  pockets, slots, bosses, ribs and cross bores;
- *turned*: a stepped shaft or flanged bush (chamfered steps, axial bore or
  counterbore, cross holes, a groove, a milled flat, bolt holes);
- *organic*: a smooth union of random ellipsoids with noise on top (a
  radial surface, so it is a closed manifold by construction), or two such
  lumps pressed together;
- *figure*: a stacked lathe profile (pawn, vase, rook-like), or the knight
  (the Staunton STL of the data folder, :mod:`bench.datadir`) at a random scale.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import manifold3d as mf
import numpy as np
import trimesh

from bench.datadir import KNIGHT
from bench.generate import solids as s
from bench.generate.solids import GenerationError

PART_KINDS = ("prismatic", "turned", "organic", "figure")
#: Features a prismatic part may get, drawn with replacement.
BLOCK_FEATURES = ("through bore", "blind bore", "counterbore", "pocket", "slot", "boss", "rib",
                  "cross bore")
#: Subdivisions of the icosphere an organic part is warped from (10242 vertices).
ORGANIC_SUBDIVISIONS = 5


@dataclass(frozen=True, eq=False)
class Part:
    """A generated part.

    Attributes
    ----------
    seed : int
    kind : str
        One of :data:`PART_KINDS`.
    name : str
        What was built, e.g. ``"channel 64x30x22: counterbore, rib"``.
    solid : manifold3d.Manifold
    mesh : trimesh.Trimesh
        The same solid, in its model frame.
    """

    seed: int
    kind: str
    name: str
    solid: mf.Manifold = field(repr=False)
    mesh: trimesh.Trimesh = field(repr=False)

    @property
    def volume(self) -> float:
        return float(self.solid.volume())

    @property
    def size_mm(self) -> float:
        """Largest extent of the bounding box."""
        return float(np.max(self.mesh.extents))


def make_part(seed: int, kind: str | None = None, *, max_size_mm: float = 120.0) -> Part:
    """The part of ``seed`` (class drawn unless ``kind`` is given), at most ``max_size_mm`` long.

    Raises
    ------
    GenerationError
        No valid part in 20 draws (not seen in practice).
    """
    rng = np.random.default_rng([seed, 0x9A27])
    if kind is None:
        kind = str(rng.choice(PART_KINDS))
    if kind not in BUILDERS:
        raise ValueError(f"unknown part kind {kind!r} (one of {', '.join(PART_KINDS)})")
    last: Exception | None = None
    for _ in range(20):
        try:
            solid, name = BUILDERS[kind](rng)
            solid = s.checked(solid, name)
        except GenerationError as exc:
            last = exc
            continue
        extent = float(np.max(np.subtract(*reversed(np.reshape(solid.bounding_box(), (2, 3))))))
        if extent > max_size_mm:
            solid = solid.scale([max_size_mm / extent] * 3)
            name += f" (scaled to {max_size_mm:.0f} mm)"
        lo = np.reshape(solid.bounding_box(), (2, 3))
        mesh = s.mesh_of(solid.translate(list(-0.5 * (lo[0] + lo[1]))))  # centred in its model frame
        # A leaf solid made from the mesh: booleans on it do not re-run its construction.
        return Part(seed=seed, kind=kind, name=name, solid=s.solid_of(mesh), mesh=mesh)
    raise GenerationError(f"seed {seed}: no valid {kind} part in 20 draws ({last})")


# -- prismatic --------------------------------------------------------------------

def prismatic(rng: np.random.Generator) -> tuple[mf.Manifold, str]:
    w = float(rng.uniform(25.0, 110.0))
    d = float(rng.uniform(20.0, min(w, 80.0)))
    h = float(rng.uniform(8.0, min(45.0, 0.8 * d)))
    style = str(rng.choice(["plain", "filleted", "chamfered", "bracket", "channel"]))
    wall = float(rng.uniform(1.5, 3.5))
    if style == "plain":
        body = s.box([w, d, h])
    elif style == "filleted":
        body = s.rounded_box([w, d, h], float(rng.uniform(1.0, min(w, d) / 5)))
    elif style == "chamfered":
        body = s.chamfered_box([w, d, h], float(rng.uniform(0.8, min(4.0, h / 3))))
    elif style == "bracket":
        t = float(rng.uniform(3.0, 8.0))
        up = float(rng.uniform(15.0, 60.0))
        h = t
        body = s.box([w, d, t]) + s.box([t, d, up])
        for y in rng.uniform(0.15, 0.85, int(rng.integers(0, 3))) * d:
            # A triangular gusset between base and upright (a rib).
            g = float(rng.uniform(0.3, 0.7)) * min(w, up)
            web = mf.CrossSection([[(t, t), (t + g, t), (t, t + g)]]).extrude(wall)
            body += s.placed(web, np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float),
                             [0.0, float(y) + wall / 2, 0.0])
    else:  # channel: a U of thin walls
        body = s.box([w, d, h]) - s.box([w + 2, d - 2 * wall, h], [-1.0, wall, wall])
    features = [str(f) for f in rng.choice(BLOCK_FEATURES, size=int(rng.integers(2, 6)))]
    top = h if style != "channel" else wall
    made = []
    for feature in features:
        try:
            body = s.checked(_block_feature(body, feature, rng, w, d, top, style), feature)
            made.append(feature)
        except GenerationError:
            continue  # that feature would have cut the part apart: leave it out
    return body, f"{style} block {w:.0f}x{d:.0f}x{h:.0f}: {', '.join(made) or 'no features'}"


def _block_feature(body: mf.Manifold, feature: str, rng: np.random.Generator, w: float, d: float,
                   top: float, style: str) -> mf.Manifold:
    """One feature on (or through) the top face at z = ``top`` of a ``w`` x ``d`` block."""
    r = float(rng.uniform(1.5, max(2.0, min(w, d) / 8)))
    x0 = 0.2 * w if style == "bracket" else 0.0  # keep off the upright
    x, y = float(rng.uniform(x0 + r + 2, w - r - 2)), float(rng.uniform(r + 2, d - r - 2))
    if feature == "through bore":
        return body - s.cylinder_z(r, top + 2, z0=-1, x=x, y=y)
    if feature == "blind bore":
        depth = float(rng.uniform(0.3, 0.8)) * top
        return body - s.cylinder_z(r, depth + 1, z0=top - depth, x=x, y=y)
    if feature == "counterbore":
        depth = float(rng.uniform(0.2, 0.45)) * top
        return (body - s.cylinder_z(r, top + 2, z0=-1, x=x, y=y)
                - s.cylinder_z(r * float(rng.uniform(1.5, 2.0)), depth + 1, z0=top - depth, x=x, y=y))
    if feature == "pocket":
        a, b = float(rng.uniform(5, max(6, w / 3))), float(rng.uniform(5, max(6, d / 3)))
        depth = float(rng.uniform(0.2, 0.6)) * top
        cut = s.rounded_box([a, b, depth + 1], float(rng.uniform(0.5, min(a, b) / 3)))
        return body - cut.translate([x - a / 2, y - b / 2, top - depth])
    if feature == "slot":
        width = float(rng.uniform(2.0, min(10.0, d / 4)))
        depth = float(rng.uniform(0.2, 0.5)) * top
        if rng.random() < 0.5:  # straight across, edge to edge
            return body - s.box([w + 2, width, depth + 1], [-1, y - width / 2, top - depth])
        length = float(rng.uniform(2 * width, max(2.5 * width, w / 2)))
        ends = np.array([[x - length / 2, y, top - depth], [x + length / 2, y, top - depth]])
        ends[:, 0] = np.clip(ends[:, 0], width, w - width)
        slot = mf.Manifold.batch_hull([s.cylinder_z(width / 2, depth + 1, z0=e[2], x=e[0], y=e[1])
                                       for e in ends])
        return body - slot
    if feature == "boss":
        rb = float(rng.uniform(3.0, max(3.5, min(w, d) / 6)))
        hb = float(rng.uniform(3.0, 15.0))
        x = float(np.clip(x, x0 + rb + 1, w - rb - 1))
        y = float(np.clip(y, rb + 1, d - rb - 1))
        boss = s.cylinder_z(rb, hb + 0.5, z0=top - 0.5, x=x, y=y)
        if rng.random() < 0.5:
            boss -= s.cylinder_z(0.5 * rb, hb + 1, z0=top, x=x, y=y)
        return body + boss
    if feature == "rib":
        t = float(rng.uniform(1.2, 3.0))
        length = float(rng.uniform(10.0, max(11.0, 0.6 * w)))
        height = float(rng.uniform(4.0, 15.0))
        x = float(np.clip(x, x0 + length / 2, w - length / 2))
        return body + s.box([length, t, height + 0.5], [x - length / 2, y - t / 2, top - 0.5])
    if feature == "cross bore":
        zc = float(rng.uniform(0.35, 0.65)) * top
        rc = min(r, 0.35 * top)
        if rc < 1.0:
            raise GenerationError("too thin for a cross bore")
        return body - s.cylinder_along(np.array([-1.0, y, zc]), np.array([1.0, 0, 0]), rc, w + 2)
    raise ValueError(feature)


# -- turned -------------------------------------------------------------------------

def turned(rng: np.random.Generator) -> tuple[mf.Manifold, str]:
    length = float(rng.uniform(20.0, 110.0))
    radius = float(rng.uniform(6.0, min(40.0, 0.45 * length + 6)))
    steps = int(rng.integers(1, 5))
    cuts = np.sort(rng.uniform(0.15, 0.85, steps - 1)) * length
    heights = np.concatenate([[0.0], cuts, [length]])
    radii = rng.uniform(0.45, 1.0, steps) * radius
    radii[int(rng.integers(steps))] = radius
    chamfer = float(rng.uniform(0.0, 0.12)) * float(radii.min())
    profile_r, profile_z = [], []
    for i in range(steps):
        z0, z1, r = heights[i], heights[i + 1], radii[i]
        c = min(chamfer, 0.3 * (z1 - z0))
        profile_r += [r - c, r, r, r - c] if c > 0.05 else [r, r]
        profile_z += [z0, z0 + c, z1 - c, z1] if c > 0.05 else [z0, z1]
    body = s.revolve_profile(np.array(profile_r), np.array(profile_z))
    made = [f"{steps} step{'s' if steps > 1 else ''}"] + (["chamfers"] if chamfer > 0.05 else [])
    rmin = float(radii.min())
    if rng.random() < 0.6 and rmin > 4:
        rb = float(rng.uniform(0.2, 0.55)) * rmin
        if rng.random() < 0.5:
            body -= s.cylinder_z(rb, length + 2, z0=-1)
            made.append("axial through bore")
        else:
            depth = float(rng.uniform(0.2, 0.7)) * length
            body -= s.cylinder_z(rb, depth + 1, z0=length - depth)
            made.append("axial blind bore")
        if rng.random() < 0.5:
            top_r = float(radii[-1])
            cb = min(rb * float(rng.uniform(1.4, 1.9)), 0.8 * top_r)
            body -= s.cylinder_z(cb, 0.15 * length + 1, z0=length - 0.15 * length)
            made.append("counterbore")
    for _ in range(int(rng.integers(0, 3))):
        z = float(rng.uniform(0.1, 0.9)) * length
        r_here = float(np.interp(z, profile_z, profile_r))
        rc = float(rng.uniform(0.8, max(1.0, 0.25 * r_here)))
        if rc < 0.9 * min(z, length - z):
            turn = float(rng.uniform(0, 2 * math.pi))
            axis = np.array([math.cos(turn), math.sin(turn), 0.0])
            body -= s.cylinder_along(np.array([0, 0, z]) - axis * (radius + 2), axis, rc, 2 * radius + 4)
            made.append("cross hole")
    if rng.random() < 0.4:
        z = float(rng.uniform(0.15, 0.85)) * length
        r_here = float(np.interp(z, profile_z, profile_r))
        gw, gd = float(rng.uniform(1.0, 4.0)), float(rng.uniform(0.5, 0.2 * r_here + 0.6))
        ring = s.cylinder_z(r_here + 2, gw, z0=z - gw / 2) - s.cylinder_z(r_here - gd, gw + 2, z0=z - gw / 2 - 1)
        body -= ring
        made.append("groove")
    if rng.random() < 0.35:
        depth = float(rng.uniform(0.08, 0.25)) * radius
        z0 = float(rng.uniform(0.0, 0.5)) * length
        body -= s.box([3 * radius, 3 * radius, float(rng.uniform(0.2, 0.5)) * length],
                      [radius - depth, -1.5 * radius, z0])
        made.append("flat")
    if rng.random() < 0.3 and length > 25:
        # A flange at the bottom with bolt holes.
        fr = radius * float(rng.uniform(1.2, 1.6))
        ft = float(rng.uniform(3.0, 8.0))
        flange = s.cylinder_z(fr, ft)
        n_holes = int(rng.integers(3, 7))
        for k in range(n_holes):
            a = 2 * math.pi * k / n_holes
            rr = 0.5 * (fr + radius)
            flange -= s.cylinder_z(0.22 * (fr - radius) + 0.8, ft + 2, z0=-1,
                                   x=rr * math.cos(a), y=rr * math.sin(a))
        body += flange
        made.append(f"flange with {n_holes} bolt holes")
    return body, f"turned {length:.0f} x Ø{2 * radius:.0f}: {', '.join(made)}"


# -- organic ---------------------------------------------------------------------------

def organic(rng: np.random.Generator) -> tuple[mf.Manifold, str]:
    if rng.random() < 0.3:
        a, _ = _lump(rng, float(rng.uniform(10.0, 25.0)))
        b, _ = _lump(rng, float(rng.uniform(8.0, 20.0)))
        shift = _unit(rng.normal(size=3)) * float(rng.uniform(0.5, 0.9)) * 15.0
        return a + b.translate(list(shift)), "two lumps pressed together"
    lump, lobes = _lump(rng, float(rng.uniform(12.0, 40.0)))
    return lump, f"smooth blob of {lobes} ellipsoid{'s' if lobes > 1 else ''}"


def _lump(rng: np.random.Generator, size_mm: float) -> tuple[mf.Manifold, int]:
    """A smooth union of random ellipsoids with low-frequency noise, as a radial surface.

    Every vertex of an icosphere moves along its own ray from the centre to
    the outermost zero of the blended field, so the mesh stays a closed,
    non-self-intersecting sphere whatever the field.
    """
    lobes = int(rng.integers(1, 5))
    core = rng.uniform(0.6, 1.0, 3) * size_mm
    centres = [np.zeros(3)]
    axes = [core]
    rotations = [_random_rotation(rng)]
    for _ in range(lobes - 1):
        centres.append(_unit(rng.normal(size=3)) * core * float(rng.uniform(0.4, 0.8)))
        axes.append(core.mean() * rng.uniform(0.3, 0.65, 3))
        rotations.append(_random_rotation(rng))
    blend = float(rng.uniform(0.1, 0.3)) * size_mm
    sphere = trimesh.creation.icosphere(subdivisions=ORGANIC_SUBDIVISIONS, radius=1.0)
    directions = np.asarray(sphere.vertices)

    def field(p: np.ndarray) -> np.ndarray:
        """Positive inside: a smooth maximum of each ellipsoid's approximate inside depth."""
        depth = []
        for c, a, rot in zip(centres, axes, rotations, strict=True):
            local = (p - c) @ rot
            depth.append((1.0 - np.linalg.norm(local / a, axis=-1)) * a.min())
        stacked = np.stack(depth)
        top = stacked.max(axis=0)
        return top + blend * np.log(np.exp((stacked - top) / blend).sum(axis=0))

    reach = 2.5 * size_mm
    t = np.linspace(0.0, reach, 96)
    values = field(directions[:, None, :] * t[None, :, None])  # (n, 96)
    inside = values > 0
    last = inside.shape[1] - 1 - np.argmax(inside[:, ::-1], axis=1)
    lo, hi = t[last], t[np.minimum(last + 1, len(t) - 1)]
    for _ in range(18):  # bisection on each ray, vectorised
        mid = 0.5 * (lo + hi)
        ins = field(directions * mid[:, None]) > 0
        lo, hi = np.where(ins, mid, lo), np.where(ins, hi, mid)
    radius = 0.5 * (lo + hi)
    noise = np.zeros(len(directions))
    for _ in range(int(rng.integers(2, 6))):
        k = _unit(rng.normal(size=3)) * float(rng.uniform(1.0, 4.0))
        noise += float(rng.uniform(0.01, 0.05)) * np.sin(directions @ k + float(rng.uniform(0, 6.3)))
    radius = np.maximum(radius * (1.0 + noise), 0.2 * size_mm)
    mesh = trimesh.Trimesh(directions * radius[:, None], sphere.faces, process=False)
    m64 = mf.Mesh64(vert_properties=np.array(mesh.vertices, dtype=np.float64, order="C"),
                    tri_verts=np.array(mesh.faces, dtype=np.uint64, order="C"))
    return mf.Manifold(m64), lobes


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# -- figures -----------------------------------------------------------------------------

def figure(rng: np.random.Generator) -> tuple[mf.Manifold, str]:
    if rng.random() < 0.35:
        scale = float(rng.uniform(0.6, 1.8))
        return _knight().scale([scale] * 3), f"knight x{scale:.2f}"
    height = float(rng.uniform(25.0, 110.0))
    width = float(rng.uniform(0.15, 0.35)) * height + 4.0
    style = str(rng.choice(["pawn", "vase", "rook"]))
    knots = int(rng.integers(4, 8))
    zk = np.linspace(0.0, height, knots)
    rk = rng.uniform(0.3, 1.0, knots) * width / 2
    rk[0] = width / 2  # a broad foot to stand on
    z = np.linspace(0.0, height, 120)
    # Smooth profile through the knots (cosine-weighted blend of neighbours).
    r = np.interp(z, zk, rk)
    r = np.convolve(np.pad(r, 6, mode="edge"), np.hanning(13) / np.hanning(13).sum(), mode="valid")
    r = np.maximum(r, 0.12 * width)
    body = s.revolve_profile(r, z)
    made = [style]
    if style == "pawn":
        head = 0.5 * float(rng.uniform(0.7, 1.1)) * width
        body += s.ball(np.array([0.0, 0.0, height + 0.6 * head]), head)
    elif style == "vase":
        mouth = 0.6 * float(r[-1])
        body -= s.cylinder_z(mouth, 0.4 * height, z0=0.6 * height + 0.01)
        made.append("hollow mouth")
    else:
        top = float(r[-1])
        notches = int(rng.integers(3, 7))
        for k in range(notches):
            a = math.pi * k / notches
            cut = s.box([2 * top + 4, 0.35 * top, 0.1 * height + 1], [-top - 2, -0.175 * top, 0.9 * height])
            body -= cut.rotate([0.0, 0.0, math.degrees(a)])
        made.append(f"{notches} crenels")
    if rng.random() < 0.3:
        tilt = float(rng.uniform(-30, 30))
        cut = s.box([3 * width, 0.08 * width + 0.8, 0.5 * height], [-1.5 * width, -0.04 * width - 0.4, 0.7 * height])
        body -= cut.rotate([tilt, 0.0, 0.0])
        made.append("mitre cut")
    return body, f"figure {height:.0f} mm: {', '.join(made)}"


@functools.lru_cache(maxsize=1)
def _knight() -> mf.Manifold:
    from simulators.workpiece import Workpiece

    return Workpiece.from_file(KNIGHT)._solid()


BUILDERS: dict[str, Callable[[np.random.Generator], tuple[mf.Manifold, str]]] = {
    "prismatic": prismatic, "turned": turned, "organic": organic, "figure": figure}
