"""Registration benchmark: ours vs Open3D's documented pipeline vs the paper's method.

Cases: the real Stanford pairs (bun045 -> bun000, bun090 -> bun045, ground
truth from bun.conf with qw negated) and simulated turntable scans of
carved parts (the repaired knight, an L bracket) where the source scan is of
the carved part and the target of the uncarved one. Each case is one pair
of clouds; the source is moved by ``--poses`` random rigid poses (any
rotation, so upside down too) and all three methods run on the same poses.

Success: rotation error < 1° and translation error (at the source's
centroid) < 0.5 % of the object's bounding diagonal. Times are in-process
wall times on already loaded arrays; the ``station register`` command is
timed separately as a whole process (Python and Open3D imports included).

    .venv/bin/python -m bench.registration [--quick] [--poses N]
"""

from __future__ import annotations

import argparse
import logging
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from bench import registration_open3d
from bench.datadir import DATA
from bench.results import machine, table, write_section
from core.io.files import quiet_open3d, read_cloud, write_ply
from core.points.sampling import bounding_diagonal
from core.registration.align import register
from core.registration.icp import rotation_angle_deg
from core.types import PointCloud

if TYPE_CHECKING:
    import open3d as o3d  # imported where used

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
#: What ``station register`` imports before it can work: its CLI module and the
#: geometry stack (numpy, plyfile through core.io.files, Open3D without its plotly
#: helpers, as the CLI loads it: :mod:`station.lazy_imports`).
STARTUP_IMPORTS = ("import station.lazy_imports as lazy; lazy.defer_open3d_plotly(); "
                   "import station.cli, station.commands.register, core.io.files, core.registration.align, open3d")
ROTATION_OK_DEG = 1.0
TRANSLATION_OK_FRACTION = 0.005


@dataclass(frozen=True)
class Case:
    name: str
    source: PointCloud
    target: PointCloud
    truth: np.ndarray  # (4, 4) source -> target


@dataclass(frozen=True)
class Trial:
    rotation_deg: float
    translation_fraction: float
    seconds: float
    timings: dict[str, float]

    @property
    def ok(self) -> bool:
        return self.rotation_deg < ROTATION_OK_DEG and self.translation_fraction < TRANSLATION_OK_FRACTION


# -- cases -----------------------------------------------------------------------

def _stanford_pose(name: str) -> np.ndarray:
    for line in (DATA / "bun.conf").read_text().splitlines():
        parts = line.split()
        if len(parts) == 9 and parts[0] == "bmesh" and parts[1] == name:
            tx, ty, tz, qx, qy, qz, qw = map(float, parts[2:])
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_quat([qx, qy, qz, -qw]).as_matrix()  # qw negated
            pose[:3, 3] = [tx, ty, tz]
            return pose
    raise KeyError(name)


def stanford_case(source: str, target: str) -> Case:
    truth = np.linalg.inv(_stanford_pose(f"{target}.ply")) @ _stanford_pose(f"{source}.ply")
    return Case(f"{source} -> {target} (real)", read_cloud(DATA / f"{source}.ply"),
                read_cloud(DATA / f"{target}.ply"), truth)


def carved_case(name: str, views: int, seed: int) -> Case:
    """Turntable scans of a carved part (source) and the part before carving (target)."""
    import manifold3d

    from simulators.physics import simulate_scan
    from simulators.workpiece import Workpiece

    if name == "knight":
        before = Workpiece.from_file(DATA / "knight.stl")
        lo, hi = before.mesh.bounds
        after = before.carve_sphere(np.array([(lo[0] + hi[0]) / 2, hi[1] - 8.0, hi[2] - 4.0]), 5.0)
    else:
        solid = (manifold3d.Manifold.cube([40.0, 20.0, 10.0]) + manifold3d.Manifold.cube([10.0, 20.0, 35.0])
                 + manifold3d.Manifold.cylinder(30.0, 4.0, 4.0, 32).translate([30.0, 10.0, 10.0]))
        mesh = solid.to_mesh()
        import trimesh

        before = Workpiece.from_mesh(trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3],
                                                     np.asarray(mesh.tri_verts)))
        after = before.carve_sphere(np.array([40.0, 20.0, 10.0]), 7.0)
    src, src_pose = simulate_scan(after.mesh, views=views, seed=seed)
    tgt, tgt_pose = simulate_scan(before.mesh, views=views, seed=seed + 1)
    return Case(f"{name}, carved (sim, {views} views)", src, tgt, tgt_pose @ np.linalg.inv(src_pose))


