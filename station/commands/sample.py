"""``station sample MODEL --density D | --count N -o OUT.ply``."""

from __future__ import annotations

import argparse
import math
import sys

from core.errors import InputError
from core.io.files import read_geometry, write_ply
from core.points.sampling import check_sample_memory, sample_mesh
from station.output import check_output_file, naming


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sample", help="sample a model's surface into a point cloud",
                       description="Area-weighted random points on a mesh (or STEP) surface, with face normals.")
    p.add_argument("model", help="mesh (STL, OBJ, OFF, PLY, 3MF) or STEP model")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--density", type=float, help="points per unit area (model units squared)")
    group.add_argument("--count", type=int, help="number of points")
    p.add_argument("-o", "--output", required=True, help="output point cloud (.ply)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.density is not None and not (args.density > 0 and math.isfinite(args.density)):
        raise InputError(f"--density must be a positive number, got {args.density}")
    if args.count is not None:
        if args.count <= 0:
            raise InputError(f"--count must be positive, got {args.count}")
        try:
            check_sample_memory(args.count)
        except InputError as exc:
            raise InputError(f"--count {args.count} refused: {exc.problem}") from None
    check_output_file(args.output, (".ply",), what="sample")
    geometry = read_geometry(args.model)
    with naming(args.model):
        if geometry.kind == "brep":
            from core.cad.sampling import sample_brep

            sample = sample_brep(geometry.brep, density=args.density, count=args.count, seed=args.seed)
        elif geometry.mesh is not None:
            sample = sample_mesh(geometry.mesh, density=args.density, count=args.count, seed=args.seed)
        else:
            raise InputError("is a point cloud; sample needs a mesh or STEP model", args.model)
    write_ply(args.output, sample.points, sample.normals, {"face_id": sample.face_index})
    print(f"wrote {len(sample.points)} points to {args.output}", file=sys.stderr)
    return 0
