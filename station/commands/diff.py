"""``station diff REFERENCE SCAN --out DIR [--json] [--tolerance T] [--seed S]``.

Finds the material removed and added between REFERENCE (the previous scan
or model: mesh, or STEP) and SCAN (the new scan, any pose) and writes
``changes.json``, ``scan_labels.ply``, ``deviation.png`` and
``histogram.png`` into DIR. With ``--json`` the content of
``changes.json`` is the only thing on stdout.

``station --config F diff V1 V2 --out DIR`` compares two versions of the
history instead (V1's model against V2's scan) when both arguments are
version references (``3``, ``v3``, ``head``) and neither is a file.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import sys
from pathlib import Path

from core.errors import InputError

logger = logging.getLogger(__name__)

_VERSION_REF = re.compile(r"^(?:v?\d+|head)$", re.IGNORECASE)


def is_version_ref(text: str) -> bool:
    """True for ``3``, ``v3`` or ``head`` that does not also name an existing file."""
    return bool(_VERSION_REF.match(text.strip())) and not Path(text).exists()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diff", help="find what changed between a previous scan or model and a new scan",
        description="Align SCAN to REFERENCE, find material removed and added (points where the "
                    "reference has no data are 'no data', never change) and write changes.json, "
                    "scan_labels.ply, deviation.png and histogram.png into --out.")
    from station.cli import add_config_option

    add_config_option(p)
    p.add_argument("reference", help="previous scan (PLY, PCD, XYZ...) or model (STL, OBJ, PLY mesh, STEP), "
                                     "or a version of the history (3, v3, head)")
    p.add_argument("scan", help="new scan of the modified object, in any pose, or a version of the history")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--json", action="store_true", help="print changes.json's content on stdout, nothing else")
    p.add_argument("--tolerance", type=float, default=None,
                   help="fixed threshold in the data's units instead of the measured level of detection")
    p.add_argument("--seed", type=int, default=0, help="seed for registration (same seed, same result)")
    p.add_argument("--part", default=None,
                   help="with two versions: the part 'head' means (default: this station's current part)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from station.output import check_output_dir

    if args.tolerance is not None and not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise InputError(f"--tolerance must be a positive number, got {args.tolerance}")
    check_output_dir(args.out)
    if is_version_ref(args.reference) and is_version_ref(args.scan):
        from station.commands import vdiff

        args.older, args.newer = args.reference, args.scan
        return vdiff.run(args)
    if args.json:
        from station.output import stdout_reserved

        with stdout_reserved() as real_stdout:
            text = _diff(args)
            real_stdout.write(text + "\n")
        return 0
    _diff(args)
    return 0


def _diff(args: argparse.Namespace) -> str:
    """Run the comparison, write the outputs, return changes.json's text."""
    from core.changes.detect import detect_changes
    from core.changes.report import changes_json, write_change_outputs
    from core.io.files import quiet_open3d, read_cloud, read_geometry

    reference = read_geometry(args.reference)
    scan = read_cloud(args.scan)
    with quiet_open3d():
        result = detect_changes(reference, scan, tolerance=args.tolerance, seed=args.seed)
    paths = write_change_outputs(result, args.out, reference=reference)
    text = changes_json(result)
    if not args.json:
        unit = f" {result.units}" if result.units else ""
        print(f"level of detection {result.level_of_detection:.4g}{unit}, "
              f"{int(result.no_data.sum())} of {len(result.distance)} scan points without reference data, "
              f"{len(result.regions)} region(s)")
        for r in result.regions:
            print(f"  region {r.id}: {r.kind}, {r.points} points, area {r.area:.4g}, volume {r.volume:.4g}, "
                  f"max depth {r.max_depth:.4g}")
        print(f"wrote {', '.join(str(p) for p in paths.values())}", file=sys.stderr)
    return text