# -- how well a pose fits the data (the real pairs' ground truth has its own error) --------

@dataclass(frozen=True)
class DataFit:
    """How well one source -> target pose fits the raw points."""

    rotation_deg: float  # from the published pose
    median_residual: float  # |point-to-plane| at full resolution, in point spacings
    overlap: float  # share of source points with a target point within 3 spacings


def data_fit(case: Case, transform: np.ndarray) -> DataFit:
    """Median full-resolution point-to-plane residual of ``transform``, independent of every method.

    Target normals are plain 20-neighbour plane fits on the raw target, a
    measure none of the compared methods optimises; residuals count only
    within 3 point spacings (the mutual overlap).
    """
    from scipy.spatial import cKDTree

    from core.points.normals import estimate_normals

    target = case.target.points
    normals = estimate_normals(target, k=20)
    tree = cKDTree(target)
    spacing = float(np.median(tree.query(target[::20], k=2)[0][:, 1]))
    moved = case.source.points @ transform[:3, :3].T + transform[:3, 3]
    dist, nearest = tree.query(moved, distance_upper_bound=3.0 * spacing, workers=-1)
    ok = np.isfinite(dist)
    residual = np.abs(np.einsum("ij,ij->i", moved[ok] - target[nearest[ok]], normals[nearest[ok]]))
    return DataFit(rotation_angle_deg(transform, case.truth), float(np.median(residual)) / spacing,
                   float(ok.mean()))


def fit_line(case: Case, seed: int) -> str:
    """One line comparing ours, Open3D's and the published pose by :func:`data_fit`."""
    fits = {"ours": data_fit(case, ours(case.source, case.target, seed)[0]),
            "Open3D": data_fit(case, open3d_pipeline(case.source, case.target, seed)[0]),
            "bun.conf": data_fit(case, case.truth)}
    parts = "; ".join(f"{name} {f.median_residual:.4f} ({f.rotation_deg:.3f}° from bun.conf)"
                      for name, f in fits.items())
    return (f"- {case.name}, fit to the raw points from the unmoved start (median full-resolution "
            f"point-to-plane residual, in point spacings, over the {fits['ours'].overlap:.0%} overlap; "
            f"lower fits better): {parts}.")


# -- methods -----------------------------------------------------------------------

def ours(source: PointCloud, target: PointCloud, seed: int) -> tuple[np.ndarray, dict[str, float]]:
    result = register(source, target, seed=seed)
    return result.transform, result.timings


def _o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def open3d_pipeline(source: PointCloud, target: PointCloud, seed: int) -> tuple[np.ndarray, dict[str, float]]:
    """Open3D's global registration tutorial: FPFH + RANSAC, then point-to-plane ICP on full clouds."""
    return registration_open3d.open3d_pipeline(source.points, target.points, seed), {}


def paper_method(source: PointCloud, target: PointCloud, seed: int,
                 sample: int = 5000) -> tuple[np.ndarray, dict[str, float]]:
    """The paper as written: centre, PCA axes, sign flips, point-to-point ICP from each, least error.

    Both clouds are random-sampled (the paper's step 3) to ``sample`` points;
    ICP pairs every point with its closest point (no distance cut-off) and runs
    until the error stops falling.
    """
    import open3d as o3d

    from core.registration.candidates import principal_frame

    reg = o3d.pipelines.registration
    rng = np.random.default_rng(seed)

    def subsample(points: np.ndarray) -> np.ndarray:
        return points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]

    sp, tp = subsample(source.points), subsample(target.points)
    cs, es = principal_frame(sp)
    ct, et = principal_frame(tp)
    src, tgt = _o3d(sp), _o3d(tp)
    reach = float(bounding_diagonal(tp))  # effectively unlimited: every point gets a partner
    best, best_rmse = np.eye(4), np.inf
    for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):  # proper rotations only
        rotation = et @ np.diag(signs) @ es.T
        init = np.eye(4)
        init[:3, :3], init[:3, 3] = rotation, ct - rotation @ cs
        result = reg.registration_icp(src, tgt, reach, init, reg.TransformationEstimationPointToPoint(),
                                      reg.ICPConvergenceCriteria(1e-6, 1e-6, 100))
        if result.inlier_rmse < best_rmse:
            best, best_rmse = np.asarray(result.transformation), result.inlier_rmse
    return best, {}


