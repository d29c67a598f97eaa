"""``station simulate DEVICE ...``: run a simulated scanner in the foreground.

Each simulated device package (``simulators.<name>.cli``) adds its own
sub-parser through ``add_parser(subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib

DEVICES = ("nextengine", "digitizer", "ciclop")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run a simulated scanner (for tests and demos)",
                       description="Serve a simulated scanner over a simulated workpiece until stopped.")
    devices = p.add_subparsers(dest="device", metavar="DEVICE", required=True)
    for name in DEVICES:
        try:
            module = importlib.import_module(f"simulators.{name}.cli")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(f"simulators.{name}"):
                continue  # that simulator is not installed in this build
            raise
        module.add_parser(devices)
