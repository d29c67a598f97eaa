"""Benchmark: points per second of the Digitizer triangulation pipeline.

Frames of the (repaired) knight are rendered once by the simulated camera,
then the host pipeline -- laser-on minus laser-off, sub-pixel stripe peak
per row, ray / laser-plane intersection, rotation about the turntable axis
-- is timed on them. Rendering is not part of the figure (a real camera
delivers the frames). Writes the ``triangulation`` section of
``bench/RESULTS.md``.

Run: ``.venv/bin/python -m bench.triangulation [--views N] [--repeats R]``
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from bench.datadir import DATA
from bench.results import machine, table, write_section
from core.capture.triangulation import triangulate_view
from simulators.digitizer.bench import DigitizerSimulator, load_workpiece
from simulators.digitizer.scene import BenchOptics

logger = logging.getLogger(__name__)

RESOLUTIONS = ((320, 240), (640, 480), (1280, 960))


def _frames(sim: DigitizerSimulator, views: int) -> list[tuple[float, np.ndarray, dict[int, np.ndarray]]]:
    out = []
    for view in range(views):
        angle = view * 360.0 / views
        off = sim.renderer.render(angle, {1: False, 2: False})
        on = {n: sim.renderer.render(angle, {n: True}) for n in (1, 2)}
        out.append((angle, off, on))
    return out


def _time_pipeline(frames: list, calibration: object, repeats: int) -> tuple[float, int]:
    best_s, points = float("inf"), 0
    for _ in range(repeats):
        started = time.perf_counter()
        count = 0
        for angle, off, on in frames:
            base = off.astype(np.float32)
            for laser, frame in on.items():
                pts, _, _ = triangulate_view(frame.astype(np.float32) - base, calibration, laser, angle,
                                             threshold=25.0)
                count += len(pts)
        best_s = min(best_s, time.perf_counter() - started)
        points = count
    return best_s, points


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--knight", default=str(DATA / "knight.stl"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    knight = load_workpiece(args.knight)
    rows = []
    for width, height in RESOLUTIONS:
        optics = BenchOptics.default(width=width, height=height, seed=0)
        sim = DigitizerSimulator(knight, Path("/tmp") / f"bench-digitizer-{width}.sock", seed=0, optics=optics)
        try:
            frames = _frames(sim, args.views)
            seconds, points = _time_pipeline(frames, sim.true_calibration(), args.repeats)
        finally:
            sim.camera.stop()
            sim.board.stop()
        n_frames = 2 * len(frames)
        rows.append((f"{width}x{height}", n_frames, points, seconds * 1e3 / n_frames, points / seconds,
                     n_frames / seconds))
        logger.info("%dx%d: %d points from %d laser frames in %.3f s", width, height, points, n_frames, seconds)
    md = "\n".join([
        "## Triangulation (Digitizer-style scanner)",
        "",
        f"Machine: {machine()}. `bench/triangulation.py`: the host pipeline per laser frame (laser-on minus "
        "laser-off, sub-pixel stripe peak per row, ray / laser-plane intersection, rotation about the "
        f"calibrated axis) on simulated frames of the knight, {args.views} views x 2 lasers, best of "
        f"{args.repeats}; rendering excluded. One point per image row per laser frame at most.",
        "",
        table(["resolution", "laser frames", "points", "ms / frame", "points / s", "frames / s"], rows),
    ])
    write_section("triangulation", md)


if __name__ == "__main__":
    main()
