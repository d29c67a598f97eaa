"""Shop history speed: 100 parts × 100 versions, on SQLite and on PostgreSQL.

Fills a database with parts, stations and versions shaped like real ones
(six file rows each, regions, summaries, branches; on PostgreSQL each
file's bytes in ``blob_chunks``; on SQLite the blob files are not written,
the listing never opens them), then measures:

* ``station history --part P --json`` as a user runs it (a new process
  each time, what the ``station`` console script runs, Python start-up
  included, ``.pyc`` caching in effect: the first run, which compiles them,
  is reported apart), for random parts: target under 1 s;
* its floor: the same rows queried by the engine's own client (``sqlite3``,
  ``psql``) as a new process, and the bare interpreter (``python -c pass``);
* on PostgreSQL, the bench page's first paint in real Chromium (playwright),
  the page served by :func:`station.web.server.start_web_server` on that
  database, and the time until the first page of the part's history is in
  the tree: target under 2 s.

The throwaway PostgreSQL server is ``tests/pg.py``'s (Debian's
``postgresql`` package). Random parts, stations and branch points come from
a fresh seed printed at the start (``--seed`` repeats a run). The machine is
shared: the load average is printed beside every figure, and CPU time (user
+ system of the process) is the steady one. Writes the "shop history"
section of ``bench/RESULTS.md``.

    .venv/bin/python bench/history.py [--parts 100] [--versions 100] [--runs 5] [--seed S]
                                      [--engines sqlite,postgresql] [--no-page]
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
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
#: What the ``station`` console script runs (``from station.cli import main``).
STATION = [sys.executable, "-c", "import sys; from station.cli import main; sys.exit(main())"]
#: The rows ``history --part P --json`` prints, as a plain query (the peer clients' floor).
PEER_SQL = ("SELECT v.*, f.role, f.sha256, f.suffix, f.size_bytes FROM versions v "
            "LEFT JOIN version_files f ON f.version_id = v.id "
            "WHERE v.part_id = (SELECT id FROM parts WHERE name = '{part}') ORDER BY v.id, f.role")


@dataclass
class Run:
    """One timed process: wall and CPU seconds, and the 1-minute load average when it ended."""

    wall_s: float
    cpu_s: float
    load: float


@dataclass
class EngineResult:
    engine: str
    fill_s: float
    first: Run | None = None
    plan: str = ""
    no_pyc: list[Run] = field(default_factory=list)
    cli: list[Run] = field(default_factory=list)
    peer: list[Run] = field(default_factory=list)
    bare: list[Run] = field(default_factory=list)
    driver: list[Run] = field(default_factory=list)
    help: list[Run] = field(default_factory=list)
    inside: list[float] = field(default_factory=list)
    listing: list[float] = field(default_factory=list)
    page: list[tuple[str, float, float, int]] = field(default_factory=list)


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


def version_row(rng: np.random.Generator, vid: int, part_id: int, parent: int | None,
                created: datetime) -> dict:
    n_regions = int(rng.integers(0, 4)) if parent else 0
    regions = [{"id": j, "kind": str(rng.choice(["removed", "added"])), "points": int(rng.integers(50, 900)),
                "area": float(rng.uniform(5, 400)), "volume": float(rng.uniform(1, 900)),
                "max_depth": float(rng.uniform(0.2, 6)), "centroid": rng.uniform(-30, 30, 3).tolist(),
                "model_volume_change": float(-rng.uniform(1, 900)), "action": "subtracted"}
               for j in range(n_regions)]
    return {
        "id": vid, "part_id": part_id, "station": str(rng.choice(STATIONS)), "parent_id": parent,
        "created": created, "trigger": "pedal", "trigger_detail": {},
        "device_driver": "nextengine", "device_model": "HD", "device_serial": "SN1",
        "device_firmware": "1.2", "device_profile": "macro", "device_calibration_hash": "cafe",
        "scan_units": "mm", "scan_points": 20000, "transform": np.eye(4).tolist(), "rmse": 0.05,
        "fitness": 0.95, "ambiguous": False, "level_of_detection": 0.2, "regions": regions,
        "model_format": "stl", "summary": {"removed_volume": 10.0, "timings_s": {"capture": 30.0}}}


def populate(url: str, data_dir: Path, parts: int, per_part: int, rng: np.random.Generator) -> list[str]:
    """Parts with per_part versions each (about one in ten a branch), bulk-inserted; their names.

    On PostgreSQL each file's bytes go to ``blobs``/``blob_chunks`` as a station stores them.
    """
    with History(url, data_dir, station=STATIONS[0]) as history:
        names = [f"part-{i:03d}" for i in range(parts)]
        for name in names:
            history.new_part(name)
        part_ids = {p.name: p.id for p in history.parts()}
        engine = history.engine
    shared = engine.dialect.name == "postgresql"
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
            versions.append(version_row(rng, vid, part_ids[name], parent, created + timedelta(minutes=10 * vid)))
            for role in ROLES:
                data, suffix = fake_file(rng, role, vid, model)
                sha = hashlib.sha256(data).hexdigest()
                files.append({"version_id": vid, "role": role, "sha256": sha, "suffix": suffix,
                              "size_bytes": len(data)})
                if shared and sha not in seen:
                    seen.add(sha)
                    blobs.append({"sha256": sha, "size_bytes": len(data), "chunks": 1, "created": created})
                    chunks.append({"sha256": sha, "seq": 0, "data": data})
        heads[part_ids[name]] = chain[-1]
    with engine.begin() as conn:
        for rows, table_model in ((blobs, BlobRow), (chunks, BlobChunkRow), (versions, VersionRow),
                                  (files, VersionFileRow)):
            for start in range(0, len(rows), BATCH):
                conn.execute(table_model.__table__.insert(), rows[start:start + BATCH])
        for part_id, head in heads.items():
            conn.execute(RefRow.__table__.update().where(RefRow.part_id == part_id, RefRow.name == "head")
                         .values(version_id=head))
        if shared:
            for table_name in ("versions", "version_files"):
                conn.exec_driver_sql(f"SELECT setval(pg_get_serial_sequence('{table_name}', 'id'), "
                                     f"(SELECT max(id) FROM {table_name}))")
        conn.exec_driver_sql("ANALYZE")
    engine.dispose()
    return names


def timed(args: Sequence[str], env: dict[str, str], check: Callable[[str], None] | None = None) -> Run:
    """Run a process once: wall s, CPU s (user + system of the child), load average at its end."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    result = subprocess.run(list(args), cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
                            env=env)
    elapsed = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(args[:4])}...: exit {result.returncode}: {result.stderr.strip()[-500:]}")
    if check is not None:
        check(result.stdout)
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return Run(elapsed, cpu_s, os.getloadavg()[0])


