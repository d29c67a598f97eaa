"""``station demo``: a simulated carving session, no hardware.

What it does, in order:

1. makes the chess knight (:func:`simulators.figures.chess_knight`, generated,
   so a bare clone needs no data file) or repairs ``--workpiece``, and saves it
   as the workpiece and the initial model;
2. starts ``station simulate nextengine`` over that workpiece file;
3. runs the daemon in this process, with a simulated foot pedal (real
   ``input_event`` records through a FIFO) as its trigger;
4. for each step: changes the workpiece (step 1 leaves it untouched; the
   last glues on a handle), presses the pedal, shows the scan's progress
   and prints the regions found beside the true change;
5. copies each version's model and deviation images to
   ``DATA_DIR/versions/vN/`` and prints where they are.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_path

if TYPE_CHECKING:
    from collections.abc import Iterator

    import trimesh

    from simulators.workpiece import Workpiece
    from station.history import Version

logger = logging.getLogger(__name__)

MARKER = ".station-demo"
SIM_START_TIMEOUT_S = 180.0
#: How long the daemon waits for the simulated scanner's answer: it ray-casts
#: each view on the CPU the daemon shares, so a loaded machine is slower than a
#: real unit (whose default is a few seconds).
SIM_ANSWER_TIMEOUT_MS = 120_000
STEP_TIMEOUT_S = 900.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run a simulated carving session (no hardware)",
                       description="Scan, carve, scan again... on the simulated scanner, triggered by a "
                                   "simulated foot pedal; prints what the station found beside the truth.")
    p.add_argument("--data-dir", default="station-demo", help="where the demo's history goes (default ./station-demo)")
    p.add_argument("--steps", type=int, default=4, help="scans in the session, at least 2 (default 4)")
    p.add_argument("--seed", type=int, default=0, help="poses and noise of the simulated scans")
    p.add_argument("--workpiece", default=None,
                   help="the part to carve, a mesh file in mm (default: the generated chess knight)")
    p.add_argument("--views", type=int, default=6, help="turntable views per scan (default 6)")
    p.add_argument("--placements", type=int, default=1,
                   help="scans per version, the part laid another way between them (default 1)")
    p.set_defaults(func=run)


@dataclass(frozen=True)
class Step:
    """One step of the session: what the designer does to the part."""

    title: str
    kind: str  # "none", "removed", "added"
    depth_mm: float
    apply: Callable[[Workpiece], Workpiece]


def surface_spot(mesh: trimesh.Trimesh, aim: np.ndarray | list[float]) -> tuple[np.ndarray, np.ndarray]:
    """The surface point nearest ``aim`` and its outward normal."""
    import trimesh

    point, _, face = trimesh.proximity.closest_point(mesh, np.asarray(aim, dtype=float)[None])
    return point[0], mesh.face_normals[face[0]]


def session(mesh: trimesh.Trimesh, steps: int) -> list[Step]:
    """A baseline scan, carving steps, and a glued-on handle last (as in the paper)."""
    lo, hi = mesh.bounds
    mid = (lo + hi) / 2
    size = float(np.linalg.norm(hi - lo))
    r = size / 70  # tool sizes follow the part's size (the knight: about 1 mm)

    def gouge(w: Workpiece) -> Workpiece:
        p, n = surface_spot(w.mesh, [hi[0], mid[1] - 8 * r, mid[2]])
        return w.carve_sphere(p + n * 5 * r, radius_mm=8 * r)

    def drill(w: Workpiece) -> Workpiece:
        p, n = surface_spot(w.mesh, [lo[0], mid[1] + 6 * r, mid[2]])
        return w.drill(p, -n, radius_mm=2.5 * r, depth_mm=6 * r)

    def saw(w: Workpiece) -> Workpiece:
        p, n = surface_spot(w.mesh, [mid[0], mid[1] - 14 * r, hi[2]])
        return w.saw_cut(p, n, width_mm=2.5 * r, depth_mm=4 * r, length_mm=14 * r)

    def file(w: Workpiece) -> Workpiece:
        p, n = surface_spot(w.mesh, [mid[0], mid[1] + 2 * r, lo[2]])
        path = np.array([p + n * 2 * r - [0, 5 * r, 0], p + n * 2 * r + [0, 5 * r, 0]])
        return w.file_stroke(path, radius_mm=4.5 * r)

    def handle(w: Workpiece) -> Workpiece:
        p, n = surface_spot(w.mesh, [hi[0], mid[1] + 10 * r, mid[2]])
        return w.add_box(p + n * 3 * r, np.full(3, 8 * r))

    carving = [Step("ball-burr gouge in the flank", "removed", 3 * r, gouge),
               Step("saw a slot into the side", "removed", 4 * r, saw),
               Step("drill a hole", "removed", 6 * r, drill),
               Step("file a groove", "removed", 2.5 * r, file)]
    middle = [carving[i % len(carving)] for i in range(max(steps - 2, 0))]
    return [Step("scan the untouched part", "none", 0.0, lambda w: w), *middle,
            Step("glue on a handle", "added", 7 * r, handle)]


def demo_workpiece(path: str | Path | None = None) -> Workpiece:
    """The part the demo carves: the mesh file at ``path``, repaired, or the generated knight."""
    from simulators.figures import chess_knight
    from simulators.workpiece import Workpiece

    if path is None:
        say("station demo: making the chess knight (simulators.figures)")
        return Workpiece.from_mesh(chess_knight())
    say(f"station demo: loading and repairing {path}")
    return Workpiece.from_file(path)


def run(args: argparse.Namespace) -> int:
    if args.steps < 2:
        raise InputError(f"--steps must be at least 2, got {args.steps}")
    if args.views < 1:
        raise InputError(f"--views must be positive, got {args.views}")
    from station.config import MAX_PLACEMENTS

    if not 1 <= args.placements <= MAX_PLACEMENTS:
        raise InputError(f"--placements must be 1 to {MAX_PLACEMENTS}, got {args.placements}")

    data_dir = _fresh_dir(Path(args.data_dir))
    work = demo_workpiece(args.workpiece)
    for step in work.repair_steps:
        say(f"  repair: {step}")
    workpiece_path = work.save(data_dir / "workpiece.stl")
    model_path = work.save(data_dir / "model.stl")
    steps = session(work.mesh, args.steps)
    with _simulator(data_dir, workpiece_path, args.seed, args.views) as sim_config:
        config_path = _write_config(data_dir, sim_config, model_path, args.placements)
        results = _session(config_path, data_dir, work, steps, workpiece_path, args.placements)
    _print_where(config_path, data_dir, results)
    return 0 if all(r["version"] is not None for r in results) else 1


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _fresh_dir(path: Path) -> Path:
    path = path.resolve()
    if path.exists() and any(path.iterdir()):
        if not (path / MARKER).exists():
            raise InputError("exists and is not a station demo dir; pick another --data-dir", path)
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / MARKER).write_text("made by `station demo`; the next demo run replaces this folder\n")
    return path


@contextlib.contextmanager
def _simulator(data_dir: Path, workpiece: Path, seed: int, views: int) -> Iterator[dict[str, Any]]:
    config = data_dir / "simulator.toml"
    log = data_dir / "simulator.log"
    args = [sys.executable, "-m", "station.cli", "simulate", "nextengine", "--workpiece", str(workpiece),
            "--write-config", str(config), "--seed", str(seed), "--views", str(views),
            "--data-dir", str(data_dir / "data"), "--socket", str(data_dir / "nextengine.sock")]
    say("station demo: starting the simulated NextEngine-style scanner")
    with log.open("w") as log_file:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=log_file, start_new_session=True)
    try:
        deadline = time.monotonic() + SIM_START_TIMEOUT_S
        while not (config.exists() and "[control]" in config.read_text()):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise InputError(f"the simulator did not start: {log.read_text()[-500:]}", log)
            time.sleep(0.2)
        yield tomllib.loads(config.read_text())
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _write_config(data_dir: Path, sim: dict[str, Any], model: Path, placements: int = 1) -> Path:
    from station.config import load_config

    settings = {"timeout_ms": SIM_ANSWER_TIMEOUT_MS, **sim["scanner"]}
    scanner = "\n".join(f"{k} = {_toml_value(v)}" for k, v in settings.items())
    text = f"""# Written by `station demo`: the demo's simulated station.
