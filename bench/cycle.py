"""Benchmark: the daemon's cycle, pedal to committed version, stage by stage (issue 21).

The real daemon (in this process, as ``station demo`` runs it) against
``station simulate nextengine`` serving the repaired knight; each cycle is a
trigger through :meth:`station.daemon.Daemon.accept`, exactly what a pedal
press does. The session: a first scan of the untouched part against its
model, then carves (the demo's gouge, slot, hole, groove) alternating with
unchanged re-scans, with a handle glued on at step 4. Every version's
``summary`` holds its stage times (:mod:`station.timings`); this script reads
them back from the history and reports per-stage medians and 95th
percentiles, the cycle from the end of capture to the committed version
(what the user waits for once the turntable stops), and the capture itself
(the simulated scanner's own time: its turntable at 360 deg/s and the
exposure per view).

Run: ``.venv/bin/python -m bench.cycle [--cycles 20] [--views 8] [--profile out.prof]``;
writes the ``cycle`` section of ``bench/RESULTS.md`` (``--no-write`` to skip).
The seed is drawn fresh each run and printed (``--seed`` repeats a run).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import logging
import os
import pstats
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.results import machine, table, write_section
from station.timings import STAGES

logger = logging.getLogger(__name__)
#: Set by SIGTERM: the session ends after the current cycle and reports what it has.
STOP = threading.Event()

ROOT = Path(__file__).resolve().parents[1]
CYCLE_TIMEOUT_S = 900.0
#: The session's step that glues on the handle.
HANDLE_STEP = 4


@dataclass(frozen=True)
class Cycle:
    """One committed version's figures."""

    step: str
    kind: str
    timings_s: dict[str, float]
    cpu_s: dict[str, float]
    cycle_s: float
    peak_memory_mb: float
    points: int
    regions: int

    @property
    def after_capture_s(self) -> float:
        """End of capture to committed: the cycle's wall time less the capture."""
        return self.cycle_s - self.timings_s.get("capture", 0.0)


def plan(mesh: Any, cycles: int) -> list[tuple[str, str, Callable[[Any], Any]]]:
    """(title, kind, change) per cycle: untouched, carves alternating with re-scans, the handle
    glued on as the fourth step (so a run stopped early has it too)."""
    from station.commands.demo import session

    demo = session(mesh, 6)  # untouched, the four carves, the handle
    untouched, carves, handle = demo[0], demo[1:-1], demo[-1]
    steps = [(untouched.title, "none", untouched.apply)]
    k = 0
    while len(steps) < cycles:
        if len(steps) == HANDLE_STEP - 1:
            steps.append((handle.title, "added", handle.apply))
        elif len(steps) % 2:
            carve = carves[k % len(carves)]
            steps.append((carve.title, "removed", carve.apply))
            k += 1
        else:
            steps.append(("re-scan, unchanged", "none", lambda w: w))
    return steps


def write_config(folder: Path, sim: dict[str, Any], model: Path) -> Path:
    """The simulator's station config plus the initial model."""
    from station.config import load_config

    def value(v: Any) -> str:
        return json.dumps(v)

    scanner = "\n".join(f"{k} = {value(v)}" for k, v in sim["scanner"].items())
    path = folder / "station.toml"
    path.write_text(f"""[station]
data_dir = {value(sim['station']['data_dir'])}
scanner_retry_s = 1.0

[scanner]
{scanner}

[model]
path = {value(str(model))}

[control]
socket = {value(str(folder / 'control.sock'))}
""")
    load_config(path)
    return path


def start_simulator(folder: Path, workpiece: Path, seed: int, views: int) -> tuple[subprocess.Popen, dict]:
    import tomllib

    config = folder / "simulator.toml"
    log = (folder / "simulator.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "station.cli", "simulate", "nextengine", "--workpiece",
                             str(workpiece), "--write-config", str(config), "--seed", str(seed),
                             "--views", str(views), "--data-dir", str(folder / "data"),
                             "--socket", str(folder / "nextengine.sock")],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log, start_new_session=True)
    deadline = time.monotonic() + 180
    while not (config.exists() and "[control]" in config.read_text()):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"simulator did not start: {(folder / 'simulator.log').read_text()[-800:]}")
        time.sleep(0.2)
    return proc, tomllib.loads(config.read_text())


