"""Change detection benchmark (issue 15): procedural parts nobody tuned for, fresh seeds every run.

Usage (from the repository root)::

    .venv/bin/python bench/changes.py --parts 12 --quick   # ~5 min signal; prints, RESULTS.md untouched
    .venv/bin/python bench/changes.py                      # full run: 40 parts + 14 unchanged pairs,
                                                           # writes the "changes" section of RESULTS.md
    .venv/bin/python bench/changes.py --seed S             # replay a whole run (master seed S)
    .venv/bin/python bench/changes.py --case SEED --keep /tmp/case   # replay one case, keep its files

Every run draws a fresh master seed (printed first) and from it one seed
per case (printed on every row). A case's seed alone decides everything
about it: ``seed % 10`` its type (0-5: removed/added at 0.1 mm noise,
6-7: removed/added at 0.5 mm, 8-9: an unchanged pair at 0.1/0.5 mm), then
the part (:mod:`bench.generate.parts`), the change (tool, spot anywhere
on the surface, size), both stable rest poses and the scanner noise.

Each case scans the old part and the new one (or the old one again) on the
simulated turntable (:mod:`simulators.physics`, ~80k points, 8 views, a
new stable rest pose each; the change's face not on the table in the new
scan, though it may have been in the old one), then runs ``station diff``
as a user does, once against the old scan (scan-to-scan) and once against
the old model (model-to-scan), and scores its ``changes.json`` and
``scan_labels.ply`` against the ground truth (:mod:`bench.generate.scans`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.generate import runner
from bench.generate.changes import make_change
from bench.generate.parts import make_part
from bench.generate.scans import (
    coverage_radius,
    point_truth,
    rest_pose,
    scan,
    seen_by,
    to_model,
)
from bench.generate.station import run_station
from bench.generate.surface import Surface

SECTION = "changes"
logger = logging.getLogger("bench.changes")

#: ``seed % 10`` -> (change, noise profile).
CASE_TYPES = ([("removed", "nextengine-macro"), ("added", "nextengine-macro")] * 3
              + [("removed", "digitizer"), ("added", "digitizer"),
                 ("unchanged", "nextengine-macro"), ("unchanged", "digitizer")])
SIGMA_MM = {"nextengine-macro": 0.1, "digitizer": 0.5}
NOISE = {"nextengine-macro": "0.1 mm", "digitizer": "0.5 mm"}
#: Nominal tool depth (or height) drawn per profile, mm.
DEPTH_MM = {"nextengine-macro": (1.0, 3.0), "digitizer": (3.0, 6.0)}
#: Truth bands in noise sigmas: changed surface at >= 3 sigma off the old
#: surface, unchanged at <= 1 sigma, in between not scored.
BAND_SIGMAS = (1.0, 3.0)
#: Fewer truly changed scored points than this: the case has no IoU (the scan or reference did not see it).
MIN_TRUTH_POINTS = 30
IOU_TARGET = 0.85
IOU_TARGET_COARSE = 0.6
COARSE_DEPTH_MM = 3.0
UNCHANGED_VOLUME_SHARE = 0.005


@dataclass
class Row:
    """One ``station diff`` of one case."""

    seed: int
    part_kind: str
    part: str
    change: str
    tool: str
    what: str
    profile: str
    reference: str
    depth_mm: float
    true_volume_mm3: float
    part_volume_mm3: float
    scan_points: int
    truth_points: int = 0
    unseen_points: int = 0
    iou: float = float("nan")
    sign: float = float("nan")
    regions: int = 0
    false_regions: int = 0
    found_volume_mm3: float = 0.0
    region_volume_mm3: float = 0.0
    refinements: int | None = None
    lod_mm: float = float("nan")
    seconds: float = 0.0
    exit: int = 0
    error: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def volume_err_pct(self) -> float:
        if self.true_volume_mm3 <= 0:
            return float("nan")
        return 100.0 * (self.found_volume_mm3 - self.true_volume_mm3) / self.true_volume_mm3

    @property
    def measurable(self) -> bool:
        return self.change != "unchanged" and (self.truth_points >= MIN_TRUTH_POINTS or self.exit != 0)


def plan(master: int, parts: int) -> list[int]:
    """Case seeds of a run: ``parts`` changed cases cycling the 8 changed types, a third as many unchanged pairs."""
    rng = np.random.default_rng(master)
    seeds = [int(rng.integers(1, 10**8)) * 10 + i % 8 for i in range(parts)]
    unchanged = [int(rng.integers(1, 10**8)) * 10 + (9 if j % 3 == 2 else 8)
                 for j in range(max(1, math.ceil(parts / 3)))]
    # An unchanged pair after every third changed case: a run stopped early has some of each.
    for j, seed in enumerate(unchanged):
        seeds.insert(min(4 * j + 3, len(seeds)), seed)
    return seeds


def run_case(seed: int, *, points: int, keep: Path | None = None) -> list[Row]:
    """Both comparisons of one case (see the module docstring)."""
    from core.io.files import write_mesh, write_ply

    kind, profile = CASE_TYPES[seed % 10]
    rng = np.random.default_rng([seed, 1])
    part = make_part(seed)
    sigma = SIGMA_MM[profile]
    band = (BAND_SIGMAS[0] * sigma, BAND_SIGMAS[1] * sigma)
    if kind == "unchanged":
        new_mesh, show, tool, what, depth, volume = part.mesh, None, "-", "unchanged", 0.0, 0.0
    else:
        change = make_change(part, seed, kind=kind, depth_mm=DEPTH_MM[profile])
        new_mesh, show, tool, what = change.mesh, change.normal, change.tool, change.description
        depth, volume = change.depth_mm, change.volume_mm3
    old_pose = rest_pose(part.mesh, rng)
    new_pose = rest_pose(new_mesh, rng, show=show)
    old_scan = scan(part.mesh, old_pose, profile=profile, seed=int(rng.integers(1 << 30)), points=points)
    new_scan = scan(new_mesh, new_pose, profile=profile, seed=int(rng.integers(1 << 30)), points=points)
    work = Path(tempfile.mkdtemp(prefix=f"bench-changes-{seed}-")) if keep is None else keep
    work.mkdir(parents=True, exist_ok=True)
    try:
        files = {"scan": work / "old_scan.ply", "model": work / "old_model.stl"}
        new_path = work / "new_scan.ply"
        for cloud, path in ((old_scan, files["scan"]), (new_scan, new_path)):
            write_ply(path, cloud.points, cloud.normals, dict(cloud.fields))
        write_mesh(files["model"], part.mesh)
        if keep is not None:
            write_mesh(work / "new_model.stl", new_mesh)
        old_surface, new_surface = Surface(part.mesh), Surface(new_mesh)
        truth = point_truth(to_model(new_scan.points, new_pose), old_surface, new_surface, band)
        old_model_points = to_model(old_scan.points, old_pose)
        covered = seen_by(old_model_points, coverage_radius(old_model_points, rng), truth.foot)
        rows = []
        for reference in ("scan", "model"):
            row = Row(seed, part.kind, part.name, kind, tool, what, profile, reference, depth, volume,
                      part.volume, len(new_scan))
            out = work / f"diff_{reference}"
            run = run_station(["diff", str(files[reference]), str(new_path), "--out", str(out)])
            row.seconds, row.exit = run.seconds, run.code
            if not run.ok:
                row.error = (run.traceback.strip().splitlines() or [""])[-1] if run.traceback else \
                    (run.stderr.strip().splitlines() or [""])[-1]
                row.iou = 0.0 if kind != "unchanged" else float("nan")
                row.truth_points = int((truth.changed & ~truth.ambiguous).sum())
            else:
                score(row, out, truth, covered if reference == "scan" else np.ones(len(new_scan), bool))
            rows.append(row)
        return rows
    finally:
        if keep is None:
            shutil.rmtree(work, ignore_errors=True)


def score(row: Row, out: Path, truth, covered: np.ndarray) -> None:
    """Fill ``row`` from one ``station diff`` output directory against the truth."""
    from core.changes.labels import label_arrays
    from core.io.files import read_cloud

    report = json.loads((out / "changes.json").read_text())
    labels = read_cloud(out / "scan_labels.ply")
    distance, region = label_arrays(labels.fields, len(labels))
    if len(distance) != len(truth.changed):
        raise RuntimeError(f"scan_labels.ply holds {len(distance)} points, the scan {len(truth.changed)}")
    regions = report.get("regions", [])
    refinements = report.get("refinements")
    row.refinements = None if refinements is None else len(refinements)
    row.lod_mm = float(report.get("level_of_detection") or float("nan"))
    row.regions = len(regions)
    row.region_volume_mm3 = float(sum(float(r.get("volume") or 0.0) for r in regions))
    row.found_volume_mm3 = float(sum(float(r.get("volume") or 0.0) for r in regions if r.get("kind") == row.change))
    # A region is false when most of its points lie on truly unchanged surface.
    unchanged = ~truth.changed & ~truth.ambiguous
    for r in regions:
        members = region == int(r["id"])
        if members.any() and unchanged[members].mean() > 0.5:
            row.false_regions += 1
    if row.change == "unchanged":
        return
    scored = covered & ~truth.ambiguous
    changed = truth.changed & scored
    row.truth_points = int(changed.sum())
    row.unseen_points = int((truth.changed & ~covered).sum())
    if row.truth_points < MIN_TRUTH_POINTS:
        row.notes.append("change not seen by both scans" if row.reference == "scan" else "change not seen")
        return
    detected = (region >= 0) & scored
    union = int((detected | changed).sum())
    row.iou = float((detected & changed).sum() / union) if union else float("nan")
    both = detected & changed
    if both.any():
        row.sign = float(np.mean(np.sign(distance[both]) == truth.sign[both]))


# -- the report ----------------------------------------------------------------------------

def summary_tables(rows: list[Row]) -> list[str]:
    from bench.generate.tables import grouped, median, share, verdict
    from bench.results import table

    changed = [r for r in rows if r.change != "unchanged"]
    fine = [r for r in changed if r.profile == "nextengine-macro" and r.measurable]
    coarse = [r for r in changed if r.profile == "digitizer" and r.measurable and r.depth_mm > COARSE_DEPTH_MM]
    unchanged = [r for r in rows if r.change == "unchanged"]
    lines = []
    targets = []
    for ref in ("scan", "model"):
        for kind in ("removed", "added"):
            group = [r for r in fine if r.reference == ref and r.change == kind]
            ok = [r.iou >= IOU_TARGET for r in group]
            targets.append([f"0.1 mm, {ref}-to-scan, {kind}: IoU ≥ {IOU_TARGET} on ≥ 95 %", share(ok),
                            verdict(bool(group) and sum(ok) >= 0.95 * len(group) if group else None)])
    zero = [r.regions == 0 for r in unchanged]
    worst = max((r.region_volume_mm3 / r.part_volume_mm3 for r in unchanged), default=0.0)
    targets.append(["unchanged pairs: 0 regions in ≥ 98 %", share(zero),
                    verdict(sum(zero) >= 0.98 * len(zero) if zero else None)])
    targets.append([f"unchanged pairs: region volume ≤ {100 * UNCHANGED_VOLUME_SHARE} % of the part",
                    f"worst {100 * worst:.2f} %", verdict(worst <= UNCHANGED_VOLUME_SHARE if unchanged else None)])
    for ref in ("scan", "model"):
        group = [r for r in coarse if r.reference == ref]
        ok = [r.iou >= IOU_TARGET_COARSE for r in group]
        targets.append([f"0.5 mm, {ref}-to-scan, deeper than {COARSE_DEPTH_MM:.0f} mm: IoU ≥ {IOU_TARGET_COARSE}",
                        share(ok), verdict(all(ok) if group else None)])
    crashed = [r for r in rows if r.exit not in (0, 1)]
    targets.append(["no traceback / crash of `station diff`", f"{len(crashed)} of {len(rows)} runs",
                    verdict(not crashed)])
    lines += ["### Targets (issue 15)", "", table(["target", "measured", ""], targets), ""]

    def summarise(group: list[Row]) -> list[object]:
        meas = [r for r in group if r.measurable]
        target = [r.iou >= (IOU_TARGET if r.profile == "nextengine-macro" else IOU_TARGET_COARSE) for r in meas]
        return [len(group), len(meas), median([r.iou for r in meas]), share(target),
                median([r.sign for r in meas]), median([abs(r.volume_err_pct) for r in meas]),
                sum(r.false_regions for r in group), median([r.seconds for r in group])]

    head = ["cases", "measurable", "median IoU", "IoU ≥ target", "sign", "median abs vol err %",
            "false regions", "median s"]
    def by_part(r: Row) -> tuple:
        return (NOISE[r.profile], r.reference, r.part_kind)

    def by_change(r: Row) -> tuple:
        return (NOISE[r.profile], r.reference, r.change, r.tool)

    lines += ["### Per class of part (changed cases)", "",
              table(["noise", "reference", "part", *head], grouped(changed, by_part, summarise)), ""]
    lines += ["### Per class of change", "",
              table(["noise", "reference", "change", "tool", *head], grouped(changed, by_change, summarise)), ""]

    def unchanged_summary(group: list[Row]) -> list[object]:
        return [len(group), share([r.regions == 0 for r in group]),
                max(100 * r.region_volume_mm3 / r.part_volume_mm3 for r in group),
                median([r.seconds for r in group])]

    lines += ["### Unchanged pairs", "",
              table(["noise", "reference", "part", "pairs", "0 regions", "max region volume % of part",
                     "median s"], grouped(unchanged, by_part, unchanged_summary)), ""]
    return lines


def case_table(rows: list[Row]) -> str:
    from bench.results import table

    def fmt(r: Row) -> list[object]:
        return [r.seed, r.part_kind, r.part, r.what, "0.1" if r.profile == "nextengine-macro" else "0.5",
                r.reference, r.depth_mm, r.true_volume_mm3, r.scan_points, r.truth_points, r.unseen_points,
                r.iou, r.sign, r.regions, r.false_regions, r.found_volume_mm3, r.volume_err_pct,
                "n/a" if r.refinements is None else r.refinements, r.lod_mm, r.seconds,
                "; ".join([*r.notes, r.error] if r.error else r.notes)]

    return table(["seed", "part", "shape", "change", "σ mm", "ref", "depth mm", "true ΔV mm³", "scan pts",
                  "true changed", "unseen", "IoU", "sign", "regions", "false", "found ΔV mm³", "vol err %",
                  "refinements", "LoD mm", "s", "notes"], [fmt(r) for r in rows])


def markdown(rows: list[Row], master: int | None, args: argparse.Namespace, wall_s: float) -> str:
    from bench.results import machine

    n_parts = len({r.seed for r in rows if r.change != "unchanged"})
    n_pairs = len({r.seed for r in rows if r.change == "unchanged"})
    replay = f"`--seed {master}`" if master is not None else "the case seeds below (`--case SEED`)"
    return "\n".join([
        "## Change detection (`bench/changes.py`)",
        "",
        f"Machine: {machine()}; code measured: {args.commit}; wall {wall_s / 60:.1f} min, "
        f"{runner.cpu_text(args)} ({'quick, ' if args.quick else ''}{args.points} points per scan).",
        "",
        f"Master seed {master} (replay: {replay}); {n_parts} changed parts and {n_pairs} unchanged pairs, "
        "each compared scan-to-scan and model-to-scan by `station diff` (in process, the command's own "
        "code path; outputs read back from `changes.json` and `scan_labels.ply`).",
        "",
        "Parts from `bench/generate/parts.py` (prismatic: blocks, brackets, channels with bores, "
        "counterbores, pockets, slots, bosses, ribs, thin walls, chamfers, fillets; turned: stepped "
        "shafts and bushes with bores, cross holes, grooves, flats, flanges; organic: smooth unions of "
        "random ellipsoids with noise; figure: lathe pieces and the knight at a random scale), 20-120 mm. "
        "Changes from `bench/generate/changes.py` anywhere on the surface (faces that stood on the table "
        "included): ball, slot, file stroke, drill, pocket removed; block, blob, handle glued on. "
        "Nominal depth 1-3 mm at 0.1 mm noise (`nextengine-macro`), 3-6 mm at 0.5 mm (`digitizer`). "
        "Each scan in a new stable rest pose (a hull facet the centre of mass falls inside), the "
        "changed face not on the table in the new scan.",
        "",
        "Truth per scan point: clean position = closest point of the new surface, depth = its distance "
        f"to the old surface; changed at ≥ {BAND_SIGMAS[1]:.0f} σ, unchanged at ≤ {BAND_SIGMAS[0]:.0f} σ, "
        "between not scored. Scan-to-scan scores only points whose old surface the reference scan saw "
        "(a reference point within its 12-neighbour radius; *unseen* = truly changed points left out). "
        f"A case with fewer than {MIN_TRUTH_POINTS} truly changed scored points is not measurable "
        "(its IoU is n/a). *false* = regions whose points lie mostly on truly unchanged surface; "
        "*vol err* = summed volume of the regions of the change's kind against the boolean's volume; "
        "*refinements* = length of `changes.json`'s `refinements` (n/a: the field is absent). "
        "A `station diff` that exits 1 (registration refused) scores IoU 0.",
        "",
        *summary_tables(rows),
        "### Every case",
        "",
        case_table(rows),
    ])


def describe(r: Row) -> str:
    return (f"{r.part_kind} '{r.what}' {r.profile} {r.reference}: "
            f"IoU {r.iou:.3f} sign {r.sign:.2f} regions {r.regions} (false {r.false_regions}) "
            f"vol {r.found_volume_mm3:.0f}/{r.true_volume_mm3:.0f} mm³ "
            f"refinements {'n/a' if r.refinements is None else r.refinements} {r.seconds:.1f} s"
            f"{' ' + r.error if r.error else ''}")


def main(argv: list[str] | None = None) -> int:
    return runner.run(argv, doc=__doc__ or "", parts_help="changed parts (default 40); a third as many unchanged pairs",
                      section=SECTION, row_type=Row, plan=plan, run_case=run_case, markdown=markdown,
                      describe=describe)


if __name__ == "__main__":
    sys.exit(main())
