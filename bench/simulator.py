"""Speed and fidelity of the simulated bench: repair, carving, turntable scans, the USB path.

Run from the project root::

    .venv/bin/python -m bench.simulator [--write]

Prints a Markdown report; ``--write`` also puts it in the ``simulator``
section of ``bench/RESULTS.md``. Timings are whole wall times on a shared
machine: noisy.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from bench.datadir import DATA
from bench.results import machine, table, write_section
from core.mesh.checks import mesh_checks
from core.mesh.repair import repair_mesh
from drivers.nextengine.backend import SocketBackend
from drivers.nextengine.scanner import NextEngineScanner
from simulators.clock import FakeClock
from simulators.nextengine.device import VirtualNextEngine
from simulators.nextengine.server import NextEngineServer
from simulators.nextengine.usbvirt import VirtualBackend
from simulators.noise import NOISE_PROFILES
from simulators.physics import SensorGeometry, TurntableBench, random_rest_pose, simulate_scan
from simulators.workpiece import Workpiece

#: A bent file stroke, relative to its start (mm).
STROKE_MM = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [5.0, 0.0, 5.0]])


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - start


def _robust_sigma(mesh: trimesh.Trimesh, pose: np.ndarray, points: np.ndarray) -> float:
    placed = mesh.copy().apply_transform(pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(placed.vertices.astype(np.float32), placed.faces.astype(np.uint32))
    d = scene.compute_signed_distance(points.astype(np.float32)).numpy()
    return float(1.4826 * np.median(np.abs(d - np.median(d))))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="update bench/RESULTS.md")
    args = parser.parse_args(argv)
    shipped = trimesh.load(DATA / "knight.stl", process=False)
    result, repair_s = _timed(repair_mesh, shipped)
    knight = result.mesh
    checks = mesh_checks(knight)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(knight.vertices.astype(np.float32), knight.faces.astype(np.uint32))
    drift = float(scene.compute_distance(shipped.vertices.astype(np.float32)).numpy().max())
    volume_ref = abs(trimesh.Trimesh(shipped.vertices, shipped.faces).volume)
    out = [f"Machine: {machine()}", "", "### Repair of knight.stl", "",
           table(["seconds", "steps", "watertight", "manifold", "volume change %", "max vertex drift mm"],
                 [[repair_s, "; ".join(result.steps), checks.watertight, checks.manifold,
                   100 * (checks.volume - volume_ref) / volume_ref, drift]])]

    work = Workpiece(mesh=knight)
    top = knight.vertices[np.argmax(knight.vertices[:, 1])]
    rows = []
    for name, call in [("carve_sphere r=4", lambda: work.carve_sphere(top, 4.0)),
                       ("drill r=2 d=10", lambda: work.drill(top, [0, -1, 0], 2.0, 10.0)),
                       ("saw_cut 1x5x40", lambda: work.saw_cut(top, [0, 1, 0], 1.0, 5.0, 40.0)),
                       ("file_stroke 3 pts r=1.5", lambda: work.file_stroke(top + STROKE_MM, 1.5)),
                       ("add_box 10x4x4", lambda: work.add_box(top, [10, 4, 4]))]:
        carved, seconds = _timed(call)
        rows.append([name, seconds, carved.volume - work.volume, mesh_checks(carved.mesh).watertight])
    out += ["", "### Workpiece tools on the knight", "",
            table(["tool", "seconds", "volume change mm³", "watertight"], rows)]

    rows = []
    for profile in NOISE_PROFILES:
        (cloud, pose), seconds = _timed(simulate_scan, knight, views=8, profile=profile, seed=1)
        rows.append([profile, "fitted", len(cloud), seconds, NOISE_PROFILES[profile].range_sigma_mm,
                     _robust_sigma(knight, pose, cloud.points)])
    pose = random_rest_pose(knight, np.random.default_rng(1))
    bench = TurntableBench(knight, sensor=SensorGeometry(), seed=1)
    bench.place(pose)
    cloud, seconds = _timed(bench.scan, 8)
    rows.append(["nextengine-macro", "SensorGeometry()", len(cloud), seconds, 0.1,
                 _robust_sigma(knight, pose, cloud.points)])
    out += ["", "### Simulated 8-view turntable scans of the knight", "",
            table(["profile", "sensor", "points", "seconds", "profile σ mm", "measured σ mm (MAD)"], rows)]

    rows = []
    device = VirtualNextEngine(work, clock=FakeClock(), seed=2)
    with NextEngineScanner(backend=VirtualBackend([device])) as scanner:
        scan, seconds = _timed(scanner.capture, 8)
    rows.append(["in-process usbvirt backend, FakeClock", len(scan.cloud), seconds])
    with tempfile.TemporaryDirectory() as tmp:
        served = VirtualNextEngine(work, clock=FakeClock(), seed=2)
        with NextEngineServer([served], Path(tmp) / "nx.sock"), \
                NextEngineScanner(backend=SocketBackend(str(Path(tmp) / "nx.sock"))) as scanner:
            scan, seconds = _timed(scanner.capture, 8)
    rows.append(["Unix socket backend (server thread), FakeClock", len(scan.cloud), seconds])
    out += ["", "### Captures through the NextEngine-style driver (8 views, point blocks)", "",
            table(["path", "points", "seconds"], rows)]
    report = "\n".join(["## Simulated bench (`bench/simulator.py`)", "", *out])
    print(report)
    if args.write:
        write_section("simulator", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
