"""A turntable range scanner, simulated by ray casting a workpiece mesh.

Frames: the **turntable frame** is fixed to the platter: z is the turntable
axis (up), z = 0 the table's surface. A workpiece put on the table in some
pose stays still in this frame while the platter turns; the sensor, fixed in
the room, goes round it instead. At turntable angle θ the sensor sits where
the room's sensor is when seen from a platter turned by θ, i.e. rotated by
-θ about z. Every point a view returns is in the turntable frame, so views
merge without any transform (the host "assembles views by the turntable
angle" by exactly this rotation).

What the sensor sees is what a triangulation scanner sees: the first hit of
each camera ray (occlusion), only where the laser also reaches the point
(``laser_baseline_mm`` to the side of the camera: laser shadows), never the
table (it occludes but is masked out, with a band of ``table_mask_mm``
above it, as real scanners do), and the errors of a
:class:`~simulators.noise.NoiseModel`. Normals are **estimated from the
range image** (cross product of neighbouring pixels' points, as a scanner's
software does), not taken from the true surface, and face the sensor.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial.transform import Rotation

from core.mesh.raycast import tensor
from core.types import SENSOR_FIELDS, PointCloud
from simulators.noise import NOISE_PROFILES, NoiseModel, noise_model

logger = logging.getLogger(__name__)

#: Side of the square of pixels a normal is estimated from.
NORMAL_WINDOW_PX = 5
#: Neighbours whose range differs by more than this many pixel sizes are
#: across a depth edge and left out of a normal's neighbourhood.
DEPTH_JUMP_PX = 4.0

__all__ = ["NOISE_PROFILES", "NoiseModel", "RangeView", "SensorGeometry", "TurntableBench",
           "random_rest_pose", "simulate_scan"]


@dataclass(frozen=True)
class SensorGeometry:
    """Where the sensor sits relative to the turntable axis, and its camera.

    Attributes
    ----------
    distance_mm : float
        From the camera to its aim point on the axis.
    elevation_deg : float
        Camera above the horizontal, looking down at the aim point (0..80).
    aim_height_mm : float
        Height of the aim point on the axis above the table.
    width_px, height_px : int
        Range image size.
    fov_deg : float
        Horizontal field of view; the vertical one follows from the aspect.
    laser_baseline_mm : float
        Laser source offset sideways from the camera (0: no laser shadows).
    table_mask_mm : float
        Returns this close above the table plane are discarded.
    """

    distance_mm: float = 200.0
    elevation_deg: float = 20.0
    aim_height_mm: float = 30.0
    width_px: int = 480
    height_px: int = 360
    fov_deg: float = 35.0
    laser_baseline_mm: float = 60.0
    table_mask_mm: float = 0.2

    def __post_init__(self) -> None:
        if self.distance_mm <= 0 or not 0 < self.fov_deg < 170:
            raise ValueError("distance_mm must be > 0 and fov_deg in (0, 170)")
        if not 0 <= self.elevation_deg <= 80:
            raise ValueError(f"elevation_deg must be in [0, 80], got {self.elevation_deg}")
        if self.width_px < 2 or self.height_px < 2:
            raise ValueError("the range image needs at least 2 x 2 pixels")

    @classmethod
    def fitting(cls, mesh: trimesh.Trimesh, *, margin: float = 1.15, **overrides: float) -> SensorGeometry:
        """A sensor aimed at ``mesh`` (in its turntable pose) that fits it in view.

        The distance keeps the default field of view and puts the mesh's
        bounding sphere, times ``margin``, inside the image's height.
        """
        base = cls(**overrides)  # type: ignore[arg-type]
        lo, hi = mesh.bounds
        radius = 0.5 * float(np.linalg.norm(hi - lo)) * margin
        vfov = 2 * np.arctan(np.tan(np.radians(base.fov_deg) / 2) * base.height_px / base.width_px)
        distance = radius / np.sin(vfov / 2)
        return replace(base, distance_mm=float(distance),
                       aim_height_mm=float(0.5 * (lo[2] + hi[2])),
                       laser_baseline_mm=float(base.laser_baseline_mm * distance / cls.distance_mm))

    def camera(self, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera position ``(3,)`` and unit ray directions ``(h, w, 3)`` in the turntable frame."""
        position, dirs = _camera_at_zero(self)
        turn = _rot_z(-angle_deg)
        return turn @ position, dirs @ turn.T

    def laser(self, angle_deg: float) -> np.ndarray:
        """Laser source position ``(3,)`` in the turntable frame."""
        position, _ = _camera_at_zero(self)
        el = np.radians(self.elevation_deg)
        forward = -np.array([np.cos(el), 0.0, np.sin(el)])
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        return _rot_z(-angle_deg) @ (position + right * self.laser_baseline_mm)


