"""``station register SOURCE TARGET [--json] [--seed S] [-o ALIGNED.ply]``."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from station.output import check_output_file, print_json, stdout_reserved

#: Formats the aligned source is written in, by the suffix of ``-o``: a
#: cloud only as PLY (its normals and fields kept), a mesh as any mesh format.
CLOUD_OUTPUT = (".ply",)
MESH_OUTPUT = (".ply", ".stl", ".obj", ".off", ".3mf")

if TYPE_CHECKING:  # the geometry stack (scipy, trimesh; Open3D when registering) loads in run()
    import numpy as np

    from core.registration.align import Registration
    from core.types import Geometry


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "register", help="align SOURCE onto TARGET from any pose",
        description="Find the rigid transform that lays SOURCE (a scan or a model) onto TARGET, "
                    "from any starting pose, including upside down. Models are sampled at a "
                    "density matched to the other input.")
    p.add_argument("source", help="scan or model to move (PLY, PCD, XYZ, CSV, STL, OBJ, OFF, 3MF, STEP)")
    p.add_argument("target", help="scan or model that stays put")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument("--seed", type=int, default=0, help="seed for the feature-matching step (default 0)")
    p.add_argument("-o", "--output",
                   help="write the aligned SOURCE here: a cloud as .ply, a model as .ply .stl .obj .off .3mf")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: building the parser (``station --help``,
    # any other command's start-up) should not pay for the geometry stack.
    from core.io.files import read_geometry
    from core.registration.align import register_geometry

    if args.output:
        check_output_file(args.output, MESH_OUTPUT, what="aligned source")
    with stdout_reserved() as stdout:
        source = read_geometry(args.source)
        if args.output and source.mesh is None:
            check_output_file(args.output, CLOUD_OUTPUT, what="aligned source (a point cloud)")
        target = read_geometry(args.target)
        result = register_geometry(source, target, seed=args.seed)
        if args.output:
            _write_aligned(args.output, source, result.transform)
        if args.json:
            print_json(stdout, {"source": str(args.source), "target": str(args.target),
                                **result.to_dict()})
        else:
            stdout.write(_human(result))
            stdout.flush()
    if args.output:
        print(f"wrote the aligned source to {args.output}", file=sys.stderr)
    return 0


def _write_aligned(path: str, source: Geometry, transform: np.ndarray) -> None:
    from core.io.files import write_mesh, write_ply

    if source.mesh is not None:
        mesh = source.mesh.copy()
        mesh.apply_transform(transform)
        write_mesh(path, mesh)
        return
    assert source.cloud is not None
    moved = source.cloud.transformed(transform)
    write_ply(path, moved.points, moved.normals, dict(moved.fields))


def _human(result: Registration) -> str:
    rows = "\n".join("    " + "  ".join(f"{v: .6g}" for v in row) for row in result.transform)
    lines = [
        "transform (source -> target):", rows,
        f"rmse {result.rmse:.4g}   fitness {result.fitness:.1%}   inlier distance "
        f"{result.inlier_distance:.3g}   candidate {result.candidate}   {result.seconds:.2f} s",
    ]
    if result.ambiguous and result.ambiguity is not None:
        lines.append(
            f"WARNING: ambiguous: another pose {result.ambiguity['rotation_deg']:.0f}° away scores "
            f"{result.ambiguity['score_ratio']:.0%} as well (symmetric part?): check the alignment")
    return "\n".join(lines) + "\n"