[station]
data_dir = {_toml_value(sim['station']['data_dir'])}
scanner_retry_s = 1.0
placements = {placements}

[scanner]
{scanner}

[model]
path = {_toml_value(str(model))}

[control]
socket = {_toml_value(str(data_dir / 'control.sock'))}

[trigger.pedal]
type = "pedal"
device = {_toml_value(str(data_dir / 'pedal.fifo'))}
key = "KEY_B"
rediscover_s = 0.2
"""
    path = data_dir / "station.toml"
    path.write_text(text)
    load_config(path)  # fail here, not in the daemon, if anything is off
    return path


def _toml_value(value: object) -> str:
    import json

    return json.dumps(value)


def _session(config_path: Path, data_dir: Path, work: Workpiece, steps: list[Step], workpiece_path: Path,
             placements: int = 1) -> list[dict]:
    from simulators.pedal import SimulatedPedal
    from station.config import load_config
    from station.daemon import Daemon

    daemon = Daemon(load_config(config_path))
    events = daemon.bus.subscribe()
    pedal = SimulatedPedal(data_dir / "pedal.fifo")
    pedal.plug()
    results = []
    daemon.start()
    loop = threading.Thread(target=daemon.loop, name="station-loop", daemon=True)
    loop.start()
    try:
        history = daemon.history
        if history is None:  # start() opens it or raises; never None past it
            raise RuntimeError("demo: the daemon started without opening its history")
        _wait(events, lambda s: s["scanner"]["connected"] and "waiting for pedal" in s["status"], 60.0,
              "the daemon never saw both the scanner and the pedal")
        for number, step in enumerate(steps, start=1):
            before = work
            work = step.apply(work)
            if work is not before:
                work.save(workpiece_path)
            true_volume = abs(work.volume - before.volume)
            say(f"\nstep {number}/{len(steps)}: {step.title} — pressing the pedal")
            for placement in range(1, placements + 1):
                if placement > 1:
                    say(f"  laying the part another way for placement {placement} of {placements}"
                        " — pressing the pedal")
                    _lay_another_way(work, placement).save(workpiece_path)
                while not events.empty():  # what happened before this press is not this scan's progress
                    events.get_nowait()
                pedal.press()
                final = _follow_scan(events, number, len(steps))
                if final["event"] != "scan:placement":
                    break
            if final["event"] == "scan:failed":
                say(f"  scan failed: {final['last_error']}")
                results.append({"step": number, "title": step.title, "version": None})
                continue
            version = history.get(final["last_version"])
            _print_table(number, step, version, true_volume)
            results.append({"step": number, "title": step.title, "version": version.id})
    finally:
        daemon.stop()
        loop.join(timeout=120)
        daemon.shutdown()
        pedal.unplug()
    return results


def _lay_another_way(work: Workpiece, placement: int) -> Workpiece:
    """The same part turned a quarter turn per placement: the simulator puts it back in a new pose."""
    import trimesh

    from simulators.workpiece import Workpiece

    turn = trimesh.transformations.rotation_matrix(np.pi / 2 * (placement - 1), [1.0, 0.0, 0.0])
    return Workpiece.from_mesh(work.mesh.copy().apply_transform(turn), repair=False)


def _wait(events: queue.Queue, done: Callable[[dict], bool], timeout_s: float, why: str) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = events.get(timeout=0.5)
        except queue.Empty:
            continue
        if done(state):
            return state
    raise InputError(f"demo: {why} within {timeout_s:.0f} s")


def _follow_scan(events: queue.Queue, number: int, total: int) -> dict:
    """Draw a progress bar from the bus until the scan commits or fails."""
    tty = sys.stderr.isatty()
    deadline = time.monotonic() + STEP_TIMEOUT_S
    last_line = ""
    while time.monotonic() < deadline:
        try:
            state = events.get(timeout=0.5)
        except queue.Empty:
            continue
        if state["event"] in ("scan:committed", "scan:failed", "scan:placement"):
            if tty:
                sys.stderr.write("\n")
            return state
        progress = state.get("progress")
        if progress and state["state"] == "capturing":
            done, views = progress["done"], progress["total"]
            bar = "#" * round(24 * done / max(views, 1))
            line = f"  scan {number}/{total} [{bar:<24}] {done}/{views} views"
        else:
            line = f"  scan {number}/{total} {state['status']}"
        if line != last_line:
            sys.stderr.write(("\r" + line.ljust(60)) if tty else line + "\n")
            sys.stderr.flush()
            last_line = line
    raise InputError(f"demo: scan {number} did not finish within {STEP_TIMEOUT_S:.0f} s")


def _print_table(number: int, step: Step, version: Version, true_volume: float) -> None:
    units = version.units
    truth = "no change" if step.kind == "none" else \
        f"{step.kind} {true_volume:8.1f} {units}³, depth {step.depth_mm:.1f} {units}"
    print(f"\nstep {number}: {step.title}  →  version {version.id} (parent {version.parent or '-'}), "
          f"registration rmse {version.rmse or 0:.3f} {units}")
    print(f"  {'region':>6}  {'kind':8} {'volume found':>14} {'model change':>14} {'depth':>8}   truth: {truth}")
    if not version.regions:
        print(f"  {'-':>6}  {'none':8} {'':>14} {'':>14} {'':>8}")
    for region in sorted(version.regions, key=lambda r: -float(r.get("volume") or 0)):
        change = region.get("model_volume_change")
        print(f"  {region['id']:>6}  {region['kind']:8} {float(region.get('volume') or 0):10.1f} {units}³ "
              f"{'' if change is None else f'{change:+10.1f} {units}³':>14} "
              f"{float(region.get('max_depth') or 0):6.2f} {units}")
    sys.stdout.flush()


def _print_where(config_path: Path, data_dir: Path, results: list[dict]) -> None:
    from station.config import load_config
    from station.history import History

    out = data_dir / "versions"
    with History.from_config(load_config(config_path)) as history:
        print(f"\nversions (copies of each version's files in {out}):")
        for version in history.versions():
            folder = out / f"v{version.id}"
            folder.mkdir(parents=True, exist_ok=True)
            for role, f in version.files.items():
                if role in ("model", "deviation", "histogram", "changes", "labels"):
                    with atomic_path(folder / f"{role}{f.suffix}") as tmp:
                        shutil.copyfile(f.path, tmp)
            files = ", ".join(sorted(p.name for p in folder.iterdir()))
            print(f"  v{version.id}: {folder}  ({files})")
    failed = [r for r in results if r["version"] is None]
    print(f"\nhistory: {len(results) - len(failed)} versions in {data_dir / 'data'}; look with\n"
          f"  station --config {config_path} history\n  station --config {config_path} show head")
    if failed:
        print(f"{len(failed)} step(s) failed: see the messages above", file=sys.stderr)