@functools.lru_cache(maxsize=8)
def _camera_at_zero(sensor: SensorGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Camera position and ray directions at turntable angle 0 (cached: views only rotate them)."""
    el = np.radians(sensor.elevation_deg)
    aim = np.array([0.0, 0.0, sensor.aim_height_mm])
    position = aim + sensor.distance_mm * np.array([np.cos(el), 0.0, np.sin(el)])
    forward = (aim - position) / sensor.distance_mm
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    half_w = np.tan(np.radians(sensor.fov_deg) / 2)
    half_h = half_w * sensor.height_px / sensor.width_px
    # Pixel centres; row 0 is the top of the image.
    u = (np.arange(sensor.width_px) + 0.5) / sensor.width_px * 2 - 1
    v = 1 - (np.arange(sensor.height_px) + 0.5) / sensor.height_px * 2
    dirs = (forward + u[None, :, None] * half_w * right + v[:, None, None] * half_h * up)
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    position.setflags(write=False)
    dirs.setflags(write=False)
    return position, dirs


@dataclass(frozen=True)
class RangeView:
    """What the sensor returned at one turntable angle.

    Attributes
    ----------
    angle_deg : float
    range_mm : (h, w) float64
        Measured distance along each camera ray, NaN for no return.
    points : (m, 3) float64
        The returns, in the turntable frame (mm).
    normals : (m, 3) float64
        Estimated from the range image neighbourhood, facing the camera.
    pixels : (m, 2) int32
        ``(row, col)`` of each point in ``range_mm``.
    camera_mm : (3,) float64
        Camera position in the turntable frame.
    """

    angle_deg: float
    range_mm: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    camera_mm: np.ndarray


def random_rest_pose(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    """A random placement on the table: any rotation (upside down too), resting on z = 0.

    Returns
    -------
    (4, 4) float64
        Model frame -> turntable frame; the lowest point lands on the table
        and the bounding box is centred on the axis.
    """
    return resting_pose(mesh, Rotation.random(random_state=rng).as_matrix())


def resting_pose(mesh: trimesh.Trimesh, rotation: np.ndarray) -> np.ndarray:
    """Model frame -> turntable frame (4, 4): ``rotation`` (3, 3), then the
    lowest point on the table (z = 0) and the bounding box centred on the axis."""
    rotated = np.asarray(mesh.vertices) @ np.asarray(rotation).T
    lo, hi = rotated.min(axis=0), rotated.max(axis=0)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = [-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]]
    return pose


class TurntableBench:
    """A workpiece on a turntable in front of a fixed range sensor.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The workpiece in its own (model) frame, mm; watertight for sane results.
    noise : str or NoiseModel
        A profile name from :data:`NOISE_PROFILES` or a model.
    sensor : SensorGeometry, optional
        Default: :class:`SensorGeometry` ``()`` (suits parts up to ~100 mm).
    seed : int
        All randomness (noise, dropouts, outliers) derives from it, per view.
    """

    def __init__(self, mesh: trimesh.Trimesh, *, noise: str | NoiseModel = "nextengine-macro",
                 sensor: SensorGeometry | None = None, seed: int = 0) -> None:
        self.mesh = mesh
        self.noise = noise_model(noise)
        self.sensor = sensor if sensor is not None else SensorGeometry()
        self.seed = int(seed)
        self.pose = np.eye(4)
        self._placements = 0
        self._scene: o3d.t.geometry.RaycastingScene | None = None
        self._table_id = -1
        # A placeholder until the caller places it: the model frame rarely
        # rests on the table, and saying so here would only mislead.
        self.place(np.eye(4), warn=False)

    def place(self, pose: np.ndarray, *, warn: bool = True) -> None:
        """Put the workpiece on the table with ``pose`` (4, 4) model -> turntable."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"pose must be (4, 4), got {pose.shape}")
        self.pose = pose
        self._placements += 1
        vertices = np.asarray(self.mesh.vertices) @ pose[:3, :3].T + pose[:3, 3]
        if warn and vertices[:, 2].min() < -1e-6 * float(np.linalg.norm(self.mesh.extents)):
            logger.warning("workpiece reaches %.3f mm below the table; that part is hidden",
                           -vertices[:, 2].min())
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(tensor(vertices), tensor(np.asarray(self.mesh.faces), integer=True))
        # The table: a large square at z = 0 that blocks rays and returns nothing.
        size = 20.0 * (float(np.abs(vertices).max()) + self.sensor.distance_mm)
        table_v = np.array([[-size, -size, 0], [size, -size, 0], [size, size, 0], [-size, size, 0]],
                           dtype=np.float32)
        table_f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
        self._table_id = int(scene.add_triangles(tensor(table_v), tensor(table_f, integer=True)))
        self._scene = scene

    def capture_view(self, angle_deg: float) -> RangeView:
        """Cast the sensor's rays at turntable angle ``angle_deg``."""
        assert self._scene is not None
        sensor = self.sensor
        camera, dirs = sensor.camera(angle_deg)
        h, w = sensor.height_px, sensor.width_px
        flat_dirs = dirs.reshape(-1, 3)
        rays = np.hstack([np.broadcast_to(camera, flat_dirs.shape), flat_dirs]).astype(np.float32)
        hit = self._scene.cast_rays(tensor(rays))
        t_hit = hit["t_hit"].numpy().astype(np.float64)
        gid = hit["geometry_ids"].numpy()
        face_normals = hit["primitive_normals"].numpy().astype(np.float64)
        on_part = np.isfinite(t_hit) & (gid != self._table_id)
        index = np.flatnonzero(on_part)
        exact = camera + flat_dirs[index] * t_hit[index, None]
        cos = -np.einsum("ij,ij->i", flat_dirs[index], face_normals[index])
        keep = (cos > 0) & (exact[:, 2] > sensor.table_mask_mm)
        if sensor.laser_baseline_mm > 0:
            keep &= self._lit(exact, sensor.laser(angle_deg))
        index, cos = index[keep], cos[keep]
        incidence = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
        rng = np.random.default_rng([self.seed, self._placements, round(angle_deg * 1000) % 360000])
        measured = self.noise.apply(t_hit[index], incidence, rng)
        range_image: np.ndarray = np.full(h * w, np.nan)   # flat, then (h, w)
        range_image[index] = measured
        # Noise can push a point under the table mask: the scanner masks those too.
        points_all = camera + flat_dirs * range_image[:, None]
        below = np.flatnonzero(np.isfinite(range_image) & (points_all[:, 2] <= sensor.table_mask_mm))
        range_image[below] = np.nan
        range_image = range_image.reshape(h, w)
        grid = points_all.reshape(h, w, 3)
        rows, cols = np.nonzero(np.isfinite(range_image))
        if len(rows) == 0:
            empty = np.zeros((0, 3))
            return RangeView(float(angle_deg), range_image, empty, empty.copy(),
                             np.zeros((0, 2), np.int32), camera)
        # Normals only where the part is (plus a window's margin): most pixels see nothing.
        pad = NORMAL_WINDOW_PX
        r0, r1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, h)
        c0, c1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, w)
        normals_crop = _range_image_normals(grid[r0:r1, c0:c1], range_image[r0:r1, c0:c1], camera,
                                            np.radians(sensor.fov_deg) / sensor.width_px)
        normals = normals_crop[rows - r0, cols - c0]
        ok = np.isfinite(normals[:, 0])
        rows, cols, normals = rows[ok], cols[ok], normals[ok]
        return RangeView(angle_deg=float(angle_deg), range_mm=range_image,
                         points=grid[rows, cols], normals=normals,
                         pixels=np.column_stack([rows, cols]).astype(np.int32), camera_mm=camera)

    def scan(self, views: int = 8) -> PointCloud:
        """A full turn in ``views`` equal steps, merged; field ``view`` (n,) int32."""
        if views < 1:
            raise ValueError(f"views must be >= 1, got {views}")
        parts = [self.capture_view(360.0 * k / views) for k in range(views)]
        return merge_views(parts)

    def _lit(self, points: np.ndarray, laser: np.ndarray) -> np.ndarray:
        """True where the laser's first hit along its ray is the point itself."""
        assert self._scene is not None
        offset = points - laser
        distance = np.linalg.norm(offset, axis=1)
        rays = np.hstack([np.broadcast_to(laser, points.shape), offset / distance[:, None]])
        t_hit = self._scene.cast_rays(tensor(rays))["t_hit"].numpy()
        # Float32 ray casting: allow a relative slack far above its rounding.
        return t_hit >= distance * (1 - 1e-4)


