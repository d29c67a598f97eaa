"""``station export V -o FILE [--scan|--model]``: a version's model (default) or scan."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from core.errors import InputError
from core.io.atomic import atomic_path
from station.cli import add_config_option
from station.commands.history import add_part_option
from station.config import config_from_args
from station.history import History
from station.output import check_output_file


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a version's model or scan to a file",
                       description="Copy a version's model (default) or scan out of the store. A model "
                                   "may be converted by suffix (STL, OBJ, OFF, PLY, 3MF).")
    add_config_option(p)
    p.add_argument("version", help="version id, v<id> or head (of --part)")
    add_part_option(p)
    p.add_argument("-o", "--output", required=True, help="file to write")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--model", dest="role", action="store_const", const="model", default="model")
    what.add_argument("--scan", dest="role", action="store_const", const="scan")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output_file(args.output, what=f"exported {args.role}")
    config = config_from_args(args)
    with History.from_config(config) as history:
        version = history.get(args.version, args.part)
        source = version.file(args.role)  # from the shop database, the first time, streamed
    output = Path(args.output)
    if output.suffix.lower() == source.suffix.lower():
        with atomic_path(output) as tmp:
            shutil.copyfile(source, tmp)
    elif args.role == "model":
        from core.io.files import read_mesh, write_mesh

        write_mesh(output, read_mesh(source))
    else:
        raise InputError(f"a scan is exported as {source.suffix} (got {output.suffix or 'no suffix'})", output)
    print(f"wrote version {version.id}'s {args.role} to {output}", file=sys.stderr)
    return 0
