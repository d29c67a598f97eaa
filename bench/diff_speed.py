"""Benchmark: how long a user waits for ``station diff`` (issue 21), beside Open3D's peer.

One procedural part (:mod:`bench.generate.parts`) with one change removed
from it (:mod:`bench.generate.changes`, 0.1 mm noise profile), scanned on the
simulated turntable before and after (8 views, ~150k points each, sensor
positions in the files), each scan in its own rest pose. Then, each as its
own process, the way a user runs it (Python start-up and imports included):

* ``station diff model.stl new_scan.ply --out D`` (model to scan);
* ``station diff old_scan.ply new_scan.ply --out D`` (scan to scan);
* the peer: Open3D's documented global registration (FPFH + RANSAC, then
  point-to-plane ICP, :mod:`bench.registration_open3d`) and Open3D's
  cloud-to-cloud distance (C2C, ``compute_point_cloud_distance``) or, against
  the model, the point-to-mesh distance of its ``RaycastingScene``.

Wall seconds, CPU seconds and peak resident memory (``wait4``'s
``ru_maxrss``) per process, median of ``--repeat`` runs.

Run: ``.venv/bin/python -m bench.diff_speed [--points 150000] [--seed S] [--repeat 3]``;
writes the ``diff-speed`` section of ``bench/RESULTS.md`` (``--no-write`` to
skip; ``--keep DIR`` keeps the files). The seed is drawn fresh and printed.
"""

from __future__ import annotations

import argparse
import os
import secrets
import statistics
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench import memory
from bench.generate import runner
from bench.results import machine, table, write_section

ROOT = Path(__file__).resolve().parents[1]
PROFILE = "nextengine-macro"
DEPTH_MM = (1.0, 3.0)
TARGET_S = {"model": 2.0, "scan": 5.0}


@dataclass(frozen=True)
class Pair:
    """The files of one timed case."""

    model: Path
    old_scan: Path
    new_scan: Path
    description: str
    points: tuple[int, int]


@dataclass(frozen=True)
class Measured:
    wall_s: float
    cpu_s: float
    peak_mib: float
    code: int
    tail: str


def make_pair(seed: int, points: int, folder: Path) -> Pair:
    """A part, the part with one removed change, and a scan of each (sensor fields kept)."""
    from bench.generate.changes import make_change
    from bench.generate.parts import make_part
    from bench.generate.scans import rest_pose, scan
    from core.io.files import write_mesh, write_ply

    rng = np.random.default_rng([seed, 1])
    part = make_part(seed)
    change = make_change(part, seed, kind="removed", depth_mm=DEPTH_MM)
    old = scan(part.mesh, rest_pose(part.mesh, rng), profile=PROFILE, seed=int(rng.integers(1 << 30)),
               points=points)
    new = scan(change.mesh, rest_pose(change.mesh, rng, show=change.normal), profile=PROFILE,
               seed=int(rng.integers(1 << 30)), points=points)
    pair = Pair(folder / "old_model.stl", folder / "old_scan.ply", folder / "new_scan.ply",
                f"{part.name}; {change.description}", (len(old), len(new)))
    write_mesh(pair.model, part.mesh)
    write_ply(pair.old_scan, old.points, old.normals, dict(old.fields))
    write_ply(pair.new_scan, new.points, new.normals, dict(new.fields))
    return pair


def run_measured(argv: list[str]) -> Measured:
    """Run ``python ARGV`` from the repository; its wall, CPU, peak RSS, exit code, stderr's tail.

    Through :func:`bench.memory.run_measured`'s launcher: the peak is the
    command's own, not this process's (which holds the scans).
    """
    return Measured(*memory.run_measured(argv))


def median_run(argv: list[str], repeat: int) -> Measured:
    runs = [run_measured(argv) for _ in range(repeat)]
    for r in runs:
        if r.code != 0:
            print(f"{' '.join(argv)}: exit {r.code}\n{r.tail}", file=sys.stderr)
    return Measured(statistics.median(r.wall_s for r in runs), statistics.median(r.cpu_s for r in runs),
                    max(r.peak_mib for r in runs), max((r.code for r in runs), key=abs), runs[-1].tail)