def merge_views(views: list[RangeView]) -> PointCloud:
    """Concatenate views into one cloud with a ``view`` field (index in ``views``).

    The camera centre of each point's view goes into the fields
    :data:`core.types.SENSOR_FIELDS`, as a real scanner's host software knows it.
    """
    points = np.concatenate([v.points for v in views]) if views else np.zeros((0, 3))
    normals = np.concatenate([v.normals for v in views]) if views else np.zeros((0, 3))
    view = np.concatenate([np.full(len(v.points), k, dtype=np.int32) for k, v in enumerate(views)]) \
        if views else np.zeros(0, dtype=np.int32)
    sensors = np.concatenate([np.broadcast_to(v.camera_mm, v.points.shape) for v in views]) \
        if views else np.zeros((0, 3))
    fields: dict[str, np.ndarray] = {"view": view}
    fields.update({name: sensors[:, i].copy() for i, name in enumerate(SENSOR_FIELDS)})
    return PointCloud(points=points, normals=normals, fields=fields)


def simulate_scan(mesh: trimesh.Trimesh, *, pose: np.ndarray | None = None, views: int = 8,
                  profile: str | NoiseModel = "nextengine-macro", seed: int = 0,
                  sensor: SensorGeometry | None = None) -> tuple[PointCloud, np.ndarray]:
    """Scan ``mesh`` (mm) on the simulated turntable; the one-call form for benchmarks.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Model frame, millimetres (noise profiles are in mm).
    pose : (4, 4), optional
        Model -> turntable placement; default :func:`random_rest_pose` from ``seed``.
    views : int
    profile : str or NoiseModel
    seed : int
    sensor : SensorGeometry, optional
        Default: :meth:`SensorGeometry.fitting` the placed mesh, so any size of
        part fills the image.

    Returns
    -------
    cloud : PointCloud
        Turntable frame, with normals and field ``view``.
    pose : (4, 4) float64
        The placement used (model -> turntable): ``cloud ≈ mesh.apply_transform(pose)``.
    """
    if pose is None:
        pose = random_rest_pose(mesh, np.random.default_rng(seed))
    pose = np.asarray(pose, dtype=np.float64)
    if sensor is None:
        sensor = SensorGeometry.fitting(mesh.copy().apply_transform(pose))
    bench = TurntableBench(mesh, noise=profile, sensor=sensor, seed=seed)
    bench.place(pose)
    return bench.scan(views), pose


