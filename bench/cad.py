"""CAD reflection benchmark (issue 8): recovered face offset vs scanner noise, and time.

The paper's experiment: the L-shaped holder (``core.cad.parts.holder``,
hole radius 5 mm) with its hole filed 2.3 mm wider is scanned on the
simulated turntable (``simulate_scan``, 8 views) in a random rest pose with
range noise σ from 0.05 to 0.5 mm, registered to the B-rep by the shared
registration core (no ground-truth pose), and reflected with
``core.cad.reflect.reflect_step``. Reported: the recovered radius change
against 2.3 mm (robust peak, and the plain histogram bin the paper used),
the largest movement of any other face, the solid's validity, the wall
time of ``reflect_step``. Also the sanded (−1.0 mm) and built-up (+0.8 mm)
planar faces at 0.1 mm. Poses where the changed face is not seen count
as "unseen", not as errors.

Run ``.venv/bin/python bench/cad.py [--quick] [--seeds N] [--points N]``;
writes the ``cad`` section of ``bench/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.results import machine, table, write_section
from core.cad import parts
from core.cad.faces import describe_faces
from core.cad.offset import match_faces, moved_info, offset_faces
from core.cad.reflect import reflect_step
from core.cad.step import bounding_diagonal_mm, brep_geometry
from core.errors import CoreError
from core.types import Geometry
from simulators.noise import NoiseModel
from simulators.physics import simulate_scan

logger = logging.getLogger("bench.cad")

SIGMAS_MM = (0.05, 0.1, 0.2, 0.3, 0.5)


def _face(model: Geometry, kind: str, normal_z: float | None = None, offset_mm: float | None = None) -> int:
    for info in describe_faces(model.brep):
        if info.kind != kind:
            continue
        if normal_z is not None and abs(info.params["normal"][2] - normal_z) > 1e-9:
            continue
        if offset_mm is not None and abs(info.params["offset_mm"] - offset_mm) > 1e-9:
            continue
        return info.face_id
    raise LookupError(kind)


def run_case(model: Geometry, truth_shape, face_id: int, truth_mm: float, sigma_mm: float, seed: int,
             points: int, *, known_pose: bool = False) -> dict:
    """Scan the truly changed part, reflect, compare with the truth.

    With ``known_pose`` the true scan-to-model pose is handed over (no
    registration), which isolates the offset estimate from the alignment.
    """
    mesh = brep_geometry(truth_shape).mesh
    noise = NoiseModel(range_sigma_mm=sigma_mm)
    cloud, pose = simulate_scan(mesh, seed=seed, profile=noise)
    if len(cloud) > points:
        cloud = cloud.subset(np.sort(np.random.default_rng(seed).choice(len(cloud), points, replace=False)))
    started = time.perf_counter()
    try:
        result = reflect_step(model, cloud, seed=seed, transform=np.linalg.inv(pose) if known_pose else None)
    except CoreError as exc:
        return {"status": f"failed: {exc}", "seconds": time.perf_counter() - started}
    seconds = time.perf_counter() - started
    entry = result.report["faces"][face_id]
    row = {"seconds": seconds, "points": len(cloud), "valid": result.report["valid"],
           "status": entry["status"], "confidence": entry.get("peak_confidence", float("nan"))}
    if entry["status"] == "unseen":
        return row
    found = entry.get("offset_mm", float("nan"))
    row["error_mm"] = abs(found - truth_mm)
    row["histogram_error_mm"] = abs(entry.get("histogram_peak_mm", float("nan")) - truth_mm)
    # Every other face of the written solid against where it was.
    before = describe_faces(model.brep)
    expected = [moved_info(i, truth_mm if i.face_id == face_id else 0.0) for i in before]
    _, deviation = match_faces(expected, describe_faces(result.shape), size_mm=bounding_diagonal_mm(model.brep))
    row["others_mm"] = max(d for f, d in deviation.items() if f != face_id)
    row["wrong_faces"] = sorted(int(f) for f in result.report["offsets"] if int(f) != face_id)
    return row


def summarise(rows: list[dict]) -> list[object]:
    seen = [r for r in rows if "error_mm" in r]
    ok = [r for r in seen if r["status"] == "offset" and not r["wrong_faces"]]
    err = [r["error_mm"] for r in ok]
    hist = [r["histogram_error_mm"] for r in ok]
    failed = sum(1 for r in rows if r["status"].startswith("failed"))
    return [len(rows), failed, len(rows) - len(seen) - failed, len(ok),
            float(np.mean(err)) if err else float("nan"), float(np.max(err)) if err else float("nan"),
            float(np.mean(hist)) if hist else float("nan"),
            float(max((r["others_mm"] for r in ok), default=float("nan"))),
            all(r.get("valid", False) for r in ok),
            float(np.median([r["seconds"] for r in rows]))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="0.1 mm noise, one seed, hole only")
    parser.add_argument("--seeds", type=int, default=3, help="random poses per noise level")
    parser.add_argument("--points", type=int, default=30_000, help="scan points kept (random subset)")
    parser.add_argument("--no-write", action="store_true", help="print, do not touch RESULTS.md")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    logging.getLogger("core").setLevel(logging.ERROR)
    model = brep_geometry(parts.holder(hole_radius_mm=5.0))
    hole = _face(model, "cylinder")
    filed = parts.holder(hole_radius_mm=7.3)
    sigmas = (0.1,) if args.quick else SIGMAS_MM
    seeds = range(1) if args.quick else range(args.seeds)
    table_rows = []
    for sigma in sigmas:
        for known in (False, True):
            rows = [run_case(model, filed, hole, -2.3, sigma, 100 + s, args.points, known_pose=known)
                    for s in seeds]
            for r in rows:
                logger.info("hole σ=%.2f known=%s: %s", sigma, known, r)
            table_rows.append(["hole radius +2.3 mm", sigma, "true" if known else "registered", *summarise(rows)])
    if not args.quick:
        top = _face(model, "plane", normal_z=1.0, offset_mm=36.0)
        base = _face(model, "plane", normal_z=1.0, offset_mm=8.0)
        for label, face_id, truth in (("upright top sanded −1.0 mm", top, -1.0),
                                      ("base top built up +0.8 mm", base, 0.8)):
            shape = offset_faces(model.brep, {face_id: truth}).shape
            rows = [run_case(model, shape, face_id, truth, 0.1, 200 + s, args.points) for s in seeds]
            for r in rows:
                logger.info("%s: %s", label, r)
            table_rows.append([label, 0.1, "registered", *summarise(rows)])
    md = "\n".join([
        "## CAD reflection (`bench/cad.py`)",
        "",
        f"Machine: {machine()}.",
        "",
        "The paper's experiment on the L-shaped holder (B-rep made in OCP): the changed part is "
        "scanned on the simulated turntable (8 views, `NoiseModel(range_sigma_mm=σ)`, grazing "
        f"noise gain 1.5) in a random rest pose, {args.points} points kept, aligned either by the "
        "shared registration core (*registered*) or with the true pose (*true*, isolating the offset "
        "estimate), and reflected by `reflect_step`. *failed* = the registration refused the pair "
        "(RegistrationError). *error* = |recovered offset − "
        "truth| (robust peak: kernel-density mode, mean shift, 3σ trimmed mean); *hist error* = the "
        "plain histogram bin the paper used; *others* = largest movement of any other face of the "
        "updated solid; *unseen* = poses where the scanner saw too little of the face; *ok* = "
        "the face offset and no other face moved. Time = wall seconds of `reflect_step` "
        "(registration, change detection, face assignment, consensus, offset).",
        "",
        table(["change", "σ mm", "pose", "runs", "failed", "unseen", "ok", "mean error mm", "max error mm",
               "mean hist error mm", "others mm", "valid", "median s"], table_rows),
    ])
    print(md)
    if not args.no_write:
        write_section("cad", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
