"""The run of a case benchmark (``bench/changes.py``, ``bench/reflect.py``): seeds, replay, rows, report.

Each benchmark gives its own cases (``plan`` a master seed into case seeds,
``run_case`` one seed into rows), its report (``markdown``) and a line per row
(``describe``); this module draws a fresh master seed (or replays one, or
single cases), runs the cases, saves the rows after each one when asked,
and writes the benchmark's section of ``bench/RESULTS.md`` for a full run.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

#: A run with at least this many parts, not quick and not single cases, is full:
#: only a full run rewrites its RESULTS.md section unless --write is given.
FULL_PARTS = 40


def cpu_seconds() -> float:
    """CPU time of this process so far (user + system, all threads), s."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def cpu_text(args: argparse.Namespace) -> str:
    """How much CPU the run took: on a shared machine this, not the wall, says what it costs."""
    cpu = getattr(args, "cpu_s", None)
    return "CPU time not recorded" if cpu is None else f"CPU {cpu / 60:.1f} min"


def commit() -> str:
    """The code measured: HEAD, and whether core/ or station/ had uncommitted changes."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here,
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "core", "station"], cwd=here,
                               capture_output=True, text=True).stdout.strip()
        return head + (" plus uncommitted changes in core/ or station/" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parser(doc: str, parts_help: str) -> argparse.ArgumentParser:
    """The options every case benchmark takes."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--parts", type=int, default=FULL_PARTS, help=parts_help)
    p.add_argument("--quick", action="store_true", help="45k points per scan instead of 80k")
    p.add_argument("--seed", type=int, default=None, help="master seed to replay (default: fresh)")
    p.add_argument("--case", type=int, action="append", default=None, help="replay only this case seed (repeatable)")
    p.add_argument("--keep", type=Path, default=None, help="keep each case's files under this directory")
    p.add_argument("--write", action="store_true", help="update RESULTS.md even for a small or quick run")
    p.add_argument("--no-write", action="store_true", help="never update RESULTS.md")
    p.add_argument("--json", type=Path, default=None, help="also write every row as JSON here (after each case)")
    p.add_argument("--measured", default=None, help="with --from-json: what code the rows measured")
    p.add_argument("--from-json", type=Path, default=None,
                   help="no run: the report of rows saved by --json (a stopped run's too)")
    return p


def run(argv: Sequence[str] | None, *, doc: str, parts_help: str, section: str, row_type: type,
        plan: Callable[[int, int], list[int]], run_case: Callable[..., list[Any]],
        markdown: Callable[[list[Any], int | None, argparse.Namespace, float], str],
        describe: Callable[[Any], str]) -> int:
    """Parse ``argv``, run (or report saved rows), print the report, write the section. Exit code."""
    args = parser(doc, parts_help).parse_args(argv)
    args.points = 45_000 if args.quick else 80_000
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    for noisy in ("core", "station", "simulators", "trimesh"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    args.commit = commit()  # at the start: the tree may move while the run goes on
    if args.from_json:
        saved = json.loads(args.from_json.read_text())
        rows = [row_type(**r) for r in saved["rows"]]
        args.quick, args.points = saved["quick"], saved["points"]
        args.cpu_s = saved.get("cpu_s")
        args.commit = args.measured or saved.get("commit") or "not recorded"
        _report(markdown(rows, saved["master"], args, saved["wall_s"]), section, write=args.write)
        return 0
    master = None
    if args.case:
        seeds = args.case
    else:
        master = args.seed if args.seed is not None else int(np.random.SeedSequence().entropy % 10**9)
        seeds = plan(master, args.parts)
        print(f"master seed {master}: {len(seeds)} cases: {' '.join(map(str, seeds))}", flush=True)
    started = time.perf_counter()
    rows: list[Any] = []
    for i, seed in enumerate(seeds, 1):
        try:
            case_rows = run_case(seed, points=args.points, keep=args.keep / str(seed) if args.keep else None)
        except Exception:  # a benchmark reports a broken case and goes on
            logger.exception("case %d: failed", seed)
            continue
        rows += case_rows
        if args.json:  # after every case, so a stopped run keeps what it measured
            _save(args, rows, master, time.perf_counter() - started)
        for row in case_rows:
            print(f"[{i}/{len(seeds)}] case {seed} {describe(row)}", flush=True)
    wall = time.perf_counter() - started
    args.cpu_s = cpu_seconds()
    full = args.parts >= FULL_PARTS and not args.quick and not args.case
    md = markdown(rows, master, args, wall)
    print(f"\n{len(seeds)} cases in {wall / 60:.1f} min (master seed {master})", file=sys.stderr)
    if args.json:
        _save(args, rows, master, wall)
    _report(md, section, write=(full or args.write) and not args.no_write)
    return 0


def _report(md: str, section: str, *, write: bool) -> None:
    print(md)
    if write:
        from bench.results import write_section

        write_section(section, md)


def _save(args: argparse.Namespace, rows: list[Any], master: int | None, wall_s: float) -> None:
    data = {"master": master, "quick": args.quick, "points": args.points, "wall_s": wall_s,
            "cpu_s": cpu_seconds(), "commit": args.commit, "rows": [asdict(r) for r in rows]}
    args.json.write_text(json.dumps(data, indent=1, default=str))
