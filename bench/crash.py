"""Crash soak: SIGKILL the daemon at random moments of scan cycles; the history must stay exact.

Run from the project root::

    .venv/bin/python -m bench.crash [--kills 100] [--seed N] [--write]

Two processes as on a bench PC: ``station simulate nextengine`` (the
simulated NextEngine-style scanner with a stepped block on its turntable) and
``station run``. Each round starts the daemon, asks for a scan over the
control socket and SIGKILLs the daemon a random time later, drawn from zero
to 1.2 times a measured whole cycle (so some kills land in capture, some in
registration, reflection or the commit, some just after). Then the history
is opened directly: SQLite's integrity check, the recovery check, every
version committed before still there with the same files, every blob's
bytes hashing to its recorded SHA-256, at most one new version per round.
Finally a clean start removes the orphans and the next scan of the
unchanged part commits as head's child with no change found.

The seed is drawn fresh unless given, and printed; ``--write`` puts the
figures in the ``crash soak`` section of ``bench/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from bench.results import machine, table, write_section
from station.control import request, stream
from station.errors import DaemonError
from station.history import History

ROOT = Path(__file__).resolve().parents[1]
STATION = [sys.executable, "-m", "station.cli"]
VIEWS = 2
START_TIMEOUT_S = 120.0


def start_simulator(work: Path, seed: int) -> tuple[subprocess.Popen, dict[str, Any]]:
    import trimesh

    from simulators.workpiece import Workpiece

    workpiece = work / "workpiece.stl"
    # A small stepped block with a knob (some 13,000 points a scan): a cycle of seconds, so the
    # kills are many and spread over the stages.
    part = Workpiece.from_mesh(trimesh.creation.box([20, 12.5, 7.5]))
    part.add_box([6, 4, 5], [5, 4, 4]).add_sphere([-6, -3, 3.5], 2.5).save(workpiece)
    sim_config = work / "sim.toml"
    log = (work / "sim.log").open("w")
    proc = subprocess.Popen([*STATION, "simulate", "nextengine", "--workpiece", str(workpiece),
                             "--write-config", str(sim_config), "--seed", str(seed), "--views", str(VIEWS),
                             "--exposure-s", "0.01"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log,
                            start_new_session=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while not (sim_config.exists() and "[control]" in sim_config.read_text()):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"simulator did not start: {(work / 'sim.log').read_text()[-2000:]}")
        time.sleep(0.2)
    config = tomllib.loads(sim_config.read_text())
    config["station"]["scanner_retry_s"] = 0.5
    config["model"] = {"path": str(workpiece)}
    return proc, config


def write_config(path: Path, config: dict[str, Any]) -> Path:
    lines = []
    for table_name, values in config.items():
        scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
        lines.append(f"[{table_name}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in scalars.items()]
        lines.append("")
        for k, v in values.items():
            if isinstance(v, dict):
                lines.append(f"[{table_name}.{k}]")
                lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
                lines.append("")
    path.write_text("\n".join(lines))
    return path


class Daemon:
    """``station run`` in its own session, its stderr in a log file."""

    def __init__(self, config: Path, sock: Path, log: Path) -> None:
        self.sock = sock
        self.log = log
        with log.open("a") as out:
            self.proc = subprocess.Popen([*STATION, "--config", str(config), "run"], cwd=ROOT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"}, stdout=subprocess.DEVNULL,
                                         stderr=out, start_new_session=True)

    def wait_ready(self) -> dict[str, Any]:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise SystemExit(f"daemon exited {self.proc.returncode} at start: "
                                 f"{self.log.read_text()[-2000:]}")
            try:
                state = request(self.sock, {"op": "status"}, timeout_s=2.0)["state"]
            except (DaemonError, OSError, ValueError):
                time.sleep(0.05)
                continue
            if state["state"] in ("idle", "scanner-missing") and state["scanner"]["connected"]:
                return state
            time.sleep(0.05)
        raise SystemExit("daemon not ready")

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        # What is left of its session (the render worker), as systemd ends a unit's cgroup.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=60)


def snapshot(history: History) -> dict[int, dict[str, str]]:
    return {v.id: {role: f.sha256 for role, f in v.files.items()} for v in history.versions()}


def check_history(url: str, data_dir: Path, known: dict[int, dict[str, str]], *,
                  new_at_most: int = 1) -> tuple[dict, list[str]]:
    """The history after a kill: (its snapshot, problems found)."""
    problems: list[str] = []
    with History(url, data_dir) as history:
        if history.integrity_check() != "ok":
            problems.append(f"integrity_check: {history.integrity_check()}")
        report = history.recover(remove_orphans=False)
        if not report.ok:
            problems.append(f"recovery check: {report}")
        now = snapshot(history)
        for version in history.versions():
            for role, f in version.files.items():
                try:
                    digest = hashlib.sha256(f.path.read_bytes()).hexdigest()
                except OSError as exc:
                    problems.append(f"version {version.id} {role}: {exc}")
                    continue
                if digest != f.sha256:
                    problems.append(f"version {version.id} {role}: blob hash {digest[:12]} != {f.sha256[:12]}")
    for vid, files in known.items():
        if now.get(vid) != files:
            problems.append(f"version {vid} changed or vanished")
    if len(set(now) - set(known)) > new_at_most:
        problems.append(f"more than {new_at_most} new version(s): {sorted(set(now) - set(known))}")
    return now, problems


def timed_scan(sock: Path) -> tuple[float, dict[str, Any]]:
    started = time.monotonic()
    replies = list(stream(sock, {"op": "scan", "wait": True}, timeout_s=600.0))
    return time.monotonic() - started, replies[-1]


def soak(kills: int, seed: int, work: Path) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    sim, raw = start_simulator(work, seed)
    config = write_config(work / "station.toml", raw)
    sock = Path(raw["control"]["socket"])
    data_dir = Path(raw["station"]["data_dir"])
    url = f"sqlite:///{data_dir / 'history.sqlite3'}"
    log = work / "daemon.log"
    stages: Counter[str] = Counter()
    problems: list[str] = []
    starts_s: list[float] = []
    try:
        daemon = Daemon(config, sock, log)
        daemon.wait_ready()
        cycle_s, first = timed_scan(sock)  # version 1, and how long a cycle takes
        if first.get("event") != "committed":
            raise SystemExit(f"the first scan failed: {first}")
        print(f"a whole cycle takes {cycle_s:.1f} s", flush=True)
        daemon.stop()
        known, _ = check_history(url, data_dir, {})
        for k in range(kills):
            t0 = time.monotonic()
            daemon = Daemon(config, sock, log)
            daemon.wait_ready()
            starts_s.append(time.monotonic() - t0)
            delay_s = float(rng.uniform(0.0, 1.2 * cycle_s))
            request(sock, {"op": "scan"})
            deadline = time.monotonic() + delay_s
            last = "accepted"
            while time.monotonic() < deadline:
                try:
                    last = request(sock, {"op": "status"}, timeout_s=1.0)["state"]["state"]
                except (DaemonError, OSError, ValueError):
                    pass
                time.sleep(min(0.05, max(deadline - time.monotonic(), 0.0)))
            daemon.kill()
            stages[last] += 1
            known, found = check_history(url, data_dir, known)
            problems += [f"kill {k} ({last}, {delay_s:.2f} s): {p}" for p in found]
            print(f"kill {k + 1}/{kills} after {delay_s:.2f} s in {last}: {len(known)} versions, "
                  f"{'ok' if not found else '; '.join(found)}", flush=True)
        # A clean start: orphans go, the next scan of the unchanged part is right.
        daemon = Daemon(config, sock, log)
        daemon.wait_ready()
        with History(url, data_dir) as history:
            referenced = {f.path for v in history.versions() for f in v.files.values()}
            orphans = set(history.blobs.iter_files()) - referenced
            head_before = history.head_id()
        if orphans:
            problems.append(f"{len(orphans)} orphan blobs after a clean start")
        _, final = timed_scan(sock)
        daemon.stop()
        with History(url, data_dir) as history:
            if final.get("event") != "committed":
                problems.append(f"the scan after the soak failed: {final}")
            else:
                version = history.get(final["version"])
                if version.parent != head_before:
                    problems.append(f"next scan's parent {version.parent}, head was {head_before}")
                removed = sum(float(r.get("volume") or 0) for r in version.regions if r.get("kind") == "removed")
                if removed > 50.0:
                    problems.append(f"next scan of the unchanged part found {removed:.0f} mm^3 removed")
            versions = len(history.versions())
        _, found = check_history(url, data_dir, known)
        problems += found
    finally:
        if sim.poll() is None:
            sim.send_signal(signal.SIGTERM)
            sim.wait(timeout=30)
    return {"seed": seed, "kills": kills, "cycle_s": cycle_s, "stages": dict(stages), "versions": versions,
            "problems": problems, "start_s": float(np.median(starts_s)) if starts_s else 0.0}


def report(result: dict[str, Any]) -> str:
    rows = [(stage, n) for stage, n in sorted(result["stages"].items(), key=lambda kv: -kv[1])]
    verdict = "all checks passed" if not result["problems"] else f"{len(result['problems'])} problems"
    lines = [
        f"`python -m bench.crash --kills {result['kills']} --seed {result['seed']}` on {machine()}.",
        "",
        f"{result['kills']} SIGKILLs of `station run` at random moments of scan cycles (simulated "
        f"NextEngine-style scanner, a stepped block, {VIEWS} views; a whole cycle took {result['cycle_s']:.1f} s, "
        f"kills drawn from 0 to 1.2 times that; median daemon start {result['start_s']:.1f} s). After each: "
        "integrity check, recovery check, every earlier version's files unchanged and every blob's "
        f"SHA-256 right, at most one new version. Then a clean start and one more scan. Result: {verdict}; "
        f"{result['versions']} versions in the end.",
        "",
        "Where the kills landed (the daemon's last reported state):",
        "",
        table(["state", "kills"], rows),
    ]
    if result["problems"]:
        lines += ["", "Problems:", ""] + [f"- {p}" for p in result["problems"][:20]]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=100)
    parser.add_argument("--seed", type=int, default=None, help="default: drawn fresh (printed)")
    parser.add_argument("--write", action="store_true", help="write the crash soak section of RESULTS.md")
    args = parser.parse_args()
    seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
    print(f"seed {seed}", flush=True)
    with tempfile.TemporaryDirectory(prefix="crash-soak-") as tmp:
        result = soak(args.kills, seed, Path(tmp))
    text = report(result)
    print(text)
    if args.write:
        write_section("crash soak", text)
    return 0 if not result["problems"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