def run_session(folder: Path, seed: int, cycles: int, views: int,
                profile: cProfile.Profile | None) -> list[Cycle]:
    from drivers.triggers.base import TriggerEvent
    from station.commands.demo import demo_workpiece
    from station.config import load_config
    from station.daemon import Daemon

    work = demo_workpiece()
    workpiece = work.save(folder / "workpiece.stl")
    model = work.save(folder / "model.stl")
    steps = plan(work.mesh, cycles)
    proc, sim = start_simulator(folder, workpiece, seed, views)
    out: list[Cycle] = []
    try:
        daemon = Daemon(load_config(write_config(folder, sim, model)))
        daemon.start()

        def loop() -> None:
            if profile is not None:
                profile.enable()  # cProfile sees only the thread it is enabled in: the daemon's
            try:
                daemon.loop()
            finally:
                if profile is not None:
                    profile.disable()

        thread = threading.Thread(target=loop, name="station-loop", daemon=True)
        thread.start()
        deadline = time.monotonic() + 60
        while daemon.scanner is None:
            if time.monotonic() > deadline:
                raise RuntimeError("the daemon never connected to the simulated scanner")
            time.sleep(0.2)
        try:
            for number, (title, kind, change) in enumerate(steps, start=1):
                if STOP.is_set():
                    print(f"stopped after {number - 1} cycles (SIGTERM)", file=sys.stderr)
                    break
                before = work
                work = change(work)
                if work is not before:
                    work.save(workpiece)
                ticket = daemon.accept(TriggerEvent("bench", "press"))
                if isinstance(ticket, str):
                    raise RuntimeError(f"trigger refused: {ticket}")
                if not ticket.done.wait(CYCLE_TIMEOUT_S):
                    raise RuntimeError(f"cycle {number} did not finish in {CYCLE_TIMEOUT_S:.0f} s")
                if ticket.error is not None:
                    print(f"cycle {number} ({title}) failed: {ticket.error}", file=sys.stderr)
                    continue
                assert daemon.history is not None and ticket.version is not None
                v = daemon.history.get(ticket.version)
                s = v.summary
                cycle = Cycle(title, kind, dict(s["timings_s"]), dict(s.get("cpu_s", {})), float(s["cycle_s"]),
                              float(s["peak_memory_mb"]), v.points, len(v.regions))
                out.append(cycle)
                stages = " ".join(f"{k} {t:.2f}" for k, t in cycle.timings_s.items())
                print(f"cycle {number:2d} {title:32.32} {stages}  after capture {cycle.after_capture_s:.2f} s"
                      f"  peak {cycle.peak_memory_mb:.0f} MiB  {v.points} pts  {len(v.regions)} regions",
                      file=sys.stderr, flush=True)
        finally:
            daemon.stop()
            thread.join(timeout=120)
            daemon.shutdown()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return out


def stats(values: list[float]) -> tuple[float, float]:
    """Median and 95th percentile."""
    return float(np.median(values)), float(np.percentile(values, 95))


