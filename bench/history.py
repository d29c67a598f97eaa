"""Shop history speed: 100 parts × 100 versions in PostgreSQL.

Starts a throwaway PostgreSQL (``tests/pg.py``'s server, Debian's
``postgresql`` package), fills it with parts, stations and versions shaped
like real ones (six files each with its blob in ``blob_chunks``, regions,
summaries, branches), then measures:

* ``station history --part P --json`` as a user runs it (a new process
  each time, Python start-up included), for random parts: target under 1 s;
* the bench page's first paint in real Chromium (playwright), the page
  served by :func:`station.web.server.start_web_server` on that database,
  and the time until the first page of the part's history is in the tree:
  target under 2 s.

Random parts, stations and branch points come from a fresh seed printed
at the start (``--seed`` repeats a run). Writes the "shop history" section
of ``bench/RESULTS.md``.

    .venv/bin/python bench/history.py [--parts 100] [--versions 100] [--runs 5] [--seed S]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from bench.results import machine, table, write_section  # noqa: E402
from station.history import History  # noqa: E402
from station.history.models import (  # noqa: E402
    BlobChunkRow,
    BlobRow,
    RefRow,
    VersionFileRow,
    VersionRow,
)

STATIONS = ("bench-1", "bench-2", "bench-3", "bench-4")
ROLES = ("scan", "model", "changes", "labels", "deviation", "histogram")
HISTORY_LIMIT_S = 1.0
PAINT_LIMIT_S = 2.0
BATCH = 2000


def box_stl() -> bytes:
    import trimesh

    buffer = io.BytesIO()
    trimesh.creation.box(extents=(40.0, 20.0, 10.0)).export(buffer, file_type="stl")
    return buffer.getvalue()


def fake_file(rng: np.random.Generator, role: str, version_id: int, model: bytes) -> tuple[bytes, str]:
    """Small stand-ins for a version's files; the model is a real binary STL (thumbnails draw it),
    told apart by its 80-byte header."""
    if role == "model":
        return f"version {version_id}".encode().ljust(80, b" ") + model[80:], ".stl"
    suffix = {"scan": ".ply", "labels": ".ply", "changes": ".json", "deviation": ".png", "histogram": ".png"}[role]
    return rng.bytes(int(rng.integers(200, 2000))), suffix


def populate(url: str, data_dir: Path, parts: int, per_part: int, rng: np.random.Generator) -> list[str]:
    """Parts with per_part versions each (about one in ten a branch), bulk-inserted; their names."""
    with History(url, data_dir, station=STATIONS[0]) as history:
        names = [f"part-{i:03d}" for i in range(parts)]
        for name in names:
            history.new_part(name)
        part_ids = {p.name: p.id for p in history.parts()}
        engine = history.engine
    created = datetime.now(UTC) - timedelta(days=90)
    versions, files, blobs, chunks, heads = [], [], [], [], {}
    seen: set[str] = set()
    model = box_stl()
    vid = 0
    for name in names:
        chain: list[int] = []
        for _ in range(per_part):
            vid += 1
            parent = None if not chain else (chain[-1] if rng.random() > 0.1 else int(rng.choice(chain)))
            chain.append(vid)
            n_regions = int(rng.integers(0, 4)) if parent else 0
            regions = [{"id": j, "kind": str(rng.choice(["removed", "added"])), "points": int(rng.integers(50, 900)),
                        "area": float(rng.uniform(5, 400)), "volume": float(rng.uniform(1, 900)),
                        "max_depth": float(rng.uniform(0.2, 6)), "centroid": rng.uniform(-30, 30, 3).tolist(),
                        "model_volume_change": float(-rng.uniform(1, 900)), "action": "subtracted"}
                       for j in range(n_regions)]
            versions.append({
                "id": vid, "part_id": part_ids[name], "station": str(rng.choice(STATIONS)), "parent_id": parent,
                "created": created + timedelta(minutes=10 * vid), "trigger": "pedal", "trigger_detail": {},
                "device_driver": "nextengine", "device_model": "HD", "device_serial": "SN1",
                "device_firmware": "1.2", "device_profile": "macro", "device_calibration_hash": "cafe",
                "scan_units": "mm", "scan_points": 20000, "transform": np.eye(4).tolist(), "rmse": 0.05,
                "fitness": 0.95, "ambiguous": False, "level_of_detection": 0.2, "regions": regions,
                "model_format": "stl", "summary": {"removed_volume": 10.0, "timings_s": {"capture": 30.0}}})
            for role in ROLES:
                data, suffix = fake_file(rng, role, vid, model)
                sha = hashlib.sha256(data).hexdigest()
                files.append({"version_id": vid, "role": role, "sha256": sha, "suffix": suffix,
                              "size_bytes": len(data)})
                if sha not in seen:
                    seen.add(sha)
                    blobs.append({"sha256": sha, "size_bytes": len(data), "chunks": 1, "created": created})
                    chunks.append({"sha256": sha, "seq": 0, "data": data})
        heads[part_ids[name]] = chain[-1]
    with engine.begin() as conn:
        for rows, model in ((blobs, BlobRow), (chunks, BlobChunkRow), (versions, VersionRow),
                            (files, VersionFileRow)):
            for start in range(0, len(rows), BATCH):
                conn.execute(model.__table__.insert(), rows[start:start + BATCH])
        for part_id, head in heads.items():
            conn.execute(RefRow.__table__.update().where(RefRow.part_id == part_id, RefRow.name == "head")
                         .values(version_id=head))
        for table_name in ("versions", "version_files"):
            conn.exec_driver_sql(f"SELECT setval(pg_get_serial_sequence('{table_name}', 'id'), "
                                 f"(SELECT max(id) FROM {table_name}))")
        conn.exec_driver_sql("ANALYZE")
    engine.dispose()
    return names


def time_history_cli(config: Path, parts: list[str], runs: int, per_part: int,
                     rng: np.random.Generator) -> list[tuple[str, float, float]]:
    """(part, wall s, CPU s of the process) per run: on a shared machine CPU time is the steady figure."""
    times = []
    for part in rng.choice(parts, size=runs, replace=False):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.perf_counter()
        result = subprocess.run([sys.executable, "-m", "station.cli", "--config", str(config), "history",
                                 "--part", str(part), "--json"], cwd=ROOT, capture_output=True, text=True,
                                timeout=60, check=False)
        elapsed = time.perf_counter() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if result.returncode != 0:
            raise SystemExit(f"station history failed: {result.stderr.strip()}")
        entries = json.loads(result.stdout)
        assert len(entries) == per_part and {e["part"] for e in entries} == {str(part)}
        times.append((str(part), elapsed, cpu_s))
    return times


def time_startup(runs: int) -> list[float]:
    """CPU s of ``station history --help``: interpreter and imports, no database."""
    out = []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run([sys.executable, "-m", "station.cli", "history", "--help"], cwd=ROOT,
                       capture_output=True, timeout=60, check=True)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        out.append((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime))
    return out


def time_in_process(config: Path, parts: list[str], runs: int, rng: np.random.Generator) -> list[float]:
    """Wall s of what ``history --part P --json`` does once started: query, versions, JSON."""
    from station.config import load_config

    out = []
    with History.from_config(load_config(config)) as history:
        for part in rng.choice(parts, size=runs, replace=False):
            started = time.perf_counter()
            heads = {p.name: p.head for p in history.parts()}
            text = json.dumps([{**v.to_dict(), "head": v.id == heads.get(v.part)}
                               for v in history.versions(str(part))])
            out.append(time.perf_counter() - started)
            assert text.startswith("[{")
    return out


def time_page(config_path: Path, url: str, data_dir: Path, parts: list[str], runs: int,
              rng: np.random.Generator) -> list[tuple[str, float, float, int]]:
    """(part, first contentful paint s, first history page in the tree s, rows) per run."""
    from playwright.sync_api import sync_playwright
    from test_web_common import CHROMIUM, CHROMIUM_ARGS, WIDE

    from station.config import load_config
    from station.state import StateBus
    from station.web.server import start_web_server

    config = load_config(config_path)
    history = History.from_config(config)
    bus = StateBus()
    bus.update("state:changed", state="idle", status="waiting for the pedal",
               scanner={"connected": True, "identity": {"model": "bench"}, "problem": None})
    handle = start_web_server(config, history, bus, None)
    out = []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                for part in rng.choice(parts, size=runs, replace=False):
                    history.use_part(str(part))
                    page = browser.new_context(viewport=WIDE).new_page()
                    started = time.perf_counter()
                    page.goto(f"http://127.0.0.1:{handle.port}/?token={handle.settings.token}")
                    page.wait_for_selector(".tree-row", state="attached", timeout=30_000)
                    listed = time.perf_counter() - started
                    fcp = page.evaluate("() => (performance.getEntriesByName('first-contentful-paint')[0]"
                                        " || {startTime: NaN}).startTime / 1000")
                    rows = page.locator(".tree-row").count()
                    out.append((str(part), float(fcp), listed, rows))
                    page.context.close()
            finally:
                browser.close()
    finally:
        handle.stop()
        history.close()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", type=int, default=100)
    parser.add_argument("--versions", type=int, default=100, help="versions per part")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--no-write", action="store_true", help="do not write bench/RESULTS.md")
    args = parser.parse_args()
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    print(f"seed {seed}", flush=True)
    rng = np.random.default_rng(seed)
    from pg import start_server, stop_server

    server, pg_data = start_server()
    try:
        url = server.new_database()
        with tempfile.TemporaryDirectory(prefix="bench-history-") as scratch:
            scratch_dir = Path(scratch)
            started = time.perf_counter()
            names = populate(url, scratch_dir / "filler", args.parts, args.versions, rng)
            fill_s = time.perf_counter() - started
            total = args.parts * args.versions
            print(f"filled {total} versions ({6 * total} files) in {fill_s:.1f} s", flush=True)
            config = scratch_dir / "station.toml"
            config.write_text(f'[station]\ndata_dir = "{scratch_dir / "data"}"\nname = "bench-1"\n'
                              f'database_url = "{url}"\n[control]\nsocket = "{scratch_dir / "c.sock"}"\n'
                              f'[web]\nport = 0\n')
            cli = time_history_cli(config, names, args.runs, args.versions, rng)
            for part, s, cpu_s in cli:
                print(f"station history --part {part} --json: {s:.3f} s wall, {cpu_s:.3f} s CPU", flush=True)
            startup = time_startup(args.runs)
            inside = time_in_process(config, names, args.runs, rng)
            print(f"start-up CPU {statistics.median(startup):.3f} s; in-process query+JSON "
                  f"{statistics.median(inside):.3f} s", flush=True)
            page = time_page(config, url, scratch_dir / "data", names, args.runs, rng)
            for part, fcp, listed, rows in page:
                print(f"page for {part}: first paint {fcp:.3f} s, history listed {listed:.3f} s ({rows} rows)",
                      flush=True)
    finally:
        stop_server(server, pg_data)
    cli_s = [s for _, s, _ in cli]
    cpu_s = [c for _, _, c in cli]
    fcp_s = [f for _, f, _, _ in page]
    listed_s = [x for _, _, x, _ in page]
    ok = max(cli_s) < HISTORY_LIMIT_S and max(fcp_s) < PAINT_LIMIT_S
    load = os.getloadavg()[0]
    rows = [
        ["`station history --part P --json` (new process)", statistics.median(cli_s), max(cli_s),
         f"< {HISTORY_LIMIT_S:g} s"],
        ["... its CPU time (user + system)", statistics.median(cpu_s), max(cpu_s), "—"],
        ["... of which start-up: CPU of `station history --help` (no database)", statistics.median(startup),
         max(startup), "—"],
        [f"... and the history's share: parts, {args.versions} versions and JSON in-process", statistics.median(inside),
         max(inside), "—"],
        ["bench page first contentful paint (Chromium)", statistics.median(fcp_s), max(fcp_s),
         f"< {PAINT_LIMIT_S:g} s"],
        ["bench page: first history page (50 versions) in the tree", statistics.median(listed_s), max(listed_s),
         "—"],
    ]
    markdown = f"""## Shop history (`bench/history.py`)

{args.parts} parts × {args.versions} versions ({args.parts * args.versions} versions, {6 * args.parts * args.versions}
files with their bytes in `blob_chunks`, about one version in ten a branch, four stations) in a throwaway
PostgreSQL 15 on the same machine; {args.runs} random parts per measurement, seed {seed}. Filling took
{fill_s:.1f} s (bulk insert).

{table(["what", "median s", "max s", "target"], rows)}

{"Both targets met." if ok else "A target was MISSED."} Machine: {machine()}, shared with other jobs
(load average {load:.1f} at the end of the run: wall times include waiting for a CPU).
"""
    if not args.no_write:
        write_section("shop history", markdown)
    print(markdown)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