def history_check(part: str, per_part: int) -> Callable[[str], None]:
    def check(stdout: str) -> None:
        entries = json.loads(stdout)
        assert len(entries) == per_part and {e["part"] for e in entries} == {part}, "wrong entries"
        assert all("station" in e and "files" in e for e in entries)
    return check


def driver_module(engine: str) -> str:
    return "sqlite3" if engine == "sqlite" else "psycopg"


def peer_command(engine: str, url: str, db_path: Path | None, server: object, part: str) -> list[str]:
    """The engine's own client querying the rows the listing prints."""
    sql = PEER_SQL.format(part=part)
    if engine == "sqlite":
        return ["sqlite3", "-readonly", str(db_path), sql]
    database = url.split("@/", 1)[1].split("?", 1)[0]
    return ["psql", "-h", str(server.socket_dir), "-U", server.user, "-d", database, "-At", "-c", sql]


def query_plan(url: str, part: str) -> str:
    """The database's plan for the listing's first page of one part (index or scan)."""
    from sqlalchemy import create_engine

    from station.history.listing import page_sql

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            part_id = conn.exec_driver_sql(f"SELECT id FROM parts WHERE name = '{part}'").scalar()
            sql = page_sql([f"part_id = {int(part_id)}"]).replace("?", "0")
            if engine.dialect.name == "sqlite":
                return "; ".join(str(row[-1]) for row in conn.exec_driver_sql(f"EXPLAIN QUERY PLAN {sql}"))
            return "; ".join(" ".join(str(row[0]).split()) for row in conn.exec_driver_sql(f"EXPLAIN {sql}"))
    finally:
        engine.dispose()


def time_in_process(config: Path, parts: list[str], runs: int, rng: np.random.Generator) -> list[float]:
    """Wall s of the ORM read of ``history --part P --json`` once started (parts, versions, JSON)."""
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


def time_listing(config: Path, parts: list[str], runs: int, rng: np.random.Generator) -> list[float]:
    """Wall s of what ``history --part P --json`` now does once started: the listing read and its JSON."""
    from station.config import load_config
    from station.history.listing import open_listing

    config_read = load_config(config)
    out = []
    for part in rng.choice(parts, size=runs, replace=False):
        started = time.perf_counter()
        listing = open_listing(config_read.db_url, config_read.data_dir, config_read.station_name)
        assert listing is not None, "the listing fell back to History"
        with listing:
            heads = listing.heads()
            text = json.dumps([{**v.to_dict(), "head": v.id == heads.get(v.part)}
                               for v in listing.versions(str(part))], allow_nan=False)
        out.append(time.perf_counter() - started)
        assert text.startswith("[{")
    return out