def report(cycles: list[Cycle], seed: int, views: int, load: str, commit: str, profile_text: str,
           planned: int) -> str:
    rows = []
    for stage in STAGES:
        values = [c.timings_s[stage] for c in cycles if stage in c.timings_s]
        cpu = [c.cpu_s[stage] for c in cycles if stage in c.cpu_s]
        if values:
            rows.append([stage, *stats(values), max(values), float(np.median(cpu)) if cpu else "–",
                         len(values)])
    after_cpu = [sum(v for k, v in c.cpu_s.items() if k != "capture") for c in cycles]
    rows.append(["end of capture → committed", *stats([c.after_capture_s for c in cycles]),
                 max(c.after_capture_s for c in cycles), float(np.median(after_cpu)), len(cycles)])
    rows.append(["whole cycle (capture included)", *stats([c.cycle_s for c in cycles]),
                 max(c.cycle_s for c in cycles), float(np.median([sum(c.cpu_s.values()) for c in cycles])),
                 len(cycles)])
    by_kind = []
    for kind in ("none", "removed", "added"):
        group = [c for c in cycles if c.kind == kind]
        if group:
            by_kind.append([kind, len(group), *stats([c.after_capture_s for c in group]),
                            float(np.median([c.timings_s.get("capture", 0.0) for c in group]))])
    capture = float(np.median([c.timings_s.get("capture", 0.0) for c in cycles]))
    after = float(np.median([c.after_capture_s for c in cycles]))
    peak = [c.peak_memory_mb for c in cycles]
    points = int(np.median([c.points for c in cycles]))
    return "\n".join([
        "## Scan cycle (`bench/cycle.py`)",
        "",
        f"Machine: {machine()}; load average at the start {load} (other jobs were running on it: "
        "times are wall times on shared cores). Commit " + commit + f"; seed {seed}; {len(cycles)} "
        f"{'' if len(cycles) >= planned else f'(of {planned} planned: stopped early) '}cycles of the daemon against the simulated NextEngine-style scanner ({views} views, "
        f"~{points} points per scan), the knight: untouched, carves alternating with unchanged "
        "re-scans, a handle glued on at step 4. Seconds per stage from each version's `summary.timings_s`:",
        "",
        table(["stage", "median s", "p95 s", "max s", "median CPU s", "cycles"], rows),
        "",
        "CPU s: the daemon process's CPU seconds in that stage, all threads, median (the render "
        "worker's own CPU is not in it: it draws while the model is reflected).",
        "",
        table(["step kind", "cycles", "after capture median s", "p95 s", "capture median s"], by_kind),
        "",
        f"The cycle from the end of capture to the committed version takes {after:.1f} s (median), "
        f"{after / capture if capture else float('nan'):.1f}x the simulated scanner's own capture time "
        f"({capture:.1f} s median: turntable at 360 deg/s and 0.05 s exposure per view). "
        f"Peak resident memory of a cycle (VmHWM, reset per cycle; the daemon process): median "
        f"{np.median(peak):.0f} MiB, max {max(peak):.0f} MiB.",
        "",
        *([profile_text] if profile_text else []),
    ])


def profile_summary(profile: cProfile.Profile, limit: int = 25) -> str:
    """The daemon thread's top functions by own time and by cumulative time."""
    import io

    lines = []
    for key in ("tottime", "cumulative"):
        stream = io.StringIO()
        pstats.Stats(profile, stream=stream).strip_dirs().sort_stats(key).print_stats(limit)
        lines.append(stream.getvalue())
    return "\n".join(lines)


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20, help="versions to commit (default 20, at least 3)")
    parser.add_argument("--views", type=int, default=8, help="turntable views per scan (default 8)")
    parser.add_argument("--seed", type=int, default=None, help="repeat a run (default: a fresh seed)")
    parser.add_argument("--profile", type=Path, default=None, help="write the daemon thread's cProfile here")
    parser.add_argument("--no-write", action="store_true", help="do not touch bench/RESULTS.md")
    args = parser.parse_args(argv)
    if args.cycles < 3:
        parser.error("--cycles must be at least 3")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"bench.cycle: seed {seed}, {args.cycles} cycles, load average {load}", file=sys.stderr)
    signal.signal(signal.SIGTERM, lambda *_: STOP.set())
    profile = cProfile.Profile() if args.profile else None
    with tempfile.TemporaryDirectory(prefix="bench-cycle-") as tmp:
        cycles = run_session(Path(tmp), seed, args.cycles, args.views, profile)
    if not cycles:
        print("no cycle committed", file=sys.stderr)
        return 1
    profile_text = ""
    if profile is not None:
        profile.dump_stats(args.profile)
        print(profile_summary(profile), file=sys.stderr)
    markdown = report(cycles, seed, args.views, load, git_commit(), profile_text, args.cycles)
    print(markdown)
    if not args.no_write:
        write_section("cycle", markdown)
    return 0 if len(cycles) == args.cycles else 1


if __name__ == "__main__":
    raise SystemExit(main())
