"""The Digitizer bench's optics and the frames its camera sees.

The bench's true geometry (:class:`BenchOptics`) is known here, so tests can
check that calibration recovers it. The world frame is the turntable frame
at angle 0: origin at the table's centre on its top surface, ``z`` up, the
camera on the ``-y`` side looking at the axis. The lasers stand beside the
camera; each fans a (nearly) vertical plane through (nearly) the axis, with
small seeded imperfections a calibration has to find.

Frames (:func:`render`) are ray cast with Open3D: the workpiece (and the
table, or a calibration plate) under ambient light and, for each laser that
is on, that laser's plane as a Gaussian stripe on the surface, where the
camera sees the surface (first hit) *and* the laser reaches it (a second ray
from the laser), with laser speckle, plus sensor noise. Images hold the red channel, 8 bits.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

from core.capture.calibration import (
    CameraIntrinsics,
    ChessboardPlate,
    LaserPlane,
    ScannerCalibration,
    TurntableAxis,
)
from core.capture.triangulation import rotation_about
from core.mesh.raycast import tensor

#: An albedo function: hit points ``(m, 3)`` in the object's (turntable) frame -> ``(m,)`` in [0, 1].
Albedo = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class BenchOptics:
    """True camera and laser geometry, in the world (turntable-at-0) frame, mm.

    Attributes
    ----------
    camera : CameraIntrinsics
    camera_position_mm : (3,) float64
    camera_rotation : (3, 3) float64
        Columns are the camera's x (right), y (down), z (forward) axes in the world.
    laser_origins_mm : mapping laser -> (3,) float64
    laser_normals : mapping laser -> (3,) float64
    stripe_sigma_mm : float
        The laser line's Gaussian half width on the surface.
    """

    camera: CameraIntrinsics
    camera_position_mm: np.ndarray
    camera_rotation: np.ndarray
    laser_origins_mm: Mapping[int, np.ndarray]
    laser_normals: Mapping[int, np.ndarray]
    stripe_sigma_mm: float = 0.35

    @classmethod
    def default(cls, *, width: int = 320, height: int = 240, seed: int = 0,
                distance_mm: float = 300.0, laser_offset_mm: float = 120.0,
                view_width_mm: float = 120.0) -> BenchOptics:
        """A Digitizer-like bench: camera ``distance_mm`` from the axis, lasers beside it.

        ``seed`` tilts each laser plane by up to ~1 deg and shifts it up to
        ~1 mm off the axis, and tilts the camera by up to ~1 deg.
        """
        rng = np.random.default_rng(seed)
        fx = width * distance_mm / view_width_mm
        camera = CameraIntrinsics(fx=fx, fy=fx, cx=(width - 1) / 2 + rng.uniform(-2, 2),
                                  cy=(height - 1) / 2 + rng.uniform(-2, 2), width=width, height=height)
        cam_pos = np.array([0.0, -distance_mm, 60.0])
        target = np.array([0.0, 0.0, 35.0]) + np.array([0.0, 0.0, rng.uniform(-2, 2)])
        forward = (target - cam_pos) / np.linalg.norm(target - cam_pos)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        rot = np.column_stack([right, down, forward])
        rot = rotation_about(forward, rng.uniform(-1.0, 1.0)) @ rot      # a little camera roll
        origins, normals = {}, {}
        for laser, side in ((1, -1.0), (2, 1.0)):
            origin = np.array([side * laser_offset_mm, -distance_mm + 20.0, 60.0])
            aim = np.array([0.0, 0.0, 0.0]) + np.array([rng.uniform(-1, 1), 0.0, 0.0])
            along = aim - origin
            along[2] = 0.0
            normal = np.cross(along, [0.0, 0.0, 1.0])
            normal /= np.linalg.norm(normal)
            tilt_axis = along / np.linalg.norm(along)
            normal = rotation_about(tilt_axis, rng.uniform(-1.0, 1.0)) @ normal
            origins[laser], normals[laser] = origin, normal / np.linalg.norm(normal)
        # A real line laser's stripe spans a few pixels: make its half width one pixel at the axis.
        return cls(camera=camera, camera_position_mm=cam_pos, camera_rotation=rot,
                   laser_origins_mm=origins, laser_normals=normals, stripe_sigma_mm=distance_mm / fx)

    def to_camera(self, points_w: np.ndarray) -> np.ndarray:
        """World points ``(m, 3)`` into the camera frame."""
        return (np.asarray(points_w, dtype=np.float64) - self.camera_position_mm) @ self.camera_rotation

    def true_calibration(self) -> ScannerCalibration:
        """The calibration a perfect calibration routine would find."""
        rot = self.camera_rotation
        lasers = {n: LaserPlane.through(self.to_camera(self.laser_origins_mm[n][None])[0],
                                        rot.T @ self.laser_normals[n]) for n in self.laser_origins_mm}
        axis = TurntableAxis(origin_mm=self.to_camera(np.zeros((1, 3)))[0], direction=rot.T @ np.array([0, 0, 1.0]))
        return ScannerCalibration(camera=self.camera, lasers=lasers, axis=axis)

    def pixel_rays_world(self, supersample: int = 1) -> np.ndarray:
        """Unit ray directions in the world frame, ``(h, w, supersample**2, 3)``.

        ``supersample`` rays per pixel side, spread evenly over the pixel's
        area (a sensor pixel integrates light over its area; one ray at its
        centre aliases edges and corners).
        """
        c = self.camera
        sub = (np.arange(supersample) + 0.5) / supersample - 0.5
        su, sv = np.meshgrid(sub, sub)
        u = np.arange(c.width, dtype=np.float64)[None, :, None] + su.ravel()[None, None, :]
        v = np.arange(c.height, dtype=np.float64)[:, None, None] + sv.ravel()[None, None, :]
        u, v = np.broadcast_arrays(u, v)
        d = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d @ self.camera_rotation.T


@dataclass
class SceneObject:
    mesh: trimesh.Trimesh
    albedo: Albedo


def constant_albedo(value: float) -> Albedo:
    return lambda points: np.full(len(points), value)


def checker_albedo(plate_from_world: np.ndarray, square_mm: float, cols: int, rows: int,
                   dark: float = 0.08, light: float = 0.9) -> Albedo:
    """A checkerboard printed on a plate: ``cols x rows`` squares from the plate's origin.

    The plate frame has x along the rows, y up, z out of the printed face.
    Outside the squares the plate is white (the margin the corner finder needs).
    """
    def albedo(points: np.ndarray) -> np.ndarray:
        local = points @ plate_from_world[:3, :3].T + plate_from_world[:3, 3]
        i = np.floor(local[:, 0] / square_mm)
        j = np.floor(local[:, 1] / square_mm)
        inside = (i >= 0) & (i < cols) & (j >= 0) & (j < rows) & (local[:, 2] > -1e-3)
        return np.where(inside & ((i + j) % 2 == 0), dark, light)
    return albedo


def plate_object(plate: ChessboardPlate, thickness_mm: float = 3.0) -> tuple[SceneObject, np.ndarray]:
    """The calibration plate standing on the table, its printed face ``offset_mm`` in front of the axis.

    Returns
    -------
    SceneObject
    (4, 4) float64
        Pattern frame -> world (turntable, angle 0) frame: the plate's true pose.
    """
    s = plate.square_mm
    origin = np.array([-(plate.inner_cols - 1) * s / 2, -plate.offset_mm, plate.lowest_corner_height_mm])
    axes = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])   # pattern x, y, z in the world
    world_from_pattern = np.eye(4)
    world_from_pattern[:3, :3], world_from_pattern[:3, 3] = axes, origin
    (x0, y0), (x1, y1) = plate.plate_min_mm, plate.plate_max_mm
    box = trimesh.creation.box(extents=[x1 - x0, y1 - y0, thickness_mm])
    box.apply_translation([(x0 + x1) / 2, (y0 + y1) / 2, -thickness_mm / 2])    # face at pattern z = 0
    box.apply_transform(world_from_pattern)
    # Albedo frame: the pattern frame shifted to the first square's corner.
    squares_from_world = np.eye(4)
    squares_from_world[:3, :3] = axes.T
    squares_from_world[:3, 3] = -axes.T @ origin + np.array([s, s, 0.0])
    albedo = checker_albedo(squares_from_world, s, plate.inner_cols + 1, plate.inner_rows + 1)
    return SceneObject(box, albedo), world_from_pattern


@dataclass
class Scene:
    """Objects standing on the turntable, in the turntable frame (angle 0)."""

    objects: list[SceneObject] = field(default_factory=list)
    ambient: float = 30.0
    diffuse: float = 50.0
    laser_peak: float = 170.0
    noise_sigma: float = 2.0
    #: Laser speckle: the stripe's brightness per pixel varies with this contrast (std / mean).
    speckle_contrast: float = 0.3

    def __post_init__(self) -> None:
        self._raycast = o3d.t.geometry.RaycastingScene()
        self._ids: list[int] = []
        for obj in self.objects:
            self._add(obj)

    def _add(self, obj: SceneObject) -> None:
        tmesh = o3d.t.geometry.TriangleMesh()
        tmesh.vertex.positions = tensor(np.asarray(obj.mesh.vertices))
        # Open3D's tensor meshes hold indices as int32 (the flat add_triangles takes uint32).
        tmesh.triangle.indices = o3d.core.Tensor(np.asarray(obj.mesh.faces, dtype=np.int32),
                                                 o3d.core.int32, o3d.core.Device("CPU:0"))
        self._ids.append(int(self._raycast.add_triangles(tmesh)))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """First hits of ``(m, 3)`` rays: ``t`` (inf on a miss), ``normal``, ``object`` index (-1 on a miss)."""
        rays = np.hstack([origins, directions]).astype(np.float32)
        ans = self._raycast.cast_rays(tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        geom = ans["geometry_ids"].numpy().astype(np.int64)
        index = np.full(len(t), -1, dtype=np.int64)
        for k, gid in enumerate(self._ids):
            index[geom == gid] = k
        index[~np.isfinite(t)] = -1
        return {"t": t, "normal": ans["primitive_normals"].numpy().astype(np.float64), "object": index}


def table_mesh(radius_mm: float = 100.0, thickness_mm: float = 5.0) -> trimesh.Trimesh:
    """The turntable's platter, top surface at z = 0."""
    disc = trimesh.creation.cylinder(radius=radius_mm, height=thickness_mm, sections=96)
    disc.apply_translation([0.0, 0.0, -thickness_mm / 2])
    return disc


