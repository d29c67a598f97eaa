"""Reflection benchmark (issue 15): ``station reflect`` on procedural parts, fresh seeds every run.

Usage (from the repository root)::

    .venv/bin/python bench/reflect.py --parts 12 --quick   # a few minutes; prints, RESULTS.md untouched
    .venv/bin/python bench/reflect.py                      # full run: 40 parts + 8 unchanged scans,
                                                           # writes the "reflect" section of RESULTS.md
    .venv/bin/python bench/reflect.py --seed S             # replay a whole run (master seed S)
    .venv/bin/python bench/reflect.py --case SEED --keep /tmp/case   # replay one case, keep its files

Each run draws a fresh master seed (printed) and one seed per case
(printed on every row); ``seed % 5`` is the case's type (0, 2 removed;
1, 3 added; 4 unchanged), the seed decides the rest: part, change (any
tool, spot anywhere on the surface), the stable rest pose of the scan (the
changed face not on the table) and the noise (0.1 mm, ``nextengine-macro``,
~80k points, 8 views). The true old model and the scan go through
``station reflect MODEL SCAN -o UPDATED --json`` in process, and the updated
model is measured against the true new part: volume change against the
boolean's, distance of the truly changed surface to the result, closed
volume. *seen* = share of the truly changed surface (≥ 0.1 mm off the old)
with a scan point within the scan's sampling radius (median distance to
the 6th neighbour, 0.3 mm at least): where less than 60 % was seen the volume
target does not apply (no reflection can know what no scan saw).

Issue 5's fixed knight sequence, which ``tests/test_reflect_sequence.py``
runs, is :mod:`bench.generate.knight_sequence` (re-exported here).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.generate import runner, scans
from bench.generate.changes import make_change
from bench.generate.knight_sequence import (  # the issue-5 sequence its test runs (names kept)
    PLACEMENT_SEED_STEP,
    scan,
    sequence_steps,
    surface_distances,
)
from bench.generate.parts import make_part
from bench.generate.scans import changed_surface_seen, coverage_radius, rest_pose, to_model
from bench.generate.station import run_station
from bench.generate.surface import Surface, sample_surface

SECTION = "reflect"
logger = logging.getLogger("bench.reflect")
__all__ = ["PLACEMENT_SEED_STEP", "main", "run_case", "scan", "sequence_steps", "surface_distances"]

PROFILE = "nextengine-macro"
CASE_TYPES = ("removed", "added", "removed", "added", "unchanged")
DEPTH_MM = (1.0, 3.0)
CHANGED_MM = 0.1
SEEN_MM = 0.3
SEEN_NEIGHBOURS = 6
SEEN_TARGET = 0.6
VOLUME_TARGET = 0.10
#: Surface samples of the truly changed part for the distance to the result.
DISTANCE_SAMPLES = 30_000


@dataclass
class Row:
    seed: int
    part_kind: str
    part: str
    change: str
    tool: str
    what: str
    depth_mm: float
    true_dv_mm3: float
    model_volume_mm3: float
    scan_points: int
    seen: float = float("nan")
    closed: bool = False
    reflected_dv_mm3: float = float("nan")
    changed_mean_mm: float = float("nan")
    changed_p95_mm: float = float("nan")
    regions: int = 0
    applied: int = 0
    refinements: int | None = None
    seconds: float = 0.0
    exit: int = 0
    error: str = ""

    @property
    def volume_error(self) -> float:
        if self.change == "unchanged":
            return abs(self.reflected_dv_mm3) / self.model_volume_mm3
        return abs(self.reflected_dv_mm3 - self.true_dv_mm3) / abs(self.true_dv_mm3)

    @property
    def applies(self) -> bool:
        """The volume target applies: a change, at least 60 % of it seen."""
        return self.change != "unchanged" and self.seen >= SEEN_TARGET

    @property
    def passed(self) -> bool | None:
        if self.change == "unchanged":
            return self.exit == 0 and self.closed and self.volume_error <= 1e-6
        if not self.applies:
            return None
        return self.exit == 0 and self.closed and self.volume_error <= VOLUME_TARGET


def plan(master: int, parts: int) -> list[int]:
    rng = np.random.default_rng(master)
    seeds = [int(rng.integers(1, 10**8)) * 5 + i % 4 for i in range(parts)]
    unchanged = [int(rng.integers(1, 10**8)) * 5 + 4 for _ in range(max(1, math.ceil(parts / 5)))]
    # An unchanged scan after every fourth changed case: a run stopped early has some of each.
    for j, seed in enumerate(unchanged):
        seeds.insert(min(5 * j + 4, len(seeds)), seed)
    return seeds


def run_case(seed: int, *, points: int, keep: Path | None = None) -> Row:
    from core.io.files import read_mesh, write_mesh, write_ply
    from core.mesh.checks import mesh_checks

    kind = CASE_TYPES[seed % 5]
    rng = np.random.default_rng([seed, 2])
    part = make_part(seed)
    if kind == "unchanged":
        new_mesh, show, tool, what, depth, dv = part.mesh, None, "-", "unchanged", 0.0, 0.0
    else:
        change = make_change(part, seed, kind=kind, depth_mm=DEPTH_MM)
        new_mesh, show, tool, what = change.mesh, change.normal, change.tool, change.description
        depth, dv = change.depth_mm, change.signed_volume_mm3
    pose = rest_pose(new_mesh, rng, show=show)
    cloud = scans.scan(new_mesh, pose, profile=PROFILE, seed=int(rng.integers(1 << 30)), points=points)
    row = Row(seed, part.kind, part.name, kind, tool, what, depth, dv, part.volume, len(cloud))
    old_surface = Surface(part.mesh)
    if kind != "unchanged":
        seen_points = to_model(cloud.points, pose)
        # Seen: a scan point within the scan's own sampling (its 6th neighbour), 0.3 mm at least.
        seen_mm = max(SEEN_MM, coverage_radius(seen_points, rng, k=SEEN_NEIGHBOURS))
        row.seen = changed_surface_seen(new_mesh, old_surface, [seen_points], CHANGED_MM, seen_mm, rng)
    work = Path(tempfile.mkdtemp(prefix=f"bench-reflect-{seed}-")) if keep is None else keep
    work.mkdir(parents=True, exist_ok=True)
    try:
        model, scan_path, out = work / "model.stl", work / "scan.ply", work / "updated.stl"
        write_mesh(model, part.mesh)
        write_ply(scan_path, cloud.points, cloud.normals, dict(cloud.fields))
        if keep is not None:
            write_mesh(work / "truth.stl", new_mesh)
        run = run_station(["reflect", str(model), str(scan_path), "-o", str(out), "--json"])
        row.seconds, row.exit = run.seconds, run.code
        if not run.ok:
            lines = (run.traceback or run.stderr).strip().splitlines()
            row.error = lines[-1] if lines else f"exit {run.code}"
            return row
        report = json.loads(run.stdout.strip().splitlines()[-1])
        regions = report.get("regions", [])
        row.regions = len(regions)
        row.applied = sum(1 for r in regions if r.get("action") != "skipped")
        refinements = report.get("refinements")
        row.refinements = None if refinements is None else len(refinements)
        # The file as a user's next program reads it (an STL's triangles joined by position).
        written = _joined(read_mesh(out))
        checks = mesh_checks(written)
        row.closed = checks.closed_volume
        model_volume = mesh_checks(_joined(read_mesh(model))).volume
        row.reflected_dv_mm3 = checks.volume - model_volume
        if kind != "unchanged":
            pts, _ = sample_surface(new_mesh, DISTANCE_SAMPLES, rng)
            changed = pts[old_surface.distance(pts) >= CHANGED_MM]
            if len(changed):
                d = Surface(written).distance(changed)
                row.changed_mean_mm, row.changed_p95_mm = float(d.mean()), float(np.percentile(d, 95))
        return row
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)


def _joined(mesh):
    import trimesh

    return trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)


def markdown(rows: list[Row], master: int | None, args: argparse.Namespace, wall_s: float) -> str:
    from bench.generate.tables import grouped, median, share, verdict
    from bench.results import machine, table

    changed = [r for r in rows if r.change != "unchanged"]
    unchanged = [r for r in rows if r.change == "unchanged"]
    targets = []
    for kind in ("removed", "added"):
        group = [r for r in changed if r.change == kind and r.applies]
        ok = [bool(r.passed) for r in group]
        targets.append([f"{kind}: ΔV within {100 * VOLUME_TARGET:.0f} % where ≥ {100 * SEEN_TARGET:.0f} % seen",
                        share(ok), verdict(all(ok) if group else None)])
    closed = [r.closed for r in rows if r.exit == 0]
    targets.append(["every updated model a closed volume", share(closed), verdict(all(closed) if closed else None)])
    same = [bool(r.passed) for r in unchanged]
    targets.append(["unchanged scan: model written unchanged (abs ΔV ≤ 1e-6 V)", share(same),
                    verdict(all(same) if same else None)])
    crashed = [r for r in rows if r.exit not in (0, 1)]
    targets.append(["no traceback / crash of `station reflect`", f"{len(crashed)} of {len(rows)} runs",
                    verdict(not crashed)])

    def summarise(group: list[Row]) -> list[object]:
        applies = [r for r in group if r.applies]
        return [len(group), len(applies), share([bool(r.passed) for r in applies]),
                median([100 * r.volume_error for r in applies]),
                median([100 * r.volume_error for r in group if r.exit == 0]),
                median([r.seen for r in group]), median([r.changed_mean_mm for r in group]),
                median([r.seconds for r in group])]

    head = ["cases", "≥ 60 % seen", "ΔV within 10 %", "median ΔV err % (seen)", "median ΔV err % (all)",
            "median seen", "changed surface mean mm", "median s"]

    def fmt(r: Row) -> list[object]:
        return [r.seed, r.part_kind, r.part, r.what, r.depth_mm, r.scan_points, f"{100 * r.seen:.0f} %"
                if np.isfinite(r.seen) else "-", r.true_dv_mm3, r.reflected_dv_mm3,
                f"{100 * r.volume_error:.1f} %" if np.isfinite(r.reflected_dv_mm3) else "-",
                r.changed_mean_mm, r.changed_p95_mm, "yes" if r.closed else "NO", f"{r.applied}/{r.regions}",
                "n/a" if r.refinements is None else r.refinements, r.seconds,
                {None: "n/a", True: "pass", False: "FAIL"}[r.passed], r.error]

    replay = f"`--seed {master}`" if master is not None else "the case seeds below (`--case SEED`)"
    return "\n".join([
        "## Mesh reflection (`bench/reflect.py`)",
        "",
        f"Machine: {machine()}; code measured: {args.commit}; wall {wall_s / 60:.1f} min, "
        f"{runner.cpu_text(args)} ({'quick, ' if args.quick else ''}{args.points} points per scan).",
        "",
        f"Master seed {master} (replay: {replay}); {len(changed)} changed parts, {len(unchanged)} unchanged "
        "scans. Procedural parts and changes as in the change-detection section (nominal depth 1-3 mm), "
        "one 0.1 mm scan (`nextengine-macro`, 8 views) in a new stable rest pose with the changed face "
        "not on the table, reflected by `station reflect MODEL SCAN -o UPDATED --json` (in process). "
        "ΔV = volume of the updated file as read back minus the model's, against the boolean's; *seen* = "
        f"share of the truly changed surface (≥ {CHANGED_MM} mm off the old) with a scan point within "
        f"the scan's sampling radius (median 6th-neighbour distance, ≥ {SEEN_MM} mm); the {100 * VOLUME_TARGET:.0f} % target applies where ≥ {100 * SEEN_TARGET:.0f} % was "
        "seen. *changed surface mean* = mean distance of the truly changed surface to the result. "
        "*applied* = regions whose boolean ran, of those found.",
        "",
        "### Targets (issue 15)",
        "",
        table(["target", "measured", ""], targets),
        "",
        "### Per class of part",
        "",
        table(["change", "part", *head], grouped(changed, lambda r: (r.change, r.part_kind), summarise)),
        "",
        "### Per class of change",
        "",
        table(["change", "tool", *head], grouped(changed, lambda r: (r.change, r.tool), summarise)),
        "",
        "### Every case",
        "",
        table(["seed", "part", "shape", "change", "depth mm", "scan pts", "seen", "true ΔV mm³",
               "reflected ΔV mm³", "ΔV error", "changed mean mm", "changed p95 mm", "closed", "applied",
               "refinements", "s", "target", "error"], [fmt(r) for r in rows]),
    ])


def describe(row: Row) -> str:
    return (f"{row.part_kind} '{row.what}': seen {row.seen:.2f} "
            f"ΔV {row.reflected_dv_mm3:.1f}/{row.true_dv_mm3:.1f} mm³ ({100 * row.volume_error:.1f} %) "
            f"closed {row.closed} {row.seconds:.1f} s {row.error}")


def main(argv: list[str] | None = None) -> int:
    return runner.run(argv, doc=__doc__ or "", parts_help="changed parts (default 40); a fifth as many unchanged scans",
                      section=SECTION, row_type=Row, plan=plan,
                      run_case=lambda seed, **kw: [run_case(seed, **kw)], markdown=markdown,
                      describe=describe)


if __name__ == "__main__":
    sys.exit(main())
