"""``station reflect MODEL SCAN [SCAN ...] -o UPDATED [--json] [--seed S] [--tolerance T]``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from core.errors import InputError
from core.io.files import MESH_SUFFIXES, read_cloud, read_geometry, write_mesh
from station.output import check_output_file, naming, print_json, stdout_reserved

logger = logging.getLogger(__name__)

#: Formats an updated mesh model can be written as.
OUTPUT_SUFFIXES = (*MESH_SUFFIXES, ".ply")
#: A STEP model is updated as STEP.
STEP_SUFFIXES = (".step", ".stp")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reflect", help="carry the changes a scan shows into the model",
        description="Register SCAN to MODEL, find what was removed or added, and write the updated "
                    "model (closed, manifold, in MODEL's frame and units) to UPDATED.")
    p.add_argument("model", help="computer model: STL, OBJ, PLY, OFF, 3MF (or STEP)")
    p.add_argument("scan", nargs="+",
                   help="scan of the modified object, any pose (PLY, PCD, XYZ, ...); give several for "
                        "several placements (e.g. laid on its side to see what faced the table)")
    p.add_argument("-o", "--output", required=True,
                   help="updated model; its suffix names the format (.stl .obj .ply .off .3mf, .step for STEP)")
    p.add_argument("--json", action="store_true", help="print one JSON object describing what was done")
    p.add_argument("--seed", type=int, default=0, help="seed for the random choices (default 0)")
    p.add_argument("--tolerance", type=float, default=None,
                   help="smallest change to carry over, in model units (default: the measured level of detection)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.tolerance is not None and not args.tolerance > 0:
        raise InputError(f"--tolerance must be a positive number, got {args.tolerance}")
    step_model = Path(args.model).suffix.lower() in STEP_SUFFIXES
    check_output_file(args.output, STEP_SUFFIXES if step_model else OUTPUT_SUFFIXES, what="updated model")
    with stdout_reserved() as out:
        report = _reflect(Path(args.model), [Path(p) for p in args.scan], Path(args.output),
                          args.seed, args.tolerance)
        if args.json:
            print_json(out, report)
    return 0


def _reflect(model_path: Path, scan_paths: list[Path], output: Path, seed: int,
             tolerance: float | None) -> dict[str, Any]:
    geometry = read_geometry(model_path)
    if geometry.kind == "cloud":
        raise InputError("is a point cloud; reflect needs a mesh or STEP model", model_path)
    scans = [read_cloud(path) for path in scan_paths]
    if geometry.kind == "brep":
        scan = scans[0]
        if len(scans) > 1:
            from core.reflect.placements import merge_placements

            scan = merge_placements(geometry, scans, seed=seed, tolerance=tolerance).cloud
        with naming(model_path):
            report = _reflect_step(geometry, scan, output, seed, tolerance)
        report["scans"] = [str(p) for p in scan_paths]
        return report
    suffix = output.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise InputError(f"cannot write a mesh as {suffix or '(no suffix)'!r} "
                         f"(use one of {', '.join(OUTPUT_SUFFIXES)})", output)
    from core.reflect.mesh import reflect_mesh

    assert geometry.mesh is not None
    with naming(model_path):
        result = reflect_mesh(geometry.mesh, scans, seed=seed, tolerance=tolerance)
    write_mesh(output, result.mesh)
    report = result.to_dict()
    report.update({"model": str(model_path), "scan": str(scan_paths[0]),
                   "scans": [str(p) for p in scan_paths], "output": str(output)})
    applied = sum(1 for r in result.regions if r.action != "skipped")
    print(f"{applied} of {len(result.regions)} regions applied; wrote {output}", file=sys.stderr)
    return report


def _reflect_step(geometry: Any, scan: Any, output: Path, seed: int,
                  tolerance: float | None) -> dict[str, Any]:
    try:
        from core.cad.reflect import reflect_step
    except ModuleNotFoundError as exc:
        if exc.name not in ("core.cad.reflect", "core.cad"):
            raise
        raise InputError("STEP reflection is not available", geometry.path) from None
    result = reflect_step(geometry, scan, seed=seed, tolerance=tolerance)
    result.write(output)
    report = dict(result.report)
    report.update({"model": str(geometry.path), "output": str(output)})
    print(f"wrote {output}", file=sys.stderr)
    return report
