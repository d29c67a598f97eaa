"""The daemon loop without a model (issue 15): version 1 from the first scan, five changes, re-scans.

Usage (from the repository root)::

    .venv/bin/python bench/loop.py                 # fresh seed; prints, and writes the "loop" section
    .venv/bin/python bench/loop.py --seed S        # replay
    .venv/bin/python bench/loop.py --steps 3 --no-write --keep /tmp/loop

The real daemon (:class:`station.daemon.Daemon`, no ``[model] path``) runs
in this process against the simulated NextEngine-style scanner (served on
a Unix socket by :class:`simulators.nextengine.server.NextEngineServer`, the
driver talking to it over that socket) and is triggered by the simulated
foot pedal (``input_event`` records through a FIFO), as ``station demo``
drives it. The part is a procedural one (:mod:`bench.generate.parts`, at
most 70 mm so the fixed macro sensor sees it whole); the scanner puts it
back in a new stable rest pose whenever the workpiece file changes.

Sequence: scan the untouched part (version 1 is reconstructed from that
scan), then five times: change the part (removed and added in turn, any
tool, anywhere on the surface), scan; pick it up and put it back
untouched (a new rest pose), scan again. Per scan: the regions the version
lists, which of them lie at the true change (region centroid within
3 mm + half the change's size of its changed surface), their volume
against the boolean's, the refinements in ``changes.json`` (n/a if the
field is absent), how much of the part's surface this scan saw for the
first time, and how far the stored registration is off the true pose: its
rotation, its displacement at the part's centre, and the angle between the
error rotation's axis and the part's least-inertia (long) axis (near 0: the
registration turned the part about its own axis, as ICP lets a turned part
drift; NaN where there is no error rotation to have an axis).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.generate.changes import make_change
from bench.generate.parts import Part, make_part
from bench.generate.scans import rest_pose, seen_by
from bench.generate.surface import Surface, sample_surface

logger = logging.getLogger("bench.loop")

MAX_SIZE_MM = 70.0
DEPTH_MM = (1.0, 3.0)
VOLUME_TARGET = 0.20
#: A region is at the change when its centroid is this close to the changed surface (plus half the change's size).
NEAR_MM = 3.0
#: A surface sample counts as seen by a scan with a point this close.
SEEN_MM = 0.3
SCAN_TIMEOUT_S = 3600.0


@dataclass
class Scan:
    step: int
    what: str
    kind: str  # "first", "removed", "added", "rescan"
    true_volume_mm3: float
    version: int | None = None
    regions: int = 0
    at_change: int = 0
    found_volume_mm3: float = 0.0
    model_change_mm3: float | None = None
    refinements: int | None = None
    first_seen_pct: float = float("nan")
    rotation_error_deg: float = float("nan")
    translation_error_mm: float = float("nan")
    error_axis_to_long_axis_deg: float = float("nan")
    #: Share of the change's surface this scan saw (steps: this step's change;
    #: re-scans: the step's change before it).
    change_seen_pct: float = float("nan")
    #: Re-scans: regions at the step's change before it (what that step's scan did not see).
    at_last_change: int = 0
    seconds: float = 0.0
    error: str = ""

    @property
    def volume_error(self) -> float:
        if self.kind not in ("removed", "added") or self.true_volume_mm3 <= 0:
            return float("nan")
        return abs(self.found_volume_mm3 - self.true_volume_mm3) / self.true_volume_mm3

    @property
    def passed(self) -> bool | None:
        if self.version is None:
            return False
        if self.kind == "rescan":
            return self.regions == 0
        if self.kind == "first":
            return None
        return self.volume_error <= VOLUME_TARGET and self.regions == self.at_change


def stable_pose(mesh, rng: np.random.Generator) -> np.ndarray:
    """The simulator's ``rest_pose`` hook: a stable face down (see :mod:`bench.generate.scans`)."""
    return rest_pose(mesh, rng)