def time_page(config_path: Path, parts: list[str], runs: int,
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


def write_config(scratch: Path, url: str) -> Path:
    config = scratch / "station.toml"
    database = f'database_url = "{url}"\n' if url.startswith("postgresql") else ""
    config.write_text(f'[station]\ndata_dir = "{scratch / "data"}"\nname = "bench-1"\n{database}'
                      f'[control]\nsocket = "{scratch / "c.sock"}"\n[web]\nport = 0\n')
    return config


def measure(engine: str, url: str, scratch: Path, server: object, args: argparse.Namespace,
            rng: np.random.Generator) -> EngineResult:
    started = time.perf_counter()
    names = populate(url, scratch / ("filler" if engine != "sqlite" else "data"), args.parts, args.versions, rng)
    result = EngineResult(engine, time.perf_counter() - started)
    print(f"[{engine}] filled {args.parts * args.versions} versions in {result.fill_s:.1f} s "
          f"(load {os.getloadavg()[0]:.1f})", flush=True)
    config = write_config(scratch, url)
    # .pyc caching as in an installed tree, in a cache of the bench's own.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(scratch / "pycache")
    history = [*STATION, "--config", str(config), "history", "--json", "--part"]
    db_path = scratch / "data" / "history.sqlite3" if engine == "sqlite" else None
    parts = [str(p) for p in rng.choice(names, size=args.runs + 1, replace=False)]
    result.plan = query_plan(url, parts[0])
    print(f"[{engine}] plan of a page of one part: {result.plan}", flush=True)
    result.first = timed([*history, parts[0]], env, history_check(parts[0], args.versions))
    print(f"[{engine}] first run into an empty .pyc cache: {result.first.wall_s:.3f} s wall, "
          f"{result.first.cpu_s:.3f} s CPU (load {result.first.load:.1f})", flush=True)
    for part in parts[1:]:
        run = timed([*history, part], env, history_check(part, args.versions))
        peer = timed(peer_command(engine, url, db_path, server, part), env)
        bare = timed([sys.executable, "-c", "pass"], env)
        result.driver.append(timed([sys.executable, "-c", f"import {driver_module(engine)}"], env))
        result.cli.append(run)
        result.peer.append(peer)
        result.bare.append(bare)
        print(f"[{engine}] station history --part {part} --json: {run.wall_s:.3f} s wall, {run.cpu_s:.3f} s CPU "
              f"(load {run.load:.1f}); {Path(peer_command(engine, url, db_path, server, part)[0]).name}: "
              f"{peer.wall_s:.3f} s wall, {peer.cpu_s:.3f} s CPU; python -c pass {bare.wall_s:.3f} s",
              flush=True)
    result.help = [timed([*STATION, "history", "--help"], env) for _ in range(args.runs)]
    # The project's modules compiled on every run; the libraries' installed .pyc files still read.
    cold_env = {**{k: v for k, v in env.items() if k != "PYTHONPYCACHEPREFIX"}, "PYTHONDONTWRITEBYTECODE": "1"}
    result.no_pyc = [timed([*history, part], cold_env, history_check(part, args.versions)) for part in parts[1:4]]
    print(f"[{engine}] without .pyc files: {statistics.median(r.wall_s for r in result.no_pyc):.3f} s wall, "
          f"{statistics.median(r.cpu_s for r in result.no_pyc):.3f} s CPU", flush=True)
    result.inside = time_in_process(config, names, args.runs, rng)
    result.listing = time_listing(config, names, args.runs, rng)
    print(f"[{engine}] history --help CPU {statistics.median(r.cpu_s for r in result.help):.3f} s; "
          f"in-process ORM read+JSON {statistics.median(result.inside):.3f} s", flush=True)
    if engine == "postgresql" and not args.no_page:
        result.page = time_page(config, names, args.runs, rng)
        for part, fcp, listed, rows in result.page:
            print(f"[{engine}] page for {part}: first paint {fcp:.3f} s, history listed {listed:.3f} s "
                  f"({rows} rows)", flush=True)
    return result


def med_max(values: Sequence[float]) -> list[float]:
    return [min(values), statistics.median(values), max(values)]


def engine_table(r: EngineResult, versions: int) -> str:
    client = "sqlite3" if r.engine == "sqlite" else "psql"
    rows = [
        ["`station history --part P --json` (new process): wall", *med_max([x.wall_s for x in r.cli]),
         f"< {HISTORY_LIMIT_S:g} s"],
        ["... its CPU time (user + system)", *med_max([x.cpu_s for x in r.cli]), "—"],
        ["... load average (1 min) at its end", *med_max([x.load for x in r.cli]), "—"],
        [f"floor: `{client}` querying the same rows (new process): wall", *med_max([x.wall_s for x in r.peer]),
         "—"],
        ["... its CPU time", *med_max([x.cpu_s for x in r.peer]), "—"],
        ["floor: `python -c pass`: wall", *med_max([x.wall_s for x in r.bare]), "—"],
        ["... its CPU time", *med_max([x.cpu_s for x in r.bare]), "—"],
        [f"floor: `python -c 'import {driver_module(r.engine)}'` (the driver alone): CPU",
         *med_max([x.cpu_s for x in r.driver]), "—"],
        ["`station history --help` (start-up, no database): CPU", *med_max([x.cpu_s for x in r.help]), "—"],
        [f"the ORM read (`History.versions`, {versions} versions, JSON) in-process: wall", *med_max(r.inside),
         "—"],
        [f"the listing's read (`station.history.listing`, {versions} versions, JSON) in-process: wall",
         *med_max(r.listing), "—"],
    ]
    if r.first is not None:
        rows.insert(3, ["first run into an empty `.pyc` cache (compiles the standard library and libraries too): wall / CPU", "",
                        r.first.wall_s, r.first.cpu_s, "—"])
    if r.no_pyc:
        rows.insert(4, ["every run compiling the project's modules (`PYTHONDONTWRITEBYTECODE=1`): median wall / CPU", "",
                        statistics.median(x.wall_s for x in r.no_pyc), statistics.median(x.cpu_s for x in r.no_pyc),
                        "—"])
    if r.page:
        rows += [
            ["bench page first contentful paint (Chromium)", *med_max([f for _, f, _, _ in r.page]),
             f"< {PAINT_LIMIT_S:g} s"],
            ["bench page: first history page (50 versions) in the tree", *med_max([x for _, _, x, _ in r.page]),
             "—"],
        ]
    return table(["what", "min s", "median s", "max s", "target"], rows)


def met(r: EngineResult) -> bool:
    ok = max(x.wall_s for x in r.cli) < HISTORY_LIMIT_S
    return ok and (not r.page or max(f for _, f, _, _ in r.page) < PAINT_LIMIT_S)


def report(results: list[EngineResult], args: argparse.Namespace, seed: int) -> str:
    total = args.parts * args.versions
    sections = []
    for r in results:
        where = ("SQLite (WAL) file; blob files not written (the listing never opens them)"
                 if r.engine == "sqlite" else
                 "a throwaway PostgreSQL on the same machine (Unix socket), every file's bytes in `blob_chunks`")
        sections.append(f"### {r.engine}\n\n{where}; filled in {r.fill_s:.1f} s (bulk insert). "
                        f"{'Target met.' if met(r) else 'A target was MISSED.'}\n\n"
                        f"{engine_table(r, args.versions)}\n\nPlan of a page of one part's versions: "
                        f"`{r.plan}`.")
    body = "\n\n".join(sections)
    return f"""## Shop history (`bench/history.py`)

{args.parts} parts × {args.versions} versions ({total} versions, {6 * total} file rows, about one version in ten
a branch, four stations); {args.runs} random parts per measurement, each a new process as the `station`
console script runs it, with `.pyc` caching in effect; seed {seed}.

{body}

Machine: {machine()}, shared with other jobs: wall times include waiting for a CPU (the load average
beside them says how busy it was); CPU time is the steady figure.
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", type=int, default=100)
    parser.add_argument("--versions", type=int, default=100, help="versions per part")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--engines", default="sqlite,postgresql")
    parser.add_argument("--no-page", action="store_true", help="skip the bench page in Chromium")
    parser.add_argument("--no-write", action="store_true", help="do not write bench/RESULTS.md")
    args = parser.parse_args()
    seed = args.seed if args.seed is not None else int.from_bytes(os.urandom(4), "little")
    print(f"seed {seed}", flush=True)
    rng = np.random.default_rng(seed)
    from pg import start_server, stop_server

    results = []
    for engine in args.engines.split(","):
        with tempfile.TemporaryDirectory(prefix=f"bench-history-{engine}-") as scratch:
            scratch_dir = Path(scratch)
            if engine == "sqlite":
                url = f"sqlite:///{scratch_dir / 'data' / 'history.sqlite3'}"
                results.append(measure(engine, url, scratch_dir, None, args, rng))
                continue
            server, pg_data = start_server()
            try:
                results.append(measure(engine, server.new_database(), scratch_dir, server, args, rng))
            finally:
                stop_server(server, pg_data)
    markdown = report(results, args, seed)
    if not args.no_write:
        write_section("shop history", markdown)
    print(markdown)
    return 0 if all(met(r) for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
