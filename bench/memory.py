"""Benchmark: a 1-million-point scan end to end, peak memory and time (issue 21).

The repaired knight is the model; the scan is the knight after the demo's
ball-burr gouge, sampled with 1,000,000 points over its surface (area
weighted), moved off the model by a random rigid pose and given 0.05 mm of
Gaussian noise along the normals (the NextEngine macro profile's order).
Each command then runs as its own process, as a user runs it, and its
peak resident memory is read from the kernel (``wait4``'s ``ru_maxrss``,
taken by a small launcher process so the bench's own size does not count):

* ``station diff model.stl scan.ply`` (model to scan);
* ``station reflect model.stl scan.ply -o updated.stl``;
* with ``--scan-to-scan``, ``station diff before.ply scan.ply`` (two 1M-point scans).

Run: ``.venv/bin/python -m bench.memory [--points 1000000] [--scan-to-scan]``;
writes the ``memory`` section of ``bench/RESULTS.md`` (``--no-write`` to skip).
The seed is drawn fresh and printed.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from bench.generate import runner
from bench.results import machine, table, write_section

ROOT = Path(__file__).resolve().parents[1]
NOISE_MM = 0.05
TIMEOUT_S = 3600.0


def make_scan(mesh: trimesh.Trimesh, count: int, seed: int, path: Path) -> None:
    """``count`` noisy points of ``mesh`` in a random pose, with normals, as PLY."""
    from scipy.spatial.transform import Rotation

    from core.io.files import write_ply
    from core.points.sampling import sample_mesh

    rng = np.random.default_rng(seed)
    sample = sample_mesh(mesh, count=count, seed=seed)
    normals = sample.normals
    points = sample.points + normals * rng.normal(0.0, NOISE_MM, (count, 1))
    rotation = Rotation.random(random_state=rng).as_matrix()
    shift = rng.uniform(-20.0, 20.0, 3)
    write_ply(path, points @ rotation.T + shift, normals @ rotation.T)


#: Run by :func:`run_measured` as the measured command's parent: it forks
#: the command and reports the command's own usage. (A child's ``ru_maxrss``
#: starts from what its parent held when it forked, so a bench that has
#: made 1M-point scans cannot wait for the command itself: small commands
#: would all show the bench's own size.)
LAUNCHER = """
import json, os, sys, time
start = time.monotonic()
pid = os.fork()
if pid == 0:
    os.execv(sys.argv[2], sys.argv[2:])
_, status, usage = os.wait4(pid, 0)
with open(sys.argv[1], "w") as out:
    json.dump({"wall_s": time.monotonic() - start, "cpu_s": usage.ru_utime + usage.ru_stime,
               "peak_kib": usage.ru_maxrss, "code": os.waitstatus_to_exitcode(status)}, out)
"""


def run_measured(args: list[str]) -> tuple[float, float, float, int, str]:
    """``python ARGS`` from the repository: wall seconds, CPU seconds, peak RSS (MiB), exit code, stderr's tail."""
    with tempfile.TemporaryDirectory(prefix="bench-run-") as tmp, tempfile.TemporaryFile() as err:
        report = Path(tmp) / "usage.json"
        subprocess.run([sys.executable, "-c", LAUNCHER, str(report), sys.executable, *args], cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=err, check=False)
        err.seek(0)
        tail = err.read().decode(errors="replace")[-600:]
        usage = json.loads(report.read_text())
    return usage["wall_s"], usage["cpu_s"], usage["peak_kib"] / 1024.0, int(usage["code"]), tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--scan-to-scan", action="store_true", help="also diff two scans of that size")
    parser.add_argument("--only", choices=("diff", "reflect"), default=None, help="run just this command")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    from station.commands.demo import demo_workpiece, session

    seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"bench.memory: seed {seed}, {args.points} points, load average {load}", file=sys.stderr)
    rows, failed = [], False
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        folder = Path(tmp)
        work = demo_workpiece()
        model = work.save(folder / "model.stl")
        gouge = session(work.mesh, 3)[1]
        carved = gouge.apply(work)
        scan = folder / "scan.ply"
        make_scan(carved.mesh, args.points, seed, scan)
        runs = [("station diff model→scan", ["diff", str(model), str(scan), "--out", str(folder / "d1")]),
                ("station reflect", ["reflect", str(model), str(scan), "-o", str(folder / "updated.stl")])]
        if args.only is not None:
            runs = [run for run in runs if run[1][0] == args.only]
        if args.scan_to_scan:
            before = folder / "before.ply"
            make_scan(work.mesh, args.points, seed + 1, before)
            runs.append(("station diff scan→scan", ["diff", str(before), str(scan), "--out",
                                                    str(folder / "d2")]))
        for name, cmd in runs:
            wall_s, cpu_s, peak_mb, code, tail = run_measured(["-m", "station.cli", *cmd])
            print(f"{name}: {wall_s:.1f} s ({cpu_s:.1f} CPU s), peak {peak_mb:.0f} MiB, exit {code}",
                  file=sys.stderr)
            if code != 0:
                failed = True
                print(tail, file=sys.stderr)
            rows.append([name, wall_s, cpu_s, peak_mb / 1024.0, code])
    commit = runner.commit()
    markdown = "\n".join([
        "## One-million-point scan (`bench/memory.py`)",
        "",
        f"Machine: {machine()}; load average at the start {load} (shared with other jobs). Commit "
        f"{commit}; seed {seed}. The knight with the demo's gouge sampled with {args.points:,} points "
        f"(random pose, {NOISE_MM} mm noise), each command its own process; peak memory is the "
        "process's `ru_maxrss`:",
        "",
        table(["command", "wall s", "CPU s", "peak GiB", "exit"], rows),
    ])
    print(markdown)
    if not args.no_write:
        write_section("memory", markdown)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