class Station:
    """The simulated scanner, the daemon and the pedal, all in this process."""

    def __init__(self, work: Path, workpiece: Path, seed: int, views: int) -> None:
        from simulators.nextengine.device import DeviceTiming, VirtualNextEngine
        from simulators.nextengine.server import NextEngineServer
        from simulators.workpiece import WorkpieceFile

        self.work = work
        self.device = VirtualNextEngine(WorkpieceFile(workpiece), seed=seed,
                                        timing=DeviceTiming(exposure_s=0.0), rest_pose=stable_pose)
        self.server = NextEngineServer([self.device], work / "ne.sock")
        self.views = views

    def __enter__(self) -> Station:
        from simulators.nextengine.cli import write_station_config
        from simulators.pedal import SimulatedPedal
        from station.config import load_config
        from station.daemon import Daemon

        self.server.start()
        config = self.work / "station.toml"
        write_station_config(config, data_dir=self.work / "data", socket_path=self.work / "ne.sock",
                             views=self.views, mode="macro")
        fifo = self.work / "pedal.fifo"
        with config.open("a") as f:
            f.write(f'[trigger.pedal]\ntype = "pedal"\ndevice = "{fifo}"\nkey = "KEY_B"\nrediscover_s = 0.2\n')
        self.daemon = Daemon(load_config(config))
        self.events = self.daemon.bus.subscribe()
        self.pedal = SimulatedPedal(fifo)
        self.pedal.plug()
        self.daemon.start()
        self.thread = threading.Thread(target=self.daemon.loop, name="station-loop", daemon=True)
        self.thread.start()
        self._wait(lambda s: s["scanner"]["connected"] and "waiting for pedal" in s["status"], 120.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.daemon.stop()
        self.thread.join(timeout=120)
        self.daemon.shutdown()
        self.pedal.unplug()
        self.server.stop()

    def scan(self) -> tuple[dict, float]:
        """Press the pedal; the final state (committed or failed) and the seconds it took."""
        while not self.events.empty():
            self.events.get_nowait()
        started = time.perf_counter()
        self.pedal.press()
        state = self._wait(lambda s: s["event"] in ("scan:committed", "scan:failed"), SCAN_TIMEOUT_S)
        return state, time.perf_counter() - started

    def _wait(self, done, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                state = self.events.get(timeout=0.5)
            except queue.Empty:
                continue
            if done(state):
                return state
        raise TimeoutError(f"the daemon did not get there within {timeout_s:.0f} s")


def run(seed: int, steps: int, views: int, keep: Path | None) -> tuple[Part, list[Scan]]:
    rng = np.random.default_rng([seed, 3])
    part = make_part(seed, max_size_mm=MAX_SIZE_MM)
    print(f"loop seed {seed}: part {part.kind} '{part.name}', {part.volume:.0f} mm³", flush=True)
    work = Path(tempfile.mkdtemp(prefix="bench-loop-", dir="/tmp")) if keep is None else keep
    work.mkdir(parents=True, exist_ok=True)
    workpiece = work / "workpiece.stl"
    # The file holds the part turned by ``turn``; the scanner's pose maps the file's frame to the table.
    turn = np.eye(4)
    _save(part, turn, workpiece)
    current = part
    seen_model: list[np.ndarray] = []
    v1_frame: np.ndarray | None = None
    results: list[Scan] = []
    truths: dict[str, list[list[float]]] = {}
    last_change = None
    try:
        with Station(work, workpiece, seed, views) as station:
            plan = [("first", None)] + [(k, "rescan") for k in
                                          (["removed", "added"] * steps)[:steps]]
            for step, (kind, _) in enumerate(plan):
                for phase in ([kind] if kind == "first" else [kind, "rescan"]):
                    change = None
                    if phase in ("removed", "added"):
                        last_change = None
                        change = make_change(current, int(rng.integers(1 << 30)), kind=phase, depth_mm=DEPTH_MM)
                        current = Part(current.seed, current.kind, current.name, change.solid, change.mesh)
                    if phase != "first":
                        turn = _random_turn(rng)
                        _save(current, turn, workpiece)
                    try:
                        state, seconds = station.scan()
                    except TimeoutError as exc:  # reported, and the loop ends here
                        results.append(Scan(step, "scan", phase, 0.0, error=str(exc)))
                        print(f"step {step} {phase}: {exc}", flush=True)
                        return part, results
                    pose = station.device.pose @ turn  # model frame -> this scan's table frame
                    if v1_frame is None:
                        v1_frame = pose
                    record = Scan(step, change.description if change else
                                  ("untouched part" if phase == "first" else "untouched, put back another way"),
                                  phase, change.volume_mm3 if change else 0.0, seconds=seconds)
                    results.append(record)
                    if state["event"] != "scan:committed":
                        record.error = str(state.get("last_error", "failed"))[:120]
                    else:
                        _score(record, station.daemon.history.get(state["last_version"]), change,
                               current, pose, v1_frame, seen_model, rng, last_change=last_change)
                        if keep is not None:  # the true scan -> version-1 transform, to replay a step
                            truths[str(record.version)] = (v1_frame @ np.linalg.inv(pose)).tolist()
                            (work / "truth.json").write_text(json.dumps(truths, indent=1))
                    if change is not None:
                        last_change = change
                    print(f"step {step} {phase}: {record.what}: version {record.version}, regions "
                          f"{record.regions} (at the change {record.at_change}), found "
                          f"{record.found_volume_mm3:.0f} of {record.true_volume_mm3:.0f} mm³, refinements "
                          f"{'n/a' if record.refinements is None else record.refinements}, first seen "
                          f"{record.first_seen_pct:.1f} %, change seen {record.change_seen_pct:.0f} %, at the "
                          f"last change {record.at_last_change}, registration off {record.rotation_error_deg:.2f}° "
                          f"(about an axis {record.error_axis_to_long_axis_deg:.1f}° from the part's "
                          f"least-inertia axis) {record.translation_error_mm:.2f} mm, {seconds:.0f} s "
                          f"{record.error}", flush=True)
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return part, results


def _random_turn(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    turn = np.eye(4)
    turn[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    return turn


def _save(part: Part, turn: np.ndarray, path: Path) -> None:
    from core.io.files import write_mesh

    write_mesh(path, part.mesh.copy().apply_transform(turn))


def _score(record: Scan, version, change, current: Part, pose: np.ndarray, v1_frame: np.ndarray,
           seen_model: list[np.ndarray], rng: np.random.Generator, *, last_change=None) -> None:
    from core.io.files import read_cloud
    from core.registration.icp import rotation_angle_deg

    record.version = version.id
    if version.transform is not None and v1_frame is not pose:
        # True scan -> version-1 frame: back from this scan's table to the model, then to version 1's table.
        truth = v1_frame @ np.linalg.inv(pose)
        found = np.asarray(version.transform, float).reshape(4, 4)
        record.rotation_error_deg = rotation_angle_deg(truth, found)
        error = found @ np.linalg.inv(truth)
        # Translation error measured at the part's centre, where it is not inflated by the rotation's lever.
        centre = v1_frame[:3, :3] @ current.mesh.bounds.mean(axis=0) + v1_frame[:3, 3]
        record.translation_error_mm = float(np.linalg.norm(error[:3, :3] @ centre + error[:3, 3] - centre))
        long_axis = v1_frame[:3, :3] @ current.mesh.principal_inertia_vectors[0]
        record.error_axis_to_long_axis_deg = _axis_angle_deg(error, long_axis)
    regions = list(version.regions)
    record.regions = len(regions)
    try:
        report = json.loads(Path(version.file("changes")).read_text())
        refinements = report.get("refinements")
        record.refinements = None if refinements is None else len(refinements)
    except Exception:  # version 1 has no changes.json
        record.refinements = None
    # What this scan saw of the part, for the first time.
    cloud = read_cloud(version.file("scan"))
    inverse = np.linalg.inv(pose)
    model_points = cloud.points @ inverse[:3, :3].T + inverse[:3, 3]
    samples, _ = sample_surface(current.mesh, 30_000, rng)
    now = seen_by(model_points, SEEN_MM, samples)
    before = seen_by(np.vstack(seen_model), SEEN_MM, samples) if seen_model else np.zeros(len(samples), bool)
    record.first_seen_pct = 100.0 * float((now & ~before).mean())
    seen_model.append(model_points)
    judged = change if change is not None else last_change
    if judged is None:
        return
    # The change's surface in version 1's frame (the frame every version's model keeps).
    pts, _ = sample_surface(judged.mesh, 30_000, rng)
    moved = pts[Surface(judged.old.mesh).distance(pts) > 0.05]
    if len(moved):
        record.change_seen_pct = 100.0 * float(seen_by(model_points, SEEN_MM, moved).mean())
    moved_v1 = moved @ v1_frame[:3, :3].T + v1_frame[:3, 3]
    size = float(np.ptp(moved, axis=0).max()) if len(moved) else 0.0
    near = NEAR_MM + 0.5 * size
    at = [r for r in regions if len(moved_v1) and float(np.min(np.linalg.norm(
        moved_v1 - np.asarray(r["centroid"], float), axis=1))) <= near]
    if change is None:
        # A re-scan's region at the change before it: what that step's scan did not see.
        record.at_last_change = len(at)
        return
    record.at_change = len(at)
    for r in at:
        if r.get("kind") == change.kind:
            record.found_volume_mm3 += float(r.get("volume") or 0.0)
            if r.get("model_volume_change") is not None:
                record.model_change_mm3 = (record.model_change_mm3 or 0.0) + float(r["model_volume_change"])


def _axis_angle_deg(error: np.ndarray, direction: np.ndarray) -> float:
    """Angle between the axis of ``error``'s rotation (``(4, 4)``) and the line along ``(3,)`` ``direction``.

    In degrees, 0 to 90 (axes have no sign); NaN when ``error`` does not rotate.
    About which axis is a registration off: the part's own long axis (a turned
    part's drift) or across it?
    """
    from scipy.spatial.transform import Rotation

    about = Rotation.from_matrix(error[:3, :3]).as_rotvec()
    length = float(np.linalg.norm(about)) * float(np.linalg.norm(direction))
    if not length > 1e-12:
        return float("nan")
    return float(np.degrees(np.arccos(min(1.0, abs(float(about @ direction)) / length))))


def markdown(seed: int, part: Part, results: list[Scan], wall_s: float, measured: str,
             views: int = 8) -> str:
    from bench.generate.tables import share, verdict
    from bench.results import machine, table

    rescans = [r for r in results if r.kind == "rescan"]
    steps = [r for r in results if r.kind in ("removed", "added")]
    refined = [r for r in results if r.kind != "first" and r.first_seen_pct >= 1.0]
    have_field = any(r.refinements is not None for r in results)
    targets = [
        ["every re-scan of the untouched part: 0 regions", share([r.regions == 0 for r in rescans]),
         verdict(all(r.regions == 0 for r in rescans) if rescans else None)],
        [f"every step's region volume within {100 * VOLUME_TARGET:.0f} % of the truth",
         share([r.volume_error <= VOLUME_TARGET for r in steps]),
         verdict(all(r.volume_error <= VOLUME_TARGET for r in steps) if steps else None)],
        ["every re-scan: no region but at the step's change before it (what that step's scan missed)",
         share([r.regions == r.at_last_change for r in rescans]),
         verdict(all(r.regions == r.at_last_change for r in rescans) if rescans else None)],
        ["no region away from the change", share([r.version is not None and r.regions == r.at_change for r in steps]),
         verdict(all(r.version is not None and r.regions == r.at_change for r in steps) if steps else None)],
        ["surface first seen (≥ 1 % of the part) shows as refinements",
         share([bool(r.refinements) for r in refined]) if have_field else "n/a (no `refinements` in changes.json)",
         verdict(all(bool(r.refinements) for r in refined) if have_field and refined else None)],
    ]
    rows = [[r.step, r.kind, r.what, r.version, r.regions, r.at_change, r.true_volume_mm3, r.found_volume_mm3,
             "-" if r.model_change_mm3 is None else r.model_change_mm3,
             f"{100 * r.volume_error:.1f} %" if np.isfinite(r.volume_error) else "-",
             "n/a" if r.refinements is None else r.refinements, r.first_seen_pct, r.change_seen_pct,
             r.at_last_change if r.kind == "rescan" else "-",
             r.rotation_error_deg, r.translation_error_mm, r.error_axis_to_long_axis_deg, r.seconds,
             {None: "-", True: "pass", False: "FAIL"}[r.passed], r.error] for r in results]
    return "\n".join([
        "## Daemon loop without a model (`bench/loop.py`)",
        "",
        f"Machine: {machine()}; code measured: {measured}; wall {wall_s / 60:.1f} min.",
        "",
        f"Seed {seed} (replay: `--seed {seed}`): part {part.kind}, '{part.name}', {part.volume:.0f} mm³. "
        "The real daemon with no `[model] path` (version 1 reconstructed from the first scan), the "
        f"simulated NextEngine-style scanner over its socket ({views} views, `nextengine-macro`, the fixed macro "
        "sensor) and the simulated pedal; each step changes the part and is scanned in a new stable rest "
        "pose, then the untouched part is put back another way and scanned again. *at change* = regions "
        f"whose centroid lies within {NEAR_MM:.0f} mm + half the change's size of its true surface; "
        "*found* = their volume of the change's kind (detection), *model ΔV* = what the model's booleans "
        "did with them; *first seen* = share of the part's surface this scan saw for the first time; "
        f"*change seen* = share of the change's surface with a scan point within {SEEN_MM} mm (a re-scan: "
        "of the change before it); *at last change* = a re-scan's regions at the change before it, "
        "which can be what that step's scan did not see; "
        "*registration off* = the version's stored scan-to-model transform against the true one "
        "(rotation, and displacement at the part's centre); *error axis to long axis* = the angle "
        "between that error rotation's axis and the part's least-inertia axis, in degrees (near 0: turned "
        "about its own axis; nan for version 1 and where the scan failed).",
        "",
        table(["target", "measured", ""], targets),
        "",
        table(["step", "scan", "what", "version", "regions", "at change", "true ΔV mm³", "found mm³",
               "model ΔV mm³", "vol err", "refinements", "first seen %", "change seen %",
               "at last change", "registration off °",
               "registration off mm", "error axis to long axis °", "pedal to version s", "target",
               "error"], rows),
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=None, help="replay this seed (default: fresh)")
    parser.add_argument("--steps", type=int, default=5, help="change steps (default 5)")
    parser.add_argument("--views", type=int, default=8, help="turntable views per scan (default 8)")
    parser.add_argument("--keep", type=Path, default=None, help="keep the station's files here")
    parser.add_argument("--no-write", action="store_true", help="print, do not update RESULTS.md")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    seed = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % 10**9)
    from bench.generate.runner import commit

    measured = commit()  # at the start: the tree may move while the loop runs
    started = time.perf_counter()
    part, results = run(seed, args.steps, args.views, args.keep)
    md = markdown(seed, part, results, time.perf_counter() - started, measured, args.views)
    print(md)
    if not args.no_write and args.steps >= 5:
        from bench.results import write_section

        write_section("loop", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