@dataclass
class _Geometry:
    """Ray-cast results for one table angle, kept while only the lasers change."""

    angle_deg: float
    points: np.ndarray   # (h*w, 3) turntable frame, NaN on a miss
    normals: np.ndarray  # (h*w, 3)
    albedo: np.ndarray   # (h*w,)
    hit: np.ndarray      # (h*w,) bool


class Renderer:
    """Renders the camera's frames of a :class:`Scene` seen through :class:`BenchOptics`."""

    def __init__(self, optics: BenchOptics, scene: Scene, seed: int = 0, supersample: int = 1) -> None:
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.optics = optics
        self.scene = scene
        self.supersample = supersample
        self._rng = np.random.default_rng(seed)
        self._rays_w = optics.pixel_rays_world(supersample).reshape(-1, 3)
        self._cache: _Geometry | None = None

    def _geometry(self, angle_deg: float) -> _Geometry:
        if self._cache is not None and self._cache.angle_deg == angle_deg:
            return self._cache
        # The table turned by +angle: equivalently, the camera turned by -angle about the axis.
        undo = rotation_about(np.array([0.0, 0.0, 1.0]), -angle_deg)
        dirs = self._rays_w @ undo.T
        origin = undo @ self.optics.camera_position_mm
        hits = self.scene.cast(np.broadcast_to(origin, dirs.shape), dirs)
        hit = hits["object"] >= 0
        points = np.where(hit[:, None], origin + dirs * np.where(hit, hits["t"], 0.0)[:, None], np.nan)
        normals = hits["normal"]
        # Face the normal toward the camera (meshes of thin plates are seen from both sides).
        flip = np.einsum("ij,ij->i", normals, dirs) > 0
        normals = np.where(flip[:, None], -normals, normals)
        albedo = np.zeros(len(points))
        for k, obj in enumerate(self.scene.objects):
            sel = hits["object"] == k
            if sel.any():
                albedo[sel] = obj.albedo(points[sel])
        self._cache = _Geometry(angle_deg, points, normals, albedo, hit)
        return self._cache

    def render(self, angle_deg: float, lasers_on: Mapping[int, bool]) -> np.ndarray:
        """The camera's frame at table angle ``angle_deg``: ``(h, w)`` uint8."""
        g = self._geometry(angle_deg)
        cam = self.optics.camera
        undo = rotation_about(np.array([0.0, 0.0, 1.0]), -angle_deg)
        view = undo @ self.optics.camera_position_mm - np.nan_to_num(g.points)
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        # A diffuse lamp beside the camera: Lambert on the camera direction.
        lambert = np.clip(np.einsum("ij,ij->i", g.normals, view), 0.0, 1.0)
        image = np.where(g.hit, g.albedo * (self.scene.ambient + self.scene.diffuse * lambert), 4.0)
        for laser, on in lasers_on.items():
            if on:
                image += self._stripe(g, laser, undo)
        image = image.reshape(cam.height * cam.width, -1).mean(axis=1)   # each pixel's samples
        image += self._rng.normal(0.0, self.scene.noise_sigma, size=image.shape)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8).reshape(cam.height, cam.width)

    def _stripe(self, g: _Geometry, laser: int, undo: np.ndarray) -> np.ndarray:
        sigma = self.optics.stripe_sigma_mm
        origin = undo @ self.optics.laser_origins_mm[laser]
        normal = undo @ self.optics.laser_normals[laser]
        dist = np.where(g.hit, (np.nan_to_num(g.points) - origin) @ normal, np.inf)
        near = np.nonzero(np.abs(dist) < 4.0 * sigma)[0]
        out = np.zeros(len(dist))
        if near.size == 0:
            return out
        pts = g.points[near]
        to_pt = pts - origin
        length = np.linalg.norm(to_pt, axis=1)
        dirs = to_pt / length[:, None]
        # Lit only if the laser's own ray reaches this point first (no laser shadow).
        first = self.scene.cast(np.broadcast_to(origin, dirs.shape), dirs)["t"]
        lit = first >= length - 0.5 * sigma
        incidence = np.clip(-np.einsum("ij,ij->i", g.normals[near], dirs), 0.0, 1.0)
        profile = np.exp(-0.5 * (dist[near] / sigma) ** 2)
        brightness = self.scene.laser_peak * g.albedo[near] * (0.3 + 0.7 * incidence) * profile
        c = self.scene.speckle_contrast
        if c > 0:
            # Gamma-distributed speckle with mean 1 and the given contrast: it jitters the stripe's peak.
            brightness = brightness * self._rng.gamma(1.0 / c**2, c**2, size=brightness.shape)
        out[near] = np.where(lit, brightness, 0.0)
        return out