def commands(pair: Pair, folder: Path, seed: int) -> list[tuple[str, str, list[str]]]:
    """(reference kind, who, argv) of every timed process."""
    station = ["-m", "station.cli", "diff"]
    peer = ["-m", "bench.diff_speed", "--peer"]
    return [
        ("model", "station diff", [*station, str(pair.model), str(pair.new_scan), "--out",
                                   str(folder / "d_model"), "--seed", str(seed)]),
        ("model", "Open3D registration + point-to-mesh", [*peer, str(pair.model), str(pair.new_scan),
                                                           "--seed", str(seed)]),
        ("scan", "station diff", [*station, str(pair.old_scan), str(pair.new_scan), "--out",
                                  str(folder / "d_scan"), "--seed", str(seed)]),
        ("scan", "Open3D registration + C2C", [*peer, str(pair.old_scan), str(pair.new_scan),
                                                 "--seed", str(seed)]),
    ]


def run_peer(reference: str, scan: str, seed: int) -> int:
    """The peer as its own process: Open3D registration, then Open3D's distances (numpy and Open3D only).

    Prints the median and the 95th percentile of the unsigned distances, so
    the work cannot be skipped.
    """
    import open3d as o3d

    from bench.registration_open3d import open3d_pipeline

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    moving = np.asarray(o3d.io.read_point_cloud(Path(scan)).points)
    if reference.lower().endswith((".stl", ".obj", ".off")):
        mesh = o3d.io.read_triangle_mesh(Path(reference))
        target = np.asarray(mesh.sample_points_uniformly(max(len(moving), 20_000)).points)
        pose = open3d_pipeline(moving, target, seed)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        aligned = moving @ pose[:3, :3].T + pose[:3, 3]
        distance = scene.compute_distance(o3d.core.Tensor(aligned.astype(np.float32), o3d.core.float32,
                                                           o3d.core.Device("CPU:0"))).numpy()
    else:
        target = np.asarray(o3d.io.read_point_cloud(Path(reference)).points)
        pose = open3d_pipeline(moving, target, seed)
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(moving))
        source.transform(pose)
        distance = np.asarray(source.compute_point_cloud_distance(
            o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))))
    print(f"median {np.median(distance):.4g}, p95 {np.percentile(distance, 95):.4g}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--peer"]:
        seed = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else 0
        return run_peer(argv[1], argv[2], seed)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=150_000)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--keep", type=Path, default=None, help="keep the scans and outputs here")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"bench.diff_speed: seed {seed}, {args.points} points, load average {load}", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="bench-diff-speed-") as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        pair = make_pair(seed, args.points, folder)
        print(f"pair: {pair.description}; {pair.points[0]} / {pair.points[1]} points", file=sys.stderr)
        rows, measured = [], {}
        for kind, who, cmd in commands(pair, folder, seed):
            m = median_run(cmd, args.repeat)
            measured[kind, who] = m
            print(f"{kind}: {who}: {m.wall_s:.2f} s ({m.cpu_s:.2f} CPU s), peak {m.peak_mib:.0f} MiB, "
                  f"exit {m.code}", file=sys.stderr)
            rows.append([f"{kind} → scan", who, m.wall_s, m.cpu_s, m.peak_mib, m.code])
    ratios = []
    for kind in ("model", "scan"):
        ours = measured[kind, "station diff"]
        theirs = next(m for (k, who), m in measured.items() if k == kind and who != "station diff")
        verdict = "pass" if ours.wall_s <= TARGET_S[kind] and ours.code == 0 else "FAIL"
        ratios.append(f"- {kind} to scan: `station diff` {ours.wall_s:.2f} s against the target "
                      f"{TARGET_S[kind]:g} s (**{verdict}**); {ours.wall_s / theirs.wall_s:.2f}x the peer's "
                      f"{theirs.wall_s:.2f} s in the same run.")
    commit = runner.commit()
    markdown = "\n".join([
        "## `station diff` speed (`bench/diff_speed.py`)",
        "",
        f"Machine: {machine()}; load average at the start {load} (shared with other jobs). Commit "
        f"{commit}; seed {seed} (replay: `--seed {seed}`). Part and change: {pair.description}; "
        f"scans of {pair.points[0]:,} (before) and {pair.points[1]:,} (after) points, 8 views, "
        f"0.1 mm noise. Each command its own process (start-up and imports included), median of "
        f"{args.repeat} runs; peak memory is the largest `ru_maxrss`. The peer registers with "
        "Open3D's FPFH + RANSAC + point-to-plane ICP and measures Open3D's nearest-neighbour "
        "distance (no regions, no level of detection, no images).",
        "",
        table(["comparison", "program", "wall s", "CPU s", "peak MiB", "exit"], rows),
        "",
        *ratios,
    ])
    print(markdown)
    if not args.no_write:
        write_section("diff-speed", markdown)
    return 0 if all(m.code == 0 for m in measured.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