METHODS: dict[str, Callable[[PointCloud, PointCloud, int], tuple[np.ndarray, dict[str, float]]]] = {
    "ours": ours, "open3d fpfh+ransac+icp": open3d_pipeline, "paper (pca flips + p2p icp)": paper_method}


# -- running -------------------------------------------------------------------------

def random_pose(rng: np.random.Generator, size: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    pose[:3, 3] = rng.normal(0.0, size, 3)
    return pose


def run_case(case: Case, poses: int, seed: int) -> dict[str, list[Trial]]:
    size = bounding_diagonal(case.target.points)
    centre = case.source.points.mean(axis=0)
    rng = np.random.default_rng(seed)
    trials: dict[str, list[Trial]] = {name: [] for name in METHODS}
    for k in range(poses):
        pose = random_pose(rng, size)
        moved = case.source.transformed(pose)
        truth = case.truth @ np.linalg.inv(pose)  # moved source -> target
        moved_centre = pose[:3, :3] @ centre + pose[:3, 3]
        for name, method in METHODS.items():
            started = time.perf_counter()
            try:
                with quiet_open3d():
                    estimate, timings = method(moved, case.target, k)
            except Exception as exc:  # a refusal counts as a failure, not a crash of the benchmark
                logger.warning("%s on %s pose %d: %s", name, case.name, k, exc)
                estimate, timings = np.eye(4), {}
            seconds = time.perf_counter() - started
            offset = (estimate - truth)[:3, :3] @ moved_centre + (estimate - truth)[:3, 3]
            trials[name].append(Trial(rotation_angle_deg(estimate, truth),
                                      float(np.linalg.norm(offset)) / size, seconds, timings))
        logger.info("%s pose %d: %s", case.name, k,
                    ", ".join(f"{n} {t[-1].rotation_deg:.3f}° {t[-1].seconds:.2f}s" for n, t in trials.items()))
    return trials


@dataclass(frozen=True)
class ProcessTimes:
    """Median whole-process wall times (s) on one pair of files."""

    station: float  # ``station register SOURCE TARGET --json``
    open3d: float  # ``python -m bench.registration_open3d SOURCE TARGET``
    startup: float  # Python start-up and the imports ``station register`` needs, nothing run
    runs: int  # on the case's first ``runs`` random poses


def process_seconds(case: Case, runs: int, seed: int) -> ProcessTimes:
    """Whole processes on the case's pair written to PLY: ours, Open3D's, and the start-up alone.

    The files keep the scans' per-point fields (views, sensor positions), which
    Open3D's reader ignores.

    Run ``r`` moves the source by the same random pose as trial ``r`` of
    :func:`run_case` with this ``seed``, so the in-process trials and the
    processes see the same inputs.
    """
    size = bounding_diagonal(case.target.points)
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        src, tgt = Path(tmp) / "source.ply", Path(tmp) / "target.ply"
        # With the scans' fields (view, sensor position): station scans carry them, and with them
        # station register judges near-symmetric poses by lines of sight, as in-process.
        write_ply(tgt, case.target.points, case.target.normals, dict(case.target.fields))
        station = str(Path(sys.executable).with_name("station"))
        commands = {"station": [station, "register", str(src), str(tgt), "--json"],
                    "open3d": [sys.executable, "-m", "bench.registration_open3d", str(src), str(tgt)],
                    "startup": [sys.executable, "-c", STARTUP_IMPORTS]}
        times: dict[str, list[float]] = {name: [] for name in commands}
        for _ in range(runs):  # interleaved, so a busy spell on the machine hits all alike
            moved = case.source.transformed(random_pose(rng, size))
            write_ply(src, moved.points, moved.normals, dict(moved.fields))
            for name, command in commands.items():
                started = time.perf_counter()
                subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
                times[name].append(time.perf_counter() - started)
    return ProcessTimes(**{name: statistics.median(ts) for name, ts in times.items()}, runs=runs)


def summarise(results: list[tuple[Case, dict[str, list[Trial]]]], cli: dict[str, ProcessTimes],
              poses: int, fits: list[str] | None = None) -> str:
    rows = []
    for case, trials in results:
        points = f"{len(case.source) // 1000}k / {len(case.target) // 1000}k"
        for name, ts in trials.items():
            rows.append([case.name, points, name, f"{sum(t.ok for t in ts)}/{len(ts)}",
                         statistics.median(t.rotation_deg for t in ts),
                         100 * statistics.median(t.translation_fraction for t in ts),
                         statistics.median(t.seconds for t in ts)])
    headers = ["case", "points src / tgt", "method", "success", "median rotation error (°)",
               "median translation error (% of size)", "median time (s)"]
    lines = ["## Registration (`bench/registration.py`)\n", f"Machine: {machine()}\n",
             f"{poses} random poses per case (any rotation, upside down included); success = rotation "
             f"error < {ROTATION_OK_DEG}° and translation error < {100 * TRANSLATION_OK_FRACTION}% of the "
             "bounding diagonal. In-process wall times on loaded arrays, all methods in the same run.\n",
             table(headers, rows), ""]
    for case, trials in results:
        steps: dict[str, list[float]] = {}
        for t in trials["ours"]:
            for step, s in t.timings.items():
                steps.setdefault(step, []).append(s)
        medians = {k: statistics.median(v) for k, v in steps.items()}
        parts = ", ".join(f"{k} {v:.2f}" for k, v in medians.items())
        top = ", ".join(sorted(medians, key=lambda k: -medians[k])[:3])
        ratio = (statistics.median(t.seconds for t in trials["ours"])
                 / statistics.median(t.seconds for t in trials["open3d fpfh+ransac+icp"]))
        lines.append(f"- {case.name}: ours takes {ratio:.2f}x Open3D's time; median seconds per step: {parts} "
                     f"(largest: {top}).")
    lines.extend(fits or [])
    by_name = {case.name: trials for case, trials in results}
    for name, times in cli.items():
        same = by_name[name]["open3d fpfh+ransac+icp"][:times.runs]  # the same poses in-process
        in_process = statistics.median(t.seconds for t in same)
        lines.append(
            f"- Whole processes on {name} (median of the runs): `station register --json` {times.station:.2f} s, "
            f"of which {times.startup:.2f} s is starting Python and importing what it needs (`python -c "
            f"'{STARTUP_IMPORTS}'` alone); Open3D's pipeline as its own process (`python -m "
            f"bench.registration_open3d`, numpy and Open3D imports only) {times.open3d:.2f} s. "
            f"`station register` / Open3D process = {times.station / times.open3d:.2f}x; "
            f"`station register` / Open3D in-process on the same {times.runs} poses ({in_process:.2f} s) = "
            f"{times.station / in_process:.2f}x.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 poses, real pairs and the knight only")
    parser.add_argument("--poses", type=int, default=None, help="random poses per case (default 20)")
    parser.add_argument("--no-write", action="store_true", help="print only, leave RESULTS.md alone")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    poses = args.poses or (5 if args.quick else 20)
    cases = [stanford_case("bun045", "bun000"), stanford_case("bun090", "bun045")]
    cases.append(carved_case("knight", views=12, seed=3))
    if not args.quick:
        cases.append(carved_case("bracket", views=8, seed=5))
    results: list[tuple[Case, dict[str, list[Trial]]]] = []
    for i, case in enumerate(cases):
        results.append((case, run_case(case, poses, seed=17 + i)))
        if not args.no_write:  # a long run interrupted still leaves the cases it finished
            write_section("registration", summarise(results, {}, poses))
    big = cases[2]  # the ~150k-point pair
    cli = {big.name: process_seconds(big, 1 if args.quick else 5, seed=17 + 2)}
    fits = [fit_line(case, seed=17 + i) for i, case in enumerate(cases[:2])]
    markdown = summarise(results, cli, poses, fits)
    print(markdown)
    if not args.no_write:
        write_section("registration", markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