def _range_image_normals(grid: np.ndarray, range_image: np.ndarray, camera: np.ndarray,
                         pixel_angle_rad: float) -> np.ndarray:
    """Normals ``(h, w, 3)`` from each pixel's neighbourhood; NaN where it has none.

    As a scanner's software does: the points are averaged over a
    ``NORMAL_WINDOW_PX`` square (returns only; depth jumps larger than
    ``DEPTH_JUMP_PX`` pixel sizes are left out so an edge does not blend
    foreground with background), then the horizontal and vertical tangents
    of that smoothed image are crossed and turned to face the camera.
    """
    from scipy.ndimage import uniform_filter

    valid = np.isfinite(range_image)
    filled = np.where(valid, range_image, 0.0)
    weight = uniform_filter(valid.astype(np.float64), NORMAL_WINDOW_PX, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        local_range = uniform_filter(filled, NORMAL_WINDOW_PX, mode="constant") / weight
    pixel = float(np.nanmedian(range_image)) * pixel_angle_rad if valid.any() else 1.0
    near = valid & (np.abs(range_image - local_range) < DEPTH_JUMP_PX * pixel)
    pts = np.where(near[..., None], grid, 0.0)
    count = uniform_filter(near.astype(np.float64), NORMAL_WINDOW_PX, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        smooth = np.stack([uniform_filter(pts[..., i], NORMAL_WINDOW_PX, mode="constant")
                           for i in range(3)], axis=-1) / count[..., None]
    smooth[~(count > 0)] = np.nan
    step = NORMAL_WINDOW_PX // 2

    def tangent(axis: int) -> np.ndarray:
        ahead = np.full_like(smooth, np.nan)
        behind = np.full_like(smooth, np.nan)
        if axis == 1:
            ahead[:, :-step] = smooth[:, step:]
            behind[:, step:] = smooth[:, :-step]
        else:
            ahead[:-step] = smooth[step:]
            behind[step:] = smooth[:-step]
        central = ahead - behind
        here = np.where(valid[..., None], smooth, np.nan)
        # At the edge of the data fall back to a one-sided difference.
        one_sided = np.where(np.isfinite(ahead), ahead - here, here - behind)
        return np.where(np.isfinite(central), central, one_sided)

    normals = np.cross(tangent(1), tangent(0))
    length = np.linalg.norm(normals, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = normals / length
    normals[~(length[..., 0] > 0)] = np.nan
    towards = camera - grid
    flip = np.einsum("hwi,hwi->hw", normals, towards) < 0
    normals[flip] *= -1
    return normals


def _rot_z(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
